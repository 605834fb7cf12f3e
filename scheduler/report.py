"""One night on one HTML page (``selfcam report --night YYYY-MM-DD``): a contact
sheet of the night's images, each plant's status, its steps, the fallbacks,
retries, failures, stops and crash recoveries, and the consistency audit of
the night's files. The page is a single file: thumbnails are embedded, so it
can be mailed or archived as it is, and it puts no image into the captures
folder for PlantCV to trip over."""

from __future__ import annotations

import base64
import datetime as dt
import html
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2

from rig.files import atomic_write_text
from scheduler.captures import CaptureStore
from scheduler.journal import JOURNAL_FOLDER, Journal, Run, audit_night

THUMB_WIDTH = 240
REPORTS_FOLDER = "reports"


@dataclass
class NightRecord:
    captures: Path
    night: dt.date
    rows: list[dict[str, str]]  # the night's manifest rows, in order
    sidecars: dict[str, dict[str, Any]]  # image path → its sidecar
    events: list[dict[str, Any]]
    runs: list[Run]
    audit: list[str]


def gather(captures: str | Path, night: dt.date) -> NightRecord:
    store = CaptureStore(captures)
    journal = Journal(store.root, night)
    rows = [row for row in store.rows() if row.get("night") == night.isoformat()]
    sidecars = {store.relative(paths.image): sidecar for paths, sidecar in store.finished_captures(night)}
    return NightRecord(store.root, night, rows, sidecars, journal.events(), journal.runs(), audit_night(store, night))


def nights_on_record(captures: str | Path) -> list[str]:
    """Nights with a journal or a manifest row, for the message when one is asked for that has neither."""
    store = CaptureStore(captures)
    journals = {p.stem for p in (store.root / JOURNAL_FOLDER).glob("*.jsonl")}
    return sorted(journals | {row["night"] for row in store.rows() if row.get("night")})


def write_report(record: NightRecord, out: Path, site_name: str = "") -> Path:
    atomic_write_text(out, render(record, site_name))
    return out


def default_report_path(captures: Path, night: dt.date) -> Path:
    return captures / REPORTS_FOLDER / f"{night.isoformat()}.html"


def render(record: NightRecord, site_name: str = "") -> str:
    title = f"selfcam night {record.night.isoformat()}" + (f" — {site_name}" if site_name else "")
    body = [
        f"<h1>{_e(title)}</h1>",
        _runs_section(record),
        _contact_sheet(record),
        _plants_section(record),
        _steps_section(record),
        _problems_section(record),
        _audit_section(record),
    ]
    return (
        f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{_e(title)}</title>'
        f"<style>{STYLE}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n"
    )


STYLE = """
body{font-family:system-ui,sans-serif;margin:1.5em;color:#222}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:2px 6px;font-size:90%}
th{background:#f3f3f3}.sheet{display:flex;flex-wrap:wrap;gap:10px}
figure{margin:0;width:240px}figure img{width:240px;display:block}figcaption{font-size:80%}
.converged{color:#17702a}.not_converged{color:#9a6700}.failed,.problem{color:#b42318;font-weight:bold}
details{margin:.3em 0}
"""


def _runs_section(record: NightRecord) -> str:
    if not record.runs:
        return "<h2>Runs</h2><p>No journal for this night (captures made before the journal existed).</p>"
    rows = [
        [
            run.id,
            run.origin,
            run.started,
            run.ended or "-",
            run.state + (f" ({run.stop_reason})" if run.stop_reason else ""),
            run.resumes,
            len(run.done),
            len(run.failed),
            len(run.fallbacks),
            run.retries,
            run.stop_message,
        ]
        for run in record.runs
    ]
    return "<h2>Runs</h2>" + _table(
        [
            "run",
            "origin",
            "started (UTC)",
            "ended (UTC)",
            "state",
            "resumes",
            "imaged",
            "failed",
            "fallbacks",
            "retries",
            "message",
        ],
        rows,
    )


def _in_roster_order(record: NightRecord, rows: list[dict[str, str]]) -> list[dict[str, str]]:
    """Rows by the plants' order on the roster (as the last run listed them), then by time."""
    order = {plant: index for index, plant in enumerate(record.runs[-1].plants)} if record.runs else {}
    return sorted(rows, key=lambda row: (order.get(row["plant_id"], len(order)), row["plant_id"], row["time"]))


def _contact_sheet(record: NightRecord) -> str:
    figures = []
    for row in _in_roster_order(record, record.rows):
        if not row.get("image") or row["image"] not in record.sidecars:
            continue
        thumb = _thumbnail(record.captures / row["image"])
        caption = (
            f"<b>{_e(row['plant_id'])}</b> {_e(row['time'][11:19])} "
            f'<span class="{_e(row["status"])}">{_e(row["status"])}</span> zoom {_e(row["zoom"])}'
            + (f" · fallback {_e(row['fallback'])}" if row.get("fallback") else "")
        )
        image = (
            f'<img alt="{_e(row["image"])}" src="data:image/jpeg;base64,{thumb}">'
            if thumb
            else '<p class="problem">does not decode</p>'
        )
        figures.append(f"<figure>{image}<figcaption>{caption}</figcaption></figure>")
    return "<h2>Contact sheet</h2>" + (
        f'<div class="sheet">{"".join(figures)}</div>' if figures else "<p>No images this night.</p>"
    )


