"""The one executor of the game benchmarks: independent jobs in, results keyed by job out.

A job is a picklable module-level function and its arguments (one seeded lock-step game). The
backends differ only in where the call runs:

  * ``serial``: in this process, in order (debugging, profiling, the identity test's baseline);
  * ``local``: a :class:`concurrent.futures.ProcessPoolExecutor` of ``workers`` processes (the
    default);
  * ``dask``: a Dask ``distributed.Client`` to ``scheduler`` (``tcp://host:port``), or with no
    address a ``LocalCluster`` of ``workers`` single-threaded processes on 127.0.0.1 with the
    dashboard off, shut down at the end. Dask is the optional ``cluster`` extra, imported only
    here, only when chosen.

Every call goes through :func:`_call`, which times it and turns an exception into a failed
:class:`Outcome` (its type, message and traceback as text, since not every exception pickles),
so one broken game never loses the others; a job whose worker died or whose result could not
come back fails the same way. Results come back as they complete, each with its job's key:
callers file them by key, so no table depends on completion order. Games are seeded and read
no wall clock, so a game's result does not depend on the process or machine it ran in as long
as every worker runs the same code and libraries (a remote cluster's workers need this
checkout's pe-agent and the same numpy). Progress (done/total, failures, elapsed, ETA) goes to
stderr.
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
import time
import traceback
from collections.abc import Callable, Hashable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from typing import Any, TextIO

EXECUTORS = ("serial", "local", "dask")
CLUSTER_EXTRA_HINT = "the dask executor needs the optional 'cluster' extra: pip install 'pe-agent[cluster]'"


class ExecutorError(RuntimeError):
    """The executor itself cannot run (no scheduler at the address): no job was played."""


@dataclass(frozen=True, slots=True)
class Job:
    """One independent call ``fn(*args)``; ``fn`` must be importable by name (module level)."""

    key: Hashable
    fn: Callable[..., Any]
    args: tuple[Any, ...] = ()
    label: str = ""  # what progress and failure lines call the job; "" -> str(key)

    def name(self) -> str:
        return self.label or str(self.key)


@dataclass(frozen=True, slots=True)
class Outcome:
    """A finished job: its value, or the first line of its error and the traceback text."""

    key: Hashable
    value: Any = None
    error: str = ""  # "TypeName: message" (first line, at most 300 characters); "" when it returned
    traceback: str = ""
    wall_s: float = 0.0  # the call's wall time in the worker (0 when the worker never reported)
    cpu_s: float = 0.0  # the call's CPU time in the worker (process time)
    worker: str = ""  # "host:pid" of the process that ran it ("" when unknown)

    @property
    def ok(self) -> bool:
        return not self.error


@dataclass(frozen=True, slots=True)
class ExecutorConfig:
    """Which backend and how big; ``from_args`` builds it from the benchmark flags."""

    kind: str = "local"
    workers: int = field(default_factory=lambda: os.cpu_count() or 2)
    scheduler: str | None = None  # dask: tcp://host:port of a running scheduler; None: a LocalCluster
    timeout_s: float = 60.0  # dask: connecting to the scheduler, starting the local cluster
    progress: bool = True  # progress lines on stderr

    def __post_init__(self) -> None:
        if self.kind not in EXECUTORS:
            raise ValueError(f"unknown executor {self.kind!r} (one of {', '.join(EXECUTORS)})")
        if self.workers < 1:
            raise ValueError(f"workers must be at least 1, got {self.workers}")
        if self.scheduler is not None and self.kind != "dask":
            raise ValueError(f"--scheduler needs the dask executor, not {self.kind!r}")


def add_arguments(parser: argparse.ArgumentParser, workers_flags: Sequence[str] = ("--workers",)) -> None:
    """``--executor``, ``--workers`` (or the given spellings of it) and ``--scheduler``."""
    parser.add_argument("--executor", choices=EXECUTORS, default=None,
                        help="where games run: serial (this process), local (a process pool, the "
                             "default) or dask (a Dask cluster: --scheduler, or a local one on "
                             "127.0.0.1; needs the 'cluster' extra)")
    parser.add_argument(*workers_flags, dest="workers", type=int, default=os.cpu_count() or 2,
                        help="parallel games: local processes, or the local Dask cluster's workers "
                             "(default: all cores; a --scheduler cluster uses its own workers)")
    parser.add_argument("--scheduler", default=None, metavar="ADDR",
                        help="Dask scheduler address, e.g. tcp://10.0.0.5:8786 (implies --executor dask)")


def from_args(args: argparse.Namespace, parser: argparse.ArgumentParser | None = None) -> ExecutorConfig:
    """The configuration the flags of :func:`add_arguments` give; a bad combination is a usage
    error of ``parser`` (exit 2) when it is given, else a ValueError."""
    kind = args.executor or ("dask" if args.scheduler else "local")
    try:
        config = ExecutorConfig(kind=kind, workers=args.workers, scheduler=args.scheduler)
        if kind == "dask":
            import_distributed()  # a missing extra is a usage error now, not a traceback later
    except (ValueError, ImportError) as e:
        if parser is None:
            raise
        parser.error(str(e))
    return config


def _here() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _first_line(e: BaseException) -> str:
    text = f"{type(e).__name__}: {e}".strip().splitlines()
    return (text[0] if text else type(e).__name__)[:300]


def _call(key: Hashable, fn: Callable[..., Any], args: tuple[Any, ...]) -> Outcome:
    """Run one job where it was sent and wrap what happened (never raises an Exception)."""
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        value = fn(*args)
    except Exception as e:
        return Outcome(key, None, _first_line(e), traceback.format_exc(), time.perf_counter() - t0,
                       time.process_time() - c0, _here())
    return Outcome(key, value, "", "", time.perf_counter() - t0, time.process_time() - c0, _here())


class _Progress:
    """``  games k/n (f failed)  E s elapsed, ~R s left`` on stderr: redrawn in place on a
    terminal, about every 5 % of the jobs otherwise (logs stay short)."""

    def __init__(self, total: int, what: str, enabled: bool, stream: TextIO | None = None) -> None:
        self.total, self.what, self.enabled = total, what, enabled
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty()
        self.t0 = time.perf_counter()
        self.done = self.failed = 0
        self.open_line = False  # a terminal's progress line is drawn, without its newline

    def note(self, text: str) -> None:
        if self.enabled:
            print(("\n" if self.open_line else "") + text, file=self.stream, flush=True)
            self.open_line = False

    def update(self, outcome: Outcome, job: Job) -> None:
        self.done += 1
        if not outcome.ok:
            self.failed += 1
            where = f" on {outcome.worker}" if outcome.worker else ""
            self.note(f"  {self.what} job {job.name()} failed{where}: {outcome.error}")
        if not self.enabled:
            return
        el = time.perf_counter() - self.t0
        left = el / self.done * (self.total - self.done)
        fails = f" ({self.failed} failed)" if self.failed else ""
        line = f"  {self.what} {self.done}/{self.total}{fails}  {el:.0f} s elapsed, ~{left:.0f} s left "
        if self.tty:
            self.open_line = self.done < self.total
            print("\r" + line, end="" if self.open_line else "\n", file=self.stream, flush=True)
        elif self.done % max(1, self.total // 20) == 0 or self.done == self.total:
            print(line, file=self.stream, flush=True)


def run(jobs: Sequence[Job], config: ExecutorConfig, what: str = "games",
        stream: TextIO | None = None) -> Iterator[Outcome]:
    """Every job's outcome, as they complete (serial: in order). Keys must be unique."""
    keys = [j.key for j in jobs]
    if len(set(keys)) != len(keys):
        raise ValueError("job keys must be unique")
    progress = _Progress(len(jobs), what, config.progress, stream)
    backend = {"serial": _serial, "local": _local, "dask": _dask}[config.kind]
    for job, outcome in backend(jobs, config, progress):
        progress.update(outcome, job)
        yield outcome


