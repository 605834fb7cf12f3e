"""`selfcam bench`: benchmarks, one sub-subcommand each. A benchmark is a
module with the same four names as a command (NAME, HELP, add_arguments,
run); add its module path to BENCHMARK_MODULES to list it here."""

from __future__ import annotations

import argparse
import importlib

NAME = "bench"
HELP = """Run a benchmark. Speed figures are ratios against a reference measured in the
same run (medians over repeated frames), never absolute claims.

examples:
  selfcam bench inference
  selfcam bench inference --json
  selfcam bench inference --models resnet50,mobilenet_v2 --rounds 5"""

BENCHMARK_MODULES = [
    "scheduler.commands.bench_inference",
]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    benchmarks = parser.add_subparsers(dest="benchmark", metavar="BENCHMARK", required=True)
    for module_name in BENCHMARK_MODULES:
        module = importlib.import_module(module_name)
        sub = benchmarks.add_parser(
            module.NAME,
            help=module.HELP.splitlines()[0],
            description=module.HELP,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        module.add_arguments(sub)
        sub.set_defaults(run_benchmark=module.run)


def run(args: argparse.Namespace) -> int:
    return int(args.run_benchmark(args))