def _thumbnail(path: Path) -> str:
    image = cv2.imread(str(path))
    if image is None:
        return ""
    height, width = image.shape[:2]
    small = cv2.resize(image, (THUMB_WIDTH, max(1, round(height * THUMB_WIDTH / width))), interpolation=cv2.INTER_AREA)
    ok, jpeg = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 80])
    return base64.b64encode(jpeg.tobytes()).decode("ascii") if ok else ""


def _plants_section(record: NightRecord) -> str:
    rows = [
        [
            row["plant_id"],
            record.sidecars.get(row["image"], {}).get("name", ""),
            f'<span class="{_e(row["status"])}">{_e(row["status"])}</span>',
            row["steps"],
            row["pan"],
            row["tilt"],
            row["zoom"],
            row["policy"],
            row["fallback"] or "-",
            record.sidecars.get(row["image"], {}).get("attempts", "-"),
            row["image"] or "-",
            row["error"],
        ]
        for row in _in_roster_order(record, record.rows)
    ]
    rows += [
        [plant, "", '<span class="failed">not imaged</span>', "", "", "", "", "", "", "", "-", why]
        for plant, why in _not_imaged(record).items()
    ]
    return "<h2>Plants</h2>" + _table(
        [
            "plant",
            "name",
            "status",
            "moves",
            "pan °",
            "tilt °",
            "zoom",
            "policy",
            "fallback",
            "tries",
            "image",
            "why / error",
        ],
        rows,
        raw_columns={2},
    )


def _not_imaged(record: NightRecord) -> dict[str, str]:
    """Plants the last run was to image that it never reached, and why."""
    if not record.runs:
        return {}
    run, with_rows = record.runs[-1], {row["plant_id"] for row in record.rows}
    left = [p for p in run.plants if p not in run.done and p not in with_rows]
    reason = (
        f"the run stopped ({run.stop_reason}): {run.stop_message}"
        if run.stop_reason
        else ("the run was interrupted" if run.state == "interrupted" else "")
    )
    return {plant: reason for plant in left}


def _steps_section(record: NightRecord) -> str:
    parts = []
    for image, sidecar in record.sidecars.items():
        trace = sidecar.get("trace") or []
        runs = "; ".join(
            f"{r['policy']}: {r['outcome']}" + (f" ({r['reason']})" if r.get("reason") else "")
            for r in sidecar.get("policy_runs") or []
        )
        rows = [
            [
                s.get("step"),
                s.get("policy", ""),
                _num(s.get("pan")),
                _num(s.get("tilt")),
                s.get("zoom"),
                _num(s.get("dx")),
                _num(s.get("dy")),
                s.get("dz"),
                s.get("converged"),
            ]
            for s in trace
        ]
        parts.append(
            f"<details><summary>{_e(sidecar.get('plant_id', image))}: {len(trace)} frames"
            f"{' — ' + _e(runs) if runs else ''}</summary>"
            + _table(["step", "policy", "pan °", "tilt °", "zoom", "dx", "dy", "dz", "converged"], rows)
            + "</details>"
        )
    return "<h2>Steps</h2>" + ("".join(parts) or "<p>No images this night.</p>")


def _problems_section(record: NightRecord) -> str:
    rows = [
        [e["time"], e["event"], e.get("plant", ""), _event_detail(e)]
        for e in record.events
        if e["event"] in ("retry", "stopped", "recovered", "resume")
        or (e["event"] == "plant" and (e.get("error") or e.get("fallback")))
    ]
    return "<h2>Fallbacks, retries and errors</h2>" + (
        _table(["time (UTC)", "event", "plant", "detail"], rows) if rows else "<p>None: a clean night.</p>"
    )


def _event_detail(event: dict[str, Any]) -> str:
    kind = event["event"]
    if kind == "retry":
        return f"try {event['attempt']} after {event['after_s']:g} s: {event['error']}"
    if kind == "stopped":
        return f"{event['reason']}: {event['message']}"
    if kind == "recovered":
        return json.dumps({k: event[k] for k in ("removed", "rows_restored", "adopted")})
    if kind == "resume":
        return f"run taken up again (was {event.get('was', '?')})"
    detail = f"{event['status']}" + (f", fallback {event['fallback']}" if event.get("fallback") else "")
    return detail + (f": {event['error']}" if event.get("error") else "")


def _audit_section(record: NightRecord) -> str:
    if not record.audit:
        return (
            "<h2>Consistency</h2><p>The night's files are consistent: every image decodes, has its sidecar "
            "and one manifest row; no plant was imaged twice in a run; nothing half-written.</p>"
        )
    return "<h2>Consistency</h2><ul>" + "".join(f'<li class="problem">{_e(p)}</li>' for p in record.audit) + "</ul>"


def _table(header: list[str], rows: list[list[Any]], raw_columns: set[int] = frozenset()) -> str:
    head = "".join(f"<th>{_e(h)}</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(f"<td>{cell if i in raw_columns else _e(cell)}</td>" for i, cell in enumerate(row)) + "</tr>"
        for row in rows
    )
    return f"<table><tr>{head}</tr>{body}</table>"


def _num(value: Any) -> str:
    return f"{value:+.4f}" if isinstance(value, float) else ("" if value is None else str(value))


def _e(value: Any) -> str:
    return html.escape("" if value is None else str(value))
