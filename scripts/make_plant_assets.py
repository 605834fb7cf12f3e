"""Build the simulator's real-plant assets from the shared photo corpus.

    python scripts/make_plant_assets.py [--corpus ../shared/data/real-plants] [--out rig/sim/assets]

Reads the corpus (one folder per source, each with LICENSE.txt and
manifest.tsv) and writes, once, what the photo world renders:

- ``plants/<source>/<name>.jpg`` (BGR crop around one plant, longer side at
  most ``CROP_PX``) and ``<name>.png`` (its 0/255 plant mask);
- ``plants/index.tsv``: one row per cut-out (file, mask, source, view, species,
  test_only, series, stage, metres_per_px, licence);
- ``backgrounds/<source>/<name>.jpg``: whole photos used as clutter only;
- ``<kind>/<source>/LICENSE.txt`` verbatim, and ``NOTICE.md`` with the
  attribution of every file (repository @ commit, original path);
- ``docs/images/real-plants-contact.jpg``: every cut-out with its mask outline,
  to check the masks by eye.

Masks: the source's own masks where it has them; otherwise the excess-green
index on chromatic coordinates, closed (never opened) so thin leaves stay,
with specks and regions far from the main plant (colour-card patches) dropped.
Multi-plant images are split into plants: a tray by its pot grid, the rice
pairs by their per-plant source masks.
"""

from __future__ import annotations

import argparse
import csv
import math
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CROP_PX = 320  # longer side of a cut-out: enough for zoom, and the assets stay a few MB
PAD = 0.06  # margin around the mask's box, as a share of its longer side
JPEG_QUALITY = 85


@dataclass(frozen=True)
class SourcePlan:
    """How one source becomes cut-outs."""

    view: str  # "top" or "side"
    species: str
    test_only: bool
    masks: str  # "source", "exg" or "grid:<rows>x<cols>"
    metres_per_px: float  # of the corpus image (longer side 1024 px); 0 = from plant_size_m
    plant_size_m: tuple[float, float] = (0.0, 0.0)  # the plant's longer side, drawn per plant
    every: int = 1  # keep every n-th image (the assets stay small)


PLANTS = {
    "pcvworkshop-bellwether-setaria": SourcePlan("side", "Setaria", False, "source", 0.0, (0.08, 0.18), every=2),
    "pcvworkshop-arabidopsis-trays": SourcePlan("top", "Arabidopsis thaliana", False, "grid:4x5", 0.00055),
    "leafinst-arabidopsis-img17": SourcePlan("top", "Arabidopsis thaliana", False, "exg", 0.00032),
    "outreach-reu2015-sideview": SourcePlan("side", "Sorghum bicolor / Glycine max", False, "exg", 0.0, (0.1, 0.18)),
    "phenome2020-arabidopsis-rosettes": SourcePlan("top", "Arabidopsis thaliana", True, "exg", 0.00025),
    "pcv4paper-rice-sideview": SourcePlan("side", "Oryza sativa", True, "source", 0.0, (0.08, 0.18), every=2),
    "pcvworkshop-shoots-mixed": SourcePlan(
        "mixed", "tobacco-like dicot / soybean / quinoa", True, "exg", 0.0, (0.1, 0.2)
    ),
}
# Where each source comes from (its manifest names the commit and the original path).
ORIGINS = {
    "pcvworkshop-bellwether-setaria": "github.com/danforthcenter/plantcv-workshop",
    "pcvworkshop-arabidopsis-trays": "github.com/danforthcenter/plantcv-workshop",
    "pcvworkshop-shoots-mixed": "github.com/danforthcenter/plantcv-workshop",
    "leafinst-arabidopsis-img17": "github.com/danforthcenter/plantcv-tutorial_leaf_instance_segmentation",
    "outreach-reu2015-sideview": "github.com/danforthcenter/outreach (branch reu_2015)",
    "phenome2020-arabidopsis-rosettes": "github.com/danforthcenter/phenome2020-workshop",
    "pcv4paper-rice-sideview": "github.com/danforthcenter/plantcv-4-paper",
    "ethz-sugarbeet-topview": "github.com/ethz-asl/plant_stress_phenotyping",
    "ippn2021-seedling-tray": "github.com/salmasamiei/IPPN_Workshop_2021_Plantcv",
    "sklearn-flower": 'PyPI scikit-learn 1.9.1 wheel, sklearn/datasets/images (Flickr photo by "vultilion")',
}
# The licence each source states (verbatim in its LICENSE.txt).
LICENCES = {slug: "MIT" for slug in ORIGINS} | {"ethz-sugarbeet-topview": "BSD-3-Clause", "sklearn-flower": "CC BY 2.0"}
# Whole photos that hold many plants with no per-plant truth, or no plant at
# all: clutter on the bench, never a subject.
BACKGROUNDS = ("ethz-sugarbeet-topview", "ippn2021-seedling-tray", "sklearn-flower")
SIDE_VIEWS_IN_MIXED = ("JAAA000005_vis_sv90", "quinoa.raspi")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--corpus", type=Path, default=ROOT.parent / "shared" / "data" / "real-plants")
    parser.add_argument("--out", type=Path, default=ROOT / "rig" / "sim" / "assets")
    parser.add_argument("--contact", type=Path, default=ROOT / "docs" / "images" / "real-plants-contact.jpg")
    args = parser.parse_args()
    for kind in ("plants", "backgrounds"):
        shutil.rmtree(args.out / kind, ignore_errors=True)
    rows, notices = [], []
    for slug, plan in PLANTS.items():
        made = cut_source(args.corpus / slug, args.out / "plants" / slug, slug, plan)
        rows += made
        notices.append(_notice(args.corpus / slug, args.out / "plants" / slug, slug, "plants", plan.test_only))
        print(f"{slug}: {len(made)} plants{' (test only)' if plan.test_only else ''}")
    for slug in BACKGROUNDS:
        count = copy_backgrounds(args.corpus / slug, args.out / "backgrounds" / slug)
        notices.append(_notice(args.corpus / slug, args.out / "backgrounds" / slug, slug, "backgrounds", False))
        print(f"{slug}: {count} backgrounds")
    _write_index(args.out / "plants" / "index.tsv", rows)
    (args.out / "NOTICE.md").write_text(_NOTICE_HEAD + "\n".join(notices))
    args.contact.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.contact), contact_sheet(args.out / "plants", rows), [cv2.IMWRITE_JPEG_QUALITY, 80])


