"""Unknown start poses end to end: pursuers in their own frames link them and capture."""

from __future__ import annotations

import math

import pytest

from agent.config import ConfigError, load_config
from agent.types import Role
from sim_agent.run.lockstep import LockstepGame


@pytest.mark.slow  # ~15 s of CPU: SLAM, the camera and the tracker
@pytest.mark.parametrize("sources", ["map+rendezvous", "map"])
def test_pursuers_without_each_others_start_link_their_frames_and_capture(sources: str) -> None:
    """Lock-step, SLAM, corridor seed 1: each pursuer starts at the origin of its own frame; the
    frames are linked (by rendezvous or map registration; by the map alone with
    ``frame_sources = map``) within 0.2 m and 3 degrees of the truth, teammates' states arrive
    in the receiver's frame, and the team captures without touching."""
    cfg = load_config(
        None, sim={"seed": 1}, game={"unknown_starts": True, "frame_sources": sources, "max_time_s": 120.0}
    )
    game = LockstepGame(cfg, localization="slam")
    pursuers = {rid: r for rid, r in game.runners.items() if rid.role is Role.PURSUER}
    for rid, r in pursuers.items():
        assert r.state.frames.mine == rid and r.state.ctx.start_pose.x_m == 0.0
        assert r.state.ctx.config.game.area_m is None  # the building's outline is in a frame it cannot place
    result = game.run()
    assert result.captured and result.unknown_starts
    assert result.robot_robot_collisions == 0
    for rid in pursuers:
        assert result.merge_time_s[str(rid)] is not None
        assert result.merge_error_m[str(rid)] <= 0.2
        assert result.merge_error_deg[str(rid)] <= 3.0
    # a teammate's last state, as pursuer 1 holds it, is in pursuer 1's frame: where the truth says
    p1, p2 = sorted(pursuers)
    st = pursuers[p1].state
    if p2 in st.peers.states:
        true = game.starts[p1].inverse().compose(game.world.robots[p2].pose)
        heard = st.peers.states[p2].pose
        assert math.hypot(heard.x_m - true.x_m, heard.y_m - true.y_m) < 0.6  # link, SLAM and a tick


def test_unknown_starts_refuse_a_prior_map_and_the_omniscient_evader() -> None:
    with pytest.raises(ConfigError, match="blank maps"):
        load_config(None, game={"unknown_starts": True, "prior_map": "corridor"})
    with pytest.raises(ConfigError, match="own laser"):
        load_config(None, game={"unknown_starts": True, "evader_policy": "smart"})
    with pytest.raises(ConfigError, match="frame_sources"):
        load_config(None, game={"frame_sources": "telepathy"})
