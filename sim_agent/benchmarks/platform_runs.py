"""Measured lock-step games for the platform benchmark: CPU per agent and team traffic.

A game is played as it always is (:class:`sim_agent.run.lockstep.LockstepGame`); the benchmark
only wraps each agent's ``tick`` to read the thread's CPU time around it and each agent's bus to
count the encoded bytes it publishes, by message type. Nothing here depends on the agent's
internals beyond the runner's ``tick`` and ``bus``, so the same code measures an older checkout
of the agent (``PYTHONPATH=<old clone> python sim_agent/benchmarks/platform.py``) side by side.
"""

from __future__ import annotations

import os
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agent.config import load_config
from agent.protocol import messages as wire
from agent.types import RobotId, Role
from sim_agent.run.lockstep import LockstepGame

REPO = Path(__file__).resolve().parents[2]


def shared_map(name: str) -> str:
    """A map spec: built-in names as they are, ``willow`` and the ARIA names from the shared data
    folder (``$PE_SHARED_DIR`` or ``../shared`` next to the repository)."""
    shared = Path(os.environ.get("PE_SHARED_DIR", REPO.parent / "shared")) / "data" / "maps"
    known = {
        "willow": shared / "ros" / "willow_garage" / "willow-2010-02-18-0.10.yaml",
        "AMROffice": shared / "aria" / "AMROffice.map",
        "office": shared / "aria" / "office.map",
    }
    if name in known:
        if not known[name].exists():
            raise FileNotFoundError(f"map {name!r} needs the shared data folder: {known[name]} is missing")
        return str(known[name])
    return name


class CountingBus:
    """A bus that counts the encoded size of what its agent publishes (bytes per message type)."""

    def __init__(self, inner: Any, game: str) -> None:
        self._inner, self._game = inner, game
        self.sent_bytes: dict[str, int] = defaultdict(int)
        self.sent_count: dict[str, int] = defaultdict(int)

    def publish(self, msg: wire.Message) -> None:
        kind = type(msg).__name__
        self.sent_bytes[kind] += len(wire.encode(msg, self._game))
        self.sent_count[kind] += 1
        self._inner.publish(msg)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


@dataclass
class Measured:
    """One measured game: simulated and CPU seconds, per-agent tick CPU times (s) and traffic."""

    sim_s: float
    cpu_s: float
    captured: bool
    tick_cpu_s: dict[RobotId, list[float]] = field(default_factory=dict)
    sent_bytes: dict[RobotId, dict[str, int]] = field(default_factory=dict)

    def pursuers(self) -> list[RobotId]:
        return sorted(r for r in self.tick_cpu_s if r.role is Role.PURSUER)

    def agent_cpu_ms_per_sim_s(self) -> dict[RobotId, float]:
        return {r: 1e3 * sum(t) / self.sim_s for r, t in self.tick_cpu_s.items()}

    def world_cpu_ms_per_sim_s(self) -> float:
        agents = sum(sum(t) for t in self.tick_cpu_s.values())
        return 1e3 * (self.cpu_s - agents) / self.sim_s

    def kbit_s(self, rid: RobotId, kinds: tuple[str, ...]) -> float:
        sent = self.sent_bytes.get(rid, {})
        return 8e-3 * sum(v for k, v in sent.items() if k in kinds) / self.sim_s

    def ticks_ms(self, role: Role | None = Role.PURSUER) -> Any:
        return 1e3 * np.concatenate(
            [np.asarray(t) for r, t in self.tick_cpu_s.items() if role is None or r.role is role]
            or [np.zeros(0)]
        )


MAP_KINDS = ("MapUpdate",)
"""The map messages (whole maps); whatever else is state, reports and events. A checkout that
shares maps otherwise names its map message types here."""


def play(
    seed: int,
    *,
    localization: str,
    map_spec: str = "corridor",
    pursuers: int = 2,
    max_time_s: float = 300.0,
    explore: bool = False,
    prior_map: str | None = None,
) -> Measured:
    """One lock-step game, measured; ``explore``: no evader, a game that runs the whole
    ``max_time_s`` (its target, all of the building explored, is not met that soon), for
    fixed-length scaling runs."""
    game: dict[str, Any] = {"max_time_s": max_time_s, "prior_map": prior_map, "map": map_spec}
    if explore:
        game.update(evader_policy="none", explore_target=1.0)
    cfg = load_config(None, sim={"seed": seed, "pursuers": pursuers}, game=game)
    g = LockstepGame(cfg, localization=localization)
    ticks: dict[RobotId, list[float]] = {r: [] for r in g.runners}
    buses: dict[RobotId, CountingBus] = {}
    for rid, runner in g.runners.items():
        bus = CountingBus(runner.bus, cfg.game.game_id)
        runner.bus = bus  # type: ignore[assignment]
        buses[rid] = bus
        runner.tick = _timed(runner.tick, ticks[rid])  # type: ignore[method-assign]
    c0 = time.process_time()
    result = g.run()
    cpu = time.process_time() - c0
    sent = {r: dict(b.sent_bytes) for r, b in buses.items()}
    return Measured(float(result.sim_time_s), cpu, bool(result.captured), ticks, sent)


def _timed(tick: Any, out: list[float]) -> Any:
    def timed(now: float) -> Any:
        c0 = time.thread_time()
        r = tick(now)
        out.append(time.thread_time() - c0)
        return r

    return timed


__all__ = ["MAP_KINDS", "CountingBus", "Measured", "play", "shared_map"]
