"""Shards in an object store, against a real S3 server on this machine (moto's server mode,
tests/s3_server.py), reached through the AWS variables alone, as a user reaches a bucket:
- `python -m pipeline run --out s3://...` writes the objects a local run writes, byte for byte;
- a run killed with SIGKILL leaves no object under a shard's name that is not whole, and a
  rerun ends with the objects of an undisturbed run;
- every reader (stats, inspect, anchor sweep, verify, train, predict, eval, diagnose) meets each
  damage of a bucket's shard set with one line naming the object, and a rerun repairs it;
  `verify` finds an altered byte;
- `python -m model train --shards s3://...` trains, a DataLoader worker reading from the bucket;
- a bucket that is not there is one line.
The two-node Ray cluster writing to the bucket is in tests/test_ray_cluster.py.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.fs as pafs
import pytest

from model import cli as model_cli
from model.training.schedule import parse_shard_sets
from pipeline import cli as pipeline_cli
from pipeline.engine import RunOptions, run_pipeline
from pipeline.io.kitti import discover_frames
from pipeline.io.manifest import (
    JOURNAL_FOLDER,
    MANIFEST_NAME,
    QUARANTINE_NAME,
    SUCCESS_NAME,
    read_manifest,
)
from pipeline.io.shard_set import REPAIR, ShardSetError, open_shard_set
from pipeline.io.shards import TEMPORARY_PREFIX
from pipeline.io.store import StoreError, StorePath, location, staged_files
from tests.conftest import PROJECT_ROOT
from tests.s3_server import store_objects
from tests.test_engine import _outputs
from tests.test_shard_set import (
    CONFIG,
    DAMAGES,
    _damage,
    _one_line,
    alter_a_byte_that_only_verify_finds,
    reader_commands,
)
from tests.test_train import FAST

#: conftest's synthetic_shards configuration (CONFIG), on the command line; one worker.
RUN_FLAGS = ("--frames-per-shard", "2", "--row-group-frames", "1", "--workers", "1")
RUN_TIMEOUT_S = 120


def _command(module: str, *args: str) -> list[str]:
    return [sys.executable, "-m", module, *args]


def _run(module: str, *args: str) -> subprocess.CompletedProcess:
    """`python -m MODULE ARGS` as a user runs it, in this environment (the AWS variables)."""
    return subprocess.run(_command(module, *args), cwd=PROJECT_ROOT, capture_output=True,
                          text=True, timeout=RUN_TIMEOUT_S)  # fmt: skip


@pytest.fixture(scope="module")
def bucket(s3_server) -> str:
    return s3_server.create_bucket()


@pytest.fixture(scope="module")
def clean(bucket: str, synthetic_kitti: Path) -> StorePath:
    """OUT of an undisturbed `python -m pipeline run --out s3://BUCKET/clean`."""
    out = location(f"s3://{bucket}/clean")
    result = _run("pipeline", "run", "--data", str(synthetic_kitti), "--out", str(out), *RUN_FLAGS)
    assert result.returncode == 0, result.stdout + result.stderr
    assert f"-> {out}/shards" in result.stdout
    return out


@pytest.fixture()
def copied(clean: StorePath, bucket: str, request) -> StorePath:
    """A copy of the clean OUT under a prefix of the test's own, free to damage."""
    out = location(f"s3://{bucket}/{re.sub(r'[^a-z0-9]+', '-', request.node.name.lower())}")
    for path in clean.files():
        clean.filesystem.copy_file(path.path, (out / path.relative_to(clean).as_posix()).path)
    return out


def test_a_run_into_a_bucket_writes_the_bytes_of_a_local_run(
    clean: StorePath, synthetic_shards: Path
) -> None:
    objects = store_objects(clean)
    local = _outputs(synthetic_shards.parent)  # the run's files (and any a reader left beside)
    written = {k: v for k, v in local.items() if k.startswith("shards/") or k == QUARANTINE_NAME}
    assert objects == written  # shards, manifest, _SUCCESS, quarantine list
    assert not any(JOURNAL_FOLDER in name for name in objects)  # compacted into the manifest
    result = _run("pipeline", "verify", str(clean))
    assert result.returncode == 0, result.stderr
    assert f"verified 3 shards of {clean}/shards" in result.stdout


def test_a_killed_run_then_a_rerun_gives_the_objects_of_an_undisturbed_run(
    clean: StorePath, bucket: str, synthetic_kitti: Path
) -> None:
    out = location(f"s3://{bucket}/killed")
    shards, args = out / "shards", ("run", "--data", str(synthetic_kitti), "--out", str(out))
    process = subprocess.Popen(_command("pipeline", *args, *RUN_FLAGS), cwd=PROJECT_ROOT,
                               stdout=subprocess.DEVNULL)  # fmt: skip
    deadline = time.monotonic() + RUN_TIMEOUT_S
    # Kill while a shard is staged (being written or uploaded) and the journal lists some.
    while time.monotonic() < deadline and process.poll() is None:
        if staged_files(shards, TEMPORARY_PREFIX) and (shards / JOURNAL_FOLDER).files():
            os.kill(process.pid, signal.SIGKILL)
            break
        time.sleep(0.002)
    process.wait()
    assert process.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    leftover, undisturbed = store_objects(out), store_objects(clean)
    assert f"shards/{SUCCESS_NAME}" not in leftover and f"shards/{MANIFEST_NAME}" not in leftover
    assert read_manifest(shards)  # the journal's objects say what is done
    for name, data in leftover.items():
        if name.endswith(".parquet"):
            assert data == undisturbed[name], name  # no object that is not a whole shard
    result = _run("pipeline", *args, *RUN_FLAGS)
    assert result.returncode == 0, result.stderr
    kept = re.search(r"(\d+) built, (\d+) kept", result.stdout)
    assert kept and int(kept[2]) >= 1, result.stdout
    assert store_objects(out) == undisturbed
    assert staged_files(shards, TEMPORARY_PREFIX) == []  # the killed run's staging file removed


