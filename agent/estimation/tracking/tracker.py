"""The tracker's one entry point: a tick's laser and camera scans folded into the tracks.

``step`` is pure and deterministic (no clock, no randomness): per tick, each sensor that
delivered a scan gives its measurements and its view (what it could have seen,
:mod:`.views`); a sensor without a scan this tick gives ``None`` and no measurements. The
scans are processed one sensor at a time in stamp order (their detection probabilities and
fields of view differ): tracks predicted to the scan's stamp, JPDA-updated
(:mod:`.update`) with per-track P_D (0 where the track could not be seen), their hit and miss
records and evader evidence updated, unexplained measurements started as tentative tracks
(:mod:`.manage`). Then every track is predicted to ``now_s``, dead ones are dropped and the
evader is chosen. A scan's stamp is its view's (a stamp after ``now_s`` is taken as
``now_s``; one before a track's stamp updates it at its own stamp: the filter does not run
backwards).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from agent.estimation.tracking.manage import choose_evader, initiate, marker_evidence, prune, record
from agent.estimation.tracking.predict import predict_arrays
from agent.estimation.tracking.tracks import Measurement, MeasurementKind, Track, TrackerConfig, Tracks
from agent.estimation.tracking.update import jpda_update
from agent.estimation.tracking.views import CameraView, LaserView

DEFAULT_CONFIG = TrackerConfig()


def step(
    tracks: Tracks,
    now_s: float,
    laser: Sequence[Measurement],
    laser_view: LaserView | None,
    markers: Sequence[Measurement],
    camera_view: CameraView | None,
    cfg: TrackerConfig = DEFAULT_CONFIG,
) -> Tracks:
    """The tracks after this tick's laser scan and camera frame (either may be absent: view
    None and no measurements). Markers below ``marker_min_confidence`` are ignored."""
    if (laser_view is None and laser) or (camera_view is None and markers):
        raise ValueError("measurements need the view of the scan they came from")
    scans: list[tuple[float, MeasurementKind, list[Measurement], LaserView | CameraView]] = []
    if laser_view is not None:
        scans.append((min(laser_view.stamp_s, now_s), MeasurementKind.LASER, list(laser), laser_view))
    if camera_view is not None:
        sure = [m for m in markers if m.confidence >= cfg.marker_min_confidence]
        scans.append((min(camera_view.stamp_s, now_s), MeasurementKind.MARKER, sure, camera_view))
    scans.sort(key=lambda s: (s[0], s[1] is MeasurementKind.MARKER))
    for stamp_s, kind, meas, view in scans:
        tracks = _scan(tracks, stamp_s, kind, meas, view, cfg)
    tracks = predict_to(tracks, now_s, cfg)
    tracks = prune(tracks, now_s, cfg)
    tracks = choose_evader(tracks, cfg)
    return replace(tracks, stamp_s=now_s)


def evader(tracks: Tracks) -> Track | None:
    """The evader's track, if one is confirmed as the evader."""
    return None if tracks.evader_id is None else tracks.get(tracks.evader_id)


def moving_obstacles(tracks: Tracks) -> tuple[Track, ...]:
    """The confirmed tracks other than the evader (people, robots the laser sees)."""
    return tuple(t for t in tracks.tracks if t.confirmed and t.tid != tracks.evader_id)


def predict_to(tracks: Tracks, to_s: float, cfg: TrackerConfig = DEFAULT_CONFIG) -> Tracks:
    """Every track carried to ``to_s`` (tracks already at or after it are left as they are)."""
    ts = tracks.tracks
    dt = np.array([to_s - t.stamp_s for t in ts])
    if not (dt > 0.0).any():
        return tracks
    means, covs = _stack(ts)
    dt = np.maximum(dt, 0.0)
    means, covs = predict_arrays(means, covs, dt, cfg.accel_sigma_mps2)
    out = tuple(
        _with_state(t, means[i], covs[i], to_s) if dt[i] > 0.0 else t for i, t in enumerate(ts)
    )
    return replace(tracks, tracks=out)


