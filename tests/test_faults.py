"""Fault injection on the nightly run: devices that drop out, a model that
misbehaves, a full disk, processes killed at random points, and a soak of 30
nights with random faults. Each fault handled is counted; the summary is
printed at the end of the module (pytest's terminal summary)."""

from __future__ import annotations

import datetime as dt
import json
import math
import random
import resource
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import cv2
import pytest

from bench.faults import Fault, FaultPlan
from bench.soak import DiskGauge, EarlierCaptures, MisbehavingPolicy, faulty_rigs, soak
from rig.cameras import CameraError
from scheduler.captures import CaptureStore
from scheduler.cli import main
from scheduler.journal import Journal, audit_night
from scheduler.rigs import build_rig
from scheduler.roster import load_roster
from scheduler.runner import NightHooks, NightOutcome, NightRequest, run_night
from scheduler.site import load_site
from tests.conftest import REPO
from tests.night_sites import SIX_PLANTS, shrink

SUMMARY: Counter = Counter()
NIGHT = "2026-12-08"  # the sim site's day 7


@pytest.fixture(scope="module", autouse=True)
def fault_summary(request):
    """Print what was injected and handled once the module's tests are done."""
    yield
    if not SUMMARY:
        return
    capture = request.config.pluginmanager.getplugin("capturemanager")
    with capture.global_and_fixture_disabled():
        print("\n--- fault-injection summary (times each fault was injected and handled as required) ---")
        for name, count in sorted(SUMMARY.items()):
            print(f"{name:<84} {count:>5}")


@pytest.fixture
def small_site(sim_site: Path) -> Path:
    """The test site at 320×180."""
    return shrink(sim_site)


def edit_site(site_path: Path, **keys) -> Path:
    """Set keys of the [site] table (the test site's first table)."""
    text = site_path.read_text()
    lines = "".join(f"{key} = {json.dumps(value)}\n" for key, value in keys.items())
    site_path.write_text(text.replace('output = "captures"\n', 'output = "captures"\n' + lines, 1))
    return site_path


def run(site_path: Path, hooks: NightHooks = NightHooks(), day: int = 7) -> NightOutcome:
    site = load_site(site_path)
    roster = load_roster(site.roster_path, site.limits)
    night = dt.date(2026, 12, 1) + dt.timedelta(days=day)
    return run_night(NightRequest(site, roster, night, day), hooks=hooks)


def store_of(site_path: Path) -> CaptureStore:
    return CaptureStore(site_path.parent / "captures")


def night_of(site_path: Path) -> tuple[CaptureStore, Journal, list[dict]]:
    store = store_of(site_path)
    journal = Journal(store.root, dt.date.fromisoformat(NIGHT))
    return store, journal, [r for r in store.rows() if r["night"] == NIGHT]


def assert_consistent(site_path: Path, plants: int = 3) -> None:
    store, journal, rows = night_of(site_path)
    assert audit_night(store, journal.night) == []
    images = sorted((store.root / NIGHT).glob("*.png"))
    assert sorted(p.name.split("_")[0] for p in images) == sorted({p.name.split("_")[0] for p in images})
    assert len(images) == plants
    assert journal.runs()[-1].finished


# -- camera and gimbal ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "device, fault, kind",
    [
        ("camera", Fault("dropout", at_call=2, calls=2), "camera dropout (2 frames lost)"),
        ("camera", Fault("bad_frame", at_call=3), "camera torn frame"),
        ("camera", Fault("unplug", at_call=4, seconds=5.0), "camera unplugged 5 s (USB replugged)"),
        ("gimbal", Fault("dropout", at_call=2), "gimbal serial reply lost"),
        ("gimbal", Fault("alarm", at_call=3), "gimbal alarm"),
        ("gimbal", Fault("unplug", at_call=2, seconds=5.0), "gimbal USB serial unplugged 5 s"),
    ],
)
def test_a_device_that_drops_out_briefly_is_retried_with_backoff(small_site, device, fault, kind):
    plans: list[FaultPlan] = []
    faults = {"camera": [], "gimbal": [], device: [fault]}
    outcome = run(small_site, NightHooks(build_rig=faulty_rigs(faults["camera"], faults["gimbal"], plans)))
    fired = [f for plan in plans for f in plan.fired]
    assert fired and outcome.complete
    store, journal, rows = night_of(small_site)
    retries = [e for e in journal.events() if e["event"] == "retry"]
    assert len(retries) == len(fired)  # every error that ended a try is in the journal
    assert [r["after_s"] for r in retries] == [2.0 * 2**i for i in range(len(retries))]  # 2, 4, 8 s...
    assert all(r["status"] != "failed" for r in rows)
    if fault.kind == "unplug":
        assert sum(plan.reconnects for plan in plans) == 1
    assert_consistent(small_site)
    SUMMARY[f"{kind}: retried, plant imaged, retries in the journal"] += 1


