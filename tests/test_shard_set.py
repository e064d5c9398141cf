"""Shards checked on read (pipeline.io.shard_set), verified in full, repaired on rerun, and the
journal that keeps the manifest's bytes linear in the shards."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest

from model import cli as model_cli
from model.data.rows import read_row_group
from pipeline import cli as pipeline_cli
from pipeline.config import PipelineConfig, ShardConfig
from pipeline.engine import RunOptions, run_pipeline
from pipeline.io.kitti import discover_frames
from pipeline.io.manifest import (
    JOURNAL_NAME,
    MANIFEST_NAME,
    SUCCESS_NAME,
    ManifestWriter,
    ShardEntry,
    ShardJournal,
    read_manifest,
)
from pipeline.io.shard_set import REPAIR, ShardSetError, open_shard_set
from pipeline.io.shards import open_shard, write_shard
from pipeline.io.store import Location
from tests.conftest import PROJECT_ROOT

#: The configuration of conftest's synthetic_shards (two frames a shard, one a row group).
CONFIG = PipelineConfig(shards=ShardConfig(frames_per_shard=2, row_group_frames=1))
DAMAGED = "train/train-00001.parquet"
#: Each damage, and what the one line says about the shard.
DAMAGES = {
    "truncated": "truncated or altered",
    "missing": "missing",
    "extra": "not listed",
    "other_configuration": "another pipeline configuration",
    "no_success": f"no {SUCCESS_NAME}",
}


def _outputs(out: Path) -> dict[str, bytes]:
    """Every file under OUT/shards by relative path."""
    shards = out / "shards"
    return {p.relative_to(shards).as_posix(): p.read_bytes() for p in sorted(shards.rglob("*"))
            if p.is_file()}  # fmt: skip


@pytest.fixture()
def out(synthetic_shards: Path, tmp_path: Path) -> Path:
    """A copy of the session's synthetic OUT, free to damage."""
    copy = tmp_path / "out"
    shutil.copytree(synthetic_shards, copy / "shards")
    return copy


