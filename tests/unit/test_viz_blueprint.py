"""The viewer's layout, layers, labels, events log, camera images and the terminal's progress."""

from __future__ import annotations

import fcntl
import io
import logging
import os
import select
import struct
import termios
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import rerun.blueprint as rrb

from agent.config import Config
from agent.core.state import AgentState, Outputs, Peers, build_context, initial_state
from agent.protocol.messages import GameOver
from agent.runtime import AgentRunner
from agent.types import LogLevel, Phase, Pose2, RobotId, Role
from agent.viz import game_events
from agent.viz.blueprint import LAYERS, blueprint
from agent.viz.events import GameEvent, VizGrid, VizPoints, event
from agent.viz.rerun_viz import _labels, grid_rgba, layer_path
from agent.viz.terminal import LEGEND, ProgressPrinter, progress_line

P1, P2, E0 = RobotId(Role.PURSUER, 1), RobotId(Role.PURSUER, 2), RobotId(Role.EVADER, 0)


def _views(c: object) -> list[rrb.View]:
    if isinstance(c, rrb.View):
        return [c]
    return [v for part in getattr(c, "contents", []) for v in _views(part)]


def test_world_view_is_large_with_layers_hidden_and_side_panes() -> None:
    bp = blueprint([P1, P2, E0], cameras=True)
    root = bp.root_container
    assert isinstance(root, rrb.Horizontal)
    views = _views(root)
    names = [v.name for v in views]
    assert names[0] == "world" and "events" in names and "health" in names
    assert {"camera pursuer/1", "camera pursuer/2"} <= set(names)
    world = views[0]
    assert LAYERS in world.visualizer_overrides  # belief and SLAM layers: off in the world view
    belief = next(v for v in views if v.name.startswith("belief"))
    assert any("world/layers/belief" in c for c in belief.contents)


def test_no_camera_panes_without_a_camera_detector() -> None:
    names = [v.name for v in _views(blueprint([P1, E0], cameras=False).root_container)]
    assert not any(n.startswith("camera") for n in names)


def test_grids_become_layers_the_layout_can_hide() -> None:
    assert layer_path("world/agents/pursuer1/belief") == "world/layers/belief/pursuer1"
    assert layer_path("world/agents/pursuer2/team_map") == "world/layers/team_map/pursuer2"
    assert layer_path("world/map") == "world/map"


def test_belief_colormap_is_viridis_and_more_opaque_where_likely() -> None:
    g = VizGrid("b", bytes([0, 128, 255]), 3, 1, 0.5, 0.0, 0.0)
    rgba = grid_rgba(g)[0]
    assert tuple(rgba[0, :3]) == (68, 1, 84) and tuple(rgba[2, :3]) == (253, 231, 37)
    assert rgba[0, 3] == 0 < rgba[1, 3] < rgba[2, 3]  # where it is unlikely, the floor plan shows
    occ = grid_rgba(VizGrid("m", bytes([0, 128, 255]), 3, 1, 0.5, 0.0, 0.0, style="occupancy"))[0]
    assert list(occ[:, 3]) == [255, 0, 255]  # unknown cells transparent


def test_only_the_robots_own_labels_show() -> None:
    role = VizPoints("world/agents/pursuer1/role", ((0.0, 0.0),), 0.05, (255, 255, 255), ("chase",))
    assert _labels(role) == (["pursuer1 chase"], True)
    targets = VizPoints("world/agents/pursuer1/targets", ((0.0, 0.0),), 0.1, (0, 0, 0), ("pursuer/1 x",))
    assert _labels(targets) == (["pursuer/1 x"], False)


def _state(me: RobotId = P1) -> AgentState:
    config = Config()
    return initial_state(build_context(me, config, None, Pose2(1.0, 1.0, 0.0)))


def test_events_of_a_sighting_a_loss_and_a_capture() -> None:
    s0 = _state()
    s1 = replace(s0, phase=Phase.PURSUE)
    (sighting,) = game_events.transitions(s0, s1)
    assert sighting.path == "events/sighting" and "pursuer/1" in sighting.text
    (lost,) = game_events.transitions(s1, s0)
    assert lost.path == "events/evader_lost" and lost.level == "WARN"
    over = GameOver(P2, 3.0, "capture", captured_by=P2, distance_m=0.4)
    (cap,) = game_events.transitions(s0, replace(s0, game_over=over))
    assert cap.path == "events/capture" and "pursuer/2" in cap.text and "0.40" in cap.text
    assert game_events.transitions(s0, s0) == ()