def a_night_whose_camera_outlasts_the_retries_on_the_first_plant(site_path: Path) -> NightOutcome:
    """The camera is unplugged for 20 s at the first frame: longer than A1's
    retries (2 + 4 + 8 s), back for the others."""
    return run(site_path, NightHooks(build_rig=faulty_rigs([Fault("unplug", at_call=1, seconds=20.0)], [], [])))


def test_a_device_gone_longer_than_the_retries_skips_the_plant_with_its_reason(small_site):
    outcome = a_night_whose_camera_outlasts_the_retries_on_the_first_plant(small_site)
    store, journal, rows = night_of(small_site)
    first = rows[0]
    assert first["plant_id"] == "A1" and first["status"] == "failed" and first["image"] == ""
    assert "CameraError" in first["error"] and "unplugged" in first["error"] and "(4 tries)" in first["error"]
    assert [r["status"] != "failed" for r in rows[1:]] == [True, True]  # the night went on once it was back
    assert not outcome.complete and not outcome.progress.stopped
    assert audit_night(store, journal.night) == []
    SUMMARY["camera unplugged 20 s (> retries): plant skipped, reason in manifest, night goes on"] += 1


def test_the_night_run_again_by_hand_images_only_the_plant_that_failed(small_site, capsys):
    a_night_whose_camera_outlasts_the_retries_on_the_first_plant(small_site)
    _, journal, _ = night_of(small_site)
    assert journal.runs()[-1].finished and list(journal.runs()[-1].failed) == ["A1"]
    code = main(["night", "--site", str(small_site), "--day", "7", "--quiet"])
    assert code == 0 and "taking up run" in capsys.readouterr().out
    runs = journal.runs()
    assert len(runs) == 1 and runs[0].resumes == 1 and runs[0].failed == {}
    assert [e["plant"] for e in journal.events() if e["event"] == "plant"] == ["A1", "A2", "B3", "A1"]
    assert_consistent(small_site)
    assert main(["night", "--site", str(small_site), "--day", "7", "--quiet"]) == 0  # all imaged: a new run
    assert len(journal.runs()) == 2
    SUMMARY["a finished night with a failed plant, run again by hand: only that plant imaged"] += 1


def test_the_schedule_and_fresh_do_not_take_up_a_finished_night(small_site):
    a_night_whose_camera_outlasts_the_retries_on_the_first_plant(small_site)
    site = load_site(small_site)
    roster = load_roster(site.roster_path, site.limits)
    night = dt.date.fromisoformat(NIGHT)
    later = (dt.datetime.now(dt.UTC) + dt.timedelta(hours=1)).isoformat()  # a test by hand, then the night
    for request in (
        NightRequest(site, roster, night, 7, origin="schedule", scheduled_for=later),
        NightRequest(site, roster, night, 7, fresh=True),
    ):
        outcome = run_night(request)
        assert not outcome.resumed and len(outcome.results) == 3
    assert len(night_of(small_site)[1].runs()) == 3


def test_a_dead_device_stops_the_night_and_a_rerun_completes_it(small_site, capsys):
    edit_site(small_site, stop_after_failed_plants=2)
    outcome = run(small_site, NightHooks(build_rig=faulty_rigs([], [Fault("unplug", 1, seconds=math.inf)], [])))
    assert outcome.progress.stopped == "devices" and len(outcome.results) == 3
    store, journal, rows = night_of(small_site)
    assert [r["status"] for r in rows] == ["failed", "failed", "failed"]  # every plant recorded
    assert rows[2]["error"].startswith("not tried: the night stopped: 2 plants in a row failed")
    assert journal.runs()[-1].state == "stopped"
    code = main(["night", "--site", str(small_site), "--day", "7", "--quiet"])
    assert code == 0 and "taking up run" in capsys.readouterr().out
    assert_consistent(small_site)
    SUMMARY["gimbal dead: night stopped after 2 failed plants, the rest recorded, rerun completed it"] += 1


