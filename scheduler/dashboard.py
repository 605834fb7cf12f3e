"""The lab's local dashboard (``selfcam serve``): server-side pages with Flask,
no build step.

Pages: the overview (schedule, next run, the service and the rig, the latest
night's contact sheet, the last log lines), every night (its contact sheet and
its full report), every plant (its images night by night and its growth
curve), the roster (viewed, and edited through the same checks as ``selfcam
roster edit``: an edit that would make the roster invalid is refused and the
file left as it was), and a live frame from the camera while no night runs.

Access: the server binds to 127.0.0.1 unless told otherwise. Reading from
another address needs the lab's token, and every write needs it from any
address, so a page elsewhere cannot make a browser on the rig's computer
edit the roster. The token comes in a ``token`` query parameter once (it is
then kept in a cookie), an ``Authorization: Bearer`` header, or the edit form.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import io
import ipaddress
import os
import secrets
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from flask import Flask, Response, abort, redirect, render_template, request, url_for

from rig.files import atomic_write_bytes
from scheduler import growth, report
from scheduler.captures import CaptureStore
from scheduler.locks import RIG_LOCK, Busy, exclusive
from scheduler.roster import PLANT_FIELDS, Plant, edit_plant, load_roster
from scheduler.runner import sim_day, state_dir
from scheduler.service import LOG_FILE, format_status, service_status
from scheduler.site import Site
from validation.problems import BadInput, bad_input

TOKEN_COOKIE = "selfcam_token"
THUMB_WIDTH = 240
LOG_LINES = 40
EDITABLE = ("name", "pan", "tilt", "zoom", "species", "treatment", "notes", "enabled")


def is_loopback(address: str | None) -> bool:
    try:
        return address is not None and ipaddress.ip_address(address).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class Access:
    """The token and whether it was set by the lab (or made up for this run)."""

    token: str
    from_lab: bool

    @classmethod
    def make(cls, token: str | None) -> Access:
        return cls(token, True) if token else cls(secrets.token_urlsafe(24), False)

    def granted(self, offered: str | None) -> bool:
        return offered is not None and hmac.compare_digest(offered.encode(), self.token.encode())


def offered_token() -> str | None:
    header = request.headers.get("Authorization", "")
    if header.startswith("Bearer "):
        return header[len("Bearer ") :]
    return request.form.get("token") or request.args.get("token") or request.cookies.get(TOKEN_COOKIE)


class DiskCache:
    """Derived files (thumbnails, growth plots) made once and kept in the state
    folder, named by a hash of what they were made from: a replaced image or a
    new night makes a new one, so nothing stale is ever served."""

    def __init__(self, folder: Path):
        self.folder = folder

    def get(self, key: str, suffix: str, make: Callable[[], bytes]) -> bytes:
        path = self.folder / f"{hashlib.sha1(key.encode()).hexdigest()}{suffix}"
        if not path.exists():
            atomic_write_bytes(path, make())
        return path.read_bytes()


def file_key(path: Path) -> str:
    stat = path.stat()
    return f"{path}|{stat.st_size}|{stat.st_mtime_ns}"


def capture_path(captures: Path, relative: str) -> Path:
    """A capture inside the captures folder, or 404 (no path escapes it)."""
    path = (captures / relative).resolve()
    if captures.resolve() not in path.parents or not path.is_file():
        abort(404)
    return path


def thumbnail_jpeg(path: Path) -> bytes:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        abort(404)
    height = max(1, round(image.shape[0] * THUMB_WIDTH / image.shape[1]))
    small = cv2.resize(image, (THUMB_WIDTH, height), interpolation=cv2.INTER_AREA)
    return cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()


def night_rows(store: CaptureStore) -> dict[str, list[dict[str, str]]]:
    """Manifest rows by night, newest night first."""
    nights: dict[str, list[dict[str, str]]] = {}
    for row in store.rows():
        nights.setdefault(row.get("night", ""), []).append(row)
    return dict(sorted(nights.items(), reverse=True))


def last_log_lines(state: Path, count: int = LOG_LINES) -> list[str]:
    path = state / LOG_FILE
    if not path.exists():
        return []
    with open(path, "rb") as file:
        file.seek(max(0, path.stat().st_size - 200 * count))
        return file.read().decode("utf-8", "replace").splitlines()[-count:]


def form_changes(form: dict[str, str]) -> dict[str, Any]:
    """The edit form's fields as roster values; what does not parse is left as
    text, so the roster's own checks name it with the key and what is allowed."""
    changes: dict[str, Any] = {}
    for key in EDITABLE:
        if key == "enabled":
            changes[key] = form.get(key) == "on"
            continue
        value = form.get(key, "").strip()
        if key in ("pan", "tilt", "zoom"):
            changes[key] = _number(value, int if key == "zoom" else float)
        elif value or not PLANT_FIELDS[key].required:
            changes[key] = value
    return changes


