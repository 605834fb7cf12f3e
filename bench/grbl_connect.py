"""How long the GRBL driver takes to connect, against the GRBL emulator at real
speed: a board that resets when the port opens (DTR) and one that does not,
each with today's driver (ask ``?`` first, reset only a board that says
nothing) and with the old one (wait ``banner_timeout`` for the banner, then
soft-reset).

    .venv/bin/python -m bench.grbl_connect            # median of 5 connects each
    .venv/bin/python -m bench.grbl_connect --runs 9

A connect is the whole constructor: open the port, learn the version, read
``$$``, make sure of the settings, read the position. One connect before the
timed ones writes the step settings into the emulated EEPROM, so every timed
connect finds them in place, as a rig does on every night after its first.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from rig.gimbals.grbl import GrblGimbal
from rig.sim.grbl import GrblEmulator


class BannerFirstGimbal(GrblGimbal):
    """The driver as it was: wait the whole ``banner_timeout`` for a banner
    (which a board without DTR reset never prints), then soft-reset."""

    def _probe(self) -> str | None:
        return self._await_banner(self.banner_timeout)


DRIVERS: dict[str, type[GrblGimbal]] = {"today (? first)": GrblGimbal, "old (banner, then reset)": BannerFirstGimbal}


def connect_seconds(driver: type[GrblGimbal], port: str) -> float:
    started = time.perf_counter()
    gimbal = driver(port)
    elapsed = time.perf_counter() - started
    gimbal.close()
    return elapsed


def median_connect(driver: type[GrblGimbal], reset_on_open: bool, runs: int, folder: Path) -> float:
    with GrblEmulator(folder / "ttyGRBL", reset_on_open=reset_on_open) as emulator:
        connect_seconds(GrblGimbal, emulator.port)  # writes $100/$101 once, as a rig's first night does
        return statistics.median(connect_seconds(driver, emulator.port) for _ in range(runs))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5, help="connects timed per case (the median is printed)")
    args = parser.parse_args(argv)
    print(f"GRBL connect time, emulator at real speed, median of {args.runs} connects")
    print("| board | driver | connect |")
    print("|---|---|---|")
    with tempfile.TemporaryDirectory() as folder:
        for board, reset_on_open in (("DTR reset on open", True), ("no DTR reset", False)):
            for name, driver in DRIVERS.items():
                seconds = median_connect(driver, reset_on_open, args.runs, Path(folder))
                print(f"| {board} | {name} | {seconds:.2f} s |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