class Enumerating:
    """A rig that is not there for its first ``absent`` openings (a USB camera
    still enumerating after a power cut), then is."""

    def __init__(self, absent: int):
        self.absent, self.openings = absent, 0

    def __call__(self, site, roster, day):
        self.openings += 1
        if self.openings <= self.absent:
            raise CameraError("no camera at /dev/video0")
        return build_rig(site, roster, day)


@pytest.mark.parametrize("absent, complete", [(2, True), (10, False)])
def test_a_rig_absent_when_the_night_starts_is_waited_for_then_given_up(small_site, absent, complete):
    edit_site(small_site, retry_backoff_s=0.01)
    outcome = run(small_site, NightHooks(build_rig=Enumerating(absent)))
    store, journal, rows = night_of(small_site)
    retries = [e for e in journal.events() if e["event"] == "retry"]
    assert outcome.complete is complete and all("opening the rig: CameraError" in e["error"] for e in retries)
    if complete:
        assert len(retries) == 2
        assert_consistent(small_site)
        SUMMARY["rig absent at night start (camera enumerating): waited for, night completed"] += 1
    else:
        assert len(retries) == 3 and outcome.progress.stopped == "devices" and rows == []
        assert journal.runs()[-1].stop_reason == "devices"
        SUMMARY["rig never there: night stopped (devices), recorded, resumable"] += 1


# -- the model ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kind, why",
    [
        ("nan", "non-finite"),
        ("raise", "RuntimeError"),
        ("oscillate", "oscillating"),
        ("wander", "max_wander_deg"),
        ("stall", "not converged"),
    ],
)
def test_a_misbehaving_model_falls_back_to_the_classical_policy(small_site, kind, why):
    outcome = run(small_site, NightHooks(wrap_policy=lambda p: MisbehavingPolicy(p, kind)))
    assert outcome.complete
    store, journal, rows = night_of(small_site)
    assert [r["fallback"] for r in rows] == ["classical"] * 3
    assert all(why in r["error"] and r["policy"] == "faulty-model" for r in rows)
    centred = [r for r in rows if abs(float(r["truth_dx"])) < 0.05 and abs(float(r["truth_dy"])) < 0.05]
    assert len(centred) >= 2  # the classical policy framed them
    sidecar = json.loads((store.root / rows[0]["sidecar"]).read_text())
    assert [run["outcome"] for run in sidecar["policy_runs"]][0] in ("misbehaved", "not_converged")
    assert_consistent(small_site)
    SUMMARY[f"model {kind}: classical fallback used and recorded"] += 1


def test_when_the_fallback_misbehaves_too_the_stored_position_is_imaged(small_site):
    hooks = NightHooks(
        wrap_policy=lambda p: MisbehavingPolicy(p, "nan"),
        wrap_fallback=lambda p: MisbehavingPolicy(p, "oscillate", name=p.name),
    )
    assert run(small_site, hooks).complete
    store, journal, rows = night_of(small_site)
    roster = {p.id: p for p in load_roster(small_site.parent / "roster.toml", load_site(small_site).limits).plants}
    for row in rows:
        assert row["fallback"] == "stored_position" and "non-finite" in row["error"] and "oscillating" in row["error"]
        plant = roster[row["plant_id"]]
        assert float(row["pan"]) == pytest.approx(plant.pan, abs=0.11) and int(row["zoom"]) == plant.zoom
    assert_consistent(small_site)
    SUMMARY["model and fallback both misbehave: stored position imaged and recorded"] += 1


# -- the disk -------------------------------------------------------------------------------------


def test_too_little_disk_stops_the_night_before_a_capture_with_a_clear_message(small_site, capsys):
    edit_site(small_site, min_free_mb=10**7)  # 10 TB: more than this disk has
    assert main(["night", "--site", str(small_site), "--day", "7", "--quiet"]) == 1
    out = capsys.readouterr().out
    assert "STOPPED (disk)" in out and "below the site's min_free_mb = 10000000" in out
    store, journal, rows = night_of(small_site)
    assert rows == [] and not (store.root / NIGHT).exists()
    assert journal.runs()[-1].stop_reason == "disk"
    small_site.write_text(small_site.read_text().replace("min_free_mb = 10000000\n", ""))
    assert main(["night", "--site", str(small_site), "--day", "7", "--quiet"]) == 0
    assert_consistent(small_site)
    SUMMARY["disk below min_free_mb: stopped before capturing, message, rerun completed"] += 1


