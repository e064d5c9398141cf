"""Errors that tell bad data from bugs and from an OUT that cannot take the shards.

- A stage raising anything but InputError is a bug: OUT/errors.jsonl keeps its traceback, the
  summary counts it apart, the run exits 4 and writes no _SUCCESS; once fixed, a rerun rebuilds.
- A full OUT (a real 3 MB tmpfs) and a read-only OUT end with one line naming OUT, the file and
  what is wrong (exit 5), leave nothing partial, and a rerun once fixed matches a clean run.
- A read-only DATA works.

Mounting needs root (and CAP_SYS_ADMIN); without it the mount tests skip, and the full disk is
also simulated (ENOSPC raised by os.write for shard temporaries past a byte budget), so that
path is tested everywhere.
"""

from __future__ import annotations

import errno
import json
import os
import pickle
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

import stages.object_points
from pipeline import cli
from pipeline.config import PipelineConfig, ShardConfig
from pipeline.engine import OutputFolderError, RunOptions, run_pipeline
from pipeline.io import shards
from pipeline.io.kitti import discover_frames
from pipeline.io.manifest import (
    ERRORS_NAME,
    MANIFEST_NAME,
    QUARANTINE_NAME,
    SUCCESS_NAME,
    ShardEntry,
    ShardJournal,
    read_manifest,
)
from pipeline.io.shards import OutputError
from pipeline.testdata import make_stereo_dataset
from tests.conftest import PROJECT_ROOT

#: One frame a shard: each shard of the real stereo frame is about 1.8 MB, so a 3 MB device
#: takes the first and fills on the second.
CONFIG = PipelineConfig(shards=ShardConfig(frames_per_shard=1, row_group_frames=1))
SHARD_FLAGS = ["--frames-per-shard", "1", "--row-group-frames", "1", "--workers", "1"]
FRAMES = 4
SMALL_DEVICE = "3m"
BROKEN_FRAME = "000002"
SLOW_FSYNC_S = 0.3


def _outputs(out: Path) -> dict[str, bytes]:
    """Every file a run leaves, by path relative to OUT (the lock excluded)."""
    return {
        path.relative_to(out).as_posix(): path.read_bytes()
        for path in sorted(out.rglob("*"))
        if path.is_file() and path.name != ".lock"
    }


def _cli(data: Path, out: Path) -> subprocess.CompletedProcess[str]:
    command = [sys.executable, "-m", "pipeline", "run", "--data", str(data), "--out", str(out)]
    return subprocess.run(
        [*command, *SHARD_FLAGS], cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=300
    )


def _mount(*args: str) -> None:
    result = subprocess.run(["mount", *args], capture_output=True, text=True)
    if result.returncode != 0:
        pytest.skip(f"cannot mount here ({result.stderr.strip()}): needs root and CAP_SYS_ADMIN")


@contextmanager
def _mounted(target: Path, *args: str) -> Iterator[Path]:
    target.mkdir(parents=True, exist_ok=True)
    _mount(*args, str(target))
    try:
        yield target
    finally:
        subprocess.run(["umount", "-l", str(target)], check=False)


@pytest.fixture(scope="module")
def dataset(kitti_object: Path, tmp_path_factory) -> Path:
    return make_stereo_dataset(kitti_object, tmp_path_factory.mktemp("data"), frames=FRAMES)


@pytest.fixture(scope="module")
def clean_run(dataset: Path, tmp_path_factory) -> dict[str, bytes]:
    out = tmp_path_factory.mktemp("clean")
    summary = run_pipeline(discover_frames(dataset), out, CONFIG, RunOptions(workers=1))
    assert (summary.frames_done, summary.frames_failed, summary.shards_built) == (FRAMES, 0, 4)
    outputs = _outputs(out)
    assert ERRORS_NAME not in outputs  # a run without failures writes no errors file
    return outputs


def _assert_one_plain_line(stderr: str, *parts: str) -> None:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr
    for part in parts:
        assert part in lines[0], (part, lines[0])


