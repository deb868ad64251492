"""The tracking games benchmark: its scores on hand-made inputs, and one short game's row."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

import agent.core.track
from sim_agent.benchmarks.bench_tracking import Cell, play, summarise, wilson
from sim_agent.benchmarks.tracking_games import (
    Body,
    Episode,
    false_track_count,
    id_changes,
    in_range_counts,
    laser_visible,
    reacq_times,
    reacquisitions,
    segment_blocked,
    team_estimate,
)

DT = 0.1


def _series(spec: list[tuple[float, str]], found_at: frozenset[float] = frozenset()) -> tuple[list, ...]:
    """Per-cycle samples from (duration s, state) runs; state in away / hidden / visible."""
    times, inr, vis, found = [], [], [], []
    t = 0.0
    for duration, what in spec:
        for _ in range(round(duration / DT)):
            times.append(round(t, 9))
            inr.append(what != "away")
            vis.append(what == "visible")
            found.append(any(abs(t - f) < 1e-6 for f in found_at))
            t += DT
    return times, inr, vis, found


def test_reacquisition_after_a_long_occlusion_is_timed_from_reappearance() -> None:
    times, inr, vis, found = _series([(1.0, "visible"), (2.5, "hidden"), (2.0, "visible")], frozenset({4.0}))
    assert reacquisitions(times, inr, vis, found) == [Episode(3.5, 0.5)]


def test_short_occlusions_and_leaving_range_start_no_episode() -> None:
    times, inr, vis, found = _series(
        [(1.0, "visible"), (1.5, "hidden"), (1.0, "visible"), (1.5, "hidden"), (1.5, "away"),
         (1.0, "visible")]
    )
    assert reacquisitions(times, inr, vis, found) == []


def test_reacquisition_is_censored_at_the_limit_and_at_the_end() -> None:
    times, inr, vis, found = _series([(3.0, "hidden"), (25.0, "visible"), (3.0, "hidden"), (1.0, "visible")])
    eps = reacquisitions(times, inr, vis, found)
    assert eps == [Episode(3.0, None, "limit"), Episode(31.0, None, "end")]
    assert reacq_times(eps) == [20.0]  # the cut one is left out of the median


def test_reacquisition_found_on_reappearance_is_zero_and_one_episode_at_a_time() -> None:
    # re-found at once; then a second occlusion while a third episode is pending does not restart it
    times, inr, vis, found = _series(
        [(2.5, "hidden"), (1.0, "visible"), (2.5, "hidden"), (0.5, "visible"), (2.5, "hidden"),
         (1.0, "visible")],
        frozenset({2.5, 9.0}),
    )
    eps = reacquisitions(times, inr, vis, found)
    assert eps == [Episode(2.5, 0.0), Episode(6.0, 3.0)]


def test_id_switches_and_regains() -> None:
    assert id_changes([None, None, 3, 3, 5, None, 5, 7, 7, None, None, 2]) == (2, 2)
    assert id_changes([None, 4, 4, 4]) == (0, 0)  # the first acquisition is neither
    assert id_changes([]) == (0, 0)


@dataclass(frozen=True)
class _Est:
    stamp_s: float
    detected_s: float
    detected_at: tuple[float, float] | None
    velocity: tuple[float, float] = (0.0, 0.0)


def test_team_estimate_takes_the_freshest_and_predicts_it() -> None:
    old = _Est(9.0, 9.0, (0.0, 0.0))
    new = _Est(9.5, 9.5, (1.0, 2.0), (0.4, 0.0))
    assert team_estimate([old, new], 10.0) == pytest.approx((1.2, 2.0))
    assert team_estimate([new, old], 11.5) == pytest.approx((1.8, 2.0))  # 2 s on: still predicted
    assert team_estimate([old, new], 11.6) is None  # older than 2 s: a miss
    assert team_estimate([_Est(-math.inf, -math.inf, None)], 1.0) is None
    assert team_estimate([], 1.0) is None


def test_in_range_share_counts_misses_and_ignores_out_of_range_time() -> None:
    in_range = [True, True, True, False, True]
    errors = [0.1, None, 0.7, 0.0, 0.5]
    assert in_range_counts(in_range, errors) == (4, 2)


def test_false_tracks_are_those_never_near_a_body() -> None:
    assert false_track_count({1: 0.2, 2: 1.0, 3: 1.01, 4: math.inf}) == 2


def test_laser_visibility_range_field_of_view_walls_and_bodies() -> None:
    ahead = Body("person/1", 3.0, 0.0, 0.25)
    behind = Body("person/2", -3.0, 0.0, 0.25)
    far = Body("person/3", 8.5, 0.0, 0.25)
    hidden = Body("evader/0", 5.0, 0.0, 0.2)  # behind person 1
    side = Body("person/4", 0.0, 4.0, 0.25)  # at 90 degrees: the edge of the field of view
    bodies = [ahead, behind, far, hidden, side]

    def open_los(a: tuple[float, float], b: tuple[float, float]) -> bool:
        return True

    seen = laser_visible(0.0, 0.0, 0.0, bodies, bodies, open_los)
    assert [b.key for b in seen] == ["person/1", "person/4"]
    no_walls = laser_visible(0.0, 0.0, 0.0, bodies, bodies, lambda a, b: b[1] == 0.0)
    assert [b.key for b in no_walls] == ["person/1"]
    turned = laser_visible(0.0, 0.0, math.pi, bodies, bodies, open_los)
    assert [b.key for b in turned] == ["person/2", "person/4"]
    assert segment_blocked((0.0, 0.0), (5.0, 0.0), [ahead])
    assert not segment_blocked((0.0, 0.0), (5.0, 1.0), [ahead])


def test_wilson_interval() -> None:
    lo, hi = wilson(30, 30)
    assert lo == pytest.approx(0.8865, abs=1e-3) and hi == 1.0
    lo, hi = wilson(15, 30)
    assert lo < 0.5 < hi and lo == pytest.approx(1.0 - hi)


ROW_FIELDS = (
    "map", "people", "estimator", "seed", "detector", "evader_policy", "evader_sensing", "error", "captured",
    "capture_time_s", "reason", "sim_time_s", "robot_person_contacts", "robot_person_contacts_all",
    "robot_robot_collisions", "ospa_m", "ospa_samples", "evader_id_switches", "evader_id_regains",
    "pursuer_min", "in_range_cycles", "in_range_near", "in_range_share", "confirmed_tracks", "false_tracks",
    "false_tracks_per_min", "reacq_episodes", "reacq_censored", "reacq_cut", "reacq_median_s",
    "reacq_times_s", "tracker_p50_ms", "tracker_p99_ms", "step_p50_ms", "step_p99_ms", "cpu_s", "wall_s",
)


@pytest.mark.slow  # a few seconds: the fast tier stays under two minutes
def test_a_short_game_gives_a_full_row() -> None:
    cell = Cell("corridor", 5, "tracker")
    fold_tracks = agent.core.track.fold_tracks
    row = play(cell, "corridor", 0, 20.0, "oracle")
    assert agent.core.track.fold_tracks is fold_tracks  # the timing patch is undone
    assert set(ROW_FIELDS) <= set(row)
    assert row["error"] == "" and row["people"] == 5 and row["detector"] == "oracle"
    assert row["sim_time_s"] == pytest.approx(20.1, abs=0.2)
    # a laser cycle every 0.2 s, scored for both pursuers
    assert row["ospa_samples"] == pytest.approx(2 * row["sim_time_s"] / 0.2, abs=4)
    assert 0.0 <= row["ospa_m"] <= 1.0
    assert row["tracker_p99_ms"] >= row["tracker_p50_ms"] > 0.0
    assert row["step_p99_ms"] >= row["tracker_p99_ms"]  # the tick includes the tracking stage
    assert len(row["_step_s"]) == len(row["_tracker_s"]) > 0
    line = summarise(cell, [row], 20.0)
    assert line["games"] == 1 and line["errors"] == 0
    assert not np.isnan(line["step_p99_ms"])
