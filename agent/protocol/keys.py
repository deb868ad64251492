"""Every Zenoh key expression the team uses is built here.

Layout: ``pe/<game>/<role>/<id>/<topic>`` for per-robot streams, ``pe/<game>/events`` for
game-wide events and ``pe/<game>/alive/<role>/<id>`` for liveliness tokens. High-variance
parts come last, so ``pe/<game>/*/*/state`` selects every robot's state.
"""

from __future__ import annotations

from agent.types import RobotId

ROOT = "pe"


def robot_topic(game: str, robot: RobotId, topic: str) -> str:
    return f"{ROOT}/{game}/{robot.role.value}/{robot.number}/{topic}"


def all_robots_topic(game: str, topic: str) -> str:
    return f"{ROOT}/{game}/*/*/{topic}"


def events(game: str) -> str:
    return f"{ROOT}/{game}/events"


def alive(game: str, robot: RobotId) -> str:
    return f"{ROOT}/{game}/alive/{robot.role.value}/{robot.number}"


def alive_all(game: str) -> str:
    return f"{ROOT}/{game}/alive/*/*"


def robot_from_key(key: str) -> RobotId | None:
    """The robot named in a per-robot or liveliness key, or None if the key has no robot."""
    parts = key.split("/")
    for i in range(len(parts) - 1):
        if parts[i] in ("pursuer", "evader") and parts[i + 1].isdigit():
            return RobotId.parse(f"{parts[i]}/{parts[i + 1]}")
    return None


def sim_topic(game: str, robot: RobotId, topic: str) -> str:
    """Simulation-only link between the world process and one robot's simulated drivers."""
    return f"{ROOT}/{game}/sim/{robot.role.value}/{robot.number}/{topic}"


def sim_status(game: str) -> str:
    return f"{ROOT}/{game}/sim/status"