def test_a_disk_filling_mid_night_stops_cleanly_and_the_rerun_does_not_duplicate(small_site):
    outcome = run(small_site, NightHooks(free_bytes=DiskGauge(passes=1)))
    assert outcome.progress.stopped == "disk" and [r.plant.id for r in outcome.results] == ["A1"]
    outcome = run(small_site)
    assert outcome.resumed and outcome.already_done == ["A1"] and [r.plant.id for r in outcome.results] == ["A2", "B3"]
    assert_consistent(small_site)
    SUMMARY["disk filled after one plant: stopped, rerun imaged only the rest"] += 1


def _limit_file_size(max_bytes: int):
    def limit() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit then fails with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (max_bytes, max_bytes))

    return limit


def test_a_write_that_fails_for_space_leaves_nothing_half_written(small_site):
    """A real failing write: the kernel refuses files over 40 kB in the child,
    so the first image (a 320×180 PNG is about 90 kB) cannot be written."""
    command = [sys.executable, "-m", "scheduler.cli", "night", "--site", str(small_site), "--day", "7", "--quiet"]
    done = subprocess.run(
        command, cwd=REPO, capture_output=True, text=True, timeout=120, preexec_fn=_limit_file_size(40_000)
    )
    assert done.returncode == 1, done.stderr
    assert "STOPPED (disk)" in done.stdout and "File too large" in done.stdout
    store, journal, rows = night_of(small_site)
    assert audit_night(store, journal.night) == [] and rows == []
    assert list((store.root / NIGHT).iterdir()) == []  # no temporary file, no sidecar without its image
    assert main(["night", "--site", str(small_site), "--day", "7", "--quiet"]) == 0
    assert_consistent(small_site)
    SUMMARY["write refused by the kernel (EFBIG): stopped, nothing half-written, rerun completed"] += 1


# -- killed processes -----------------------------------------------------------------------------


def _night_command(site: Path) -> list[str]:
    return [sys.executable, "-m", "scheduler.cli", "night", "--site", str(site), "--day", "7", "--quiet"]


def _assert_six_plants_complete(site: Path) -> None:
    store, journal, rows = night_of(site)
    assert audit_night(store, journal.night) == []
    images = sorted((store.root / NIGHT).glob("*.png"))
    assert sorted(p.name.split("_")[0] for p in images) == [f"P{i}" for i in range(6)]
    assert sorted(r["image"] for r in rows if r["image"]) == [f"{NIGHT}/{p.name}" for p in images]
    assert all(cv2.imread(str(p)) is not None for p in images)
    assert journal.runs()[-1].finished