def _number(text: str, kind: type) -> Any:
    try:
        return kind(text)
    except ValueError:
        return text


def growth_png(series: list[growth.Capture]) -> bytes:
    """A plant's projected area (pixels at zoom 0) by night, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure = growth.plot_growth(growth.measure(series))
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=80)
    plt.close(figure)
    return buffer.getvalue()


def live_jpeg(site: Site, grab: Callable[[Site], np.ndarray]) -> bytes:
    """A frame from the camera, taken only while no night holds the rig."""
    try:
        with exclusive(state_dir(site) / RIG_LOCK, "selfcam serve: live frame"):
            frame = grab(site)
    except Busy as error:
        abort(
            Response(
                f"the rig is busy ({error}); the live frame comes back when the night is over\n",
                status=409,
                mimetype="text/plain",
            )
        )
    return cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()


def grab_frame(site: Site) -> np.ndarray:
    """Open the site's rig, take one frame where it points, close it."""
    from scheduler.rigs import build_rig

    roster = load_roster(site.roster_path, site.limits)
    built = build_rig(site, roster, sim_day(site, dt.date.today()))
    try:
        return built.rig.frame()
    finally:
        built.close()


def create_app(site: Site, access: Access, grab: Callable[[Site], np.ndarray] = grab_frame) -> Flask:
    app = Flask(__name__)
    store = CaptureStore(site.output)
    state = state_dir(site)
    cache = DiskCache(state / "dashboard")

    @app.before_request
    def check_access() -> Response | None:
        if request.method != "GET" or not is_loopback(request.remote_addr):
            if not access.granted(offered_token()):
                abort(403, "this needs the dashboard's token")
        if request.method == "GET" and access.granted(request.args.get("token")):
            response = redirect(request.path)
            response.set_cookie(TOKEN_COOKIE, access.token, httponly=True, samesite="Strict")
            return response
        return None

    @app.context_processor
    def common() -> dict[str, Any]:
        return {"site": site, "token": access.token if access.granted(offered_token()) else ""}

    @app.get("/")
    def overview() -> str:
        nights = night_rows(store)
        latest = next(iter(nights.items()), ("", []))
        return render_template(
            "overview.html", status=format_status(service_status(site)), latest=latest, log_lines=last_log_lines(state)
        )

    @app.get("/nights")
    def nights() -> str:
        return render_template("nights.html", nights=night_rows(store))

    @app.get("/nights/<night>")
    def night(night: str) -> str:
        rows = night_rows(store).get(night)
        if rows is None:
            abort(404, f"no night {night} in {store.root}")
        return render_template("night.html", night=night, rows=rows)

    @app.get("/nights/<night>/report")
    def night_report(night: str) -> str:
        try:
            day = dt.date.fromisoformat(night)
        except ValueError:
            abort(404)
        return report.render(report.gather(store.root, day), site.name)

    @app.get("/plants/<plant_id>")
    def plant(plant_id: str) -> str:
        rows = [row for row in store.rows() if row.get("plant_id") == plant_id]
        return render_template("plant.html", plant_id=plant_id, rows=rows)

    def growth_plot(plant_id: str) -> bytes:
        series = [c for c in growth.load_series(store.root) if c.plant_id == plant_id]
        key = "growth|" + "|".join(file_key(c.image) for c in series)
        return cache.get(key, ".png", lambda: growth_png(series))

    @app.get("/plants/<plant_id>/growth.png")
    def plant_growth(plant_id: str) -> Response:
        return Response(growth_plot(plant_id), mimetype="image/png")

    def warm_up() -> None:
        """Make every plant's growth plot before anyone asks: measuring a
        season of images takes seconds, a cached plot milliseconds."""
        for plant_id in sorted({c.plant_id for c in growth.load_series(store.root)}):
            growth_plot(plant_id)

    app.config["warm_up"] = warm_up

    @app.get("/thumbs/<path:image>")
    def thumb(image: str) -> Response:
        path = capture_path(store.root, image)
        return Response(
            cache.get(file_key(path), ".jpg", lambda: thumbnail_jpeg(path)),
            mimetype="image/jpeg",
            headers={"Cache-Control": "private, max-age=86400"},
        )

    @app.get("/roster")
    def roster() -> str:
        return render_template(
            "roster.html",
            plants=load_roster(site.roster_path, site.limits).plants,
            problems=[],
            edited=request.args.get("edited"),
        )

    @app.post("/roster/<plant_id>")
    def roster_edit(plant_id: str) -> Response | tuple[str, int]:
        try:
            edit_plant(site.roster_path, site.limits, plant_id, form_changes(request.form))
        except BadInput as error:
            plants = load_roster(site.roster_path, site.limits).plants
            return render_template(
                "roster.html", plants=plants, problems=[str(p) for p in error.problems], edited=None, refused=plant_id
            ), 400
        return redirect(url_for("roster", edited=plant_id))

    @app.get("/live")
    def live() -> str:
        return render_template("live.html")

    @app.get("/live.jpg")
    def live_frame() -> Response:
        return Response(live_jpeg(site, grab), mimetype="image/jpeg", headers={"Cache-Control": "no-store"})

    @app.template_filter("thumb_url")
    def thumb_url(row: dict[str, str]) -> str:
        return url_for("thumb", image=row["image"])

    app.jinja_env.globals["plant_fields"] = [f for f in Plant.__dataclass_fields__ if f in EDITABLE]
    return app


