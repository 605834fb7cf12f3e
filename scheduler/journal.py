"""The per-night journal: ``captures/journal/<YYYY-MM-DD>.jsonl``.

One JSON object a line, appended and fsynced as the night goes (a line cut
by a power cut is dropped on open). A night may hold several runs: the one
the schedule started, a rerun after a crash that resumed it, a second run a
person asked for. Events, each with ``event``, ``run`` and ``time`` (UTC):

    run        a run starts: origin ("schedule" or "manual"), scheduled_for, plants, policy, pid
    resume     a run is taken up again: an unfinished one (after a crash, a stop or
               a restart), or a finished one whose failed plants are tried again
    recovered  what the crash left and was put right: removed, rows_restored, adopted
    retry      the camera or gimbal failed on a plant; it is tried again after a wait
    plant      a plant is done: status, image ("" when it failed), fallback, error, attempts
    stopped    the run stopped cleanly before its end: reason ("disk", "devices", "signal"), message
    finished   every plant was visited

A run is finished, stopped, or (no closing event: the process died)
interrupted. The captures themselves are the truth of what was imaged (an
image on disk commits a capture, see ``scheduler.captures``), so ``recover``
first reconciles the journal and the manifest with the night's folder.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2

from scheduler.captures import CaptureStore, append_durably, json_default, repair_cut_line, row_from_sidecar

JOURNAL_FOLDER = "journal"


@dataclass
class Run:
    id: str
    origin: str
    started: str
    plants: list[str]
    serves: list[str] = field(default_factory=list)  # scheduled fire times it was started or resumed for
    done: dict[str, str] = field(default_factory=dict)  # plant → its image in this run
    failed: dict[str, str] = field(default_factory=dict)  # plant → why (until a later try images it)
    fallbacks: dict[str, str] = field(default_factory=dict)  # plant → the fallback that framed it
    retries: int = 0
    resumes: int = 0
    state: str = "interrupted"  # until a closing event says "finished" or "stopped"
    stop_reason: str = ""
    stop_message: str = ""
    ended: str = ""

    @property
    def finished(self) -> bool:
        return self.state == "finished"


class Journal:
    def __init__(self, captures_root: str | Path, night: dt.date):
        self.night = night
        self.path = Path(captures_root) / JOURNAL_FOLDER / f"{night.isoformat()}.jsonl"
        repair_cut_line(self.path)

    def append(self, event: str, run: str, **fields: Any) -> dict[str, Any]:
        record = {"event": event, "run": run, "time": _utc_now(), **fields}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        append_durably(self.path, json.dumps(record, default=json_default) + "\n")
        return record

    def events(self) -> list[dict[str, Any]]:
        if not self.path.exists():
            return []
        return [json.loads(line) for line in self.path.read_text(encoding="utf-8").splitlines() if line.strip()]

    def runs(self) -> list[Run]:
        runs: dict[str, Run] = {}
        for record in self.events():
            _fold(runs, record)
        return list(runs.values())

    def to_take_up(self, *, failed_too: bool) -> Run | None:
        """The latest run, if it did not finish (or, with ``failed_too``, if it
        finished with plants failed): taking it up images only the plants it
        has no image of. A person who runs the night again after a camera
        dropped out on one plant wants that plant, not a second image of every
        other one."""
        runs = self.runs()
        if not runs:
            return None
        latest = runs[-1]
        return latest if not latest.finished or (failed_too and bool(latest.failed)) else None

    def serving(self, fire_time: str) -> Run | None:
        """The run that serves this scheduled fire time: one started or resumed
        for it, else one that started after it (a person ran the night by hand
        after the schedule missed it: the night is imaged, not to be imaged twice)."""
        fire = dt.datetime.fromisoformat(fire_time)
        runs = self.runs()
        return next((run for run in runs if fire_time in run.serves), None) or next(
            (run for run in runs if dt.datetime.fromisoformat(run.started) >= fire), None
        )

    def start_run(self, origin: str, plants: list[str], policy: str, scheduled_for: str | None) -> Run:
        run_id = uuid.uuid4().hex[:12]
        self.append(
            "run", run_id, origin=origin, scheduled_for=scheduled_for, plants=plants, policy=policy, pid=os.getpid()
        )
        return self._run(run_id)

    def resume(self, run: Run, scheduled_for: str | None) -> Run:
        self.append("resume", run.id, scheduled_for=scheduled_for, pid=os.getpid(), was=run.state)
        return self._run(run.id)

    def _run(self, run_id: str) -> Run:
        return next(run for run in self.runs() if run.id == run_id)


def _fold(runs: dict[str, Run], record: dict[str, Any]) -> None:
    """Apply one journal event to the runs it describes."""
    event, run = record["event"], runs.get(record["run"])
    if event == "run":
        runs[record["run"]] = Run(
            record["run"],
            record["origin"],
            record["time"],
            list(record["plants"]),
            serves=[record["scheduled_for"]] if record.get("scheduled_for") else [],
        )
        return
    if run is None:
        return  # a recovery note written before any run of this night
    if event == "resume":
        run.resumes += 1
        run.state = "interrupted"
        if record.get("scheduled_for"):
            run.serves.append(record["scheduled_for"])
    elif event == "retry":
        run.retries += 1
    elif event == "plant":
        _fold_plant(run, record)
    elif event in ("stopped", "finished"):
        run.state, run.ended = event, record["time"]
        run.stop_reason, run.stop_message = record.get("reason", ""), record.get("message", "")


def _fold_plant(run: Run, record: dict[str, Any]) -> None:
    plant = record["plant"]
    if record.get("image"):
        run.done[plant] = record["image"]
        run.failed.pop(plant, None)
        if record.get("fallback"):
            run.fallbacks[plant] = record["fallback"]
    else:
        run.failed[plant] = record.get("error", "")


@dataclass
class Recovery:
    removed: list[str] = field(default_factory=list)  # unfinished captures' files deleted
    rows_restored: list[str] = field(default_factory=list)  # finished captures whose row the crash lost
    adopted: list[str] = field(default_factory=list)  # plants this run had imaged without the journal knowing

    def __bool__(self) -> bool:
        return bool(self.removed or self.rows_restored or self.adopted)

    def describe(self) -> str:
        parts = [
            f"{len(self.removed)} unfinished file(s) removed" if self.removed else "",
            f"{len(self.rows_restored)} manifest row(s) restored" if self.rows_restored else "",
            f"{len(self.adopted)} capture(s) adopted" if self.adopted else "",
        ]
        return ", ".join(p for p in parts if p)


def recover(store: CaptureStore, journal: Journal, run: Run | None) -> Recovery:
    """Put a night right after a crash: delete unfinished captures, restore the
    manifest rows of finished ones, and tell the journal which plants of
    ``run`` were imaged before it could write so (they are not imaged twice)."""
    recovery = Recovery(removed=store.remove_unfinished(journal.night))
    listed = {row["image"] for row in store.rows() if row.get("image")}
    for paths, sidecar in store.finished_captures(journal.night):
        image = store.relative(paths.image)
        if image not in listed:
            store.append(row_from_sidecar(sidecar, image, store.relative(paths.sidecar)))
            recovery.rows_restored.append(image)
        plant = sidecar.get("plant_id")
        if run is not None and sidecar.get("run") == run.id and plant not in run.done:
            journal.append(
                "plant",
                run.id,
                plant=plant,
                status=sidecar.get("status"),
                image=image,
                fallback=sidecar.get("fallback", ""),
                error=sidecar.get("error", ""),
                attempts=sidecar.get("attempts", 1),
                adopted=True,
            )
            run.done[plant] = image
            recovery.adopted.append(plant)
    if recovery:
        journal.append(
            "recovered",
            run.id if run else "",
            removed=recovery.removed,
            rows_restored=recovery.rows_restored,
            adopted=recovery.adopted,
        )
    return recovery


def audit_night(store: CaptureStore, night: dt.date, decode: bool = True) -> list[str]:
    """Every way the night's files break the captures contract, one line each
    (empty: consistent): leftovers of unfinished captures, images that do not
    decode, images without exactly one manifest row, rows whose files are
    missing, and a plant imaged twice in one run."""
    problems = [f"left over: {path}" for path in _leftovers(store, night)]
    rows = [row for row in store.rows() if row.get("night") == night.isoformat() and row.get("image")]
    counts: dict[str, int] = {}
    for row in rows:
        counts[row["image"]] = counts.get(row["image"], 0) + 1
        if not (store.root / row["image"]).exists() or not (store.root / row["sidecar"]).exists():
            problems.append(f"manifest row for a missing file: {row['image']}")
    per_run: dict[tuple[str, str], list[str]] = {}
    for paths, sidecar in store.finished_captures(night):
        image = store.relative(paths.image)
        if counts.get(image, 0) != 1:
            problems.append(f"{image}: {counts.get(image, 0)} manifest rows (want 1)")
        if decode and cv2.imread(str(paths.image), cv2.IMREAD_UNCHANGED) is None:
            problems.append(f"{image}: does not decode")
        per_run.setdefault((sidecar.get("run", ""), sidecar.get("plant_id", "")), []).append(image)
    problems += [
        f"plant {plant} imaged {len(images)} times in run {run}: {', '.join(images)}"
        for (run, plant), images in per_run.items()
        if run and len(images) > 1
    ]
    return problems


def _leftovers(store: CaptureStore, night: dt.date) -> list[str]:
    folder = store.night_folder(night)
    if not folder.is_dir():
        return []
    paths = list(folder.glob(".*.tmp")) + [p for p in folder.glob("*.json") if not p.with_suffix(".png").exists()]
    paths += [p for p in folder.glob("*.png") if not p.with_suffix(".json").exists()]
    return sorted(store.relative(p) for p in paths)


def _utc_now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="milliseconds")
