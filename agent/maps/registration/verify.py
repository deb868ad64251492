"""The acceptance test both registration methods share: is the overlap of two maps under a
candidate transform consistent?

B's occupied and free cells are warped into A's grid (nearest cell). Over the cells both maps
know, every wall cell of either map is checked against the other map: it *agrees* when the
other map has a wall within ``wall_tolerance_m``, it *conflicts* when it lands on the other
map's clearly free space (``clear_below``) farther than that from any of its walls (free space
of one map on a wall of the other: the signature of a wrong merge, of a different building and
of a symmetric alias whose overlap reaches past the symmetric part). A transform is accepted only with enough
common area, enough common walls, most of them agreeing and almost none conflicting; a wrong
merge corrupts every later plan, a late one only delays the team, so the thresholds are set for
zero false accepts first (see ``docs/benchmarks/map_registration.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from agent.maps.registration.base import Prepared, RegistrationConfig, Transform2, cell_warp


@dataclass(frozen=True, slots=True)
class Verification:
    """Consistency of one transform: the figures and the verdict."""

    score: float  # agreement * (1 - conflict), in [0, 1]
    overlap_cells: int  # cells known in both maps
    walls: int  # wall cells of either map inside the common known area
    agreement: float  # fraction of those walls meeting a wall of the other map
    conflict: float  # fraction of those walls on the other map's clear free space
    accepted: bool
    reason: str


def usable(p: Prepared, config: RegistrationConfig) -> str:
    """"" when the map can be registered at all, else why not."""
    if int(p.known.sum()) < config.min_known_cells:
        return "map too small"
    if int(p.occ.sum()) < config.min_occupied_cells:
        return "too few walls"
    return ""


def verify(a: Prepared, b: Prepared, t: Transform2, config: RegistrationConfig) -> Verification:
    """Verify ``t`` (B -> A) on the overlap of ``a`` and ``b``."""
    h, w = a.occ.shape
    m = cell_warp(a, b, t)
    bo = cv2.warpAffine(b.occ.view(np.uint8), m, (w, h), flags=cv2.INTER_NEAREST,
                        borderValue=0).astype(bool)
    bf = cv2.warpAffine(b.free.view(np.uint8), m, (w, h), flags=cv2.INTER_NEAREST,
                        borderValue=0).astype(bool)
    bc = cv2.warpAffine(b.clear.view(np.uint8), m, (w, h), flags=cv2.INTER_NEAREST,
                        borderValue=0).astype(bool)
    known_a, known_b = a.known, bo | bf
    overlap = int(np.count_nonzero(known_a & known_b))
    if overlap < config.min_overlap_cells:
        return Verification(0.0, overlap, 0, 0.0, 0.0, False, "too little overlap")
    tol = config.wall_tolerance_m
    bo_in = bo & known_a
    b_near = a.wall_dist_m <= tol
    b_agree = int(np.count_nonzero(bo_in & b_near))
    b_conflict = int(np.count_nonzero(bo_in & a.clear & ~b_near))
    ao_in = a.occ & known_b
    if bo.any():
        dist_b = cv2.distanceTransform((~bo).view(np.uint8), cv2.DIST_L2, 5) * a.resolution_m
    else:
        dist_b = np.full(bo.shape, np.inf, dtype=np.float32)
    a_near = dist_b <= tol
    a_agree = int(np.count_nonzero(ao_in & a_near))
    a_conflict = int(np.count_nonzero(ao_in & bc & ~a_near))
    walls = int(np.count_nonzero(bo_in)) + int(np.count_nonzero(ao_in))
    if walls < max(1, config.min_overlap_walls):
        return Verification(0.0, overlap, walls, 0.0, 0.0, False, "too few walls in the overlap")
    agreement = (a_agree + b_agree) / walls
    conflict = (a_conflict + b_conflict) / walls
    score = agreement * (1.0 - conflict)
    if conflict > config.max_conflict:
        reason = "inconsistent"
    elif agreement < config.min_wall_agreement:
        reason = "walls disagree"
    else:
        reason = "accepted"
    return Verification(score, overlap, walls, agreement, conflict, reason == "accepted", reason)