def _damage(out: Location, damage: str) -> Location:
    """Damage OUT/shards as `damage` says (OUT a folder or an object store's prefix); returns
    the path the error names."""
    shards = out / "shards"
    shard = shards / DAMAGED
    if damage == "truncated":
        data = shard.read_bytes()
        shard.write_bytes(data[: len(data) // 2])
    elif damage == "missing":
        shard.unlink()
    elif damage == "extra":
        shard = shards / "train" / "train-00007.parquet"
        shard.write_bytes((shards / DAMAGED).read_bytes())
    elif damage == "other_configuration":  # the same rows, made with other settings
        rows = open_shard(shard).read().to_pylist()
        write_shard(shard, rows, CONFIG.replace(allow_missing_right=True))
    elif damage == "no_success":
        (shards / SUCCESS_NAME).unlink()
        return shards
    return shard


def _one_line(capsys, *parts: str) -> None:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for part in parts:
        assert part in lines[0], (part, lines[0])


def reader_commands(shards: str, out: str, tmp_path: Path) -> dict[str, tuple[Any, list[str]]]:
    """Every reader of shards as its command line runs it, on OUT/shards `shards` of OUT `out`
    (folders or URIs): name -> (the CLI module, its argv); local outputs under tmp_path."""
    ckpt = ["--ckpt", str(tmp_path / "no.pt")]  # the shards are refused before it is wanted
    split = ["--shards", shards, "--split", "train"]
    return {
        "stats": (pipeline_cli, ["stats", "--shards", shards, "--out", str(tmp_path / "s")]),
        "inspect": (pipeline_cli, ["inspect", "--shards", shards, "--frame", "000000"]),
        "anchors": (pipeline_cli, ["anchors", "sweep", "--shards", shards]),
        "verify": (pipeline_cli, ["verify", out]),
        "train": (model_cli, ["train", "--shards", shards, "--out", str(tmp_path / "t")]),
        "predict": (model_cli, ["predict", *ckpt, *split, "--out", str(tmp_path / "p")]),
        "eval": (model_cli, ["eval", *ckpt, *split, "--out", str(tmp_path / "e")]),
        "diagnose": (model_cli, ["diagnose", *ckpt, *split]),
    }


@pytest.mark.parametrize("damage", list(DAMAGES))
def test_every_reader_names_the_damaged_shard_and_a_rerun_repairs_it(
    out: Path, synthetic_kitti: Path, tmp_path: Path, capsys, damage: str
) -> None:
    clean = _outputs(out)
    named = _damage(out, damage)
    shards = str(out / "shards")
    with pytest.raises(ShardSetError) as error:
        open_shard_set(shards)
    assert str(error.value).startswith(f"{named}: ") and DAMAGES[damage] in str(error.value)
    assert REPAIR in str(error.value)
    readers = reader_commands(shards, str(out), tmp_path)
    for name, (cli, argv) in readers.items():
        assert cli.main(argv) == pipeline_cli.EXIT_BAD_INPUT, name
        _one_line(capsys, str(named), DAMAGES[damage])
    run_pipeline(discover_frames(synthetic_kitti), out, CONFIG, RunOptions(progress=False))
    assert _outputs(out) == clean


def test_the_trainer_refuses_a_truncated_shard_in_one_line(out: Path, tmp_path: Path) -> None:
    """The issue's own case, as a user runs it: one line, exit 2, no pyarrow traceback."""
    listed = read_manifest(out / "shards")[DAMAGED].bytes
    named = _damage(out, "truncated")
    command = [sys.executable, "-m", "model", "train", "--shards", str(out / "shards")]
    result = subprocess.run(command + ["--out", str(tmp_path / "t")], cwd=PROJECT_ROOT,
                            capture_output=True, text=True, timeout=120)  # fmt: skip
    assert result.returncode == pipeline_cli.EXIT_BAD_INPUT, result.stderr
    assert result.stderr.strip() == (
        f"error: {named}: {named.stat().st_size} bytes, {MANIFEST_NAME} lists {listed} "
        f"(truncated or altered); {REPAIR}"
    )


def alter_a_byte_that_only_verify_finds(out, capsys) -> None:
    """Flip one bit of OUT's DAMAGED shard (a folder or a bucket's prefix), the size unchanged:
    the cheap check on read passes it, `verify` names it in one line."""
    shard = out / "shards" / DAMAGED
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0x01
    shard.write_bytes(bytes(data))
    open_shard_set(out / "shards")
    assert pipeline_cli.main(["verify", str(out)]) == pipeline_cli.EXIT_BAD_INPUT
    _one_line(capsys, str(shard), "content digest", "bytes altered")


def test_verify_finds_an_altered_byte_and_a_verifying_rerun_repairs_it(
    out: Path, synthetic_kitti: Path, capsys
) -> None:
    clean = _outputs(out)
    assert pipeline_cli.main(["verify", str(out)]) == 0
    assert "verified 3 shards" in capsys.readouterr().out
    alter_a_byte_that_only_verify_finds(out, capsys)
    refs = discover_frames(synthetic_kitti)
    kept = run_pipeline(refs, out, CONFIG, RunOptions(progress=False))
    assert kept.shards_built == 0  # sizes as listed: kept without --verify
    repaired = run_pipeline(refs, out, CONFIG, RunOptions(progress=False, verify=True))
    assert repaired.shards_built == 1
    assert _outputs(out) == clean


def test_a_damaged_row_group_is_named_with_its_shard(out: Path) -> None:
    """Bytes altered after the check: the row group's pages no longer parse. The error names the
    shard and the row group, whichever reader meets it."""
    shard = out / "shards" / DAMAGED
    footer = pq.read_metadata(shard)
    column = footer.row_group(0).column(0)
    start = column.data_page_offset
    data = bytearray(shard.read_bytes())
    data[start : start + column.total_compressed_size] = (
        bytes([0xFF]) * column.total_compressed_size
    )
    shard.write_bytes(bytes(data))
    with pytest.raises(ShardSetError, match=rf"^{shard}: row group 0 is unreadable"):
        read_row_group(shard, 0)
    read_row_group(shard, 1)  # the other row group is fine


def test_a_re_raised_worker_error_keeps_its_one_line() -> None:
    """torch's DataLoader raises a worker's error again as type(message with its traceback)."""
    line = "/x/train-00001.parquet: row group 3 is unreadable (bad page)"
    worker = (
        "Caught ShardSetError in DataLoader worker process 0.\nOriginal Traceback (most recent "
        f'call last):\n  File "rows.py", line 1\npipeline.io.shard_set.ShardSetError: {line}\n'
    )
    assert str(ShardSetError(worker)) == line


#: An upper bound on the manifest's text besides its shard lines (version, hash, brackets).
MANIFEST_HEAD_BYTES = 200


def _entry(index: int) -> ShardEntry:
    return ShardEntry(
        path=f"train/train-{index:05d}.parquet", split="train", index=index,
        frames=tuple(f"training/{index:06d}{k}" for k in range(32)), rows=32, objects=index,
        bytes=3_600_000 + index, xxh3_128=f"{index:032x}", config_hash="c" * 64,
        inputs_hash="i" * 32, quarantined=(),
    )  # fmt: skip


def _bytes_recording(shards_dir: Path, count: int) -> int:
    """The bytes a run of `count` shards writes to record them: a journal line a shard, then the
    manifest once."""
    journal, manifest = ShardJournal(shards_dir), ManifestWriter(shards_dir, "c" * 64)
    entries = [_entry(i) for i in range(count)]
    for entry in entries:
        journal.append(entry)
    assert read_manifest(shards_dir) == {e.path: e for e in entries}  # a killed run's record
    lines = sum(len(e.manifest_line) + 1 for e in entries)
    assert journal.bytes_written == lines  # appended, never rewritten
    manifest.write(entries)
    journal.remove()
    assert lines < manifest.bytes_written < lines + count * len(",  ") + MANIFEST_HEAD_BYTES
    return journal.bytes_written + manifest.bytes_written


def test_the_bytes_recording_a_run_grow_linearly_with_its_shards(tmp_path: Path) -> None:
    small, large = 100, 400
    (tmp_path / "small").mkdir(), (tmp_path / "large").mkdir()
    bytes_small = _bytes_recording(tmp_path / "small", small)
    bytes_large = _bytes_recording(tmp_path / "large", large)
    # Linear: four times the shards, four times the bytes (the manifest's head aside); a manifest
    # rewritten whole after each shard would write about sixteen times as much.
    assert bytes_large / bytes_small == pytest.approx(large / small, rel=0.01)


def test_a_torn_journal_line_is_ignored_and_a_run_compacts_the_journal(
    out: Path, synthetic_kitti: Path
) -> None:
    shards = out / "shards"
    clean = _outputs(out)
    manifest = json.loads((shards / MANIFEST_NAME).read_text())
    (shards / MANIFEST_NAME).unlink()
    (shards / SUCCESS_NAME).unlink()
    lines = [json.dumps(e, sort_keys=True) for e in manifest["shards"]]
    # A run killed mid-append: two whole lines and half of the third.
    (shards / JOURNAL_NAME).write_text(lines[0] + "\n" + lines[1] + "\n" + lines[2][:40])
    assert sorted(read_manifest(shards)) == sorted(e["path"] for e in manifest["shards"][:2])
    summary = run_pipeline(
        discover_frames(synthetic_kitti), out, CONFIG, RunOptions(progress=False)
    )
    assert (summary.shards_skipped, summary.shards_built) == (2, 1)
    assert _outputs(out) == clean  # the journal compacted into the same manifest, and removed
