"""Visualization items the core emits; adapters (Rerun, none) draw them.

Pure data so the core stays free of I/O; entity paths follow ``world/...`` for things in the
team frame and ``events`` for the text log.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class VizPoints:
    path: str
    positions: tuple[tuple[float, float], ...]
    radius_m: float
    color: tuple[int, int, int]
    labels: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class VizLines:
    path: str
    strips: tuple[tuple[tuple[float, float], ...], ...]
    color: tuple[int, int, int]
    width_m: float = 0.03


@dataclass(frozen=True, slots=True)
class VizText:
    path: str
    text: str
    level: str = "INFO"


@dataclass(frozen=True, slots=True)
class VizScalar:
    path: str
    value: float


VizItem = VizPoints | VizLines | VizText | VizScalar