def test_a_night_killed_at_random_moments_and_rerun_has_every_plant_once(small_site):
    """Kill a night twice at random moments after it has written something, then
    rerun it. A run that finishes the whole night before its kill lands proves
    nothing: on a fast machine that happens, so the night is started over with
    the kill drawn sooner (a rerun of a finished night is a new night's work)."""
    (small_site.parent / "roster.toml").write_text(SIX_PLANTS)
    rng = random.Random(7)
    captures = small_site.parent / "captures"
    night_folder = captures / NIGHT
    kills, latest_kill, finished_by_a_rerun = 0, 0.6, False
    while kills < 2 and not finished_by_a_rerun:
        child = subprocess.Popen(
            _night_command(small_site), cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        existing = len(list(night_folder.glob("*"))) if night_folder.exists() else 0
        deadline = time.monotonic() + 60
        while (
            child.poll() is None
            and time.monotonic() < deadline
            and (not night_folder.exists() or len(list(night_folder.glob("*"))) <= existing)
        ):
            time.sleep(0.005)  # until this run has written something
        time.sleep(rng.uniform(0.0, latest_kill))
        if child.poll() is None:
            child.send_signal(signal.SIGKILL)
        child.wait(timeout=60)
        # A kill that lands after the night was recorded finished (while the
        # process prints its summary) cut nothing short either.
        runs = night_of(small_site)[1].runs()
        if not runs or not runs[-1].finished:
            kills += 1
        elif kills == 0:
            shutil.rmtree(captures)
            latest_kill /= 2
        else:
            finished_by_a_rerun = True
    if not finished_by_a_rerun:
        done = subprocess.run(_night_command(small_site), cwd=REPO, capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stdout + done.stderr
    _assert_six_plants_complete(small_site)
    SUMMARY["SIGKILL at a random moment (twice on one night): rerun completed it, nothing twice"] += kills


KILL_AT_WRITE = """
import os, sys
n, seen, real_fsync, real_replace = int(sys.argv[1]), [0], os.fsync, os.replace
def die():
    seen[0] += 1
    if seen[0] == n:
        os._exit(137)  # no cleanup at all, as SIGKILL
os.fsync = lambda fd: (die(), real_fsync(fd))[1]
os.replace = lambda a, b: (die(), real_replace(a, b))[1]
from scheduler.cli import main
sys.exit(main(sys.argv[2:]))
"""


@pytest.mark.parametrize(
    "points",
    [
        pytest.param((2, 4, 6, 8), id="four-steps"),
        pytest.param(tuple(range(1, 12)), id="every-step", marks=pytest.mark.slow),
    ],
)
def test_a_night_killed_at_exact_write_steps_recovers_from_each(small_site, points):
    """Death right before the n-th fsync or rename of each rerun: a capture is
    8 of them (sidecar: file, rename, folder; image: the same; manifest row;
    journal), and each rerun first writes its resume (and recovery) events,
    so successive kills land at different steps of the sequence: between a
    sidecar and its image, an image and its row, a row and the journal."""
    (small_site.parent / "roster.toml").write_text(SIX_PLANTS)
    args = ["night", "--site", str(small_site), "--day", "7", "--quiet"]
    kills = 0
    for n in points:
        killed = subprocess.run(
            [sys.executable, "-c", KILL_AT_WRITE, str(n), *args], cwd=REPO, capture_output=True, timeout=120
        )
        if killed.returncode == 0:
            break  # that run got to the end of the night first
        assert killed.returncode == 137, killed.stderr
        kills += 1
    assert kills >= len(points) - 1
    done = subprocess.run(_night_command(small_site), cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    _assert_six_plants_complete(small_site)
    store, journal, _ = night_of(small_site)
    recovered = [e for e in journal.events() if e["event"] == "recovered"]
    assert recovered  # some kills left something to put right
    SUMMARY[f"killed at an exact write step ({len(points)} steps on one night): all recovered"] += kills
    SUMMARY["crash leftovers put right (unfinished files removed, rows restored, captures adopted)"] += sum(
        len(e["removed"]) + len(e["rows_restored"]) + len(e["adopted"]) for e in recovered
    )


# -- soak -----------------------------------------------------------------------------------------


def test_the_soak_refuses_a_folder_that_holds_captures(tmp_path):
    (tmp_path / "2026-12-01").mkdir()
    (tmp_path / "2026-12-01" / "A1_2026-12-01-22-00-00.png").write_bytes(b"")  # an earlier soak's image
    with pytest.raises(EarlierCaptures, match=str(tmp_path)):
        soak(nights=1, out=tmp_path)
    assert not (tmp_path / "journal").exists()  # no night was begun


def test_soak_30_nights_with_random_faults_loses_and_duplicates_nothing(tmp_path):
    summary = soak(nights=30, seed=1, out=tmp_path / "soak")
    counts = summary["counts"]
    assert summary["problems"] == []
    assert counts["nights"] == 30 and counts["images"] == counts["expected images"] == 90
    for bad in ("images lost", "images duplicated", "images corrupt", "plants without an image"):
        assert counts.get(bad, 0) == 0, bad
    assert counts["device errors injected"] == (
        counts["device errors recorded as retries"] + counts["device errors recorded as failed plants"]
    )
    assert counts["power cuts"] >= 3 and counts.get("stopped: disk", 0) >= 3
    SUMMARY["soak: nights with random faults, every failure recorded, 0 lost/dup/corrupt"] += counts["nights"]
    for name, count in summary["faults injected"].items():
        SUMMARY[f"soak: {name}"] += count
    for name in (
        "power cuts",
        "stopped: disk",
        "stopped: devices",
        "fallback: classical",
        "fallback: stored_position",
        "device errors injected",
        "reruns",
    ):
        SUMMARY[f"soak: {name} (handled)"] += counts.get(name, 0)