def run_all(jobs: Sequence[Job], config: ExecutorConfig, what: str = "games",
            stream: TextIO | None = None) -> dict[Hashable, Outcome]:
    """Every job's outcome keyed by its key, in the jobs' order (whatever order they finished in)."""
    got = {o.key: o for o in run(jobs, config, what, stream)}
    return {j.key: got[j.key] for j in jobs}


_Stream = Iterator[tuple[Job, Outcome]]  # what a backend yields: each job with its outcome


def _lost(job: Job, e: BaseException) -> Outcome:
    """A job that never reported (its worker died, its result did not come back)."""
    return Outcome(job.key, None, _first_line(e), "".join(traceback.format_exception(e)))


def _serial(jobs: Sequence[Job], config: ExecutorConfig, progress: _Progress) -> _Stream:
    for job in jobs:
        yield job, _call(job.key, job.fn, job.args)


def _local(jobs: Sequence[Job], config: ExecutorConfig, progress: _Progress) -> _Stream:
    with ProcessPoolExecutor(max_workers=config.workers) as pool:
        futures: dict[Future[Outcome], Job] = {pool.submit(_call, j.key, j.fn, j.args): j for j in jobs}
        try:
            for fut in as_completed(futures):
                job = futures.pop(fut)
                try:
                    outcome = fut.result()
                except Exception as e:  # BrokenProcessPool: a worker died; every pending job fails with it
                    outcome = _lost(job, e)
                yield job, outcome
        finally:  # the caller stopped early (Ctrl-C, an error): drop the queued games, not wait for them
            pool.shutdown(wait=True, cancel_futures=True)