def serve(site: Site, host: str, port: int, token: str | None) -> int:
    """Serve until interrupted (waitress, a production WSGI server)."""
    import waitress

    access = Access.make(token)
    if not is_loopback(host) and not access.from_lab:
        raise bad_input(
            "command line",
            "serving beyond this computer needs the lab's token: set SELFCAM_DASHBOARD_TOKEN or --token-file",
            key="--host",
            value=host,
        )
    shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
    print(f"selfcam dashboard for {site.name}: http://{shown}:{port}/?token={access.token}", flush=True)
    app = create_app(site, access)
    threading.Thread(target=app.config["warm_up"], name="warm-up", daemon=True).start()
    waitress.serve(app, host=host, port=port, threads=4, ident="selfcam")
    return 0


def read_token(token_file: Path | None) -> str | None:
    """The lab's token from a file only its owner can read, else the environment."""
    if token_file is not None:
        mode = token_file.stat().st_mode if token_file.exists() else None
        if mode is None:
            raise bad_input(token_file, "no such token file", key="--token-file")
        if mode & 0o077:
            raise bad_input(
                token_file,
                f"the token file can be read by others (mode {mode & 0o777:o}); allowed: its owner only (chmod 600)",
                key="--token-file",
            )
        return token_file.read_text(encoding="utf-8").strip() or None
    return os.environ.get("SELFCAM_DASHBOARD_TOKEN") or None
