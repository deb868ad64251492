"""The JPDA tracker (agent.estimation.tracking): prediction, the per-track-P_D update, and
whole scenes ray-cast at 5 Hz through the moving-object extraction: crossing walkers keep
their identities, the evader is kept through an occlusion, a new object's velocity converges,
a marker-coloured shirt never becomes the evader, clutter does not make confirmed tracks."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest
from numpy.typing import NDArray

from agent.estimation.tracking import tracker
from agent.estimation.tracking.moving import moving_objects, static_from_grid
from agent.estimation.tracking.predict import predict, predict_arrays
from agent.estimation.tracking.tracks import (
    Measurement,
    MeasurementKind,
    Track,
    TrackerConfig,
    Tracks,
    TrackStatus,
)
from agent.estimation.tracking.update import jpda_update
from agent.estimation.tracking.views import CameraView, LaserView, laser_view
from agent.maps.grid import OCCUPIED, OccupancyGrid, rasterize_segments
from agent.types import BeamFlag, LaserScan, Pose2
from tests.worlds import raycast_discs

CFG = TrackerConfig()
DT = 0.2  # a SICK scan every 0.2 s
HALL = np.array([[-1, -5, 9, -5], [9, -5, 9, 5], [9, 5, -1, 5], [-1, 5, -1, -5]], dtype=float)
ROBOT = (0.0, 0.0, 0.0)
Path = Callable[[float], tuple[float, float]]


def line(start: tuple[float, float], velocity: tuple[float, float]) -> Path:
    return lambda t: (start[0] + velocity[0] * t, start[1] + velocity[1] * t)


def hall_map(res: float = 0.05) -> OccupancyGrid:
    occ = np.zeros((round(11 / res), round(11 / res)), dtype=bool)
    rasterize_segments(occ, HALL, -1.5, -5.5, res)
    return OccupancyGrid(np.where(occ, OCCUPIED, 0).astype(np.int8), res, -1.5, -5.5)


def scan_world(discs: list[tuple[float, float, float]], pose: tuple[float, float, float],
               stamp_s: float, rng: np.random.Generator) -> LaserScan:
    """A 180° SICK-like scan (1 cm noise) of the hall and discs (x, y, radius)."""
    scan, r = raycast_discs(HALL, discs, pose)
    hit = np.isfinite(r)
    r = np.where(hit, r + 0.01 * rng.standard_normal(len(r)), 30.0)
    flags = np.where(hit, BeamFlag.OK, BeamFlag.NO_RETURN).astype(np.uint8)
    return LaserScan(stamp_s, scan.angle_min_rad, scan.angle_increment_rad, r, 30.0, flags)


def seen(scan: LaserScan, pose: tuple[float, float, float], body: tuple[float, float, float]) -> int:
    """How many beams of ``scan`` ended on ``body``."""
    ang = pose[2] + scan.bearings_rad
    x = pose[0] + scan.ranges_m * np.cos(ang)
    y = pose[1] + scan.ranges_m * np.sin(ang)
    return int((np.hypot(x - body[0], y - body[1]) < body[2] + 0.05).sum())


def run(people: list[Path], seconds: float, *, evader: int | None = None, shirt: int | None = None,
        shirt_confidence: float = 0.3, radius: float = 0.25, seed: int = 0,
        cfg: TrackerConfig = CFG) -> tuple[list[Tracks], list[list[int]]]:
    """The tracks after each scan of people walking ``people`` paths seen from ROBOT, and how
    many beams hit each person. The ``evader`` carries the marker: a sure marker measurement
    (noisy truth) in each frame where the laser sees it inside the camera's 60° view; the
    ``shirt`` is marker-coloured: a detection of ``shirt_confidence`` in every such frame."""
    rng = np.random.default_rng(seed)
    static = static_from_grid(hall_map())
    pose = Pose2(*ROBOT)
    tracks = Tracks()
    history: list[Tracks] = []
    beams: list[list[int]] = []
    for k in range(round(seconds / DT) + 1):
        t = k * DT
        bodies = [(*p(t), radius) for p in people]
        scan = scan_world(bodies, ROBOT, t, rng)
        lv = laser_view(scan, pose)
        cam = CameraView(t, 0.0, 0.0, 0.0, math.radians(30.0), 8.0, lv)
        counts = [seen(scan, ROBOT, b) for b in bodies]
        markers = []
        for who, conf in ((evader, 0.9), (shirt, shirt_confidence)):
            if who is None or counts[who] < 3 or abs(math.atan2(bodies[who][1], bodies[who][0])) > 0.5:
                continue
            xy = np.asarray(bodies[who][:2]) + 0.05 * rng.standard_normal(2)
            markers.append(Measurement(t, (float(xy[0]), float(xy[1])), (0.05**2, 0.0, 0.0, 0.05**2),
                                       MeasurementKind.MARKER, conf))
        meas = moving_objects(scan, pose, static)
        tracks = tracker.step(tracks, t, meas, lv, markers, cam, cfg)
        history.append(tracks)
        beams.append(counts)
    return history, beams


def nearest(tracks: Tracks, xy: tuple[float, float], confirmed: bool = True) -> Track | None:
    cands = [t for t in tracks.tracks if t.confirmed or not confirmed]
    return min(cands, key=lambda t: math.dist(t.position, xy), default=None)


# ------------------------------------------------------------------------------ the pieces


def test_prediction_composes_and_grows_the_covariance() -> None:
    t = Track(1, (1.0, 2.0, 0.5, -0.2), tuple(np.diag([0.01, 0.01, 0.1, 0.1]).ravel().tolist()), 0.0)
    once = predict(t, 1.0, CFG)
    twice = predict(predict(t, 0.3, CFG), 1.0, CFG)
    assert once.position == pytest.approx((1.5, 1.8))
    assert np.allclose(once.covariance_array(), twice.covariance_array(), atol=1e-12)
    assert once.position_sigma_m > t.position_sigma_m
    assert predict(t, -1.0, CFG) is t
    m, p = predict_arrays(t.mean_array()[None], t.covariance_array()[None], np.array([0.0]), 1.0)
    assert np.array_equal(m[0], t.mean_array()) and np.array_equal(p[0], t.covariance_array())


def test_one_sure_measurement_is_the_kalman_update() -> None:
    x = np.array([[0.0, 0.0, 1.0, 0.0]])
    p = np.diag([0.04, 0.04, 0.25, 0.25])[None]
    z = np.array([[0.1, -0.05]])
    r = np.diag([0.01, 0.02])[None]
    res = jpda_update(x, p, z, r, np.array([1.0]), 1.0, 1e-9, 0.999)
    h = np.eye(2, 4)
    s = h @ p[0] @ h.T + r[0]
    k = p[0] @ h.T @ np.linalg.inv(s)
    assert res.beta[0, 1] == pytest.approx(1.0, abs=1e-6)
    assert np.allclose(res.means[0], x[0] + k @ (z[0] - x[0, :2]), atol=1e-6)
    assert np.allclose(res.covs[0], (np.eye(4) - k @ h) @ p[0], atol=1e-6)


def _brute(lik: NDArray[np.float64], pd: NDArray[np.float64], lam: float, pg: float) -> NDArray[np.float64]:
    """Marginals with per-track P_D, by enumeration."""
    n, m = lik.shape
    beta = np.zeros((n, m + 1))
    for choice in itertools.product(range(m + 1), repeat=n):
        used = [c for c in choice if c]
        if len(used) != len(set(used)):
            continue
        w = math.prod(1 - pd[i] * pg if c == 0 else pd[i] * lik[i, c - 1] / lam for i, c in enumerate(choice))
        for i, c in enumerate(choice):
            beta[i, c] += w
    return beta / beta[0].sum()


def test_per_track_detection_probability_is_exact() -> None:
    rng = np.random.default_rng(3)
    x = np.column_stack((rng.uniform(0, 1, (3, 2)), np.zeros((3, 2))))
    p = np.tile(np.diag([0.09, 0.09, 0.1, 0.1]), (3, 1, 1))
    z = rng.uniform(0, 1, (4, 2))
    r = np.tile(np.eye(2) * 0.01, (4, 1, 1))
    pd = np.array([0.9, 0.3, 0.6])
    res = jpda_update(x, p, z, r, pd, 0.8, 0.5, 0.99)
    v = z[None] - x[:, None, :2]
    s = p[:, None, :2, :2] + r[None]
    d2 = np.einsum("nmi,nmij,nmj->nm", v, np.linalg.inv(s), v)
    lik = np.where(d2 <= -2 * math.log(0.01), np.exp(-d2 / 2) / (2 * math.pi * np.sqrt(np.linalg.det(s))), 0)
    assert np.allclose(res.beta, _brute(lik, pd, 0.5, 0.99), atol=1e-12)
    # an unseen track takes nothing and is unchanged
    res0 = jpda_update(x, p, z, r, np.array([0.9, 0.0, 0.6]), 0.8, 0.5, 0.99)
    assert res0.beta[1, 0] == 1.0
    assert np.array_equal(res0.means[1], x[1]) and np.array_equal(res0.covs[1], p[1])


def test_the_laser_view_says_what_was_hidden() -> None:
    rng = np.random.default_rng(0)
    scan = scan_world([(2.0, 0.0, 0.25)], ROBOT, 0.0, rng)
    lv = laser_view(scan, Pose2(*ROBOT))
    pts = np.array([[2.0, 0.0], [4.0, 0.0], [4.0, 2.0], [-2.0, 0.0], [12.0, 0.0]])
    vis = lv.visible(pts, 0.25, 0.25, 0.0)
    # itself; behind it; in the clear; behind the scanner; behind the wall
    assert vis.tolist() == [True, False, True, False, False]
    assert isinstance(lv, LaserView)


def test_bad_calls_raise() -> None:
    m = Measurement(0.0, (1.0, 0.0), (0.01, 0.0, 0.0, 0.01))
    with pytest.raises(ValueError):
        tracker.step(Tracks(), 0.0, [m], None, [], None)
    with pytest.raises(ValueError):
        TrackerConfig(marker_p_detect=1.0)


# ------------------------------------------------------------------------------ whole scenes


@pytest.mark.parametrize("b_path", [
    line((2.6, -2.5), (0.0, 1.0)),  # crossing at right angles, 0.6 m apart at the crossing
    line((5.0, 0.6), (-1.0, 0.0)),  # head on, passing 0.6 m apart
])
def test_crossing_walkers_keep_their_identities(b_path: Path) -> None:
    a_path = line((1.0, 0.0), (1.0, 0.0))
    hist, _ = run([a_path, b_path], 4.0)
    start, end = hist[7], hist[-1]  # confirmed by 1.4 s; the crossing is at about 1.6 s
    a0, b0 = nearest(start, a_path(1.4)), nearest(start, b_path(1.4))
    a1, b1 = nearest(end, a_path(4.0)), nearest(end, b_path(4.0))
    assert a0 is not None and b0 is not None and a1 is not None and b1 is not None
    assert a0.tid != b0.tid
    assert (a1.tid, b1.tid) == (a0.tid, b0.tid)
    assert math.dist(a1.position, a_path(4.0)) < 0.3 and math.dist(b1.position, b_path(4.0)) < 0.3
    assert len(end.confirmed) == 2


def test_the_evader_is_kept_through_an_occlusion() -> None:
    def person(t: float) -> tuple[float, float]:  # walks in front of the evader, stops 1.5 s, goes on
        y = -2.0 + 0.8 * min(t, 2.5) + 0.8 * max(t - 4.0, 0.0)
        return 2.0, y

    ev = line((4.0, -0.3), (0.0, 0.1))
    hist, beams = run([ev, person], 8.0, evader=0)
    hidden = [k for k, c in enumerate(beams) if c[0] == 0]
    assert len(hidden) >= 8  # the evader is out of the laser's (and camera's) sight 1.6 s or more
    tid = tracker.evader(hist[hidden[0] - 1])
    assert tid is not None
    for k, tr in enumerate(hist[hidden[0]:], start=hidden[0]):
        e = tracker.evader(tr)
        assert e is not None and e.tid == tid.tid  # kept, and re-associated after
        assert math.dist(e.position, ev(k * DT)) < 0.6
        assert math.dist(e.position, person(k * DT)) > 1.0  # not dragged along by the passer
    assert max(hidden) < len(hist) - 10 and hist[max(hidden) + 3].get(tid.tid) is not None
    final = tracker.evader(hist[-1])
    assert final is not None and math.dist(final.position, ev(8.0)) < 0.2
    p = nearest(hist[-1], person(8.0))
    assert p is not None and p.tid != tid.tid and math.dist(p.position, person(8.0)) < 0.3


def test_a_new_objects_velocity_converges_within_a_few_scans() -> None:
    vel = (0.8, 0.6)
    path = line((1.5, -2.0), vel)
    hist, _ = run([path], 2.0)
    first = next(k for k, tr in enumerate(hist) if tr.tracks)
    assert first == 0 and hist[0].tracks[0].velocity == (0.0, 0.0)
    after = hist[first + 5]
    assert len(after.tracks) == 1
    t = after.tracks[0]
    assert t.confirmed and math.dist(t.velocity, vel) < 0.2
    assert t.tid == hist[first].tracks[0].tid


def test_a_marker_coloured_shirt_never_becomes_the_evader() -> None:
    shirt = line((2.0, -1.0), (0.3, 0.4))
    for conf in (0.3, 0.45):  # below the detector's threshold
        hist, _ = run([shirt], 5.0, shirt=0, shirt_confidence=conf)
        assert all(tr.evader_id is None for tr in hist)
        assert len(hist[-1].confirmed) == 1
    laser_only, _ = run([shirt], 5.0)
    assert all(tr.evader_id is None for tr in laser_only)
    assert laser_only[-1].confirmed[0].evader_llr < 0.0  # seen by the camera, never with a marker


def test_the_evader_is_the_track_with_the_marker_hits() -> None:
    a, b = line((2.0, -1.5), (0.2, 0.3)), line((2.5, 1.0), (0.3, -0.2))
    for who in (0, 1):
        hist, _ = run([a, b], 4.0, evader=who, shirt=1 - who, shirt_confidence=0.4)
        e = tracker.evader(hist[-1])
        truth = (a, b)[who](4.0)
        assert e is not None and math.dist(e.position, truth) < 0.3
        assert e.marker_hits >= 10
        other = nearest(hist[-1], (a, b)[1 - who](4.0))
        assert other is not None and other.tid != e.tid and other.evader_llr < 0.0


def test_a_marker_where_no_track_is_starts_the_evader_and_reacquires_it() -> None:
    cfg = CFG
    tracks = Tracks()
    cam = CameraView(0.0, 0.0, 0.0, 0.0, math.radians(30.0), 8.0, None)
    cov = (0.05**2, 0.0, 0.0, 0.05**2)
    for k in range(4):  # markers only, no laser
        t = k * DT
        m = Measurement(t, (3.0, 0.1 * t), cov, MeasurementKind.MARKER, 0.9)
        tracks = tracker.step(tracks, t, [], None, [m], replace(cam, stamp_s=t), cfg)
    e = tracker.evader(tracks)
    assert e is not None and e.status is TrackStatus.CONFIRMED and e.tid == 1
    # the laser sees the place empty for a second: the evader track is deleted
    empty = laser_view(scan_world([], ROBOT, 0.0, np.random.default_rng(1)), Pose2(*ROBOT))
    for k in range(4, 12):
        t = k * DT
        tracks = tracker.step(tracks, t, [], replace(empty, stamp_s=t), [], None, cfg)
    assert tracks.tracks == () and tracks.evader_id is None
    for k in range(12, 16):  # seen again elsewhere: a new track becomes the evader
        t = k * DT
        m = Measurement(t, (2.0, -1.0), cov, MeasurementKind.MARKER, 0.9)
        tracks = tracker.step(tracks, t, [], None, [m], replace(cam, stamp_s=t), cfg)
    e = tracker.evader(tracks)
    assert e is not None and e.tid == 2 and math.dist(e.position, (2.0, -1.0)) < 0.1


def test_clutter_rarely_makes_confirmed_tracks() -> None:
    rng = np.random.default_rng(5)
    lv = laser_view(scan_world([], ROBOT, 0.0, rng), Pose2(*ROBOT))
    tracks = Tracks()
    confirmed: set[int] = set()
    cov = (0.06**2, 0.0, 0.0, 0.06**2)
    for k in range(300):  # 60 s, 4 false measurements a scan over 8 x 8 m (0.06 per m^2)
        t = k * DT
        pts = np.column_stack((rng.uniform(0.5, 8.5, 4), rng.uniform(-4, 4, 4)))
        meas = [Measurement(t, (float(x), float(y)), cov) for x, y in pts]
        tracks = tracker.step(tracks, t, meas, replace(lv, stamp_s=t), [], None)
        confirmed |= {tr.tid for tr in tracks.confirmed}
    assert len(confirmed) <= 2
    assert len(tracks.tracks) <= 12


def test_a_visible_track_not_seen_is_deleted_and_a_hidden_one_is_kept() -> None:
    hist, _ = run([line((3.0, 0.0), (0.4, 0.0))], 1.0)  # walking away along the beam
    tracks = hist[-1]
    assert len(tracks.confirmed) == 1
    rng = np.random.default_rng(2)
    gone = laser_view(scan_world([], ROBOT, 0.0, rng), Pose2(*ROBOT))
    hidden = laser_view(scan_world([(1.5, 0.0, 0.3)], ROBOT, 0.0, rng), Pose2(*ROBOT))
    for view, deleted in ((gone, True), (hidden, False)):
        tr = tracks
        for k in range(1, CFG.max_misses + 1):
            t = 1.0 + k * DT
            tr = tracker.step(tr, t, [], replace(view, stamp_s=t), [], None)
        assert (len(tr.tracks) == 0) is deleted
        if not deleted:
            kept = tr.tracks[0]
            assert kept.misses == 0 and kept.stamp_s == pytest.approx(1.0 + CFG.max_misses * DT)


def test_a_body_that_never_moves_is_not_confirmed_unless_the_marker_sees_it() -> None:
    """Structure the map lacks yet (a standing disc the laser keeps hitting) stays tentative,
    and is dropped; the same standing body carrying the marker is confirmed as the evader."""
    still = [line((3.0, 0.5), (0.0, 0.0))]
    hist, _ = run(still, 2.0)
    assert all(not tr.confirmed for tr in hist)
    hist, _ = run(still, 2.0, evader=0)
    assert hist[-1].confirmed and hist[-1].evader_id == hist[-1].confirmed[0].tid
