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
    for entity in ("/world/map", "/world/truth/robots", "/world/agents/pursuer1", "/world/agents/evader0",
                   "/world/layers/belief/pursuer1/cells", "/world/layers/team_map/pursuer1/cells"):
        assert entity in out.stdout, f"{entity} missing from the recording"


@pytest.mark.timeout(120)
def test_lockstep_game_saves_a_recording(tmp_path: Path) -> None:
    """--save in lock-step writes one readable .rrd with the world and the agents."""
    rrd = tmp_path / "game.rrd"
    assert main(["--sim", "--lockstep", "--max-time", "10", "--save", str(rrd)]) in (0, 1)
    verify(rrd)


@pytest.mark.slow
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


def test_grid_items_become_rgba_images_that_keep_the_map_visible() -> None:
    """Belief: transparent where zero, opaque (viridis yellow) at the maximum; SLAM occupancy:
    unknown cells transparent, free white, occupied black."""
    from agent.viz.events import VizGrid
    from agent.viz.rerun_viz import grid_rgba

    heat = grid_rgba(VizGrid("b", bytes([0, 128, 255, 0]), 2, 2, 0.2, 0.0, 0.0))
    assert heat.shape == (2, 2, 4) and heat[0, 0, 3] == 0 and heat[1, 0, 3] == 255
    occ = grid_rgba(VizGrid("m", bytes([0, 128, 255, 200]), 2, 2, 0.05, 0.0, 0.0, 1.0, "occupancy"))
    assert occ[0, 0].tolist() == [255, 255, 255, 255]  # free
    assert occ[0, 1, 3] == 0  # unknown
    assert occ[1, 0].tolist() == [0, 0, 0, 255]  # occupied
