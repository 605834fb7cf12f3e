"""The ``selfcam`` command line (docs/conventions.md, "Public contracts" and
"Exit codes"): 0 success, 1 the work failed, 2 bad input or usage (every
problem printed, one per line)."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from validation.problems import BadInput

# One module per subcommand, in the order `selfcam --help` lists them.
COMMAND_MODULES = [
    "scheduler.commands.night",
    "scheduler.commands.schedule",
    "scheduler.commands.report",
    "scheduler.commands.traits",
    "scheduler.commands.serve",
    "scheduler.commands.roster",
    "scheduler.commands.rig",
    "scheduler.commands.calibrate",
    "scheduler.commands.label",
    "scheduler.commands.review",
    "scheduler.commands.train",
    "scheduler.commands.eval",
    "scheduler.commands.flywheel",
    "scheduler.commands.predict",
    "scheduler.commands.collect",
    "scheduler.commands.synth",
    "scheduler.commands.bench",
]

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser of every command, or of ``only`` that one. Each command
    module imports what its work needs (JAX, OpenCV, APScheduler), so a
    command line builds just its own command: `selfcam roster list` never
    loads JAX. `selfcam --help` and a mistyped command see them all."""
    parser = argparse.ArgumentParser(
        prog="selfcam",
        description="selfcam: an autonomous pan-tilt camera that frames and images each plant on a roster every night.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module_name in COMMAND_MODULES:
        if only is not None and _command_name(module_name) != only:
            continue
        module = importlib.import_module(module_name)
        sub = subparsers.add_parser(
            module.NAME,
            help=_first_sentence(module.HELP),
            description=module.HELP,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        module.add_arguments(sub)
        sub.set_defaults(run=module.run)
    return parser


def _command_name(module_name: str) -> str:
    return module_name.rsplit(".", 1)[1]


def _chosen_command(argv: Sequence[str]) -> str | None:
    """The command named by the first argument, if it names one."""
    names = {_command_name(m) for m in COMMAND_MODULES}
    return argv[0] if argv and argv[0] in names else None


def _first_sentence(text: str) -> str:
    """The command list shows each command's first clause: up to the first
    '.' or ':' outside brackets (escaped: argparse %-formats help strings)."""
    paragraph = " ".join(text.split("\n\n")[0].split())
    depth = 0
    for index, char in enumerate(paragraph):
        depth += {"(": 1, ")": -1}.get(char, 0)
        if depth == 0 and char in ".:" and paragraph[index + 1 : index + 2] in (" ", ""):
            paragraph = paragraph[:index]
            break
    return paragraph.replace("%", "%%")


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(only=_chosen_command(argv))
    args = parser.parse_args(argv)
    try:
        return int(args.run(args))
    except BadInput as error:
        for problem in error.problems:
            print(f"error: {problem}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
