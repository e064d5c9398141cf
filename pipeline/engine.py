"""Run shard tasks on one of three executors and keep the output folder consistent.

- serial: in this process (one worker), with a progress update per frame;
- process: a local process pool of N workers;
- ray: Ray tasks, on a local Ray or an existing cluster (`ray_address`). A task lost with its
  node (a raylet killed, a machine gone) is run again elsewhere (RAY_TASK_RETRIES), and the
  temporaries such tasks leave are removed when the run ends. Ray's own output (its "ray"
  logger below ERROR, worker output, the error messages it pushes to the driver, such as a dead
  raylet's last log lines) stays out of the terminal unless the "pipeline" logger is at INFO
  (`-v`); Ray's session logs keep all of it.
Each writes through the same atomic shard writer, so the output is byte-identical whatever ran
it. Locally (serial or pool) a shard's closing fsync and rename run on a thread of this process
while the next shard is built (pipeline.io.shards.finish_file), followed on that thread by the
manifest's rewrite, so a shard enters the manifest only once they are done and the run's own
thread never waits for the device; Ray workers, which may sit on other machines, finish their
own. The run holds OUT/.lock, removes a killed run's temporaries first, appends each finished
shard to the journal (pipeline.io.manifest.ShardJournal), and at the end writes the manifest
from it, removes shard files it does not list (a rerun never trusts them), and writes _SUCCESS
last (not when a stage failed: see pipeline.runner). A rerun keeps a listed shard whose size is
as listed, and with RunOptions.verify only one whose content digest is too; others are rebuilt.

OUT may be an object store's URI (pipeline.io.store): the same steps, each through the store:
shards staged on local disk and uploaded under their final names (a Ray worker uploads its own,
so the nodes share no filesystem), the journal an object a shard, the manifest, _SUCCESS last.
The input frames are read from local disk (every node's, for Ray).

Frames lost to a stage's bug are listed, with tracebacks, in OUT/errors.jsonl and counted apart
(RunSummary.frames_failed). An OUT that cannot take the output (full, read-only, not writable)
ends the run with OutputFolderError naming OUT, the file and what is wrong; nothing partial is left
(shards already renamed into place stay, with their manifest entries), so a rerun once the cause
is fixed keeps them and finishes as if never interrupted.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from contextlib import ExitStack, closing, contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from pipeline.config import PipelineConfig
from pipeline.io.kitti import FrameRef
from pipeline.io.manifest import (
    SUCCESS_NAME,
    ManifestWriter,
    RunLock,
    ShardJournal,
    read_manifest,
    remove_temporaries,
    remove_unlisted_shards,
    write_errors,
    write_quarantine,
)
from pipeline.io.shards import OutputError, finish_file, load_arrow_conversion, output_problem
from pipeline.io.store import Location, StoreError, StorePath
from pipeline.runner import SHARDS_FOLDER, ShardOutcome, build_shard_task, plan_shards
from schemas.frames import SCHEMA_VERSION

log = logging.getLogger(__name__)
EXECUTORS = ("local", "ray")
#: Times Ray runs a shard task again when its worker or node dies under it (Ray's own default,
#: named here because resuming a lost node's shards depends on it). Errors a task raises are
#: never retried: they are the data's or the code's, not the cluster's.
RAY_TASK_RETRIES = 3
#: The module flag of ray._private.worker that gates what Ray prints on the driver.
RAY_LOGS_FLAG = "_worker_logs_enabled"


@dataclass(frozen=True)
class RunOptions:
    """How to run: executor, workers, Ray address, rebuild policy, progress display."""

    executor: str = "local"  # "local" (one process, or a pool when workers > 1) or "ray"
    workers: int | None = None  # default: the number of cores
    ray_address: str | None = None
    force: bool = False
    progress: bool | None = None  # None: a bar only when stderr is a terminal
    verify: bool = False  # keep a listed shard only when its content digest is as listed

    @property
    def worker_count(self) -> int:
        return self.workers or os.cpu_count() or 1


@dataclass(frozen=True)
class RunSummary:
    """Totals of one run."""

    frames_done: int
    frames_quarantined: int  # bad data (InputError)
    frames_failed: int  # lost to a stage error, a bug (OUT/errors.jsonl)
    frames_skipped: int  # in shards kept from an earlier run
    objects: int
    shards_built: int
    shards_skipped: int
    bytes: int
    seconds: float

    def lines(self) -> list[str]:
        built = self.frames_done + self.frames_quarantined + self.frames_failed
        rate = built / self.seconds if self.seconds > 0 else float("inf")
        return [
            f"frames       {self.frames_done} done, {self.frames_quarantined} quarantined, "
            f"{self.frames_failed} failed in a stage, "
            f"{self.frames_skipped} skipped (already built)",
            f"objects      {self.objects}",
            f"shard files  {self.shards_built} built, {self.shards_skipped} kept "
            f"({self.bytes / 1e6:.1f} MB in all)",
            f"time         {self.seconds:.1f} s ({rate:.1f} frames/s)",
        ]


def _serial(tasks, previous, config, out_dir, options, bar) -> Iterator[ShardOutcome]:
    for task in tasks:
        outcome = build_shard_task(
            task,
            config,
            out_dir,
            previous.get(task.relative_path),
            options.force,
            on_frame=lambda: bar.update(1),
            durable=False,
            verify=options.verify,
        )
        yield outcome


def _durable_in_order(
    outcomes: Iterator[ShardOutcome], record: Callable[[ShardOutcome], None]
) -> Iterator[ShardOutcome]:
    """The outcomes of an executor whose shards are left pending, each once its shard is
    durable and in place and `record` (the journal's append) has run for it: finish_file and
    then record run on a thread while the next outcome is made (the next shard built), so their
    fsyncs' waits for the device overlap that work; one thread keeps them in order. When making
    the next one fails, the shard finished before it is still reported (its manifest entry is
    kept), then the error raised; when finishing one fails, a shard queued after it is dropped
    (its temporary removed) rather than listed."""
    finishing = ThreadPoolExecutor(max_workers=1, thread_name_prefix="finish-shard")
    failed = threading.Event()

    def finish(outcome: ShardOutcome) -> None:
        if failed.is_set():  # the run ends at its first error: a shard built after it is dropped
            if outcome.pending is not None:
                with suppress(OSError):
                    outcome.pending.temporary.unlink(missing_ok=True)
            return
        try:
            if outcome.pending is not None:
                finish_file(outcome.pending)
            record(outcome)
        except BaseException:
            failed.set()
            raise

    # closing: the executor stops at once on an error, as the run's own closing asks.
    with closing(outcomes), finishing as finisher:
        waiting: tuple[ShardOutcome, Future] | None = None
        while True:
            try:
                outcome = next(outcomes)
            except StopIteration:
                break
            except BaseException:
                if waiting is not None:
                    yield _when_durable(*waiting)
                raise
            future = finisher.submit(finish, outcome)
            if waiting is not None:
                yield _when_durable(*waiting)
            waiting = (outcome, future)
        if waiting is not None:
            yield _when_durable(*waiting)


def _recorded_in_order(
    outcomes: Iterator[ShardOutcome], record: Callable[[ShardOutcome], None]
) -> Iterator[ShardOutcome]:
    """The outcomes of an executor whose shards are durable already (Ray's), each once `record`
    has run for it, in this thread."""
    with closing(outcomes):
        for outcome in outcomes:
            record(outcome)
            yield outcome


def _when_durable(outcome: ShardOutcome, finishing: Future) -> ShardOutcome:
    """The outcome once its finishing job has returned (its error raised here)."""
    finishing.result()
    return outcome


def _process_pool(tasks, previous, config, out_dir, options, bar) -> Iterator[ShardOutcome]:
    load_arrow_conversion()  # once here rather than once in every forked worker
    with ProcessPoolExecutor(max_workers=options.worker_count) as pool:
        futures = {
            pool.submit(
                build_shard_task,
                task,
                config,
                out_dir,
                previous.get(task.relative_path),
                options.force,
                durable=False,
                verify=options.verify,
            ): task
            for task in tasks
        }
        try:
            for future in as_completed(futures):
                outcome = future.result()
                bar.update(len(futures[future].frames))
                yield outcome
        finally:
            # On an error (a full OUT, say) the shards not started yet are not built.
            for future in futures:
                future.cancel()


def _ray_init(options: RunOptions, verbose: bool) -> None:
    """Connect to the cluster at options.ray_address, or start a local Ray of worker_count CPUs.

    Quiet unless verbose: the "ray" logger at ERROR (its INFO lines, "Connecting to existing
    Ray cluster...", and its warnings stay out; the run reports what went wrong itself), no
    worker output forwarded, no dashboard.
    """
    import ray

    level = logging.INFO if verbose else logging.ERROR
    quiet = {"log_to_driver": verbose, "logging_level": level}
    if options.ray_address:
        ray.init(address=options.ray_address, **quiet)
    else:
        ray.init(num_cpus=options.worker_count, include_dashboard=False, **quiet)


@contextmanager
def _ray_driver_messages(shown: bool) -> Iterator[None]:
    """Whether the messages Ray pushes to the driver reach its stdout while the block runs.

    Ray prints them from a thread of its own, whatever log_to_driver says (a killed raylet's
    "Raylet is terminated ... Last 20 lines of the Raylet logs: [state-dump] ..." is one); the
    one switch is the flag its debugger uses to mute worker logs. They stay in Ray's session
    logs either way. The flag is put back as it was.
    """
    import ray._private.worker as ray_worker

    before = getattr(ray_worker, RAY_LOGS_FLAG, True)
    setattr(ray_worker, RAY_LOGS_FLAG, shown)
    try:
        yield
    finally:
        setattr(ray_worker, RAY_LOGS_FLAG, before)


def _ray(tasks, previous, config, out_dir, options, bar) -> Iterator[ShardOutcome]:
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    verbose = log.isEnabledFor(logging.INFO)
    started_here = not ray.is_initialized()
    with ExitStack() as stack:
        if started_here:  # a caller's own Ray session keeps the output it chose
            stack.enter_context(_ray_driver_messages(verbose))
            _ray_init(options, verbose)
            stack.callback(ray.shutdown)
        remote = ray.remote(max_retries=RAY_TASK_RETRIES)(build_shard_task)
        pending = {
            remote.remote(
                task,
                config,
                out_dir,
                previous.get(task.relative_path),
                options.force,
                verify=options.verify,
            ): task
            for task in tasks
        }
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    task = pending.pop(ref)
                    bar.update(len(task.frames))
                    try:
                        outcome = ray.get(ref)
                    except ray.exceptions.RayTaskError as error:
                        if isinstance(error.cause, OutputError | StoreError):
                            raise error.cause from None  # one line, not the remote traceback
                        raise
                    yield outcome
        finally:
            for ref in pending:  # after an error: the shards not built yet are not started
                ray.cancel(ref)


def _executor_outcomes(executor, tasks, previous, config, out_dir, options, bar, record):
    """The executor's outcomes, each once its shard is durable and recorded (local executors
    leave them pending: _durable_in_order)."""
    outcomes = executor(tasks, previous, config, out_dir, options, bar)
    if executor is _ray:
        return _recorded_in_order(outcomes, record)
    return _durable_in_order(outcomes, record)


class OutputFolderError(Exception):
    """OUT cannot take the output: one line naming OUT, the file and what is wrong."""


def run_pipeline(
    refs: Sequence[FrameRef], out_dir: Location, config: PipelineConfig, options: RunOptions
) -> RunSummary:
    """Build every shard of these frames under OUT/shards; see the module docstring.
    OutputFolderError when OUT cannot take the output."""
    if options.executor not in EXECUTORS:
        raise ValueError(f"unknown executor {options.executor!r}; choose from {EXECUTORS}")
    try:
        return _run(refs, out_dir, config, options)
    except OutputError as error:
        raise OutputFolderError(_out_problem(out_dir, error.path, error.problem)) from None
    except OSError as error:
        raise as_output_folder_error(out_dir, error) from None


def as_output_folder_error(out_dir: Location, error: OSError) -> Exception:
    """An OSError met writing under OUT -> the OutputFolderError saying so in one line, or the
    error itself when it is not about OUT taking the output (a bug, to be raised as it is)."""
    problem = output_problem(error)
    if problem is None:
        return error
    where = error.filename if error.filename is not None else out_dir
    return OutputFolderError(_out_problem(out_dir, where, problem))


def _out_problem(out_dir: Location, path: str | Location, problem: str) -> str:
    """One line: "OUT <out> cannot take the output: writing <file, relative to OUT>: <problem>"."""
    head = f"OUT {out_dir} cannot take the output"
    where = _relative_name(out_dir, path)
    return f"{head}: {problem}" if where == "." else f"{head}: writing {where}: {problem}"


def _relative_name(out_dir: Location, path: str | Location) -> str:
    """path below OUT as a relative name ("." for OUT itself), or whole when it is elsewhere."""
    if isinstance(out_dir, StorePath):
        root, text = str(out_dir), str(path)
        if text == root:
            return "."
        return text[len(root) + 1 :] if text.startswith(root + "/") else text
    try:
        return Path(path).relative_to(out_dir).as_posix()
    except ValueError:
        return str(path)


def _run(
    refs: Sequence[FrameRef], out_dir: Location, config: PipelineConfig, options: RunOptions
) -> RunSummary:
    start = time.perf_counter()
    shards_dir = out_dir / SHARDS_FOLDER
    tasks = plan_shards(refs, config.shards.frames_per_shard)
    with RunLock(out_dir):
        shards_dir.mkdir(parents=True, exist_ok=True)
        (shards_dir / SUCCESS_NAME).unlink(missing_ok=True)
        removed = remove_temporaries(shards_dir)
        if removed:
            log.warning("removed %d temporaries left by an interrupted run", removed)
        previous = read_manifest(shards_dir)  # and the journal a killed run left
        planned = {t.relative_path for t in tasks}
        # Entries of shards this run does not plan (another split, say) are kept as they are.
        entries = {p: e for p, e in previous.items() if p not in planned}
        outcomes: list[ShardOutcome] = []
        config_hash = config.config_hash(SCHEMA_VERSION)
        show = sys.stderr.isatty() if options.progress is None else options.progress
        if options.executor == "ray":
            executor = _ray
        elif options.worker_count > 1 and len(tasks) > 1:
            executor = _process_pool
        else:
            executor = _serial

        journal = ShardJournal(shards_dir)

        def record(outcome: ShardOutcome) -> None:
            """The outcome's shard appended to the journal, once that shard is durable; a kept
            shard, listed already by the manifest or the journal, costs no line."""
            entries[outcome.entry.path] = outcome.entry
            if previous.get(outcome.entry.path) != outcome.entry:  # else listed already
                journal.append(outcome.entry)

        with (
            tqdm(total=len(refs), unit="frame", disable=not show, desc="stages") as bar,
            # closing: on an error the executor stops at once and starts no further shard.
            closing(
                _executor_outcomes(executor, tasks, previous, config, out_dir, options, bar, record)
            ) as run,
        ):
            for outcome in run:
                outcomes.append(outcome)
                verb = "kept" if outcome.skipped else "wrote"
                log.info("%s %s (%d rows)", verb, outcome.entry.path, outcome.entry.rows)
        lost = remove_temporaries(shards_dir)
        if lost:  # tasks that died with their worker or node, each run again elsewhere
            log.info("removed %d temporaries of shard tasks lost and run again", lost)
        ManifestWriter(shards_dir, config_hash).write(entries.values())
        journal.remove()
        unlisted = remove_unlisted_shards(shards_dir, entries)
        if unlisted:
            log.warning("removed %d shard files the manifest does not list", unlisted)
        write_quarantine(out_dir, [r for e in entries.values() for r in e.quarantined])
        errors = [r for e in entries.values() for r in e.errors]
        write_errors(out_dir, errors)
        if not errors:
            (shards_dir / SUCCESS_NAME).write_bytes(b"")
    built = [o.entry for o in outcomes if not o.skipped]
    kept = [o.entry for o in outcomes if o.skipped]
    return RunSummary(
        frames_done=sum(e.rows for e in built),
        frames_quarantined=sum(len(e.quarantined) for e in built + kept),
        frames_failed=sum(len(e.errors) for e in built),
        frames_skipped=sum(e.rows for e in kept),
        objects=sum(e.objects for e in built + kept),
        shards_built=len(built),
        shards_skipped=len(kept),
        bytes=sum(e.bytes for e in built + kept),
        seconds=time.perf_counter() - start,
    )