# -- masks -------------------------------------------------------------------------------


def excess_green_mask(image: np.ndarray, threshold: float = 0.1) -> np.ndarray:
    """0/255 vegetation mask: 2g − r − b on chromatic coordinates, on pixels
    saturated and bright enough to judge (grey-green tray plastic and a dark
    pot rim are neither), closed with a 3×3 kernel so thin leaves stay joined."""
    pixels = image.astype(np.float32)
    total = pixels.sum(axis=2) + 1e-6
    b, g, r = (pixels[..., i] / total for i in range(3))
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    vivid = (hsv[..., 1] >= 70) & (hsv[..., 2] >= 50)
    green = ((2 * g - r - b) > threshold) & vivid & (pixels[..., 1] >= pixels[..., 2])
    mask = green.astype(np.uint8) * 255
    return cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))


def main_plant(mask: np.ndarray, reach: float = 0.04, speck: float = 0.0004) -> np.ndarray:
    """The largest region and every region within ``reach`` (share of the image
    diagonal) of it, specks dropped: a plant's separate leaves stay, a colour
    card's green patch or a neighbour across the bench goes."""
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if count <= 1:
        return mask
    areas = stats[1:, cv2.CC_STAT_AREA]
    largest = 1 + int(np.argmax(areas))
    radius = max(1, int(reach * math.hypot(*mask.shape)))
    near = cv2.dilate(
        (labels == largest).astype(np.uint8),
        cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1)),
    )
    keep = np.zeros(count, bool)
    keep[np.unique(labels[(near > 0) & (labels > 0)])] = True
    keep[1:] &= areas >= speck * mask.size
    keep[largest] = True
    keep[0] = False
    return keep[labels].astype(np.uint8) * 255


def grid_plants(mask: np.ndarray, rows: int, cols: int) -> list[np.ndarray]:
    """Split a tray's vegetation into one mask per pot of a rows×cols grid laid
    over the vegetation's bounding box: each region goes to the cell holding
    its centroid, and each cell keeps its main plant."""
    points = cv2.findNonZero(mask)
    x, y, w, h = cv2.boundingRect(points)
    count, labels, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
    col = np.clip(((centroids[:, 0] - x) / w * cols).astype(int), 0, cols - 1)
    row = np.clip(((centroids[:, 1] - y) / h * rows).astype(int), 0, rows - 1)
    plants = []
    for r in range(rows):
        for c in range(cols):
            members = np.flatnonzero((row == r) & (col == c))
            members = members[members > 0]
            if members.size:
                cell = np.isin(labels, members).astype(np.uint8) * 255
                plants.append(main_plant(cell, reach=0.02))
    return plants


