"""`selfcam review` and selfcam_data/review.py: contact sheets, dropping rows by id on the
command line or at a prompt, the cleaned copy and its log; the original CSV
is never touched."""

from __future__ import annotations

import io
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from scheduler.cli import main
from selfcam_data import review
from selfcam_data.labels import LabelRow, read_labels, write_labels
from validation.problems import BadInput


def row(image: str, **changes) -> LabelRow:
    values = dict(
        image=image,
        object_id="mug",
        scene_id="desk",
        subset="train",
        is_plant=False,
        x_px=120.0,
        y_px=-60.0,
        width=640,
        height=480,
        zoom=6,
        source="phone",
    )
    values.update(changes)
    return LabelRow.from_pixels(**values)


@pytest.fixture
def labelled(tmp_path) -> Path:
    """Six rows: four good images, one missing file, one whose size disagrees."""
    images = tmp_path / "set" / "images"
    images.mkdir(parents=True)
    rng = np.random.default_rng(0)
    rows = []
    for index in range(4):
        name = f"images/mug_{index}.png"
        cv2.imwrite(str(tmp_path / "set" / name), rng.integers(0, 255, (480, 640, 3), dtype=np.uint8))
        rows.append(row(name, x_px=30.0 * index))
    rows[3] = row("images/mug_3.png", source="sim", true_dx=0.1, true_dy=-0.2)
    rows.append(row("images/gone.png"))
    cv2.imwrite(str(images / "small.png"), np.zeros((240, 320, 3), np.uint8))
    rows.append(row("images/small.png"))
    path = tmp_path / "set" / "labels.csv"
    write_labels(path, rows)
    return path


def run_review(monkeypatch, stdin_text: str, *argv: str) -> int:
    monkeypatch.setattr(sys, "stdin", io.StringIO(stdin_text))
    return main(["review", *argv, "--no-progress"])


def test_parse_ids_takes_ranges_and_commas():
    assert review.parse_ids("3 7,12-14", 20) == [3, 7, 12, 13, 14]
    with pytest.raises(ValueError, match="'x9' is not an id"):
        review.parse_ids("2 x9", 20)
    with pytest.raises(ValueError, match="ids run from 1 to 20"):
        review.parse_ids("19-21", 20)
    assert review.parse_drop_line("4 5: subject occluded", 9, "?") == {4: "subject occluded", 5: "subject occluded"}


def test_an_interactive_prompt_explains_a_bad_line_and_goes_on():
    out = io.StringIO()
    drops = review.prompt_drops(["2 x\n", "2 3: blurred\n", "5\n", "\n", "6\n"], out, 9, interactive=True)
    assert drops == {2: "blurred", 3: "blurred", 5: "dropped at the prompt"}  # 6 came after the empty line
    assert "'x' is not an id" in out.getvalue() and "drop> " in out.getvalue()
    with pytest.raises(review.Quit):
        review.prompt_drops(["2\n", "quit\n"], io.StringIO(), 9, interactive=True)


def test_piped_ids_with_a_bad_line_are_refused_whole():
    with pytest.raises(BadInput) as caught:
        review.prompt_drops(["2\n", "\n", "abc\n", "12\n"], io.StringIO(), 9, interactive=False)
    found = [str(p) for p in caught.value.problems]
    assert len(found) == 2 and "stdin:3" in found[0] and "stdin:4" in found[1]


def has_colour_near(image: np.ndarray, x: int, y: int, colour: tuple[int, int, int], radius: int = 2) -> bool:
    patch = image[y - radius : y + radius + 1, x - radius : x + radius + 1].astype(int)
    return bool(np.abs(patch - colour).sum(axis=2).min() < 60)


def test_draw_label_puts_the_arrow_tip_and_zoom_window_at_the_subject():
    blank = np.full((240, 320, 3), 128, np.uint8)
    label = row("x.png", x_px=160.0, y_px=-120.0, zoom=10)  # subject at (480, 360) of 640×480
    drawn = review.draw_label(blank, label)
    # At half size the subject is at (240, 180); the zoom-10 window is half the frame: 160×120.
    assert has_colour_near(drawn, 240, 180, review.ARROW)
    assert has_colour_near(drawn, 200, 150, review.ARROW)  # on the way from the centre (160, 120)
    assert has_colour_near(drawn, 200, 120, review.WINDOW) and has_colour_near(drawn, 160, 180, review.WINDOW)
    assert not has_colour_near(drawn, 100, 60, review.ARROW) and np.array_equal(drawn[10, 10], blank[10, 10])
    assert not has_colour_near(drawn, 240, 180, review.TRUTH)
    simulated = review.draw_label(blank, row("x.png", source="sim", true_dx=-0.5, true_dy=0.5))
    assert has_colour_near(simulated, 80, 60, review.TRUTH)


