"""The game benchmarks' executor: serial, local processes and a Dask cluster on loopback.

Games are seeded and read no wall clock, so the rows a game gives must not depend on the
process that played it: the cluster tests play the same short games (ground-truth poses) in
this process and on a two-worker ``LocalCluster`` bound to 127.0.0.1 (dashboard off; Dask
does no multicast and lock-step games use no Zenoh) and compare the rows field by field, the
wall time excepted. A job that raises is reported with its key and error; the others return.
"""

from __future__ import annotations

import argparse
import csv
import math
import multiprocessing
import os
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from sim_agent.benchmarks import blank_maps, executor, games
from sim_agent.benchmarks.executor import ExecutorConfig, Job, Outcome, run_all

HERE = f"{socket.gethostname()}:{os.getpid()}"
SEEDS = (0, 1, 2)
MAX_TIME_S = 20.0  # long enough for the seeds to differ (coverage, separations), short to play


def _sqrt_jobs() -> list[Job]:
    return [Job(x, math.sqrt, (float(x),)) for x in (4, -1, 9, 16)]


def _game_jobs() -> list[Job]:
    """Three seeds of each benchmark's game function, as the benchmarks build them."""
    setup = games.Setup("default", "corridor", 2, "limit-cycle", "improved-global-max")
    cell = blank_maps.Cell("main", "corridor", False, "improved-global-max", 2, "truth")
    return [Job(("games", s), games.play, (setup, "corridor", s, MAX_TIME_S)) for s in SEEDS] + [
        Job(("blank", s), blank_maps.play, (cell, "corridor", s, MAX_TIME_S, 0.9)) for s in SEEDS
    ]


def _rows(outcomes: dict[Any, Outcome]) -> dict[Any, dict[str, Any]]:
    """Every job's row without its wall time (the one field that may differ between runs)."""
    assert all(o.ok for o in outcomes.values()), {k: o.error for k, o in outcomes.items() if not o.ok}
    return {k: {f: v for f, v in o.value.items() if f != "wall_s"} for k, o in outcomes.items()}


def _check_sqrt(outcomes: dict[Any, Outcome]) -> None:
    assert list(outcomes) == [4, -1, 9, 16]  # keyed, in the jobs' order
    assert {k: o.value for k, o in outcomes.items() if o.ok} == {4: 2.0, 9: 3.0, 16: 4.0}
    bad = outcomes[-1]
    assert not bad.ok and bad.value is None
    assert bad.error == "ValueError: math domain error"
    assert "ValueError" in bad.traceback and bad.worker


@pytest.mark.parametrize("kind", ["serial", "local"])
def test_a_failing_job_is_reported_and_the_others_return(
    kind: str, capsys: pytest.CaptureFixture[str]
) -> None:
    outcomes = run_all(_sqrt_jobs(), ExecutorConfig(kind, workers=2), what="jobs")
    _check_sqrt(outcomes)
    ran_here = {o.worker == HERE for o in outcomes.values()}
    assert ran_here == {kind == "serial"}
    err = capsys.readouterr().err
    assert "jobs job -1 failed" in err and "math domain error" in err
    assert "jobs 4/4 (1 failed)" in err and "elapsed" in err and "left" in err


def test_job_keys_must_be_unique() -> None:
    with pytest.raises(ValueError, match="unique"):
        list(executor.run([Job(1, abs, (1,)), Job(1, abs, (2,))], ExecutorConfig("serial")))


def _flags(*argv: str) -> ExecutorConfig:
    p = argparse.ArgumentParser()
    executor.add_arguments(p)
    return executor.from_args(p.parse_args(list(argv)), p)


def test_flags_choose_the_executor(capsys: pytest.CaptureFixture[str]) -> None:
    assert _flags().kind == "local"
    assert _flags("--executor", "serial", "--workers", "3") == ExecutorConfig("serial", workers=3)
    assert _flags("--scheduler", "tcp://127.0.0.1:8786") == ExecutorConfig(
        "dask", workers=os.cpu_count() or 2, scheduler="tcp://127.0.0.1:8786")
    with pytest.raises(SystemExit) as e:
        _flags("--executor", "local", "--scheduler", "tcp://127.0.0.1:8786")
    assert e.value.code == 2 and "--scheduler needs the dask executor" in capsys.readouterr().err


