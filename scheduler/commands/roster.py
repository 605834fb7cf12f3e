"""`selfcam roster`: list, check and edit the plant roster in place."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from scheduler import roster as roster_file
from scheduler.site import load_site

NAME = "roster"
HELP = """List, validate and edit the plant roster (TOML, one [[plant]] table per plant).
Edits keep the file's comments and order, and a roster that would be invalid
after an edit is never written.

examples:
  selfcam roster list
  selfcam roster validate configs/roster.example.toml
  selfcam roster add --id C1 --name "Tomato #1" --pan 20 --tilt -30 --zoom 5 --species "Solanum lycopersicum"
  selfcam roster edit C1 --pan 21.5 --notes "moved to the window side"
  selfcam roster edit C1 --disable
  selfcam roster remove C1"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--site", type=Path, help="site config whose limits apply (default: as for `night`)")
    common.add_argument("--roster", type=Path, dest="roster_option", help="roster file (default: the site's)")

    listing = actions.add_parser("list", parents=[common], help="print the plants")
    listing.add_argument("roster", nargs="?", type=Path)
    validate = actions.add_parser("validate", parents=[common], help="check the roster, print every problem")
    validate.add_argument("roster", nargs="?", type=Path)

    add = actions.add_parser("add", parents=[common], help="add a plant")
    _plant_options(add, required=True)
    edit = actions.add_parser("edit", parents=[common], help="change keys of a plant")
    edit.add_argument("plant_id")
    _plant_options(edit, required=False)
    state = edit.add_mutually_exclusive_group()
    state.add_argument("--enable", dest="enabled", action="store_const", const=True)
    state.add_argument("--disable", dest="enabled", action="store_const", const=False)
    remove = actions.add_parser("remove", parents=[common], help="remove a plant")
    remove.add_argument("plant_id")


def _plant_options(parser: argparse.ArgumentParser, required: bool) -> None:
    parser.add_argument("--id", required=required, help="letters, digits and '-' (becomes part of file names)")
    parser.add_argument("--name", required=required)
    parser.add_argument("--pan", type=float, required=required, help="degrees, positive = right")
    parser.add_argument("--tilt", type=float, required=required, help="degrees, positive = up")
    parser.add_argument("--zoom", type=int, required=required, help="zoom level 0..16")
    for key in ("species", "treatment", "notes"):
        parser.add_argument(f"--{key}")


def run(args: argparse.Namespace) -> int:
    site = load_site(args.site)
    path = getattr(args, "roster", None) or args.roster_option or site.roster_path
    if args.action == "list":
        print(format_plants(roster_file.load_roster(path, site.limits).plants))
    elif args.action == "validate":
        plants = roster_file.load_roster(path, site.limits).plants
        print(f"{path}: valid, {len(plants)} plants ({sum(p.enabled for p in plants)} enabled)")
    elif args.action == "add":
        plant = roster_file.add_plant(path, site.limits, _values(args))
        print(f"{path}: added {plant.id}")
    elif args.action == "edit":
        plant = roster_file.edit_plant(path, site.limits, args.plant_id, _values(args))
        print(f"{path}: edited {plant.id}")
    elif args.action == "remove":
        roster_file.remove_plant(path, site.limits, args.plant_id)
        print(f"{path}: removed {args.plant_id}")
    return 0


def _values(args: argparse.Namespace) -> dict[str, Any]:
    keys = ("id", "name", "pan", "tilt", "zoom", "species", "treatment", "notes", "enabled")
    return {key: getattr(args, key) for key in keys if getattr(args, key, None) is not None}


def format_plants(plants) -> str:
    header = f"{'id':<10} {'name':<24} {'pan':>7} {'tilt':>7} {'zoom':>4} {'on':>3}  species / treatment"
    rows = [header, "-" * len(header)]
    for p in plants:
        rows.append(
            f"{p.id:<10} {p.name[:24]:<24} {p.pan:>7.2f} {p.tilt:>7.2f} {p.zoom:>4} "
            f"{'yes' if p.enabled else 'no':>3}  {p.species}{' / ' + p.treatment if p.treatment else ''}"
        )
    return "\n".join(rows)