@pytest.mark.parametrize("damage", list(DAMAGES))
def test_every_reader_names_the_damaged_object_and_a_rerun_repairs_it(
    copied: StorePath, clean: StorePath, synthetic_kitti: Path, tmp_path: Path, capsys, damage
) -> None:
    named = _damage(copied, damage)
    shards = str(copied / "shards")
    with pytest.raises(ShardSetError) as error:
        open_shard_set(shards)
    assert str(error.value).startswith(f"{named}: ") and DAMAGES[damage] in str(error.value)
    assert REPAIR in str(error.value)
    for name, (cli, argv) in reader_commands(shards, str(copied), tmp_path).items():
        assert cli.main(argv) == pipeline_cli.EXIT_BAD_INPUT, name
        _one_line(capsys, str(named), DAMAGES[damage])
    run_pipeline(discover_frames(synthetic_kitti), copied, CONFIG, RunOptions(progress=False))
    assert store_objects(copied) == store_objects(clean)


def test_verify_finds_an_altered_byte_in_the_bucket_and_a_verifying_rerun_repairs_it(
    copied: StorePath, clean: StorePath, synthetic_kitti: Path, capsys
) -> None:
    alter_a_byte_that_only_verify_finds(copied, capsys)
    refs = discover_frames(synthetic_kitti)
    options = RunOptions(progress=False, workers=1, verify=True)
    assert run_pipeline(refs, copied, CONFIG, options).shards_built == 1
    assert store_objects(copied) == store_objects(clean)


def test_training_reads_its_shards_from_the_bucket(
    small_synthetic_shards: Path, bucket: str, tmp_path: Path
) -> None:
    """`python -m model train --shards s3://...` on conftest's half-scale set copied into the
    bucket (as `aws s3 sync` would): two DataLoader workers (forked, as `make train`'s are, each
    with a client of its own) read the row groups from the bucket, the trainer the held-out
    frames. The disparity network alone: the detector adds time, not reads."""
    out = location(f"s3://{bucket}/small")
    pafs.copy_files(str(small_synthetic_shards.parent), out.path, destination_filesystem=out.fs)
    run = tmp_path / "run"
    settings = [s for s in FAST if not s.startswith("num_workers=")]
    settings += ["num_workers=2", "network.detection=none"]
    shards = str(out / "shards")
    result = _run("model", "train", "--shards", shards, "--out", str(run), "--max-steps", "2",
                  *settings)  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert (run / "checkpoint.pt").is_file()
    summary = json.loads((run / "summary.json").read_text())
    assert summary["shards"] == shards and summary["steps"] == 2
    assert summary["val_epe_px_after"] > 0  # the held-out frame was read and scored


def test_a_bucket_that_is_not_there_is_one_line(
    s3_server, synthetic_kitti: Path, tmp_path: Path, capsys
) -> None:
    out = "s3://no-such-bucket-here/out"
    argv = ["run", "--data", str(synthetic_kitti), "--out", out, *RUN_FLAGS]
    assert pipeline_cli.main(argv) == pipeline_cli.EXIT_OUTPUT_UNWRITABLE
    _one_line(capsys, f"OUT {out} cannot take the output", "no-such-bucket-here")
    argv = ["train", "--shards", f"{out}/shards", "--out", str(tmp_path / "t")]
    assert model_cli.main(argv) == pipeline_cli.EXIT_BAD_INPUT
    _one_line(capsys, f"{out}/shards: no such shard folder")


def test_locations_are_paths_or_objects_of_a_store(s3_server) -> None:
    assert location("out/shards") == Path("out/shards")
    assert location("file:///tmp/out") == Path("/tmp/out")
    shards = location("s3://bucket/prefix/") / "shards"
    assert isinstance(shards, StorePath) and str(shards) == "s3://bucket/prefix/shards"
    assert (shards / "train").parent == shards and shards.name == "shards"
    with pytest.raises(StoreError, match=r"^nosuchscheme://x: not a location pyarrow.fs can open"):
        location("nosuchscheme://x")
    # make train's `model schedule --shards`: a URI stays one, NAME=URI too (Path would drop a /).
    sets = parse_shard_sets(["s3://bucket/a/shards", "raw=s3://bucket/b/shards"])
    assert {name: str(where) for name, where in sets.items()} == {
        "default": "s3://bucket/a/shards",
        "raw": "s3://bucket/b/shards",
    }
