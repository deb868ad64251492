"""OSPA as the tracking benchmark scores it."""

import math

import pytest

from sim_agent.benchmarks.tracking_metrics import ospa


def test_identical_sets_score_zero_and_empty_sets_too() -> None:
    pts = [(0.0, 0.0), (3.0, 1.0)]
    assert ospa(pts, list(reversed(pts))) == 0.0
    assert ospa([], []) == 0.0


def test_a_missing_track_costs_the_cut_off_over_the_count() -> None:
    # one of two truths tracked exactly: (0 + c) / 2
    assert ospa([(0.0, 0.0)], [(0.0, 0.0), (5.0, 5.0)], c_m=1.0) == pytest.approx(0.5)
    assert ospa([], [(1.0, 1.0)], c_m=2.0) == 2.0


def test_localisation_error_below_the_cut_off_is_charged_in_metres() -> None:
    assert ospa([(0.3, 0.4)], [(0.0, 0.0)]) == pytest.approx(0.5)
    assert ospa([(3.0, 4.0)], [(0.0, 0.0)], c_m=1.0) == 1.0  # far: the cut-off


def test_the_assignment_is_optimal_not_greedy() -> None:
    # greedy pairing of the first estimate with its nearest truth would cost more
    est = [(0.0, 0.0), (1.0, 0.0)]
    truth = [(0.45, 0.0), (-1.0, 0.0)]  # greedy: 0.45 + 2.0; optimal: 1.0 + 0.55
    best = (1.0 + 0.55) / 2
    assert ospa(est, truth, c_m=10.0) == pytest.approx(best)


def test_order_two_and_bad_parameters() -> None:
    assert ospa([(0.0, 0.0)], [(0.0, 0.0), (9.0, 9.0)], c_m=1.0, p=2.0) == pytest.approx(math.sqrt(0.5))
    with pytest.raises(ValueError):
        ospa([], [], c_m=0.0)
    with pytest.raises(ValueError):
        ospa([], [], p=0.5)
