"""Map registration: the rigid transform taking one robot's map frame into another's, found from
the two occupancy grids alone and accepted only after a consistency check.

Two methods behind :func:`register`: :attr:`Method.FEATURES`, m-explore's feature matching
rebuilt with OpenCV (the baseline, :mod:`.features`), and :attr:`Method.OURS`, wall-orientation
spectrum + FFT correlation + correlative refinement (:mod:`.ours`). Both end in the same
verification (:mod:`.verify`). Pure and deterministic: no randomness (OpenCV's RANSAC is
seeded by OpenCV itself per call, so the same inputs give the same answer), no I/O.
Measured in ``docs/benchmarks/map_registration.md``.
"""

from __future__ import annotations

from agent.estimation.occupancy import LogOddsGrid
from agent.maps.registration.base import (
    Detector,
    Method,
    Registration,
    RegistrationConfig,
    Transform2,
    prepare,
    transform_error,
)
from agent.maps.registration.features import register_features
from agent.maps.registration.ours import register_ours
from agent.maps.registration.verify import Verification, usable, verify

__all__ = [
    "DEFAULT_CONFIG",
    "Detector",
    "Method",
    "Registration",
    "RegistrationConfig",
    "Transform2",
    "Verification",
    "check",
    "register",
    "transform_error",
]


DEFAULT_CONFIG = RegistrationConfig()  # frozen, so one shared default is safe


def register(a: LogOddsGrid, b: LogOddsGrid, method: Method = Method.OURS,
             config: RegistrationConfig = DEFAULT_CONFIG) -> Registration:
    """The transform taking b's frame into a's, verified; pure and deterministic."""
    pa, pb = prepare(a, config), prepare(b, config)
    for name, p in (("a", pa), ("b", pb)):
        why = usable(p, config)
        if why:
            return Registration(None, 0.0, 0, False, f"{name}: {why}")
    if method is Method.FEATURES:
        return register_features(pa, pb, config)
    return register_ours(pa, pb, config)


def check(a: LogOddsGrid, b: LogOddsGrid, t: Transform2,
          config: RegistrationConfig = DEFAULT_CONFIG) -> Verification:
    """The verification alone: is ``t`` (b -> a) consistent with both maps? (For a transform
    found otherwise, by rendezvous say.)"""
    return verify(prepare(a, config), prepare(b, config), t, config)
