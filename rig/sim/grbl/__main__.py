"""``python -m rig.sim.grbl``: serve an emulated GRBL on a pty until Ctrl-C."""

from __future__ import annotations

import argparse
import signal
import time

from rig.sim.grbl.machine import VERSION
from rig.sim.grbl.transport import GrblEmulator


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m rig.sim.grbl",
        description="Serve an emulated GRBL 1.1 gimbal controller on a pseudo-terminal until Ctrl-C, "
        "so `selfcam rig check` can run without hardware.",
    )
    parser.add_argument(
        "--link",
        default="/tmp/selfcam-grbl",
        help="path of the symlink to the pty that the site's gimbal port names (default: %(default)s)",
    )
    parser.add_argument(
        "--speedup",
        type=float,
        default=1.0,
        help="emulated seconds per wall-clock second (default: %(default)s, real time)",
    )
    parser.add_argument(
        "--no-dtr",
        action="store_true",
        help="behave like an adapter without DTR: opening the port does not reset the board",
    )
    args = parser.parse_args(argv)
    emulator = GrblEmulator(
        args.link,
        speedup=args.speedup,
        reset_on_open=not args.no_dtr,
        settings={100: 1 / 0.107, 101: 1 / 0.057, 110: 1800, 111: 1200, 120: 60, 121: 40},
    )
    signal.signal(signal.SIGTERM, _interrupt)  # `kill` stops it as cleanly as Ctrl-C: the link goes too
    with emulator:
        print(f"GRBL {VERSION} emulator on {emulator.port} (speed-up x{args.speedup:g}); Ctrl-C to stop", flush=True)
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            pass
    return 0


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


if __name__ == "__main__":
    raise SystemExit(main())
