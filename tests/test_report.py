"""The report (`make report`, `make eval`'s page) as a person sees it: both sites of a small
synthetic set and a one-step model, opened in a real headless Chromium (tests/browser.py).

What is checked on every page reached by links: no console error, every img loaded with a
natural size, every link an existing file; the tables hold the numbers of stats.json, of the
shards themselves and of metrics.json; screenshots are not blank.
"""

from __future__ import annotations

import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import pyarrow.dataset as ds
import pytest

from model.evaluation.page import write_model_page
from model.evaluation.report import FITS_ROW, NETWORK_ROW
from pipeline.cli import main as pipeline_main
from pipeline.io.manifest import QuarantineRecord, ShardEntry
from pipeline.io.shards import list_shards
from pipeline.report.frames import FrameSummary, ObjectSummary, draw_details, read_frames
from pipeline.report.gallery import gallery_order, quarantine_neighbours
from pipeline.report.html import esc, table
from pipeline.report.settings import ReportConfig
from pipeline.report.site import write_report
from tests.browser import VIEWPORT_PX, Chromium, crawl, file_path

#: A screenshot is blank when its pixels barely vary or it shows only a handful of colours.
MIN_SCREENSHOT_STD = 10.0
MIN_SCREENSHOT_COLOURS = 50
#: Frames a gallery page holds here: fewer than the set's, so the gallery has two pages.
PAGE_FRAMES = 4


@pytest.fixture(scope="module")
def sites(synthetic_shards: Path, evaluated_model: dict) -> dict[str, Path]:
    """The shard set's report (with the model's figures) and the model's page, linked both ways."""
    out, eval_dir = synthetic_shards.parent, evaluated_model["eval"]
    write_model_page(eval_dir)
    index = write_report(
        out, ReportConfig(frames_per_page=PAGE_FRAMES, detail_frames=2), [eval_dir]
    )
    model = write_model_page(eval_dir)  # again: now the set's frame pages exist to link to
    return {"out": out, "index": index, "model": model, "eval": eval_dir}


@pytest.fixture(scope="module")
def seen(sites: dict[str, Path], tmp_path_factory) -> dict:
    """Every page of both sites, as Chromium showed it, and screenshots of four of them."""
    folder = tmp_path_factory.mktemp("browser")
    report, model = sites["index"].parent, sites["model"].parent
    with Chromium(folder / "profile") as browser:
        pages = crawl(browser, sites["index"], (report, model))
        shots = {}
        for name, page in (("index", sites["index"]), ("labels", report / "labels.html"),
                           ("frame", next((report / "frames").glob("*.html"))),
                           ("model", sites["model"])):  # fmt: skip
            browser.open(page.as_uri())
            shots[name] = browser.screenshot(folder / f"{name}.png")
    return {"pages": pages, "shots": shots}


def test_every_page_loads_without_errors_broken_pictures_or_links(sites, seen) -> None:
    pages = seen["pages"]
    frames = len(ds.dataset(list_shards(sites["out"] / "shards")).to_table(columns=["frame_id"]))
    assert len([p for p in pages if p.parent.name == "frames"]) == frames
    assert sites["model"].resolve() in pages and (sites["index"].parent / "labels.html") in pages
    for page, view in pages.items():
        assert view.errors == [], page
        assert view.images, page
        for src, width, height, complete in view.images:
            assert complete and width > 0 and height > 0, (page, src)
        for href in view.links:
            assert file_path(href).is_file(), (page, href)


def _rows(view, first_header: str, second_header: str) -> list[list[str]]:
    """The body rows of the page's table whose header row starts with these two cells."""
    for rows in view.tables:
        if rows and rows[0][:2] == [first_header, second_header]:
            return rows[1:]
    raise AssertionError(f"no table headed {first_header}, {second_header} on {view.url}")


def test_the_set_tables_hold_the_shards_and_stats_json(sites, seen) -> None:
    report = sites["index"].parent
    front = seen["pages"][sites["index"]]
    table_ = ds.dataset(list_shards(sites["out"] / "shards")).to_table(columns=["split"])
    splits = {row[0]: row[1] for row in _rows(front, "split", "frames")}
    for split in set(table_["split"].to_pylist()):
        assert splits[split] == str(table_["split"].to_pylist().count(split))
    assert splits["all"] == str(len(table_))
    stats = json.loads((report / "stats" / "stats.json").read_text())
    labels = seen["pages"][report / "labels.html"]
    coverage = {row[0]: row for row in _rows(labels, "class", "objects") if len(row) == 9}
    for name, entry in stats["classes"].items():
        counts = ("objects", "in_volume", "with_positive_anchor")
        assert coverage[name][1:4] == [str(entry[k]) for k in counts]
    car = stats["classes"]["Car"]
    by_depth = {row[0]: row for row in _rows(labels, "depth", "objects")}
    for depth, recall in car["recall_by_depth"].items():
        shown = by_depth[f"{depth} m"]
        assert shown[1] == str(recall["n"])
        for threshold, cell in zip(("0.3", "0.5", "0.7"), shown[2:5], strict=True):
            assert cell == ("-" if recall[threshold] is None else f"{recall[threshold]:.2f}")