def _white_wall(image: np.ndarray) -> np.ndarray:
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    return (hsv[..., 1] < 40) & (hsv[..., 2] > 170)


def plant_masks(image: np.ndarray, folder: Path, stem: str, plan: SourcePlan) -> list[np.ndarray]:
    if plan.masks == "source":
        paths = sorted((folder / "masks").glob(f"{stem}*.png"))
        # The source masks were drawn at full size: resized, they carry a fringe
        # of the plain white cabinet wall, which is no leaf.
        wall = _white_wall(image)
        masks = [((cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) > 127) & ~wall).astype(np.uint8) * 255 for p in paths]
        # An image the source did not mask is left out: its plants could not be told apart.
        return [main_plant(m, reach=0.05) for m in masks if np.count_nonzero(m)]
    if plan.masks.startswith("grid:"):
        rows, cols = (int(v) for v in plan.masks[5:].split("x"))
        # A tray's teal plastic passes the green test; leaves are greener than they are blue.
        bluish = image[..., 0].astype(np.int16) + 10 > image[..., 1]
        return grid_plants(np.where(bluish, 0, excess_green_mask(image)).astype(np.uint8), rows, cols)
    return [main_plant(excess_green_mask(image), reach=0.02)]


# -- cut-outs ----------------------------------------------------------------------------


def cut_source(folder: Path, out: Path, slug: str, plan: SourcePlan) -> list[dict]:
    out.mkdir(parents=True, exist_ok=True)
    shutil.copy(folder / "LICENSE.txt", out / "LICENSE.txt")
    rows = []
    for path in sorted(folder.glob("*.jpg"))[:: plan.every]:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        for index, mask in enumerate(plant_masks(image, folder, path.stem, plan)):
            if np.count_nonzero(mask) < 200:
                continue  # a seedling not yet up: nothing to frame
            name = f"{path.stem}-{index}" if index or plan.masks != "exg" else path.stem
            rows.append(_write_cutout(image, mask, out, slug, name, path.stem, plan))
    return rows


def _write_cutout(
    image: np.ndarray, mask: np.ndarray, out: Path, slug: str, name: str, stem: str, plan: SourcePlan
) -> dict:
    x, y, w, h = cv2.boundingRect(cv2.findNonZero(mask))
    pad = int(PAD * max(w, h)) + 2
    x0, y0 = max(0, x - pad), max(0, y - pad)
    x1, y1 = min(image.shape[1], x + w + pad), min(image.shape[0], y + h + pad)
    crop, crop_mask = image[y0:y1, x0:x1], mask[y0:y1, x0:x1]
    scale = min(1.0, CROP_PX / max(crop.shape[:2]))
    if scale < 1.0:
        size = (max(1, round(crop.shape[1] * scale)), max(1, round(crop.shape[0] * scale)))
        crop = cv2.resize(crop, size, interpolation=cv2.INTER_AREA)
        crop_mask = (cv2.resize(crop_mask, size, interpolation=cv2.INTER_AREA) > 96).astype(np.uint8) * 255
    cv2.imwrite(str(out / f"{name}.jpg"), crop, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    cv2.imwrite(str(out / f"{name}.png"), crop_mask)
    view = plan.view if plan.view != "mixed" else ("side" if stem in SIDE_VIEWS_IN_MIXED else "top")
    return {
        "file": f"{slug}/{name}.jpg",
        "mask": f"{slug}/{name}.png",
        "source": slug,
        "view": view,
        "species": plan.species,
        "test_only": "yes" if plan.test_only else "no",
        "series": _series(slug, stem, name),
        "stage": _stage(stem),
        "metres_per_px": f"{_metres_per_px(plan, w, h, name) / scale:.6g}",
        "licence": f"{slug}/LICENSE.txt",
    }


def _metres_per_px(plan: SourcePlan, w: int, h: int, name: str) -> float:
    """Of the corpus image: the source's scale, or one that makes the plant's
    longer side a size drawn (by name, so reruns agree) from the source's range."""
    if plan.metres_per_px:
        return plan.metres_per_px
    low, high = plan.plant_size_m
    share = np.random.default_rng(list(name.encode())).uniform()
    return (low + share * (high - low)) / max(w, h)


def _series(slug: str, stem: str, name: str) -> str:
    """Photos of one plant over time share a series: the growth of a photo plant."""
    if slug == "phenome2020-arabidopsis-rosettes":
        return re.sub(r"_-?\d+dpi$", "", stem)
    if slug == "leafinst-arabidopsis-img17":
        return "img17"
    return name


def _stage(stem: str) -> str:
    """Sort key of a photo within its series: days after inoculation, or the date."""
    found = re.search(r"_(-?\d+)dpi$", stem) or re.search(r"(\d{4}-\d{2}-\d{2})", stem)
    return found.group(1) if found else "0"


def copy_backgrounds(folder: Path, out: Path) -> int:
    out.mkdir(parents=True, exist_ok=True)
    shutil.copy(folder / "LICENSE.txt", out / "LICENSE.txt")
    paths = sorted(folder.glob("*.jpg"))
    for path in paths:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        scale = min(1.0, 512 / max(image.shape[:2]))
        image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(out / path.name), image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    return len(paths)


# -- index, notices, contact sheet -------------------------------------------------------


def _write_index(path: Path, rows: list[dict]) -> None:
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]), delimiter="\t", lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)


