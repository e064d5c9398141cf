"""The engine: identical output on every executor, resume, kill -9, quarantine, the lock."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline.config import PipelineConfig, ShardConfig
from pipeline.engine import RunOptions, run_pipeline
from pipeline.io.digests import file_digest
from pipeline.io.kitti import discover_frames
from pipeline.io.manifest import (
    JOURNAL_NAME,
    MANIFEST_NAME,
    MANIFEST_VERSION,
    QUARANTINE_NAME,
    SELECTION_NAME,
    SUCCESS_NAME,
    ErrorRecord,
    ManifestWriter,
    QuarantineRecord,
    RunLock,
    ShardEntry,
    inputs_hash,
    read_manifest,
)
from pipeline.runner import plan_shards
from pipeline.testdata import make_stereo_dataset
from tests.conftest import PROJECT_ROOT, cropped_png

CONFIG = PipelineConfig(shards=ShardConfig(frames_per_shard=2, row_group_frames=1))


def _outputs(out: Path) -> dict[str, bytes]:
    """Every file a run leaves, by path relative to OUT (the lock excluded)."""
    files = {}
    for path in sorted(out.rglob("*")):
        if path.is_file() and path.name != ".lock":
            files[path.relative_to(out).as_posix()] = path.read_bytes()
    return files


def _run(data: Path, out: Path, **options) -> object:
    refs = discover_frames(data)
    return run_pipeline(refs, out, CONFIG, RunOptions(progress=False, **options))


@pytest.fixture(scope="module")
def dataset(kitti_object: Path, tmp_path_factory) -> Path:
    return make_stereo_dataset(kitti_object, tmp_path_factory.mktemp("data"), frames=7)


@pytest.fixture(scope="module")
def clean_run(dataset: Path, tmp_path_factory) -> dict[str, bytes]:
    out = tmp_path_factory.mktemp("clean")
    summary = _run(dataset, out, workers=1)
    assert (summary.frames_done, summary.shards_built) == (7, 4)
    return _outputs(out)


def test_one_worker_two_workers_and_ray_give_identical_bytes(
    dataset: Path, clean_run: dict[str, bytes], tmp_path: Path
) -> None:
    assert SUCCESS_NAME in "".join(clean_run)
    pool = tmp_path / "another name"
    _run(dataset, pool, workers=2)
    assert _outputs(pool) == clean_run
    ray_out = tmp_path / "ray"
    _run(dataset, ray_out, executor="ray", workers=2)
    assert _outputs(ray_out) == clean_run


def _entry(index: int, **fields) -> ShardEntry:
    frames = tuple(f"training/{index:03d}{k}" for k in range(3))
    values = dict(
        path=f"training/training-{index:05d}.parquet",
        split="training",
        index=index,
        frames=frames,
        rows=3,
        objects=index,
        bytes=1000 + index,
        xxh3_128=f"{index:032x}",
        config_hash="c" * 64,
        inputs_hash="i" * 32,
        quarantined=(),
    )
    return ShardEntry(**{**values, **fields})


def test_manifest_is_a_line_a_shard_and_reads_back(tmp_path: Path) -> None:
    """ManifestWriter's text is the JSON of the configuration hash, the selection and every
    entry, sorted by path, one line a shard; read_manifest gives the entries back."""
    selection = {
        "lists": {"train": "eigen_train.txt"},
        "missing": [{"split": "train", "frame": "x\ny"}],
    }
    (tmp_path / SELECTION_NAME).write_text(json.dumps(selection))
    bad = QuarantineRecord("001", "training", "training/001", "label_2/001.txt", 'a "quoted"\nline')
    bug = ErrorRecord("002", "training", "training/002", "stages.uvd_boxes", "E: x", "Traceback\n")
    entries = [_entry(2, errors=(bug,)), _entry(0), _entry(1, quarantined=(bad,))]
    writer = ManifestWriter(tmp_path, "h" * 64)
    writer.write([])
    assert json.loads((tmp_path / MANIFEST_NAME).read_text())["shards"] == []
    writer.write(entries)
    text = (tmp_path / MANIFEST_NAME).read_text()
    ordered = [json.loads(json.dumps(e.to_json())) for e in sorted(entries, key=lambda e: e.path)]
    assert json.loads(text) == {
        "config_hash": "h" * 64,
        "manifest_version": MANIFEST_VERSION,
        "selection": selection,
        "shards": ordered,
    }
    shard_lines = [json.loads(line.rstrip(",")) for line in text.splitlines() if "xxh3_128" in line]
    assert shard_lines == ordered
    assert "errors" not in shard_lines[0] and "errors" in shard_lines[2]
    assert read_manifest(tmp_path) == {e.path: e for e in entries}


def test_rerun_skips_current_and_rebuilds_damaged_shards(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    _run(dataset, out, workers=1)
    first = _outputs(out)
    shards = out / "shards" / "training"
    manifest = json.loads((out / "shards" / MANIFEST_NAME).read_text())
    # The digest taken while writing is the one of the file on disk, and the inputs hash taken
    # from the bytes the readers read is the one of the input files as they are on disk.
    tasks = {t.relative_path: t for t in plan_shards(discover_frames(dataset), 2)}
    for entry in manifest["shards"]:
        assert entry["xxh3_128"] == file_digest(out / "shards" / entry["path"])
        assert entry["inputs_hash"] == inputs_hash(tasks[entry["path"]].frames)
    again = _run(dataset, out, workers=1)
    assert (again.shards_built, again.shards_skipped, again.frames_skipped) == (0, 4, 7)
    (shards / "training-00001.parquet").unlink()
    data = (shards / "training-00002.parquet").read_bytes()
    (shards / "training-00002.parquet").write_bytes(data[: len(data) // 2])  # truncated
    data = bytearray((shards / "training-00003.parquet").read_bytes())
    data[100] ^= 0xFF  # corrupt, same size
    (shards / "training-00003.parquet").write_bytes(bytes(data))
    (shards / "training-00009.parquet").write_bytes(data)  # a file no manifest lists
    repaired = _run(dataset, out, workers=1)  # sizes only: the missing and the truncated one
    assert (repaired.shards_built, repaired.shards_skipped) == (2, 2)
    assert not (shards / "training-00009.parquet").exists()  # never trusted, removed
    verified = _run(dataset, out, workers=1, verify=True)  # digests: the altered one too
    assert (verified.shards_built, verified.shards_skipped) == (1, 3)
    assert _outputs(out) == first
    forced = _run(dataset, out, workers=1, force=True)
    assert forced.shards_built == 4
    stale = run_pipeline(
        discover_frames(dataset),
        out,
        CONFIG.replace(allow_missing_right=True),
        RunOptions(workers=1, progress=False),
    )
    assert stale.shards_built == 4  # another configuration hash: every shard is stale
    _run(dataset, out, workers=1)
    manifest = json.loads((out / "shards" / MANIFEST_NAME).read_text())
    manifest["manifest_version"] = 1  # the sha256 manifests of earlier versions are not trusted
    (out / "shards" / MANIFEST_NAME).write_text(json.dumps(manifest))
    assert _run(dataset, out, workers=1).shards_built == 4
    assert _outputs(out) == first


def test_killed_run_then_rerun_matches_clean_run(
    dataset: Path, clean_run: dict[str, bytes], tmp_path: Path
) -> None:
    out = tmp_path / "killed"
    command = [sys.executable, "-m", "pipeline", "run", "--data", str(dataset), "--out", str(out)]
    command += ["--frames-per-shard", "2", "--row-group-frames", "1", "--workers", "1"]
    process = subprocess.Popen(command, cwd=PROJECT_ROOT, stdout=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    # Kill while a shard is half written: a temporary exists and the journal lists some shards.
    while time.monotonic() < deadline and process.poll() is None:
        temporaries = list((out / "shards").rglob(".*.tmp-*")) if out.exists() else []
        if temporaries and (out / "shards" / JOURNAL_NAME).exists():
            os.kill(process.pid, signal.SIGKILL)
            break
        time.sleep(0.002)
    process.wait()
    assert process.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    leftover = _outputs(out)
    assert SUCCESS_NAME not in "".join(leftover) and MANIFEST_NAME not in "".join(leftover)
    assert read_manifest(out / "shards")  # the journal says what is done
    for name in leftover:
        if name.endswith(".parquet"):
            assert name in clean_run and leftover[name] == clean_run[name]  # no partial shard
    summary = _run(dataset, out, workers=1)
    assert summary.shards_skipped >= 1
    assert _outputs(out) == clean_run


def test_second_concurrent_run_is_refused(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "locked"
    with RunLock(out):
        result = subprocess.run(
            [sys.executable, "-m", "pipeline", "run", "--data", str(dataset), "--out", str(out)],
            cwd=PROJECT_ROOT,
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert result.returncode == 2
    assert "another run" in result.stderr and str(out / ".lock") in result.stderr
    assert not (out / "shards").exists()


def test_every_kind_of_bad_frame_is_quarantined(kitti_object: Path, tmp_path: Path) -> None:
    data = make_stereo_dataset(kitti_object, tmp_path / "data", frames=10)
    training = data / "training"
    damage = {
        "000001": ("image_2/000001.png", "PNG does not decode"),
        "000002": ("velodyne/000002.bin", "not a multiple of 16"),
        "000003": ("calib/000003.txt", "missing calibration key(s): Tr_imu_to_velo"),
        "000004": ("calib/000004.txt", "non-finite"),
        "000005": ("label_2/000005.txt", "label line has 14 fields"),
        "000006": ("image_3/000006.png", "right image is missing"),
        "000007": ("image_3/000007.png", "right image is 1242x374, left image is 1242x375"),
        "000008": ("label_2/000008.txt", "negative dimension"),
    }
    png = (training / "image_2/000001.png").read_bytes()
    (training / "image_2/000001.png").write_bytes(png[: len(png) // 3])
    velodyne = (training / "velodyne/000002.bin").read_bytes()
    (training / "velodyne/000002.bin").write_bytes(velodyne[:-6])
    calib = (training / "calib/000003.txt").read_text().splitlines()
    without_imu = [line for line in calib if not line.startswith("Tr_imu_to_velo")]
    (training / "calib/000003.txt").write_text("\n".join(without_imu))
    with_inf = "\n".join(calib).replace("7.215377000000e+02", "inf", 1)
    (training / "calib/000004.txt").write_text(with_inf)
    label = (training / "label_2/000005.txt").read_text().splitlines()
    (training / "label_2/000005.txt").write_text(label[0] + "\n" + label[1].rsplit(" ", 1)[0])
    (training / "image_3/000006.png").unlink()
    cropped = cropped_png(training / "image_3/000007.png", rows=1)
    (training / "image_3/000007.png").write_bytes(cropped)
    (training / "label_2/000008.txt").write_text(label[0].replace(" 1.63 ", " -1.63 "))

    out = tmp_path / "out"
    command = [sys.executable, "-m", "pipeline", "run", "--data", str(data), "--out", str(out)]
    result = subprocess.run(command, cwd=PROJECT_ROOT, capture_output=True, text=True)
    assert result.returncode == 3, result.stderr
    assert "2 done, 8 quarantined" in result.stdout
    records = [json.loads(x) for x in (out / QUARANTINE_NAME).read_text().splitlines()]
    assert {r["frame_id"]: (r["file"], r["reason"]) for r in records}.keys() == damage.keys()
    for record in records:
        file, reason = damage[record["frame_id"]]
        assert record["file"] == f"training/{file}"
        assert reason in record["reason"]
    # The good frames all landed.
    import pyarrow.parquet as pq

    table = pq.ParquetDataset(sorted((out / "shards").rglob("*.parquet"))).read()
    assert sorted(table.column("frame_id").to_pylist()) == ["000000", "000009"]
    kept = subprocess.run([*command, "--keep-going"], cwd=PROJECT_ROOT, capture_output=True)
    assert kept.returncode == 0