def test_the_model_tables_hold_metrics_json(sites, seen) -> None:
    metrics = json.loads((sites["eval"] / "metrics.json").read_text())
    view = seen["pages"][sites["model"].resolve()]
    ap = {(row[1], row[2], row[3]): row[4:] for row in _rows(view, "method", "output")}
    assert {(output, name) for output, name, _ in ap} == {
        (output, name) for output in (NETWORK_ROW, FITS_ROW) for name in ("Car", "Car@0.5")
    }
    for output, key in ((NETWORK_ROW, "detection_network"), (FITS_ROW, "detection")):
        for name in ("Car", "Car@0.5"):
            for metric in ("2d", "bev", "3d"):
                values = metrics[key][name][metric]
                expected = [("-" if v is None else f"{v:.2f}")
                            for v in values["AP40"] + values["AP11"]]  # fmt: skip
                assert ap[output, name, metric] == expected
    depth = {row[0]: row for row in _rows(view, "method", "Abs Rel")}
    assert depth["this model"][1] == f"{metrics['depth']['abs_rel']:.3f}"
    assert depth["this model"][8] == f"{metrics['disparity']['epe']:.2f}"
    # The model's figures link to the set's frame pages, and those show the figure back.
    linked = [h for h in view.links if "/report/frames/" in h]
    assert linked and len(linked) == len(metrics["figures"])
    frame_view = seen["pages"][file_path(linked[0]).resolve()]
    assert any("/report/model/" in src for src, *_ in frame_view.images)


def test_screenshots_are_not_blank(seen) -> None:
    for name, path in seen["shots"].items():
        pixels = cv2.imread(str(path))
        assert pixels is not None and pixels.shape[:2] == VIEWPORT_PX[::-1], name
        packed = pixels.astype(np.int32) @ np.array([1 << 16, 1 << 8, 1], dtype=np.int32)
        colours = len(np.unique(packed))
        assert pixels.std() > MIN_SCREENSHOT_STD and colours > MIN_SCREENSHOT_COLOURS, name


def _frame(split: str, source: str, ious: list[float | None], positives: list[int]) -> FrameSummary:
    objects = [ObjectSummary("Car", 0, 0.0, 0, 10.0, True, iou, n, 100)
               for iou, n in zip(ious, positives, strict=True)]  # fmt: skip
    return FrameSummary(split, source.split("/")[1], source, "kitti-object", 100, 50, objects)


def test_frames_beside_refusals_then_the_worst_anchored_come_first() -> None:
    refused = QuarantineRecord("000002", "train", "training/000002", "label_2/000002.txt", "bad")
    sources = tuple(f"training/{n:06d}" for n in range(6))
    entry = ShardEntry("train/train-00000.parquet", "train", 0, sources, 5, 9, 1, "x", "c", "i",
                       (refused,))  # fmt: skip
    neighbours = quarantine_neighbours({entry.path: entry})
    assert neighbours == {("train", "training/000001"), ("train", "training/000003")}
    frames = [
        _frame("train", "training/000000", [0.9], [3]),
        _frame("train", "training/000001", [0.95], [4]),
        _frame("train", "training/000004", [0.4], [1]),
        _frame("train", "training/000005", [0.8, 0.6], [2, 0]),
        _frame("train", "training/000003", [None], [0]),
    ]
    order = [f.source[-1] for f in gallery_order(frames, neighbours)]
    assert order == ["1", "3", "5", "4", "0"]


def test_worker_processes_draw_the_pictures_one_process_draws(synthetic_shards, tmp_path) -> None:
    files = list_shards(synthetic_shards)
    assert len(files) > 1  # else the processes have nothing to share
    drawn = {}
    for workers in (1, 2):
        folder = tmp_path / f"workers_{workers}"
        with ProcessPoolExecutor(workers) as pool:
            frames = read_frames(files, folder, ReportConfig(), pool)
            draw_details(frames[:2], folder, pool)
        pictures = {p.name: p.read_bytes() for p in folder.iterdir()}
        drawn[workers] = ([(f.key, f.objects, sorted(f.pictures)) for f in frames], pictures)
    frames, pictures = drawn[1]
    assert drawn[2] == drawn[1]
    assert {"bev", "thumbnail"} <= set(frames[0][2]) and "bev" not in frames[2][2]
    assert sum(name.endswith("_bev.png") for name in pictures) == 2


def test_text_is_escaped_in_tables() -> None:
    assert esc('<a href="x">') == "&lt;a href=&quot;x&quot;&gt;"
    assert "<td>&lt;b&gt;</td>" in table(("h",), [("<b>",)], text_columns=0)


def test_a_folder_without_shards_is_one_clear_error(tmp_path: Path, capsys) -> None:
    assert pipeline_main(["report", str(tmp_path)]) == 2
    error = capsys.readouterr().err
    assert str(tmp_path / "shards") in error and "no shard files" in error
