"""The labels CSV schema (docs/conventions.md, Labels CSV): round trip, and every kind of bad row named;
and `selfcam label`, which makes such a CSV from folders of photos."""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from bench import rotation_pairs as rp
from scheduler.cli import main
from selfcam_data.labels import COLUMNS, LabelRow, append_labels, format_labels, read_labels, rebase, write_labels
from selfcam_data.layout import resolve_image
from validation.problems import BadInput


def row(image: str = "offset/mug_1.jpg", **changes) -> LabelRow:
    values = dict(
        image=image,
        object_id="mug",
        scene_id="kitchen",
        subset="train",
        is_plant=False,
        x_px=-96.0,
        y_px=36.0,
        width=1280,
        height=720,
        zoom=4,
        source="phone",
        centred_image="centred/mug.jpg",
        matches=412,
        inliers=398,
    )
    values.update(changes)
    return LabelRow.from_pixels(**values)


def problems_of(path: Path) -> list[str]:
    with pytest.raises(BadInput) as caught:
        read_labels(path)
    return [str(problem) for problem in caught.value.problems]


def test_from_pixels_normalises_by_half_the_image_size():
    label = row()
    assert label.dx == pytest.approx(-96.0 / 640.0)
    assert label.dy == pytest.approx(36.0 / 360.0)


def test_rows_survive_a_write_and_read(tmp_path):
    rows = [
        row(),
        row("centred/mug.jpg", x_px=0.0, y_px=0.0, centred_image="", matches=None, inliers=None),
        row("sim/0001.png", source="sim", true_dx=-0.15, true_dy=0.1, is_plant=True),
    ]
    path = tmp_path / "labels.csv"
    write_labels(path, rows)
    assert path.read_text().splitlines()[0] == ",".join(COLUMNS)
    assert read_labels(path) == rows


def test_optional_columns_may_be_missing_from_the_header(tmp_path):
    path = tmp_path / "labels.csv"
    text = format_labels([row(centred_image="", matches=None, inliers=None)])
    header, line = (line.split(",") for line in text.splitlines())
    keep = [i for i, name in enumerate(header) if name not in ("centred_image", "matches", "inliers")]
    path.write_text("\n".join(",".join(cells[i] for i in keep) for cells in (header, line)) + "\n")
    assert read_labels(path)[0].matches is None


def test_missing_and_unknown_columns_are_named(tmp_path):
    path = tmp_path / "labels.csv"
    path.write_text("image,object_id,dx,dy,colour\nmug.jpg,mug,0.1,0.2,red\n")
    found = problems_of(path)
    assert any(
        "missing column(s) scene_id, subset, is_plant, x_px, y_px, zoom, width, height, source" in p and ":1" in p
        for p in found
    )
    assert any("colour" in p and "unknown column" in p for p in found)


def test_every_bad_value_is_reported_with_line_column_and_value(tmp_path):
    path = tmp_path / "labels.csv"
    good = format_labels([row()]).splitlines()
    cells = good[1].split(",")
    header = good[0].split(",")
    cells[header.index("subset")] = "holdout"
    cells[header.index("zoom")] = "17"
    bad_second = good[1].split(",")
    bad_second[header.index("image")] = "offset/mug_2.jpg"
    bad_second[header.index("is_plant")] = "yes"
    path.write_text("\n".join([good[0], ",".join(cells), ",".join(bad_second)]) + "\n")
    found = problems_of(path)
    assert any(":2" in p and "subset = 'holdout'" in p and "train, val, test" in p for p in found)
    assert any(":2" in p and "zoom = '17'" in p and "0..16" in p for p in found)
    assert any(":3" in p and "is_plant = 'yes'" in p and "0 or 1" in p for p in found)


def test_dx_that_disagrees_with_x_px_is_reported(tmp_path):
    path = tmp_path / "labels.csv"
    text = format_labels([row()]).replace("-0.150000", "0.150000")
    path.write_text(text)
    assert any("dx = 0.15" in p and "x_px / (width/2)" in p for p in problems_of(path))


def test_simulated_rows_need_their_truth():
    assert any(name == "true_dx" for name, _, _ in row(source="sim").problems())
    with pytest.raises(ValueError, match="true_dx"):
        format_labels([row(source="sim")])