def test_contact_sheets_mark_broken_images_and_replace_stale_pages(labelled, tmp_path):
    rows = read_labels(labelled)
    out = tmp_path / "sheets"
    out.mkdir()
    (out / "sheet_009.png").write_bytes(b"old")
    (out / "notes.txt").write_text("mine")
    pages, troubled = review.contact_sheets(rows, labelled, out, review.Layout(columns=2, rows=2), progress=False)
    assert [p.name for p in pages] == ["sheet_001.png", "sheet_002.png"]
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "sheet_001.png", "sheet_002.png"]
    assert cv2.imread(str(pages[0])).shape[1] == 2 * (320 + 8)
    problems = {tile.id: tile.problem for tile in troubled}
    assert set(problems) == {5, 6}
    assert "not found" in problems[5] and "the CSV says 640×480, the image is 320×240" in problems[6]


def test_a_thumbnail_is_upright_and_sized_like_opencv_reads_it(tmp_path):
    path = tmp_path / "turned.jpg"
    exif = Image.Exif()
    exif[review.ORIENTATION_TAG] = 6  # stored landscape, shown portrait
    Image.new("RGB", (400, 300), (10, 200, 30)).save(path, exif=exif)
    thumbnail, size = review.load_thumbnail(path, (320, 240))
    height, width = cv2.imread(str(path)).shape[:2]
    assert size == (width, height) == (300, 400)
    assert thumbnail.shape[:2] == (240, 180)


def test_review_drops_piped_ids_and_never_touches_the_original(labelled, monkeypatch):
    before = labelled.read_bytes()
    assert run_review(monkeypatch, "5 6: files broken\n2\n", str(labelled)) == 0
    assert labelled.read_bytes() == before
    clean = labelled.with_name("labels.clean.csv")
    assert [r.image for r in read_labels(clean)] == ["images/mug_0.png", "images/mug_2.png", "images/mug_3.png"]
    log = labelled.with_name("labels.removed.csv").read_text().splitlines()
    assert log[0] == ",".join(review.LOG_COLUMNS)
    assert [line.split(",")[:2] for line in log[1:]] == [
        ["2", "images/mug_1.png"],
        ["5", "images/gone.png"],
        ["6", "images/small.png"],
    ]
    assert "files broken" in log[2] and "dropped at the prompt" in log[1]
    assert (labelled.parent / "labels_review" / "sheet_001.png").exists()


def test_broken_rows_left_in_make_exit_code_2_after_writing(labelled, monkeypatch, capsys):
    assert run_review(monkeypatch, "", str(labelled), "--drop", "1", "--out", str(labelled.parent / "c.csv")) == 2
    errors = capsys.readouterr().err
    assert "row 5: image not found" in errors and "row 6: the CSV says 640×480" in errors
    assert len(read_labels(labelled.parent / "c.csv")) == 5


def test_a_cleaned_csv_elsewhere_still_finds_the_images(labelled, monkeypatch, tmp_path):
    out = tmp_path / "elsewhere" / "clean.csv"
    assert run_review(monkeypatch, "", str(labelled), "--drop", "5-6", "--no-sheets", "--out", str(out)) == 0
    rows = read_labels(out)
    assert rows[0].image == "../set/images/mug_0.png"
    assert all((out.parent / r.image).exists() for r in rows)


def test_bad_ids_and_outputs_are_refused_before_anything_is_written(labelled, monkeypatch, capsys):
    assert run_review(monkeypatch, "", str(labelled), "--drop", "7") == 2
    assert "ids run from 1 to 6" in capsys.readouterr().err
    assert run_review(monkeypatch, "", str(labelled), "--drop", "1", "--out", str(labelled)) == 2
    assert "never edited" in capsys.readouterr().err
    assert run_review(monkeypatch, "3 nine\n", str(labelled), "--no-sheets") == 2
    assert "stdin:1" in capsys.readouterr().err
    assert not labelled.with_name("labels.clean.csv").exists()
    assert not labelled.with_name("labels.removed.csv").exists()


def test_a_csv_with_missing_columns_is_reported(tmp_path, monkeypatch, capsys):
    path = tmp_path / "labels.csv"
    path.write_text("image,dx,dy\na.png,0.1,0.2\n")
    assert run_review(monkeypatch, "", str(path)) == 2
    assert "missing column(s) object_id" in capsys.readouterr().err