def _assert_nothing_partial(out: Path, clean: dict[str, bytes]) -> None:
    """No temporary, no _SUCCESS, and every shard on disk complete and in the manifest."""
    files = _outputs(out)
    assert not [name for name in files if ".tmp-" in name], files.keys()
    assert f"shards/{SUCCESS_NAME}" not in files
    on_disk = {name for name in files if name.endswith(".parquet")}
    for name in on_disk:
        assert files[name] == clean[name]
    listed = {f"shards/{path}" for path in read_manifest(out / "shards")}  # manifest and journal
    assert listed <= on_disk


# ----------------------------------------------------------------------------- stage bugs
def test_a_stage_bug_is_recorded_apart_and_fails_the_run(
    dataset: Path, clean_run: dict[str, bytes], tmp_path: Path, monkeypatch, capsys
) -> None:
    original = stages.object_points.count_points_in_boxes

    def broken(frame, rect=None):
        if frame.frame_id == BROKEN_FRAME:
            raise IndexError("index 7 is out of bounds for axis 0 with size 7")
        return original(frame, rect)

    monkeypatch.setattr(stages.object_points, "count_points_in_boxes", broken)
    out = tmp_path / "out"
    args = ["run", "--data", str(dataset), "--out", str(out), *SHARD_FLAGS]
    assert cli.main([*args, "--keep-going"]) == cli.EXIT_STAGE_ERROR  # --keep-going hides no bug
    captured = capsys.readouterr()
    assert "3 done, 0 quarantined, 1 failed in a stage" in captured.out
    _assert_one_plain_line(captured.err, "1 frames failed", str(out / ERRORS_NAME))
    records = [json.loads(line) for line in (out / ERRORS_NAME).read_text().splitlines()]
    assert len(records) == 1
    record = records[0]
    assert (record["frame_id"], record["source"]) == (BROKEN_FRAME, f"training/{BROKEN_FRAME}")
    assert record["stage"] == "stages.object_points"
    assert record["error"] == "IndexError: index 7 is out of bounds for axis 0 with size 7"
    trace = record["traceback"]
    assert trace.startswith("Traceback (most recent call last):")
    assert "stages/object_points.py" in trace and "in broken" in trace
    assert trace.rstrip().endswith(record["error"])
    # Not bad data: nothing quarantined; the run is not complete.
    assert (out / QUARANTINE_NAME).read_text() == ""
    assert not (out / "shards" / SUCCESS_NAME).exists()
    manifest = json.loads((out / "shards" / MANIFEST_NAME).read_text())
    with_errors = [e["path"] for e in manifest["shards"] if e.get("errors")]
    assert with_errors == ["training/training-00002.parquet"]

    # The bug fixed, a rerun rebuilds the shard that lost the frame and nothing else.
    monkeypatch.undo()
    assert cli.main(args) == 0
    rerun = capsys.readouterr().out
    assert "4 done" not in rerun and "0 failed in a stage" in rerun and "1 built, 3 kept" in rerun
    again = run_pipeline(discover_frames(dataset), out, CONFIG, RunOptions(workers=1))
    assert (again.shards_built, again.shards_skipped) == (0, 4)
    assert _outputs(out) == clean_run  # errors.jsonl removed, manifest as a clean run's


# ----------------------------------------------------------------------------- full OUT
def test_full_out_names_the_shard_and_its_size_and_a_rerun_completes(
    dataset: Path, clean_run: dict[str, bytes], tmp_path: Path
) -> None:
    with _mounted(tmp_path / "out", "-t", "tmpfs", "-o", f"size={SMALL_DEVICE}", "tmpfs") as out:
        result = _cli(dataset, out)
        assert result.returncode == cli.EXIT_OUTPUT_UNWRITABLE, result.stderr
        shard = "shards/training/training-00001.parquet"
        needed = shards.format_size(len(clean_run[shard]))
        _assert_one_plain_line(
            result.stderr,
            f"OUT {out} cannot take the output",
            f"writing {shard}: no space left on device: it needs {needed}",
            "are free",
        )
        _assert_nothing_partial(out, clean_run)
        assert "shards/training/training-00000.parquet" in _outputs(out)
        # Room made (the same device, grown), the rerun keeps what was built and finishes.
        _mount("-o", "remount,size=64m", str(out))
        result = _cli(dataset, out)
        assert result.returncode == 0, result.stderr
        assert "1 kept" in result.stdout
        assert _outputs(out) == clean_run