def test_duplicate_images_and_ragged_rows_are_reported(tmp_path):
    path = tmp_path / "labels.csv"
    text = format_labels([row(), row()])
    path.write_text(text + "a.jpg,too,few\n")
    found = problems_of(path)
    assert any(":3" in p and "duplicate image" in p and "line 2" in p for p in found)
    assert any(":4" in p and "fewer cells" in p for p in found)


def test_a_refused_write_leaves_the_old_file_untouched(tmp_path):
    path = tmp_path / "labels.csv"
    write_labels(path, [row()])
    before = path.read_bytes()
    with pytest.raises(ValueError):
        write_labels(path, [row("b.jpg"), row("c.jpg", zoom=40)])
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["labels.csv"]


def test_append_adds_rows_and_refuses_an_image_twice(tmp_path):
    path = tmp_path / "labels.csv"
    append_labels(path, [row("a.jpg")])
    append_labels(path, [row("b.jpg")])
    assert [r.image for r in read_labels(path)] == ["a.jpg", "b.jpg"]
    before = path.read_bytes()
    with pytest.raises(BadInput, match="labelled twice"):
        append_labels(path, [row("c.jpg"), row("a.jpg")])
    assert path.read_bytes() == before


def test_missing_empty_and_non_utf8_files(tmp_path):
    assert "not found" in problems_of(tmp_path / "nope.csv")[0]
    (tmp_path / "empty.csv").write_text("")
    assert "is empty" in problems_of(tmp_path / "empty.csv")[0]
    (tmp_path / "latin.csv").write_bytes("image\ncaf\xe9.jpg\n".encode("latin-1"))
    assert "not UTF-8" in problems_of(tmp_path / "latin.csv")[0]


def test_relative_images_resolve_against_the_csv_folder(tmp_path):
    assert resolve_image(tmp_path / "set" / "labels.csv", "offset/a.jpg") == tmp_path / "set" / "offset" / "a.jpg"
    assert resolve_image(tmp_path / "labels.csv", "/data/a.jpg") == Path("/data/a.jpg")


def test_rebase_keeps_rows_pointing_at_the_same_files(tmp_path):
    moved = rebase(
        [row("offset/a.jpg", centred_image="centred/a.jpg"), row("/data/b.jpg", centred_image="")],
        tmp_path / "set" / "labels.csv",
        tmp_path / "out" / "deep" / "clean.csv",
    )
    assert [(r.image, r.centred_image) for r in moved] == [
        ("../../set/offset/a.jpg", "../../set/centred/a.jpg"),
        ("/data/b.jpg", ""),
    ]


# -- `selfcam label`: photos paired by file name (selfcam_data/autolabel.py) -------------------------

PHONE = rp.phone_view(640, 480, 52.0)  # a 2× phone lens


