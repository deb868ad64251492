"""Rerun recordings: a lock-step game and a multi-process game saved to .rrd files."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from agent.cli import main

RERUN = Path(sys.executable).with_name("rerun")


def verify(path: Path) -> None:
    assert path.is_file() and path.stat().st_size > 1000
    if not RERUN.exists() and shutil.which("rerun") is None:
        pytest.skip("the rerun CLI is not installed next to this Python")
    exe = str(RERUN) if RERUN.exists() else "rerun"
    out = subprocess.run([exe, "rrd", "print", str(path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    for entity in ("/world/map", "/world/truth/robots", "/world/agents/pursuer1", "/world/agents/evader0"):
        assert entity in out.stdout, f"{entity} missing from the recording"


@pytest.mark.timeout(120)
def test_lockstep_game_saves_a_recording(tmp_path: Path) -> None:
    """--save in lock-step writes one readable .rrd with the world and the agents."""
    rrd = tmp_path / "game.rrd"
    assert main(["--sim", "--lockstep", "--max-time", "10", "--save", str(rrd)]) in (0, 1)
    verify(rrd)


@pytest.mark.timeout(180)
def test_multiprocess_game_merges_every_process_into_one_recording(tmp_path: Path) -> None:
    """Each process saves its part with the game's recording id; the launcher merges them
    (the world's and the agents' entities end up in one file)."""
    rrd = tmp_path / "team.rrd"
    proc = subprocess.run(
        [sys.executable, "-m", "agent.cli", "--sim", "--speed", "4", "--max-time", "8", "--save", str(rrd)],
        capture_output=True, text=True, timeout=170, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert proc.returncode in (0, 1), proc.stderr[-2000:]
    verify(rrd)
    assert not list(tmp_path.glob("team.*.rrd")), "the parts should have been merged away"
