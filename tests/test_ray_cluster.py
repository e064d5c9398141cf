"""Ray as a user with a cluster runs it: a real two-node cluster on this machine.

`ray start --head` and a second `ray start --address ...` (one CPU each, their own temporary
folders and ports, token authentication with a token of the test's own), then `python -m
pipeline run --executor ray --ray-address ...` as a subprocess, the way a user runs it:
- its shards are byte-identical to a one-worker local run's;
- with the worker node's raylet killed (SIGKILL) while a shard task runs on that node, the run
  still finishes with every shard, byte-identical (the lost task is run again on the head);
- Ray's own output (its INFO lines, the dead raylet's "[state-dump]" tail) stays out of the
  terminal, and shows with -v;
- with OUT a bucket of the test's S3 server (tests/s3_server.py; its AWS variables in the
  nodes' environment), each worker uploads its own shards: the objects are the bytes of the
  local one-worker run, as on nodes that share no filesystem.

The cluster is stopped by killing the process groups of the two `ray start` commands (every Ray
daemon and worker of this cluster, nothing else: `ray stop` would kill every Ray process on the
machine, other users' clusters and tests among them).
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from pipeline.io.store import Location, location
from pipeline.synthetic import generate_synthetic_kitti
from tests.conftest import PROJECT_ROOT
from tests.s3_server import store_objects

RAY = Path(sys.executable).with_name("ray")
#: Synthetic frames generated (a quarter of KITTI's resolution, to keep generation short) and the
#: frames the test set holds: copies of them under new ids, one frame a shard, so that a run is
#: many short tasks and the raylet is killed with most of them still to do.
GENERATED_FRAMES = 4
SYNTHETIC_SCALE = 0.25
FRAMES = 40
#: Shards done before the worker's raylet is killed (it is killed only while it runs one).
SHARDS_BEFORE_KILL = 3
#: Object store of each node, bytes: Ray's minimum; shard tasks return only their manifest entry.
OBJECT_STORE_BYTES = 80 * 1024 * 1024
NODE_START_TIMEOUT_S = 120
RUN_TIMEOUT_S = 180
#: The title Ray gives a worker process while it runs a task of this function.
TASK_TITLE = b"ray::build_shard_task"
#: Ray's words in a terminal: its logger's INFO lines and what it pushes to the driver.
RAY_MARKERS = ("[state-dump]", "(raylet)", "Raylet is terminated", "worker.py", "Ray cluster")
SUBSETS = ("image_2", "image_3", "calib", "velodyne", "label_2", "disp_occ_0")


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _children(pid: int) -> list[int]:
    """Processes whose parent is pid (from /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                found.append(int(entry.name))
    return found


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def _group_members(pgid: int) -> list[int]:
    members = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if os.getpgid(int(entry.name)) == pgid:
                    members.append(int(entry.name))
            except OSError:
                continue
    return members


@dataclass
class Cluster:
    """A running two-node cluster: its address, the environment that reaches it, its nodes."""

    address: str
    env: dict[str, str]
    worker_temp: Path
    groups: list[int]  # process groups of the `ray start` commands (each node's daemons)

    def worker_raylet(self) -> int:
        """Pid of the worker node's raylet (the one whose session is under worker_temp)."""
        marker = str(self.worker_temp).encode()
        for pgid in self.groups:
            for pid in _group_members(pgid):
                line = _cmdline(pid)
                if line.split(b"\0")[0].endswith(b"/raylet") and marker in line:
                    return pid
        raise AssertionError("the worker node's raylet is not running")


def _start_node(args: list[str], env: dict[str, str], groups: list[int]) -> None:
    """Run one `ray start` in a process group of its own (its daemons stay in it)."""
    process = subprocess.Popen(
        ["nice", "-n", "15", str(RAY), "start", *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    groups.append(process.pid)
    output, _ = process.communicate(timeout=NODE_START_TIMEOUT_S)
    assert process.returncode == 0, output.decode(errors="replace")


def _stop(groups: list[int]) -> None:
    """SIGKILL every process of these groups and wait until none is left."""
    for pgid in groups:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(pgid, signal.SIGKILL)
    deadline = time.monotonic() + 30
    while any(_group_members(g) for g in groups) and time.monotonic() < deadline:
        time.sleep(0.1)


def _node_options() -> list[str]:
    """What both nodes are started with: one CPU, a small object store, ports of their own."""
    options = ["--num-cpus", "1", "--object-store-memory", str(OBJECT_STORE_BYTES)]
    return options + ["--disable-usage-stats", "--dashboard-agent-listen-port", str(_free_port())]


@pytest.fixture(scope="module")
def cluster(s3_server) -> Iterator[Cluster]:
    """The two nodes, started with this process's environment: the S3 server's AWS variables
    (s3_server) among them, as a cluster's nodes have their store's."""
    if not RAY.is_file():
        pytest.skip(f"no ray command beside {sys.executable}")
    # Short paths: Ray's socket paths under its temp dir must stay within the 107-byte limit.
    root = Path(tempfile.mkdtemp(prefix="ray-"))
    head_temp, worker_temp = root / "head", root / "worker"
    port = _free_port()
    env = {
        **os.environ,
        "RAY_USAGE_STATS_ENABLED": "0",
        "RAY_AUTH_MODE": "token",
        "RAY_AUTH_TOKEN": secrets.token_hex(32),
    }
    groups: list[int] = []
    try:
        head = ["--head", "--port", str(port), "--temp-dir", str(head_temp)]
        head += ["--include-dashboard=false", "--dashboard-port", str(_free_port())]
        _start_node(head + _node_options(), env, groups)
        address = f"127.0.0.1:{port}"
        worker = ["--address", address, "--temp-dir", str(worker_temp)]
        _start_node(worker + _node_options(), env, groups)
        yield Cluster(address, env, worker_temp, groups)
    finally:
        _stop(groups)
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """FRAMES training frames: the GENERATED_FRAMES synthetic ones, repeated under new ids."""
    generated = tmp_path_factory.mktemp("generated")
    generate_synthetic_kitti(
        generated, num_frames=GENERATED_FRAMES, seed=0, progress=False, scale=SYNTHETIC_SCALE
    )
    root = tmp_path_factory.mktemp("synthetic")
    for folder in SUBSETS:
        (root / "training" / folder).mkdir(parents=True)
        sources = sorted((generated / "training" / folder).iterdir())
        for index in range(FRAMES):
            source = sources[index % len(sources)]
            shutil.copyfile(source, root / "training" / folder / f"{index:06d}{source.suffix}")
    return root


def _run(data: Path, out: Location, env: dict[str, str], *args: str, verbose: bool = False):
    """`python -m pipeline [-v] run --data DATA --out OUT --frames-per-shard 1 ARGS`, started."""
    command = [sys.executable, "-m", "pipeline", *(["-v"] if verbose else []), "run"]
    command += ["--data", str(data), "--out", str(out), "--frames-per-shard", "1", *args]
    return subprocess.Popen(
        ["nice", "-n", "15", *command],
        cwd=PROJECT_ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _finish(process: subprocess.Popen) -> tuple[str, str]:
    stdout, stderr = process.communicate(timeout=RUN_TIMEOUT_S)
    assert process.returncode == 0, stdout + stderr
    return stdout, stderr


def _outputs(out: Path) -> dict[str, bytes]:
    """Every file a run leaves, by path relative to OUT (the lock excluded)."""
    return {
        p.relative_to(out).as_posix(): p.read_bytes()
        for p in sorted(out.rglob("*"))
        if p.is_file() and p.name != ".lock"
    }


def _shards_done(out: Path) -> int:
    return len(list((out / "shards" / "training").glob("training-*.parquet")))


@pytest.fixture(scope="module")
def one_worker(dataset: Path, cluster: Cluster, tmp_path_factory) -> dict[str, bytes]:
    out = tmp_path_factory.mktemp("one_worker")
    _finish(_run(dataset, out, cluster.env, "--workers", "1"))
    files = _outputs(out)
    assert sum(name.endswith(".parquet") for name in files) == FRAMES
    return files


def test_cluster_run_is_byte_identical_and_ray_logs_show_when_asked(
    dataset: Path, cluster: Cluster, one_worker: dict[str, bytes], tmp_path: Path
) -> None:
    ray = ("--executor", "ray", "--ray-address", cluster.address)
    stdout, stderr = _finish(_run(dataset, tmp_path, cluster.env, *ray, verbose=True))
    assert _outputs(tmp_path) == one_worker
    assert f"{FRAMES} done" in stdout
    assert "Connected to Ray cluster" in stderr  # -v: Ray's own INFO lines are shown


def test_worker_raylet_killed_mid_run_loses_no_shard_and_keeps_the_terminal_clean(
    dataset: Path, cluster: Cluster, one_worker: dict[str, bytes], tmp_path: Path
) -> None:
    raylet = cluster.worker_raylet()
    ray = ("--executor", "ray", "--ray-address", cluster.address)
    process = _run(dataset, tmp_path, cluster.env, *ray)
    deadline = time.monotonic() + RUN_TIMEOUT_S
    # Kill only while a shard task runs on the worker node, with shards still to come.
    while True:
        assert process.poll() is None, "the run ended before the raylet could be killed"
        assert time.monotonic() < deadline, "no shard task ever ran on the worker node"
        running = any(_cmdline(c).startswith(TASK_TITLE) for c in _children(raylet))
        if running and _shards_done(tmp_path) >= SHARDS_BEFORE_KILL:
            break
        time.sleep(0.01)
    os.kill(raylet, signal.SIGKILL)
    done_at_kill = _shards_done(tmp_path)
    stdout, stderr = _finish(process)
    assert done_at_kill < FRAMES
    assert _outputs(tmp_path) == one_worker  # every shard, none lost, no temporary left
    assert stdout.splitlines()[0].startswith("stages done:")
    assert f"{FRAMES} done, 0 quarantined, 0 failed" in stdout
    for marker in RAY_MARKERS:
        assert marker not in stdout + stderr, (marker, stdout, stderr)
    assert stderr == ""


def test_cluster_run_writes_its_shards_to_a_bucket(
    dataset: Path, cluster: Cluster, one_worker: dict[str, bytes], s3_server
) -> None:
    out = location(f"s3://{s3_server.create_bucket()}/ray")
    ray = ("--executor", "ray", "--ray-address", cluster.address)
    stdout, _ = _finish(_run(dataset, out, cluster.env, *ray))
    assert f"{FRAMES} done" in stdout
    assert store_objects(out) == one_worker  # every shard, the manifest, _SUCCESS, quarantine