def import_distributed() -> Any:
    """The ``distributed`` module, or an ImportError that names the ``cluster`` extra."""
    try:
        import distributed
    except ImportError as e:
        raise ImportError(f"{CLUSTER_EXTRA_HINT} ({e})") from e
    return distributed


def local_cluster(workers: int, timeout_s: float = 60.0) -> Any:
    """A Dask ``LocalCluster`` for games: ``workers`` single-threaded processes on 127.0.0.1
    (loopback only, random ports), no dashboards, quiet logs; the caller closes it."""
    distributed = import_distributed()
    import logging

    return distributed.LocalCluster(
        n_workers=workers,
        threads_per_worker=1,  # a game is one CPU-bound thread; more would share one GIL
        processes=True,
        host="127.0.0.1",
        scheduler_port=0,
        dashboard_address=None,  # no dashboard; its health/metrics routes on a free loopback port:
        scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},  # not 8787 on every interface
        worker_dashboard_address=None,
        silence_logs=logging.ERROR,
        timeout=timeout_s,
    )


def _dask(jobs: Sequence[Job], config: ExecutorConfig, progress: _Progress) -> _Stream:
    distributed = import_distributed()
    cluster = local_cluster(config.workers, config.timeout_s) if config.scheduler is None else None
    try:
        address = config.scheduler if cluster is None else cluster.scheduler_address
        try:
            client = distributed.Client(address, timeout=config.timeout_s, set_as_default=False)
        except (OSError, TimeoutError) as e:
            raise ExecutorError(f"no Dask scheduler at {address} within {config.timeout_s:g} s ({e})") from e
        with client:
            n = len(client.scheduler_info(n_workers=-1).get("workers", {}))
            progress.note(f"  dask: {n} workers at {address}")
            # pure=False: a fresh key per game, so nothing is deduplicated or taken from a cache
            futures = {client.submit(_call, j.key, j.fn, j.args, pure=False): j for j in jobs}
            for fut in distributed.as_completed(list(futures), loop=client.loop):
                job = futures.pop(fut)
                try:
                    outcome = fut.result()
                except Exception as e:  # KilledWorker, a lost connection, a result that did not unpickle
                    outcome = _lost(job, e)
                fut.release()
                yield job, outcome
    finally:
        if cluster is not None:
            cluster.close()