@pytest.fixture(scope="module")
def shoot(tmp_path_factory) -> tuple[Path, dict[str, tuple[float, float]]]:
    """Folders as a person brings them from a phone, good files and bad, and the
    true label of each good offset image."""
    root = tmp_path_factory.mktemp("shoot")
    centred_dir, offset_dir = root / "desk" / "centred", root / "desk" / "offset"
    centred_dir.mkdir(parents=True)
    offset_dir.mkdir()
    library, rng = rp.PhotoLibrary(), np.random.default_rng(3)
    truth = {}
    for name, scene, turns in (
        ("mug01@kitchen", "cluttered", [(4, 2), (-5, -3)]),
        ("fern", "cluttered", [(2, -4)]),
        ("wall", "blank", [(3, 1)]),
    ):
        centred = replace(PHONE, pan=10.0, tilt=-35.0)
        offsets = [replace(PHONE, pan=10.0 + pan, tilt=-35.0 + tilt) for pan, tilt in turns]
        images = rp.render_views([centred, *offsets], scene, rng, library)
        cv2.imwrite(str(centred_dir / f"{name}.jpg"), images[0])
        for index, (view, image) in enumerate(zip(offsets, images[1:])):
            cv2.imwrite(str(offset_dir / f"{name}_{index}.jpg"), image)
            truth[f"{name}_{index}"] = rp.true_offset(centred, view)
    whole = (offset_dir / "mug01@kitchen_0.jpg").read_bytes()
    (offset_dir / "mug01@kitchen_cut.jpg").write_bytes(whole[: len(whole) // 2])
    (offset_dir / "mug01@kitchen_text.jpg").write_text("not a picture")
    (offset_dir / "cup_1.jpg").write_bytes(whole)
    (offset_dir / "lonely.jpg").write_bytes(whole)
    (offset_dir / "fern_a.jpg").write_bytes(whole)
    (offset_dir / "fern_a.png").write_bytes(whole)
    (centred_dir / "box.jpg").write_bytes(whole)
    (centred_dir / "box.png").write_bytes(whole)
    (offset_dir / "box_1.jpg").write_bytes(whole)
    (offset_dir / "notes.txt").write_text("shot on a phone")
    return root, truth


def label(root: Path, out: Path, *extra: str) -> int:
    return main(
        [
            "label",
            "--centred",
            str(root / "desk" / "centred"),
            "--offset",
            str(root / "desk" / "offset"),
            "--out",
            str(out),
            "--no-progress",
            *extra,
        ]
    )


def test_label_writes_the_good_pairs_and_names_every_other_file(shoot, tmp_path, capsys):
    root, truth = shoot
    out = tmp_path / "labels.csv"
    assert label(root, out, "--zoom", "3") == 2  # bad files were reported
    rows = {Path(r.image).stem: r for r in read_labels(out)}
    assert set(rows) == {"mug01@kitchen", "mug01@kitchen_0", "mug01@kitchen_1", "fern", "fern_0", "wall"}
    for name in ("mug01@kitchen_0", "mug01@kitchen_1", "fern_0"):
        got = rows[name]
        assert abs(got.x_px - truth[name][0]) < 0.5 and abs(got.y_px - truth[name][1]) < 0.5
        assert got.inliers >= 12 and got.zoom == 3 and got.source == "phone"
    assert (rows["mug01@kitchen_1"].object_id, rows["mug01@kitchen_1"].scene_id) == ("mug01", "kitchen")
    assert rows["fern"].scene_id == "desk"  # the folder holding centred/
    assert rows["fern_0"].centred_image == f"{Path(os.path.relpath(root, tmp_path)).as_posix()}/desk/centred/fern.jpg"
    assert (rows["wall"].x_px, rows["wall"].centred_image) == (0.0, "")
    errors = capsys.readouterr().err
    expected = {
        "mug01@kitchen_cut.jpg": "truncated",
        "mug01@kitchen_text.jpg": "unreadable",
        "cup_1.jpg": "no centred partner",
        "lonely.jpg": "no centred partner",
        "fern_a.jpg": "duplicate name",
        "fern_a.png": "duplicate name",
        "box.jpg": "duplicate name",
        "box_1.jpg": "ambiguous",
        "wall_0.jpg": "too few features",
    }
    for name, reason in expected.items():
        assert any(name + ":" in line and reason in line for line in errors.splitlines()), (name, errors)
    assert "notes.txt" in errors  # a note, not a problem


def test_label_refuses_to_overwrite_and_appends_only_new_images(shoot, tmp_path, capsys):
    root, _ = shoot
    out = tmp_path / "labels.csv"
    out.write_text("keep me")
    assert label(root, out) == 2
    assert out.read_text() == "keep me" and "--append" in capsys.readouterr().err
    out.unlink()
    write_labels(out, [row("elsewhere/a.jpg")])
    assert label(root, out, "--append") == 2
    images = [r.image for r in read_labels(out)]
    assert images[0] == "elsewhere/a.jpg" and len(images) == 7
    before = out.read_bytes()
    assert label(root, out, "--append") == 2  # the same images again
    assert out.read_bytes() == before and "labelled twice" in capsys.readouterr().err


def test_label_reports_bad_options_together(tmp_path, capsys):
    code = main(
        [
            "label",
            "--centred",
            str(tmp_path / "none"),
            "--offset",
            str(tmp_path / "nada"),
            "--out",
            str(tmp_path / "l.csv"),
            "--zoom",
            "30",
            "--scene",
            "my scene",
        ]
    )
    assert code == 2
    errors = capsys.readouterr().err
    assert all(key in errors for key in ("--centred", "--offset", "--zoom", "--scene"))