def test_without_dask_the_dask_executor_names_the_cluster_extra(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    with pytest.raises(SystemExit) as e:
        _flags("--executor", "dask")
    assert e.value.code == 2 and "pe-agent[cluster]" in capsys.readouterr().err
    with pytest.raises(ImportError, match="cluster"):
        run_all(_sqrt_jobs(), ExecutorConfig("dask", progress=False))


def test_no_scheduler_at_the_address_is_one_clear_error() -> None:
    pytest.importorskip("distributed")
    config = ExecutorConfig("dask", scheduler="tcp://127.0.0.1:9", timeout_s=1.0, progress=False)
    with pytest.raises(executor.ExecutorError, match=r"no Dask scheduler at tcp://127\.0\.0\.1:9"):
        run_all(_sqrt_jobs(), config)


def test_the_policy_benchmark_lists_the_games_that_failed(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Seed 1 raises: the table has seed 0 only, the missing game is printed and written, exit 1."""
    real = games.play

    def play(setup: games.Setup, spec: str, seed: int, max_time_s: float) -> dict[str, Any]:
        if seed == 1:
            raise RuntimeError("seed 1 broke")
        return real(setup, spec, seed, max_time_s)

    monkeypatch.setattr(games, "play", play)
    argv = ["--games", "2", "--only", "default", "--policies", "improved-global-max", "--max-time", "5",
            "--executor", "serial", "--out", str(tmp_path)]
    assert games.main(argv) == 1
    assert [r["seed"] for r in _csv(tmp_path / "games.csv")] == ["0"]
    assert [(r["seed"], r["error"]) for r in _csv(tmp_path / "failed_games.csv")] == [
        ("1", "RuntimeError: seed 1 broke")]
    assert [r["games"] for r in _csv(tmp_path / "summary.csv")] == ["1"]
    out = capsys.readouterr().out
    assert "1 of 2 games failed" in out and "improved-global-max/seed 1: RuntimeError: seed 1 broke" in out


def test_the_benchmarks_do_not_import_dask() -> None:
    code = ("import sys, sim_agent.benchmarks.games, sim_agent.benchmarks.blank_maps; "
            "print(sorted(m for m in ('dask', 'distributed') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]"


# --- a Dask cluster on loopback ------------------------------------------------------------


@pytest.fixture(scope="module")
def scheduler() -> Iterator[str]:
    """A two-worker LocalCluster on 127.0.0.1 (processes, dashboard off), closed afterwards."""
    pytest.importorskip("distributed")
    before = set(multiprocessing.active_children())
    cluster = executor.local_cluster(2, timeout_s=60.0)
    try:
        address = cluster.scheduler_address
        workers = list(cluster.scheduler_info["workers"])
        assert address.startswith("tcp://127.0.0.1:") and len(workers) == 2
        assert all(w.startswith("tcp://127.0.0.1:") for w in workers)  # loopback only
        assert len(set(multiprocessing.active_children()) - before) == 2  # what teardown must stop
        yield address
    finally:
        cluster.close(timeout=30)
    left = [p for p in multiprocessing.active_children() if p not in before]
    for p in left:  # only the worker processes this fixture started
        p.kill()
    assert not left, f"worker processes left running: {left}"


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_games_on_a_local_cluster_give_the_serial_rows(scheduler: str) -> None:
    jobs = _game_jobs()
    serial = _rows(run_all(jobs, ExecutorConfig("serial", progress=False)))
    remote = run_all(jobs, ExecutorConfig("dask", scheduler=scheduler, progress=False))
    assert all(o.worker and o.worker != HERE for o in remote.values())  # played elsewhere
    assert _rows(remote) == serial
    # the comparison can fail: the seeds' games differ
    assert len({r["explored_fraction"] for k, r in serial.items() if k[0] == "blank"}) > 1


@pytest.mark.timeout(120)
def test_a_failing_game_on_the_cluster_is_reported_and_the_others_return(
    scheduler: str, capsys: pytest.CaptureFixture[str]
) -> None:
    setup = games.Setup("default", "corridor", 2, "limit-cycle", "improved-global-max")
    broken = games.Setup("default", "corridor", 2, "limit-cycle", "no-such-policy")
    jobs = [Job("good", games.play, (setup, "corridor", 0, 3.0)),
            Job("broken", games.play, (broken, "corridor", 0, 3.0), "broken game")]
    outcomes = run_all(jobs, ExecutorConfig("dask", scheduler=scheduler))
    assert outcomes["good"].ok, outcomes["good"].error
    assert outcomes["good"].value["seed"] == 0
    bad = outcomes["broken"]
    assert not bad.ok and bad.error.startswith("ConfigError: game.policy")
    assert bad.traceback and bad.worker and bad.worker != HERE
    err = capsys.readouterr().err
    assert "broken game failed" in err and "2/2 (1 failed)" in err


@pytest.mark.timeout(120)
def test_the_dask_executor_without_an_address_runs_its_own_cluster_and_stops_it(
    capsys: pytest.CaptureFixture[str],
) -> None:
    pytest.importorskip("distributed")
    before = set(multiprocessing.active_children())
    _check_sqrt(run_all(_sqrt_jobs(), ExecutorConfig("dask", workers=1), what="jobs"))
    assert "dask: 1 workers at tcp://127.0.0.1:" in capsys.readouterr().err
    assert set(multiprocessing.active_children()) <= before


def _csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f)]


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_the_blank_map_benchmark_on_a_cluster_writes_the_serial_tables(
    scheduler: str, tmp_path: Path
) -> None:
    """The benchmark end to end, flags included; a policy that does not exist fails in its
    cells, the others play."""
    argv = ["--seeds", "2", "--maps", "corridor", "--policies", "improved-global-max", "no-such-policy",
            "--only", "main", "--max-time", "15"]
    assert blank_maps.main([*argv, "--executor", "serial", "--out", str(tmp_path / "serial")]) == 0
    assert blank_maps.main([*argv, "--scheduler", scheduler, "--out", str(tmp_path / "dask")]) == 0
    for name in ("blank_maps_games.csv", "blank_maps_summary.csv"):
        serial, remote = _csv(tmp_path / "serial" / name), _csv(tmp_path / "dask" / name)
        assert remote == serial, name
    rows = _csv(tmp_path / "serial" / "blank_maps_games.csv")
    assert len(rows) == 8 and sum(r["error"].startswith("ConfigError: game.policy") for r in rows) == 4
    assert all(r["error"] == "" for r in rows if r["policy"] == "improved-global-max")