_NOTICE_HEAD = """# Real photographs in the simulator: attribution

The photo world (rig/sim/photo_plants.py) renders cut-outs of these real
photographs. Each folder keeps its source's licence verbatim in LICENSE.txt.
Made by scripts/make_plant_assets.py from the project's shared corpus: images
resized (longer side at most 1024 px, then cropped around each plant and
resized again), masks made as described in docs/real-plants.md.

"""


def _notice(folder: Path, out: Path, slug: str, kind: str, test_only: bool) -> str:
    with (folder / "manifest.tsv").open() as handle:
        manifest = list(csv.DictReader(handle, delimiter="\t"))
    commits = sorted({row["commit"] for row in manifest})
    lines = [
        f"## {kind}/{slug}{' (test only)' if test_only else ''}",
        "",
        f"Source: {ORIGINS[slug]} @ {', '.join(commits)}. Licence: {LICENCES[slug]} (verbatim in "
        f"{kind}/{slug}/LICENSE.txt).",
        "",
        "| file | original path |",
        "|---|---|",
    ]
    used = {p.name.split("-")[0] for p in out.glob("*.jpg")} | {p.stem for p in out.glob("*.jpg")}
    for row in manifest:
        stem = Path(row["file"]).stem
        if stem in used or stem.split("-")[0] in used:
            lines.append(f"| {row['file']} | {row['original_path']} |")
    return "\n".join(lines) + "\n"


def contact_sheet(folder: Path, rows: list[dict], cell: int = 120, columns: int = 16) -> np.ndarray:
    """Every cut-out on a grey tile with its mask outline in magenta and its
    source's initials, test-only sources framed in red."""
    sheet_rows = math.ceil(len(rows) / columns)
    sheet = np.full((sheet_rows * cell, columns * cell, 3), 90, np.uint8)
    for index, row in enumerate(rows):
        image = cv2.imread(str(folder / row["file"]))
        mask = cv2.imread(str(folder / row["mask"]), cv2.IMREAD_GRAYSCALE)
        scale = (cell - 8) / max(image.shape[:2])
        size = (max(1, int(image.shape[1] * scale)), max(1, int(image.shape[0] * scale)))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        mask = cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(image, contours, -1, (255, 0, 255), 1)
        y, x = divmod(index, columns)
        oy, ox = y * cell + (cell - size[1]) // 2, x * cell + (cell - size[0]) // 2
        sheet[oy : oy + size[1], ox : ox + size[0]] = image
        if row["test_only"] == "yes":
            cv2.rectangle(sheet, (x * cell + 1, y * cell + 1), ((x + 1) * cell - 2, (y + 1) * cell - 2), (0, 0, 255), 2)
        initials = "".join(part[0] for part in row["source"].split("-"))
        cv2.putText(
            sheet,
            initials,
            (x * cell + 4, (y + 1) * cell - 5),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.35,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
    return sheet


if __name__ == "__main__":
    main()