def test_events_of_peers_lost_found_and_back() -> None:
    s0 = _state()
    heard = replace(s0, peers=Peers(states={P2: object()}))  # type: ignore[dict-item]
    (found,) = game_events.transitions(s0, heard)
    assert found.path == "events/peer_found" and "hears pursuer/2" in found.text
    lost = replace(heard, peers=replace(heard.peers, lost=frozenset({P2})))
    (gone,) = game_events.transitions(heard, lost)
    assert gone.path == "events/peer_lost"
    (back,) = game_events.transitions(lost, heard)
    assert back.path == "events/peer_found" and "back" in back.text


def test_map_merge_has_a_kind_for_the_log() -> None:
    row = event(GameEvent.MAP_MERGE, "pursuer/1", "merged pursuer/2's map")
    assert row.path == "events/map_merge" and row.text.startswith("pursuer/1: ") and row.level == "INFO"


def test_camera_images_are_downscaled_rgb() -> None:
    bgr = np.zeros((480, 640, 3), np.uint8)
    bgr[..., 0] = 255  # blue in OpenCV's order
    img = game_events.camera_image("cameras/pursuer1/image", bgr)
    assert (img.width, img.height) == (game_events.CAMERA_WIDTH_PX, 120)
    px = np.frombuffer(img.pixels, np.uint8).reshape(img.height, img.width, 3)
    assert tuple(px[0, 0]) == (0, 0, 255)


def test_driver_faults_are_one_line_per_change(caplog: pytest.LogCaptureFixture) -> None:
    """85 ticks of 'laser: initialising' are one warning; clearing it is one info line."""
    runner = AgentRunner.__new__(AgentRunner)
    runner.state = _state()
    runner._faults = ()
    caplog.set_level(logging.INFO, logger="agent.runtime")
    out = Outputs((0.0, 0.0), log=((LogLevel.WARN, "driver fault: laser: initialising"),))
    shown = [runner._log(out, ("laser: initialising",)) for _ in range(85)]
    runner._log(Outputs((0.0, 0.0)), ())
    lines = [r.getMessage() for r in caplog.records]
    assert lines == ["pursuer/1: driver fault: laser: initialising",
                     "pursuer/1: driver faults cleared: laser: initialising"]
    assert sum(len(s) for s in shown) == 1 and shown[0][0].path == "events/fault"


def test_progress_lines_when_not_a_terminal() -> None:
    out = io.StringIO()
    p = ProgressPrinter(out=out, every_s=10.0)
    for t in range(25):
        p.show(float(t), progress_line(float(t), {"pursuer/1": "search"}, {"pursuer/1": 4.0}))
    p.done()
    lines = out.getvalue().splitlines()
    assert lines[:2] == LEGEND.splitlines()
    assert [ln.split("|")[0].strip() for ln in lines[2:]] == ["t=   0.0 s", "t=  10.0 s", "t=  20.0 s"]
    assert "d=4.0m" in lines[2]
    quiet = io.StringIO()
    ProgressPrinter(quiet=True, out=quiet).show(1.0, "x")
    assert quiet.getvalue() == ""


def test_progress_fits_the_terminal_and_updates_in_place() -> None:
    """On an 80-column terminal no line is wider than 80 columns and updates use carriage
    returns (no scrolling); the legend fits as well."""
    pytest.importorskip("tqdm")
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 80, 0, 0))
    with os.fdopen(slave, "w") as tty:
        p = ProgressPrinter(out=tty)
        phases = {f"pursuer/{i}": "search" for i in range(1, 6)}
        dist = {f"pursuer/{i}": 12.5 for i in range(1, 6)}
        for t in range(3):
            p.show(float(t), progress_line(float(t), phases, dist, 0.4))
        p.done()
    chunks = []
    while select.select([master], [], [], 0.2)[0]:
        try:
            chunks.append(os.read(master, 65536))
        except OSError:  # the slave side is closed: all read
            break
    os.close(master)
    data = b"".join(chunks).decode()
    rows = [seg for line in data.split("\n") for seg in line.split("\r")]
    assert max(len(r) for r in rows) <= 80
    assert data.count("\r") >= 3 and "t=   2.0 s" in data
    assert all(len(ln) <= 80 for ln in LEGEND.splitlines())


def test_runner_shows_the_events_of_its_change_of_state() -> None:
    """Beyond the core's items the runner shows the events of the tick's change of state."""
    runner = AgentRunner.__new__(AgentRunner)
    runner.viz = SimpleNamespace()  # not NullViz: _shown is used
    runner.state = replace(_state(), phase=Phase.PURSUE)
    runner._camera_shown_s = -1e9
    inputs = SimpleNamespace(frames=())
    shown = runner._shown(_state(), inputs, 1.0)  # type: ignore[arg-type]
    assert [s.path for s in shown] == ["events/sighting"]