def test_simulated_full_disk_behaves_the_same(
    dataset: Path, clean_run: dict[str, bytes], tmp_path: Path, monkeypatch
) -> None:
    """Everywhere, even without mount: os.write refuses shard bytes past a 3 MB budget."""
    budget = {"left": 3_000_000}
    real_write = os.write

    def write(fd: int, data) -> int:
        if ".parquet.tmp-" in os.readlink(f"/proc/self/fd/{fd}"):
            if budget["left"] < len(data):
                raise OSError(errno.ENOSPC, "No space left on device")
            budget["left"] -= len(data)
        return real_write(fd, data)

    monkeypatch.setattr(shards.os, "write", write)
    out = tmp_path / "out"
    with pytest.raises(OutputFolderError) as error:
        run_pipeline(discover_frames(dataset), out, CONFIG, RunOptions(workers=1))
    shard = "shards/training/training-00001.parquet"
    message = str(error.value)
    assert message.startswith(f"OUT {out} cannot take the output: writing {shard}")
    assert f"it needs {shards.format_size(len(clean_run[shard]))}" in message
    _assert_nothing_partial(out, clean_run)
    monkeypatch.undo()
    summary = run_pipeline(discover_frames(dataset), out, CONFIG, RunOptions(workers=1))
    assert (summary.shards_skipped, summary.shards_built) == (1, 3)
    assert _outputs(out) == clean_run


def test_small_files_on_a_full_device_say_their_size_and_leave_no_temporary(
    tmp_path: Path,
) -> None:
    with _mounted(tmp_path / "out", "-t", "tmpfs", "-o", "size=1m", "tmpfs") as out:
        filler = out / "filler"
        with pytest.raises(OSError, match="No space left"):  # fill the device to the last byte
            filler.write_bytes(bytes(2_000_000))
        manifest = out / "shards" / MANIFEST_NAME
        with pytest.raises(OutputError) as error:
            shards.atomic_write_bytes(manifest, b"x" * 10_000)
        assert error.value.path == str(manifest)
        assert error.value.problem == "no space left on device: it needs 10.0 kB, 0 B are free"
        assert sorted(p.name for p in out.rglob("*") if p.is_file()) == ["filler"]
        filler.unlink()
        shards.atomic_write_bytes(manifest, b"x" * 10_000)  # room again: written
        assert manifest.read_bytes() == b"x" * 10_000


@pytest.mark.parametrize("workers", [1, 2])
def test_a_shard_is_listed_only_once_fsynced_and_in_place(
    dataset: Path, clean_run: dict[str, bytes], tmp_path: Path, monkeypatch, workers: int
) -> None:
    """Local runs leave a shard's fsync and rename to a thread of the run's process, while the
    next shard is built: the journal lists a shard only after its temporary was fsynced (here,
    in this process) and renamed into place. A slow device (each shard's fsync 0.3 s) makes a
    journal line written too early visible."""
    synced: list[str] = []
    real_fsync = os.fsync

    def fsync(fd: int) -> None:
        name = Path(os.readlink(f"/proc/self/fd/{fd}")).name
        if ".parquet.tmp-" in name:
            time.sleep(SLOW_FSYNC_S)
        real_fsync(fd)
        synced.append(name)

    real_append = ShardJournal.append
    listed: list[str] = []

    def append(self: ShardJournal, entry: ShardEntry) -> None:
        final = self.path.parent / entry.path
        assert final.read_bytes() == clean_run[f"shards/{entry.path}"], entry.path
        assert any(name.startswith(f".{final.name}.tmp-") for name in synced), entry.path
        listed.append(entry.path)
        real_append(self, entry)

    monkeypatch.setattr(shards.os, "fsync", fsync)
    monkeypatch.setattr(ShardJournal, "append", append)
    out = tmp_path / "out"
    summary = run_pipeline(discover_frames(dataset), out, CONFIG, RunOptions(workers=workers))
    assert summary.shards_built == FRAMES and len(set(listed)) == FRAMES
    assert _outputs(out) == clean_run


