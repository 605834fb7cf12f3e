"""How fast the dashboard's pages render on a season of captures.

    python -m bench.dashboard [--nights 30] [--width 320]

Images `--nights` real simulated nights of the 8-plant demo roster (at a small
frame size, so it takes a couple of minutes), then times every page twice
through a real HTTP server on 127.0.0.1: "cold" is the first request (it makes
the thumbnails and the growth plot, which are then kept in the state folder),
"warm" the median of five more (with --warm, the growth plots are made first,
as `selfcam serve` does in the background when it starts). Prints a Markdown
table; a page's HTML is timed apart from its images, as a browser shows the
page before they arrive.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import statistics
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

from tqdm import tqdm

from scheduler.captures import CaptureStore
from scheduler.cli import main as selfcam
from scheduler.dashboard import Access, create_app
from scheduler.site import load_site
from selfcam_jax import machine

REPO = Path(__file__).resolve().parents[1]


def make_site(folder: Path, width: int) -> Path:
    height = width * 9 // 16
    text = (REPO / "configs" / "site.example.toml").read_text()
    text = (
        text.replace('roster = "roster.example.toml"', 'roster = "roster.toml"')
        .replace('output = "../captures"', 'output = "captures"')
        .replace("width = 1920", f"width = {width}")
        .replace("height = 1080", f"height = {height}")
        .replace("focal_px = 4800.0", f"focal_px = {4800.0 * width / 1920}")
    )
    (folder / "site.toml").write_text(text)
    (folder / "roster.toml").write_text((REPO / "configs" / "roster.example.toml").read_text())
    return folder / "site.toml"


def timed_get(url: str) -> float:
    started = time.perf_counter()
    with urllib.request.urlopen(url) as response:
        response.read()
    return time.perf_counter() - started


def pages(site_path: Path) -> list[str]:
    """Every kind of page, on the season's last night and its first plant."""
    store = CaptureStore(load_site(site_path).output)
    rows = [row for row in store.rows() if row.get("image")]
    last = rows[-1]
    return [
        "/",
        "/nights",
        f"/nights/{last['night']}",
        f"/nights/{last['night']}/report",
        f"/plants/{last['plant_id']}",
        f"/plants/{last['plant_id']}/growth.png",
        "/roster",
        f"/thumbs/{last['image']}",
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--nights", type=int, default=30)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument(
        "--warm",
        action="store_true",
        help="make the growth plots first, as `selfcam serve` does in the background when it starts",
    )
    args = parser.parse_args()
    from werkzeug.serving import make_server

    with tempfile.TemporaryDirectory() as folder:
        site_path = make_site(Path(folder), args.width)
        started = time.perf_counter()
        for day in tqdm(range(args.nights), desc="nights", unit="night"):
            with contextlib.redirect_stdout(io.StringIO()):  # each night's own table
                selfcam(["night", "--site", str(site_path), "--day", str(day), "--quiet"])
        print(f"imaged {args.nights} nights × 8 plants in {time.perf_counter() - started:.0f} s")
        app = create_app(load_site(site_path), Access.make(None))
        if args.warm:
            started = time.perf_counter()
            app.config["warm_up"]()  # what `selfcam serve` does in the background as it starts
            print(f"warm-up (every plant's growth plot): {time.perf_counter() - started:.1f} s")
        http = make_server("127.0.0.1", 0, app, threaded=True)
        threading.Thread(target=http.serve_forever, daemon=True).start()
        base = f"http://127.0.0.1:{http.server_port}"
        print(f"\n{machine.summary(machine.describe())}; {args.nights} nights × 8 plants at {args.width} px\n")
        print("| page | cold s | warm s (median of 5) |\n|---|---:|---:|")
        for page in pages(site_path):
            cold = timed_get(base + page)
            warm = statistics.median(timed_get(base + page) for _ in range(5))
            print(f"| `{page}` | {cold:.3f} | {warm:.3f} |")
        http.shutdown()


if __name__ == "__main__":
    main()