def _scan(
    tracks: Tracks, stamp_s: float, kind: MeasurementKind, meas: list[Measurement],
    view: LaserView | CameraView, cfg: TrackerConfig,
) -> Tracks:
    """One sensor's scan: predict, associate and update, record, initiate."""
    tracks = predict_to(tracks, stamp_s, cfg)
    ts = tracks.tracks
    means, covs = _stack(ts)
    laser = kind is MeasurementKind.LASER
    seen = visibility(view, means, covs, cfg)
    z = np.array([m.position for m in meas], dtype=np.float64).reshape(-1, 2)
    r = np.array([m.covariance for m in meas], dtype=np.float64).reshape(-1, 2, 2)
    conf = np.array([m.confidence for m in meas], dtype=np.float64)
    if laser:
        p_detect, clutter, weight = cfg.laser_p_detect, cfg.laser_clutter_per_m2, None
        p_track = p_detect * seen
    else:
        p_detect, clutter, weight = cfg.marker_p_detect, cfg.marker_clutter_per_m2, conf
        llr = np.array([t.evader_llr for t in ts])
        p_evader = np.clip(1.0 / (1.0 + np.exp(-llr)), cfg.marker_prior, 1.0)
        p_track = p_detect * p_evader * seen
    res = jpda_update(means, covs, z, r, p_track, p_detect, clutter, cfg.gate_probability,
                      cfg.max_cluster_tracks, weight)
    out: list[Track] = []
    for i, t in enumerate(ts):
        if seen[i] == 0.0:
            out.append(t)
            continue
        t = _with_state(t, res.means[i], res.covs[i], t.stamp_s)
        detected = bool(res.beta[i, 0] <= 0.5)
        can_miss = bool(seen[i] >= cfg.miss_visibility)
        t = record(t, detected, float(res.log_lr[i]), stamp_s, laser, can_miss, cfg)
        if not laser:
            t = marker_evidence(t, res.beta[i], conf, float(seen[i]), stamp_s, cfg)
        out.append(t)
    tracks = replace(tracks, tracks=tuple(out))
    origin = (view.x_m, view.y_m)
    return initiate(tracks, meas, res.explained, stamp_s, origin, cfg)


def visibility(
    view: LaserView | CameraView, means: NDArray[np.float64], covs: NDArray[np.float64], cfg: TrackerConfig
) -> NDArray[np.float64]:
    """The share (n,) of each track's position distribution the sensor could have seen: the
    mean of the visibility of five points, the mean and one σ either way along both axes of
    the position ellipse (a track whose ellipse reaches out of an occluder's shadow is partly
    visible: its P_D is scaled, not switched)."""
    n = len(means)
    if n == 0:
        return np.zeros(0)
    a, b, d = covs[:, 0, 0], covs[:, 0, 1], covs[:, 1, 1]
    half = np.sqrt(0.25 * (a - d) ** 2 + b * b)
    l1, l2 = 0.5 * (a + d) + half, np.maximum(0.5 * (a + d) - half, 0.0)  # eigenvalues, l1 >= l2
    phi = 0.5 * np.arctan2(2.0 * b, a - d)  # the major axis' direction
    c, s = np.cos(phi), np.sin(phi)
    major = np.column_stack((c, s)) * np.sqrt(l1)[:, None]
    minor = np.column_stack((-s, c)) * np.sqrt(l2)[:, None]
    offsets = np.stack((np.zeros((n, 2)), major, -major, minor, -minor), axis=1)
    pts = (means[:, None, :2] + offsets).reshape(-1, 2)
    vis = view.visible(pts, cfg.body_radius_m, cfg.occlusion_margin_m, cfg.view_edge_rad, cfg.visible_core,
                       cfg.visible_clear)
    return vis.reshape(n, 5).mean(axis=1)


def _stack(ts: tuple[Track, ...]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    n = len(ts)
    means = np.array([t.mean for t in ts], dtype=np.float64).reshape(n, 4)
    covs = np.array([t.covariance for t in ts], dtype=np.float64).reshape(n, 4, 4)
    return means, covs


def _with_state(t: Track, mean: NDArray[np.float64], cov: NDArray[np.float64], stamp_s: float) -> Track:
    x, y, vx, vy = mean.tolist()
    return replace(t, mean=(x, y, vx, vy), covariance=tuple(cov.ravel().tolist()), stamp_s=stamp_s)


__all__ = ["DEFAULT_CONFIG", "evader", "moving_obstacles", "predict_to", "step"]