def test_a_device_full_only_at_the_closing_fsync_ends_the_run_the_same(
    dataset: Path, clean_run: dict[str, bytes], tmp_path: Path, monkeypatch
) -> None:
    """Some file systems (NFS, quotas) refuse bytes only at fsync, which runs on the finishing
    thread: one OutputFolderError naming the shard and its size, nothing partial, the shard
    before it kept in the manifest, and a rerun completes."""
    shard = "shards/training/training-00001.parquet"
    real_fsync = os.fsync

    def fsync(fd: int) -> None:
        if Path(os.readlink(f"/proc/self/fd/{fd}")).name.startswith(".training-00001.parquet"):
            raise OSError(errno.ENOSPC, "No space left on device")
        real_fsync(fd)

    monkeypatch.setattr(shards.os, "fsync", fsync)
    out = tmp_path / "out"
    with pytest.raises(OutputFolderError) as error:
        run_pipeline(discover_frames(dataset), out, CONFIG, RunOptions(workers=1))
    message = str(error.value)
    assert message.startswith(f"OUT {out} cannot take the output: writing {shard}")
    assert f"it needs {shards.format_size(len(clean_run[shard]))}" in message
    _assert_nothing_partial(out, clean_run)
    assert list(read_manifest(out / "shards")) == ["training/training-00000.parquet"]  # journal
    monkeypatch.undo()
    summary = run_pipeline(discover_frames(dataset), out, CONFIG, RunOptions(workers=1))
    assert (summary.shards_skipped, summary.shards_built) == (1, 3)
    assert _outputs(out) == clean_run


def test_output_error_crosses_process_pools() -> None:
    error = OutputError("/out/shards/a.parquet", "no space left on device: it needs 1.0 MB")
    copy = pickle.loads(pickle.dumps(error))
    assert (copy.path, copy.problem, str(copy)) == (error.path, error.problem, str(error))


# ----------------------------------------------------------------------------- read-only
def test_read_only_out_says_so_and_changes_nothing(
    dataset: Path, clean_run: dict[str, bytes], tmp_path: Path
) -> None:
    with _mounted(tmp_path / "out", "-t", "tmpfs", "-o", "size=64m", "tmpfs") as out:
        # An empty read-only OUT.
        _mount("-o", "remount,ro", str(out))
        result = _cli(dataset, out)
        assert result.returncode == cli.EXIT_OUTPUT_UNWRITABLE, result.stderr
        _assert_one_plain_line(
            result.stderr, f"OUT {out} cannot take the output", "writing .lock", "read-only"
        )
        assert _outputs(out) == {}
        # A finished OUT made read-only: refused in one line, left exactly as it was.
        _mount("-o", "remount,rw", str(out))
        assert _cli(dataset, out).returncode == 0
        _mount("-o", "remount,ro", str(out))
        result = _cli(dataset, out)
        assert result.returncode == cli.EXIT_OUTPUT_UNWRITABLE
        _assert_one_plain_line(result.stderr, f"OUT {out} cannot take the output", "read-only")
        assert _outputs(out) == clean_run
        _mount("-o", "remount,rw", str(out))
        assert _cli(dataset, out).returncode == 0
        assert _outputs(out) == clean_run


def test_read_only_data_works(dataset: Path, clean_run: dict[str, bytes], tmp_path: Path) -> None:
    copy = shutil.copytree(dataset, tmp_path / "copy")
    with _mounted(tmp_path / "data", "--bind", str(copy)) as data:
        _mount("-o", "remount,bind,ro", str(data))
        with pytest.raises(OSError, match="Read-only file system"):
            (data / "probe").write_text("")
        result = _cli(data, tmp_path / "out")
        assert result.returncode == 0, result.stderr
    assert _outputs(tmp_path / "out") == clean_run
