"""Split lists of KITTI raw frames in both formats, and the overlap filter, on the real Eigen lists
and devkit mapping files in tests/data (splits/, kitti/mapping/)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from model.data.rows import read_row_group
from model.data.samples import make_sample
from pipeline.cli import main
from pipeline.config import PipelineConfig
from pipeline.io.errors import InputError
from pipeline.io.kitti import discover_frames, read_frame
from pipeline.io.kitti_raw import RawFrameKey
from pipeline.io.splits import (
    OBJECT_VAL,
    STEREO_2015,
    DevkitFiles,
    default_devkit,
    object_frames,
    overlap_reasons,
    parse_split_list,
    select_raw_frames,
    split_name_for,
)
from pipeline.synthetic.layouts import DEVKIT_FILES, RawLayout, write_synthetic_raw
from stages import lidar_disparity
from tests.test_kitti_raw import DATE, DRIVE, build_raw

DATA = Path(__file__).parent / "data"
SPLITS = DATA / "splits"
ZHOU_TRAIN = SPLITS / "monodepth2" / "eigen_zhou" / "train_files.txt"
EIGEN_TEST_LISTS = (
    SPLITS / "monodepth2" / "eigen" / "test_files.txt",
    SPLITS / "path_format" / "test_files_eigen.txt",
    SPLITS / "path_format" / "eigen_test_files_pairs.txt",
)


def overlap_counts(frames, reasons) -> tuple[int, int, int]:
    """(frames that are object-val, frames that are stereo-2015 training, frames dropped)."""
    hits = [reasons[f.key] for f in frames if f.key in reasons]
    return sum(OBJECT_VAL in r for r in hits), sum(STEREO_2015 in r for r in hits), len(hits)


def test_devkit_mapping_matches_the_devkit_readme() -> None:
    """The devkit readme: object image 000000 is raw 2011_09_28_drive_0106_sync frame 48."""
    images = object_frames(default_devkit())
    assert len(images) == 7481
    assert images[0] == RawFrameKey("2011_09_28", "2011_09_28_drive_0106_sync", 48)


def test_overlap_counts_on_the_real_eigen_lists() -> None:
    reasons = overlap_reasons(default_devkit())
    train = parse_split_list(ZHOU_TRAIN)
    assert len(train) == 21880  # 39,810 lines, l and r of one frame merged
    assert sum(1 for f in train if f.sides == {"l", "r"}) == 17930
    assert overlap_counts(train, reasons) == (1165, 71, 1215)  # 21 frames are both
    tests = [parse_split_list(path) for path in EIGEN_TEST_LISTS]
    assert [[f.key for f in t] for t in tests[1:]] == [[f.key for f in tests[0]]] * 2
    assert len(tests[0]) == 697
    assert overlap_counts(tests[0], reasons) == (117, 5, 122)
    assert {frozenset(f.sides) for f in tests[2]} == {frozenset("lr")}


def test_both_formats_padded_or_not(tmp_path: Path) -> None:
    path = tmp_path / "mixed.txt"
    path.write_text(
        f"{DATE}/{DRIVE} 0000000005 l\n\n"
        f"{DATE}/{DRIVE} 5 r\n"
        f"{DATE}/{DRIVE}/image_02/data/0000000007.jpg {DATE}/{DRIVE}/image_03/data/0000000007.jpg\n"
        f"{DATE}/{DRIVE}/image_03/data/0000000009.PNG\n"
    )
    frames = parse_split_list(path)
    assert [(f.key.index, set(f.sides), f.line) for f in frames] == [
        (5, {"l", "r"}, 1),
        (7, {"l", "r"}, 4),
        (9, {"r"}, 5),
    ]


@pytest.mark.parametrize(
    ("line", "message"),
    [
        (f"{DATE}/{DRIVE} 12 x", "not a split list line"),
        (f"{DATE}/{DRIVE} twelve l", "expected '<date>/<drive> <frame> l|r'"),
        (f"2011_09_28/{DRIVE} 12 l", "is not '<date>/<date>_drive_NNNN_sync'"),
        (f"{DATE}/{DRIVE}/image_02/data/1.png {DATE}/{DRIVE}/image_03/data/2.png", "different"),
        (f"{DATE}/{DRIVE}/image_01/data/0000000001.png", "not a split list line"),
    ],
)
def test_bad_lines_name_file_and_line(tmp_path: Path, line: str, message: str) -> None:
    path = tmp_path / "bad_files.txt"
    path.write_text(f"{DATE}/{DRIVE} 1 l\n{line}\n")
    with pytest.raises(InputError, match=message) as error:
        parse_split_list(path)
    assert (error.value.path, error.value.line) == (str(path), 2)


def test_split_names() -> None:
    assert [split_name_for(p) for p in (ZHOU_TRAIN, *EIGEN_TEST_LISTS)] == ["train", *["test"] * 3]
    assert split_name_for("eigen_train_files.txt") == "train"
    assert split_name_for("my drives.txt") == "my-drives"


def write_devkit(root: Path, val_frame: RawFrameKey, stereo_frame: RawFrameKey) -> DevkitFiles:
    """A three-image object devkit whose val image is val_frame, and a stereo 2015 mapping of one
    empty line and stereo_frame."""
    root.mkdir()
    others = [RawFrameKey("2011_09_28", "2011_09_28_drive_0001_sync", i) for i in (1, 2)]
    mapping = [others[0], val_frame, others[1]]
    (root / "map.txt").write_text("".join(f"{k.date} {k.drive} {k.stem}\n" for k in mapping))
    (root / "rand.txt").write_text("3,2,1\n")  # image 1 -> line 2 (val_frame)
    (root / "val.txt").write_text("000001")
    (root / "stereo.txt").write_text(
        f"\n{stereo_frame.date} {stereo_frame.drive} {stereo_frame.stem}\n"
    )
    return DevkitFiles(root / "map.txt", root / "rand.txt", root / "val.txt", root / "stereo.txt")


def test_selection_reports_missing_and_excluded_by_name(tmp_path: Path) -> None:
    root = build_raw(tmp_path / "raw")
    drive_dir = root / DATE / DRIVE
    for index in (1, 2):  # frames 1 and 2: copies of frame 0
        for folder, suffix in (("image_02", ".png"), ("velodyne_points", ".bin")):
            shutil.copyfile(drive_dir / folder / "data" / f"0000000000{suffix}",
                            drive_dir / folder / "data" / f"{index:010d}{suffix}")  # fmt: skip
    listed = tmp_path / "train_files.txt"
    listed.write_text(
        "".join(f"{DATE}/{DRIVE} {i} {side}\n" for i in (0, 1, 2, 3) for side in "lr")
    )
    keys = [RawFrameKey(DATE, DRIVE, i) for i in range(4)]
    reasons = overlap_reasons(write_devkit(tmp_path / "devkit", keys[1], keys[2]))
    assert reasons == {keys[1]: OBJECT_VAL, keys[2]: STEREO_2015}
    selection = select_raw_frames(root, [("train", listed), ("test", listed)], reasons, ["train"])
    assert [(r.split, r.frame_id) for r in selection.refs] == [
        ("train", f"{DRIVE}_0000000000"),
        ("test", f"{DRIVE}_0000000000"),
        ("test", f"{DRIVE}_0000000001"),
        ("test", f"{DRIVE}_0000000002"),
    ]
    assert selection.listed == {"train": 4, "test": 4}
    assert selection.missing == (("train", keys[3].name), ("test", keys[3].name))
    assert [(e.frame, e.reason) for e in selection.excluded] == [
        (keys[1].name, OBJECT_VAL),
        (keys[2].name, STEREO_2015),
    ]
    lines = selection.summary_lines()
    assert (
        lines[0].startswith("train: 4 frames listed")
        and "1 missing on disk, 2 excluded" in lines[0]
    )
    assert f"missing on disk: {keys[3].name}" in lines[2]
    record = selection.to_json()
    assert record["excluded"][0] == {"split": "train", "frame": keys[1].name, "reason": OBJECT_VAL}


def test_jpg_names_map_to_the_file_on_disk(tmp_path: Path) -> None:
    root = build_raw(tmp_path / "raw")
    listed = tmp_path / "test_files.txt"
    listed.write_text(f"{DATE}/{DRIVE}/image_02/data/0000000000.jpg\n")
    (ref,) = select_raw_frames(root, [("test", listed)]).refs
    assert ref.file("left").name == "0000000000.png"
    image = root / DATE / DRIVE / "image_02" / "data"
    (image / "0000000000.png").rename(image / "0000000000.jpg")
    (ref,) = select_raw_frames(root, [("test", listed)]).refs
    assert ref.file("left").name == "0000000000.jpg"


def test_bad_devkit_files_are_named(tmp_path: Path) -> None:
    key = RawFrameKey(DATE, DRIVE, 0)
    devkit = write_devkit(tmp_path / "devkit", key, key)
    assert overlap_reasons(devkit) == {key: f"{OBJECT_VAL}+{STEREO_2015}"}
    devkit.object_rand.write_text("3,3,1")
    with pytest.raises(InputError, match="not a permutation of 1..3") as error:
        overlap_reasons(devkit)
    assert error.value.path == str(devkit.object_rand)
    devkit.object_rand.write_text("1,2,3")
    devkit.object_val.write_text("000003\n")
    with pytest.raises(InputError, match="not an object training id"):
        overlap_reasons(devkit)


# ------------------------------------------------------------------ the command line, end to end
@pytest.fixture(scope="module")
def synthetic_raw(tmp_path_factory) -> RawLayout:
    """Eight synthetic frames as raw drives: train list 6 frames (one object-val, one stereo
    2015 by its devkit files), test list 2 frames."""
    return write_synthetic_raw(tmp_path_factory.mktemp("raw"), num_frames=8, seed=0)


def run_cli(*arguments: str) -> int:
    return main(["run", "--workers", "1", "--frames-per-shard", "4", *arguments])


def devkit_options(layout: RawLayout) -> list[str]:
    flags = ("--object-mapping", "--object-rand", "--object-val", "--stereo-mapping")
    return [item for flag, key in zip(flags, DEVKIT_FILES, strict=True)
            for item in (flag, str(layout.devkit[key]))]  # fmt: skip


def shard_rows(out: Path) -> dict[str, dict]:
    files = sorted((out / "shards").rglob("*.parquet"))
    return {row["frame_id"]: row for path in files for row in pq.read_table(path).to_pylist()}


def test_cli_raw_lists_overlap_and_exact_lidar(
    synthetic_raw: RawLayout, synthetic_kitti: Path, tmp_path: Path, capsys
) -> None:
    out = tmp_path / "out"
    lists = [f"--split={split}={path}" for split, path in synthetic_raw.lists.items()]
    code = run_cli("--source", "kitti-raw", "--data", str(synthetic_raw.root), "--out", str(out),
                   *lists, *devkit_options(synthetic_raw))  # fmt: skip
    assert code == 0
    printed = capsys.readouterr().out
    assert "train: 6 frames listed" in printed and "2 excluded as overlap" in printed
    rows = shard_rows(out)
    ids = {i: "{1}_{2:010d}".format(*synthetic_raw.frames[i]) for i in range(8)}
    excluded = {ids[i] for i in (*synthetic_raw.object_val, *synthetic_raw.stereo_2015)}
    assert set(rows) == set(ids.values()) - excluded
    assert [rows[ids[i]]["split"] for i in (0, 4)] == ["test", "test"]  # every fourth frame
    assert {row["split"] for i, row in rows.items() if i not in (ids[0], ids[4])} == {"train"}
    selection = json.loads((out / "shards" / "_manifest.json").read_text())["selection"]
    assert selection["source"] == "kitti-raw" and selection["listed"] == {"train": 6, "test": 2}
    assert sorted(e["reason"] for e in selection["excluded"]) == [OBJECT_VAL, STEREO_2015]
    # The raw frames' LiDAR disparity is the object layout's, frame for frame (same scenes).
    config = PipelineConfig()
    for ref in discover_frames(synthetic_kitti):
        index = int(ref.frame_id)
        if ids[index] in rows:
            expected = lidar_disparity.run(read_frame(ref), config, {})["disparity_png"]
            assert rows[ids[index]]["disparity_png"] == expected
            assert rows[ids[index]]["dataset"] == "kitti-raw"
    shards = sorted((out / "shards").rglob("*.parquet"))
    row = read_row_group(shards[0], 0)[0]
    size = (row.height // 4 * 4, row.width // 4 * 4)
    sample = make_sample(row, config, (0, 0), size)
    assert sample["disparity"].any()  # the trainer reads the raw shards unchanged


def test_cli_raw_without_overlap_filter_and_missing_frames(
    synthetic_raw: RawLayout, tmp_path: Path, capsys
) -> None:
    listed = tmp_path / "train_files.txt"
    date, drive, _ = synthetic_raw.frames[1]
    listed.write_text(synthetic_raw.lists["train"].read_text() + f"{date}/{drive} 99 l\n")
    out = tmp_path / "out"
    code = run_cli("--source", "kitti-raw", "--data", str(synthetic_raw.root), "--out", str(out),
                   "--split", str(listed), "--no-exclude-overlap")  # fmt: skip
    assert code == 0
    printed = capsys.readouterr().out
    assert "7 frames listed" in printed and "1 missing on disk, 0 excluded" in printed
    assert f"missing on disk: {date}/{drive} 0000000099" in printed
    assert len(shard_rows(out)) == 6
    selection = json.loads((out / "shards" / "_selection.json").read_text())
    assert selection["missing"] == [{"split": "train", "frame": f"{date}/{drive} 0000000099"}]


def test_cli_raw_synthetic_default(tmp_path: Path, capsys) -> None:
    code = run_cli("--source", "kitti-raw", "--out", str(tmp_path), "--synthetic-frames", "4")
    assert code == 0
    assert "2 excluded as overlap" in capsys.readouterr().out
    assert {row["split"] for row in shard_rows(tmp_path).values()} == {"train", "test"}
