"""Lock-step games: determinism and a full game that ends in capture."""

from __future__ import annotations

import json
from dataclasses import asdict

import pytest

from agent.config import load_config
from sim_agent.run.lockstep import LockstepGame


def play(seed: int, max_time: float = 300.0) -> dict[str, object]:
    cfg = load_config(None, sim={"seed": seed}, game={"max_time_s": max_time})
    return asdict(LockstepGame(cfg).run())


@pytest.mark.slow  # a whole game: over 5 s
def test_same_seed_same_game_bit_for_bit() -> None:
    """Two runs with one seed give identical result JSON; another seed gives another game."""
    a, b = play(7, 60.0), play(7, 60.0)
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    c = play(8, 60.0)
    assert c["path_length_m"] != a["path_length_m"]


def test_default_game_ends_in_capture_without_collisions() -> None:
    """The default scenario (2 pursuers, corridor map) is captured within the time limit."""
    r = play(1)
    assert r["captured"] is True and r["reason"] == "capture"
    assert r["captured_by"] in ("pursuer/1", "pursuer/2")
    assert r["true_distance_m"] is not None and r["true_distance_m"] < 0.9
    assert r["robot_robot_collisions"] == 0 and r["robot_wall_collisions"] == 0
    for key in ("capture_time_s", "sim_time_s", "min_pursuer_separation_m", "path_length_m", "seed", "map",
                "version"):
        assert key in r
