"""The agent core: ``step(state, inputs, now) -> (state, outputs)``.

Deterministic and free of I/O: no sockets, files, clocks, threads or global randomness.
Randomness (the random evader's destinations) comes from generators seeded by (seed, tick),
so the same inputs give the same outputs on a robot, in multi-process simulation and in
lock-step.

One tick, by stage:

1. **perceive** (:mod:`agent.core.perceive`): camera frames through the marker detector with
   the tick's laser scan;
2. **fold** (:mod:`agent.core.fold`): the pose (SLAM on odometry and laser by default, with
   the returns of known robots masked, else odometry or ground truth), the own map (SLAM's,
   or the scans at that pose), peers and their shared maps, on a blank map the planning graph
   and belief cells rebuilt from the team map (:mod:`agent.core.mapping`; with unknown start
   poses, teammates' frames found first by map registration, :mod:`agent.core.merge`, and
   their messages transformed on receipt), the way ahead,
   the JPDAF tracks of moving bodies (laser clusters and marker sightings,
   :mod:`agent.core.track`) and the evader estimate from the evader's track, detections into
   reports and the evader belief, the game's end; with several evaders (``game.evaders``) each
   evader's marker, reports, tracks, estimate and belief apart (:mod:`agent.core.evaders`);
3. **decide** (:mod:`agent.core.decide`): capture, the pursuit policy of ``game.policy`` on
   the belief or the evasion policy of ``game.evader_policy``, or stop; driving there is
   :mod:`agent.navigation.move` (Move To Destination, limit cycles, give-way);
4. **gate** (:func:`agent.navigation.safety.gate`): the command through the safety rules;
5. **share and show**: the robot's state (and SLAM map) for the team, viz items
   (:mod:`agent.core.viz`).

Decentralised: every pursuer folds the same camera frames (its own one tick late, with its
teammates' that arrive then, so in lock-step all beliefs are identical) and decides the team's
targets from the poses the team published, then takes its own.
"""

from __future__ import annotations

from dataclasses import replace

from agent.coordination import team_frames
from agent.core import decide, evaders, fold, merge, perceive, track, viz
from agent.core.state import AgentState, Inputs, Outputs
from agent.estimation import map_merge
from agent.navigation import move, safety
from agent.protocol.messages import Message, RobotState
from agent.types import LogLevel, Phase, Role


def step(state: AgentState, inputs: Inputs, now: float) -> tuple[AgentState, Outputs]:
    """Advance the agent by one tick at time ``now`` (s, the agent's clock)."""
    before = state
    ctx = state.ctx
    log: fold.Log = []
    publish: list[Message] = []
    before_map = state.own_map  # the map as it was before this tick's scan: it explains static returns
    state = fold.fold_pose(state, inputs.odometry, inputs.scans)
    state = fold.fold_map(state, inputs.scans)
    messages, hunt_reports = evaders.split_reports(state, inputs.messages)  # several evaders: theirs apart
    state, frames = fold.fold_messages(state, messages, now, log)
    state = fold.fold_lost(state, inputs.peers_lost, log)
    state, links = merge.fold_frames(state, now, log)
    publish.extend(links)
    old_world = state.world
    state = fold.fold_known(state, now)
    if state.hunts:
        state = evaders.carry(state, old_world)
    state = fold.fold_scans(state, inputs.scans)
    detections = inputs.detections
    if inputs.frames:
        detections = (*detections, *perceive.detect(inputs.frames, state.scan, ctx.perception))
    if state.captured:  # several evaders: a captured one seen again was not captured
        state = evaders.revive(state, inputs.messages, detections, log)
    first = evaders.of_evader(detections, 0) if state.hunts else detections  # evader/0's marker only
    state = track.fold_tracks(state, before_map, inputs.scans, first, now)
    if inputs.scans:
        state = merge.fold_rendezvous(state, log)
    state, reports = fold.fold_detections(state, first)
    publish.extend(reports)
    state = fold.fold_belief(state, frames, reports)
    if state.hunts:  # evader/1 on, each through the same stages on its own marker and reports
        state, more = evaders.fold_others(state, before_map, inputs.scans, detections, hunt_reports, now, log)
        publish.extend(more)
    log.extend((LogLevel.WARN, f"driver fault: {fault}") for fault in inputs.faults)
    peers = fold.fresh_peers(state.peers, now, ctx.team.peer_stale_s, log)
    state = replace(state, tick=state.tick + 1, peers=peers)

    if state.pose is None:
        return state, Outputs((0.0, 0.0), tuple(publish), log=tuple(log))

    if state.game_over is None:
        over = decide.check_capture(state, now)
        if over is not None:
            publish.append(over)
            log.append((LogLevel.INFO, f"capture announced: {over.captured_by} at d={over.distance_m:.2f} m"))
            state = evaders.announce(state, over, log)

    if state.game_over is not None:
        state = replace(state, phase=Phase.STOPPED, nav=move.stopped(state.nav))
        v, w = 0.0, 0.0
    elif ctx.me.role is Role.PURSUER:
        state, (v, w) = decide.pursuer(state, now)
    else:
        state, (v, w) = decide.evader(state, now)

    if state.game_over is None:
        assert state.pose is not None
        avoiding = state.nav.avoidance.obstacle if state.nav.avoidance is not None else None
        v, w = safety.gate(
            v,
            w,
            pose=state.pose,
            me=ctx.me,
            peers=list(state.peers.fresh),
            front_clearance_m=state.around.front_clearance_m,
            limits=ctx.config.robot,
            faults=bool(inputs.faults),
            avoiding=avoiding,
        )
    state = replace(state, v_mps=v, w_radps=w, camera_pan_rad=decide.camera_pan(state, now))
    own = _own_state(state, now)
    state = replace(state, published=own)
    publish.append(own)
    if fold.map_due(state, now):
        assert state.own_map is not None
        publish.append(map_merge.to_update(state.own_map, ctx.me, now))
        state = replace(state, map_sent_s=now)
    if not state.frames.known:  # unknown starts: every pose, report and map says whose frame it is in
        publish = [team_frames.tag(m, state.frames.mine) for m in publish]
    return state, Outputs((v, w), tuple(publish), state.camera_pan_rad, viz.items(state, before), tuple(log))


def _own_state(state: AgentState, now: float) -> RobotState:
    assert state.pose is not None
    nav = state.nav
    avoiding = nav.avoidance.obstacle if nav.avoidance is not None else None
    if avoiding is not None and avoiding.role is Role.OBJECT:
        avoiding = None  # a tracked body is this robot's own business: the protocol names robots only
    return RobotState(
        state.ctx.me, now, state.pose, state.v_mps, state.w_radps, state.phase.value, nav.goal, avoiding
    )
