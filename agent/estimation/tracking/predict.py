"""Constant-velocity prediction (continuous white-noise acceleration), to an explicit time.

x = (x, y, vx, vy); over dt the transition is F = [[I, dt I], [0, I]] and the process noise
Q = σ_a² [[dt³/3 I, dt²/2 I], [dt²/2 I, dt I]] (Bar-Shalom's continuous white-noise
acceleration model). The discretisation composes exactly (predicting to t1 then t2 equals
predicting to t2), so a track can be carried to each sensor's stamp and to the agent's tick
without the noise depending on how the interval was split. No clock is read: the caller says
when.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from agent.estimation.tracking.tracks import Track, TrackerConfig


def predict_arrays(
    means: NDArray[np.float64], covs: NDArray[np.float64], dt_s: NDArray[np.float64], accel_sigma_mps2: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Stacked means (n, 4) and covariances (n, 4, 4) predicted by ``dt_s`` (n,) seconds each
    (non-negative; 0 leaves a track as it is). New arrays are returned."""
    dt = np.asarray(dt_s, dtype=np.float64)
    out_m = means.copy()
    out_m[:, :2] += dt[:, None] * means[:, 2:]
    # F P F^T by blocks: P = [[A, B], [B^T, C]] -> A + dt(B + B^T) + dt² C, B + dt C, C
    a, b, c = covs[:, :2, :2], covs[:, :2, 2:], covs[:, 2:, 2:]
    d1, d2 = dt[:, None, None], (dt * dt)[:, None, None]
    out_p = np.empty_like(covs)
    out_p[:, :2, :2] = a + d1 * (b + np.swapaxes(b, 1, 2)) + d2 * c
    out_p[:, :2, 2:] = b + d1 * c
    out_p[:, 2:, :2] = np.swapaxes(out_p[:, :2, 2:], 1, 2)
    out_p[:, 2:, 2:] = c
    q = accel_sigma_mps2**2
    eye = np.eye(2)
    out_p[:, :2, :2] += (q * dt**3 / 3.0)[:, None, None] * eye
    cross = (q * dt**2 / 2.0)[:, None, None] * eye
    out_p[:, :2, 2:] += cross
    out_p[:, 2:, :2] += cross
    out_p[:, 2:, 2:] += (q * dt)[:, None, None] * eye
    return out_m, out_p


def predict(track: Track, to_s: float, cfg: TrackerConfig) -> Track:
    """``track`` carried to ``to_s`` (a time before its stamp leaves it unchanged: a filter
    does not run backwards)."""
    dt = to_s - track.stamp_s
    if dt <= 0.0:
        return track
    m, p = predict_arrays(track.mean_array()[None], track.covariance_array()[None], np.array([dt]),
                          cfg.accel_sigma_mps2)
    return replace(track, mean=_vec4(m[0]), covariance=tuple(p[0].ravel().tolist()), stamp_s=to_s)


def _vec4(a: NDArray[np.float64]) -> tuple[float, float, float, float]:
    x, y, vx, vy = a.tolist()
    return x, y, vx, vy
