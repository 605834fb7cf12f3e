"""`selfcam serve`: the lab's local dashboard in a browser."""

from __future__ import annotations

import argparse
from pathlib import Path

from scheduler.site import load_site

NAME = "serve"
HELP = """Serve the lab's dashboard: tonight's and past nights' contact sheets, each
plant's images and growth curve, the roster (edited with the same checks as
`selfcam roster edit`), the schedule and the last log lines, and a live frame
while no night runs.

It binds to 127.0.0.1 (this computer only) unless --host says otherwise. The
printed link carries a token: opening it once lets that browser edit the
roster. Serving to other computers needs a token the lab sets, in the
environment variable SELFCAM_DASHBOARD_TOKEN or a file only its owner can read
(--token-file); every page and every edit from elsewhere then needs it.

examples:
  selfcam serve --site configs/site.toml
  selfcam serve --site configs/site.toml --port 8090
  SELFCAM_DASHBOARD_TOKEN=$(cat /etc/selfcam/token) selfcam serve --site configs/site.toml --host 0.0.0.0"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--site", type=Path, help="site config (default: $SELFCAM_SITE, configs/site.toml, else the simulated example)"
    )
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default: 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8080, help="port (default: 8080)")
    parser.add_argument("--token-file", type=Path, help="a file holding the lab's token (chmod 600)")


def run(args: argparse.Namespace) -> int:
    from scheduler.dashboard import read_token, serve

    return serve(load_site(args.site), args.host, args.port, read_token(args.token_file))
