"""The operator's experience: outputs checked before the game, one-line errors (exit 2), a
missing viewer, the recording's parts, SIGINT, --serve, and processes that wait saying so."""

from __future__ import annotations

import logging
import os
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agent.cli import main
from sim_agent.run import launcher

CLI = [sys.executable, "-m", "agent.cli"]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pe-agent: error: "), err  # one clear line
    return err[0]


# ------------------------------------------------------------------ outputs before the game


def test_bad_output_paths_fail_before_the_game(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    fast = ["--sim", "--lockstep", "--max-time", "300"]  # a 300-s game would show: these fail at once
    t0 = time.process_time()
    assert "--result-json" in _error(capsys, [*fast, "--result-json", str(tmp_path / "no" / "r.json")])
    assert "does not exist" in _error(capsys, [*fast, "--save", str(tmp_path / "no" / "g.rrd")])
    assert "--save-map" in _error(capsys, [*fast, "--save-map", str(tmp_path / "no" / "m.yaml")])
    (tmp_path / "r.json").write_text("keep")
    assert "--force" in _error(capsys, [*fast, "--result-json", str(tmp_path / "r.json")])
    (tmp_path / "m.pursuer2.pgm").write_text("keep")
    assert "m.pursuer2.pgm" in _error(capsys, [*fast, "--save-map", str(tmp_path / "m.yaml")])
    assert "is a folder" in _error(capsys, [*fast, "--result-json", str(tmp_path)])
    assert time.process_time() - t0 < 10.0  # no game was played
    assert (tmp_path / "r.json").read_text() == "keep"


def test_unwritable_folder_is_an_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """(os.access says no: a read-only folder, as root would still write into one)"""
    monkeypatch.setattr(os, "access", lambda *_a, **_k: False)
    assert "not writable" in _error(capsys, ["--sim", "--lockstep", "--save", str(tmp_path / "g.rrd")])


def test_force_overwrites_an_existing_result(tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    out.write_text("old")
    argv = ["--sim", "--lockstep", "--max-time", "2", "--quiet", "--force", "--result-json", str(out)]
    assert main(argv) in (0, 1)
    assert out.read_text().startswith("{")


# ------------------------------------------------------------------ one-line errors, exit 2


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["--sim", "--world-only", "--cfg", "bogus/key:1"], "--cfg bogus/key:1"),
        (["--sim", "--world-only", "--cfg", "nocolon"], "--cfg"),
        (["--sim", "--world-only", "-e", "tcpx/127.0.0.1:1", "--no-multicast-scouting"], "-e/--connect"),
        (["--sim", "--world-only", "--zenoh-config", "missing.json5"], "--zenoh-config missing.json5"),
        (["--sim", "-e", "tcp/127.0.0.1:1"], "-e/--connect"),
        (["--sim", "-l", "tcp/127.0.0.1:0"], "-l/--listen"),
        (["--sim", "--lockstep", "--cfg", "mode:\"peer\""], "--lockstep"),
        (["--sim", "--seed", "-1"], "--seed"),
        (["--sim", "--pursuers", "100"], "--pursuers 100"),
        (["--sim", "--map", "missing.yaml"], "missing.yaml"),
    ],
)
def test_setup_errors_are_one_line_naming_the_flag(
    argv: list[str], named: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert named in _error(capsys, argv)


def test_tls_config_without_certificates(capsys: pytest.CaptureFixture[str]) -> None:
    """deploy's TLS peer config before `pe-agent certs` made the files: one line naming it."""
    root = Path(__file__).resolve().parents[2]
    conf = root / "deploy" / "zenoh" / "peer-tls.json5"
    text = _error(capsys, ["--sim", "--world-only", "--zenoh-config", str(conf), "--no-multicast-scouting",
                           "-l", "tls/127.0.0.1:0"])
    assert "--zenoh-config" in text and "certificate" in text


def test_a_zenoh_table_key_zenoh_rejects(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "team.toml"
    cfg.write_text('[zenoh]\n"bogus/key" = 1\n')
    assert "[zenoh] bogus/key" in _error(capsys, ["--sim", "--world-only", "--config", str(cfg)])


# ------------------------------------------------------------------ viewers


def test_missing_viewer_is_one_warning_and_the_game_goes_on(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture, capsys: pytest.CaptureFixture[str]
) -> None:
    import agent.viz.rerun_viz as rv

    monkeypatch.setattr(rv, "viewer_executable", lambda: None)
    with caplog.at_level(logging.WARNING):
        assert main(["--sim", "--lockstep", "--max-time", "2", "--spawn"]) in (0, 1)
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and "no Rerun viewer found" in warnings[0].getMessage()
    assert "not captured" in capsys.readouterr().out  # the summary


def test_connect_viewer_with_nothing_listening(
    caplog: pytest.LogCaptureFixture, capsys: pytest.CaptureFixture[str]
) -> None:
    url = f"rerun+http://127.0.0.1:{_free_port()}/proxy"
    with caplog.at_level(logging.WARNING):
        assert main(["--sim", "--lockstep", "--max-time", "2", "--connect-viewer", url]) in (0, 1)
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and url in warnings[0]
    assert "explored" in capsys.readouterr().out


def test_viewer_is_found_beside_the_interpreter(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """--spawn without the venv activated: the viewer in the interpreter's bin is used."""
    from agent.viz import sink

    viewer = tmp_path / "rerun"
    viewer.write_text("#!/bin/sh\n")
    viewer.chmod(0o755)
    monkeypatch.setattr(sink.sys, "executable", str(tmp_path / "python"))
    monkeypatch.setenv("PATH", "/nonexistent")
    assert sink.viewer_executable() == str(viewer)


# ------------------------------------------------------------------ the recording's parts


def test_parts_merge_only_from_the_private_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Without a 'rerun' program the parts move next to --save, never touching the user's files."""
    parts = tmp_path / "scratch" / "parts"
    parts.mkdir(parents=True)
    (parts / "game.world.rrd").write_bytes(b"w")
    user = tmp_path / "out"
    user.mkdir()
    (user / "game.old.rrd").write_bytes(b"old")
    monkeypatch.setattr(launcher, "viewer_executable", lambda: None)
    assert not launcher._merge_parts(parts, user / "game.rrd")
    assert (user / "game.old.rrd").read_bytes() == b"old"
    assert (user / "game.parts" / "game.world.rrd").read_bytes() == b"w"


def _wait_for(proc: subprocess.Popen[str], text: str, timeout_s: float) -> str:
    """Read the process's stderr until ``text`` appears (returns what was read)."""
    assert proc.stderr is not None
    seen = ""
    deadline = time.monotonic() + timeout_s
    while text not in seen and time.monotonic() < deadline:
        if select.select([proc.stderr], [], [], 0.5)[0]:
            line = proc.stderr.readline()
            if not line and proc.poll() is not None:
                break
            seen += line
    assert text in seen, seen
    return seen


@pytest.mark.slow
def test_multiprocess_save_keeps_other_files_and_sigint_merges(tmp_path: Path) -> None:
    """--save in a multi-process game: interrupted by SIGINT (by PID), the parts are still merged
    into the one file; a user's game.old.rrd beside it is left alone; no part is left behind."""
    (tmp_path / "game.old.rrd").write_bytes(b"old")
    rrd = tmp_path / "game.rrd"
    proc = subprocess.Popen([*CLI, "--sim", "--speed", "2", "--max-time", "120", "--save", str(rrd)],
                            stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=ENV)
    try:
        _wait_for(proc, "t=", 120.0)  # the game is on
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 2
    assert f"Rerun recording saved to {rrd}" in err, err
    assert rrd.stat().st_size > 1000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["game.old.rrd", "game.rrd"]
    assert (tmp_path / "game.old.rrd").read_bytes() == b"old"


@pytest.mark.slow
def test_serve_keeps_serving_until_ctrl_c() -> None:
    proc = subprocess.Popen([*CLI, "--sim", "--lockstep", "--max-time", "2", "--serve"],
                            stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=ENV)
    try:
        _wait_for(proc, "until Ctrl-C", 60.0)
        time.sleep(1.0)
        assert proc.poll() is None  # still serving after the game
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode in (0, 1) and "explored" in out


# ------------------------------------------------------------------ processes that wait


@pytest.mark.slow
def test_agent_without_a_world_says_what_it_waits_for() -> None:
    port = _free_port()
    proc = subprocess.Popen(
        [*CLI, "--sim", "--role", "pursuer", "--id", "1", "--game", "nobody", "--no-multicast-scouting",
         "--connect", f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0"],
        stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=ENV,
    )
    try:
        t0 = time.monotonic()
        seen = _wait_for(proc, "waiting for the world of game nobody", 60.0)
        _wait_for(proc, "waiting for the world", 15.0)  # and keeps saying so
        assert time.monotonic() - t0 < 60.0 and "Traceback" not in seen
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)


@pytest.mark.slow
def test_world_only_says_who_it_waits_for() -> None:
    proc = subprocess.Popen(
        [*CLI, "--sim", "--world-only", "--game", "alone", "--no-multicast-scouting", "--listen",
         "tcp/127.0.0.1:0"],
        stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=ENV,
    )
    try:
        seen = _wait_for(proc, "still waiting for", 60.0)
        assert "waiting for evader/0, pursuer/1, pursuer/2" in seen
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)
