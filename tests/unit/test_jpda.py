"""Exact JPDA marginals: against enumeration, closed forms, invariances and Stone Soup."""

from __future__ import annotations

import functools
import importlib.util
import math
from collections.abc import Iterator

import numpy as np
import pytest
from numpy.typing import NDArray

from agent.estimation.tracking import jpda, jpda_marginals

PATHS = ("default", "frontier", "gather")
"""The code paths: tiny sides as dense matrices, a scheduled frontier, full-state gathers."""


@pytest.fixture(params=PATHS)
def path(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    if request.param == "frontier":
        monkeypatch.setattr(jpda, "SMALL_SIDE", 0)  # every cluster scheduled
    if request.param == "gather":
        monkeypatch.setattr(jpda, "DENSE_SIDE", 0)  # full state, no dense matrices
    yield str(request.param)


def _events(w: NDArray[np.float64]) -> Iterator[tuple[tuple[int, ...], float]]:
    """Every feasible joint event (measurement per track, -1 = none) with its pair product."""

    def grow(
        i: int, used: frozenset[int], chosen: tuple[int, ...], product: float
    ) -> Iterator[tuple[tuple[int, ...], float]]:
        if i == w.shape[0]:
            yield chosen, product
            return
        yield from grow(i + 1, used, (*chosen, -1), product)
        for j in np.flatnonzero(w[i] > 0.0):
            if int(j) not in used:
                yield from grow(i + 1, used | {int(j)}, (*chosen, int(j)), product * w[i, j])

    yield from grow(0, frozenset(), (), 1.0)


def brute(lik: NDArray[np.float64], p_d: float, lam: float, p_g: float = 1.0) -> NDArray[np.float64]:
    """Bar-Shalom's joint events enumerated; at p_d * p_g == 1 the fewest-miss events."""
    n, m = lik.shape
    miss = 1.0 - p_d * p_g
    beta = np.zeros((n, m + 1))
    events = [(chosen, prod, chosen.count(-1)) for chosen, prod in _events(p_d * lik / lam)]
    fewest = min(k for _, _, k in events)
    for chosen, prod, k in events:
        weight = prod * (miss**k if miss > 0.0 else float(k == fewest))
        for i, j in enumerate(chosen):
            beta[i, j + 1] += weight
    return beta / beta.sum(axis=1, keepdims=True)


def random_case(rng: np.random.Generator, n: int, m: int, gated: float) -> NDArray[np.float64]:
    lik = rng.uniform(0.01, 3.0, (n, m)) * (rng.random((n, m)) < gated)
    return lik


@functools.cache
def enumerated_cases() -> list[tuple[NDArray[np.float64], float, float, float, NDArray[np.float64]]]:
    """Random cases up to 6 x 10 with random gates and parameters, and their enumeration."""
    rng = np.random.default_rng(14)
    shapes = [(1, 1), (1, 4), (2, 1), (3, 3), (4, 6), (5, 5), (6, 4), (6, 10), (6, 10)]
    cases = []
    for trial in range(60):
        n, m = shapes[trial % len(shapes)]
        lik = random_case(rng, n, m, gated=rng.uniform(0.2, 0.8) if n * m > 30 else 0.6)
        p_d, lam, p_g = rng.uniform(0.3, 0.99), rng.uniform(0.05, 3.0), rng.uniform(0.5, 1.0)
        cases.append((lik, p_d, lam, p_g, brute(lik, p_d, lam, p_g)))
    return cases


def test_equals_enumeration_on_random_cases_up_to_6x10(path: str) -> None:
    for lik, p_d, lam, p_g, expected in enumerated_cases():
        beta = jpda_marginals(lik, p_d, lam, p_g)
        assert beta.shape == (lik.shape[0], lik.shape[1] + 1)
        np.testing.assert_allclose(beta, expected, rtol=0, atol=1e-12)
        np.testing.assert_allclose(beta.sum(axis=1), 1.0, rtol=0, atol=1e-14)
        assert np.all(beta >= 0.0)
        assert np.all(beta[:, 1:][lik == 0.0] == 0.0)  # nothing outside the gate


def test_disconnected_clusters_are_solved_apart_and_match_enumeration(path: str) -> None:
    rng = np.random.default_rng(3)
    for _ in range(10):
        blocks = [random_case(rng, n, m, 0.7) for n, m in ((2, 3), (1, 2), (3, 2))]
        lik = np.zeros((6, 7))
        r = c = 0
        for b in blocks:
            lik[r : r + b.shape[0], c : c + b.shape[1]] = b
            r, c = r + b.shape[0], c + b.shape[1]
        rows, cols = rng.permutation(6), rng.permutation(7)
        lik = lik[rows][:, cols]
        beta = jpda_marginals(lik, 0.8, 0.4, 0.95)
        np.testing.assert_allclose(beta, brute(lik, 0.8, 0.4, 0.95), rtol=0, atol=1e-12)


def test_no_tracks_or_no_measurements() -> None:
    assert jpda_marginals(np.zeros((0, 5)), 0.9, 1.0).shape == (0, 6)
    assert jpda_marginals(np.zeros((0, 0)), 0.9, 1.0).shape == (0, 1)
    np.testing.assert_array_equal(jpda_marginals(np.zeros((3, 0)), 0.9, 1.0), np.ones((3, 1)))
    # nothing gated: every track missed, for any p_detect
    for p_d in (0.5, 1.0):
        beta = jpda_marginals(np.zeros((2, 3)), p_d, 1.0)
        np.testing.assert_array_equal(beta, [[1, 0, 0, 0], [1, 0, 0, 0]])


def _symmetric_closed_form(n: int, m: int, w: float, miss: float) -> tuple[float, float]:
    """All n tracks gate all m measurements with the same weight: P(miss), P(a given pair)."""
    z = sum(math.comb(n, k) * math.perm(m, k) * w**k * miss ** (n - k) for k in range(n + 1))
    detected = sum(
        math.comb(n - 1, k - 1) * math.perm(m, k) * w**k * miss ** (n - k) for k in range(1, n + 1)
    )
    return 1.0 - detected / z, detected / z / m


def test_8x16_fully_overlapping_matches_the_symmetric_closed_form(path: str) -> None:
    p_d, lam, p_g, lik_value = 0.9, 0.2, 0.95, 0.07
    beta = jpda_marginals(np.full((8, 16), lik_value), p_d, lam, p_g)
    miss_p, pair_p = _symmetric_closed_form(8, 16, p_d * lik_value / lam, 1.0 - p_d * p_g)
    np.testing.assert_allclose(beta[:, 0], miss_p, rtol=1e-12)
    np.testing.assert_allclose(beta[:, 1:], pair_p, rtol=1e-12)
    np.testing.assert_allclose(beta.sum(axis=1), 1.0, atol=1e-14)


def test_8x16_random_is_permutation_invariant_and_paths_agree(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rng = np.random.default_rng(816)
    lik = rng.uniform(0.01, 2.0, (8, 16))
    beta = jpda_marginals(lik, 0.9, 0.5, 0.99)
    np.testing.assert_allclose(beta.sum(axis=1), 1.0, atol=1e-14)
    rows, cols = rng.permutation(8), rng.permutation(16)
    permuted = jpda_marginals(lik[rows][:, cols], 0.9, 0.5, 0.99)
    np.testing.assert_allclose(permuted, beta[rows][:, np.r_[0, cols + 1]], atol=1e-13)
    monkeypatch.setattr(jpda, "SMALL_SIDE", 0)
    np.testing.assert_allclose(jpda_marginals(lik, 0.9, 0.5, 0.99), beta, atol=1e-13)


def test_a_chain_cluster_beyond_the_small_side_is_exact(monkeypatch: pytest.MonkeyPatch) -> None:
    # 14 tracks in a row, each gating its 3 neighbouring measurements: one cluster, 14 x 16,
    # solved by the frontier schedule; the full state over the tracks (2**14) must agree
    rng = np.random.default_rng(7)
    lik = np.zeros((14, 16))
    for i in range(14):
        lik[i, i : i + 3] = rng.uniform(0.1, 2.0, 3)
    beta = jpda_marginals(lik, 0.85, 0.3, 0.95)
    monkeypatch.setattr(jpda, "SMALL_SIDE", 14)
    np.testing.assert_allclose(jpda_marginals(lik, 0.85, 0.3, 0.95), beta, atol=1e-12)
    # and a 6-track piece of it against enumeration
    np.testing.assert_allclose(
        jpda_marginals(lik[:6, :8], 0.85, 0.3, 0.95),
        brute(lik[:6, :8], 0.85, 0.3, 0.95),
        atol=1e-12,
    )


@pytest.mark.parametrize("scale", [1e-200, 1e-300, 1e200, 1e300])
def test_extreme_likelihoods_neither_underflow_nor_overflow(path: str, scale: float) -> None:
    rng = np.random.default_rng(200)
    lik = random_case(rng, 5, 7, 0.7)
    # the same ratios likelihood / density: the same marginals
    beta = jpda_marginals(lik * scale, 0.9, 0.5 * scale, 0.95)
    np.testing.assert_allclose(beta, brute(lik, 0.9, 0.5, 0.95), atol=1e-12)


def test_tiny_likelihoods_against_density_one_give_first_order_pairs(path: str) -> None:
    # weights ~1e-200: the one-pair events dominate, beta_ij = w_ij / miss to first order
    rng = np.random.default_rng(1)
    lik = random_case(rng, 6, 8, 0.7) * 1e-200
    beta = jpda_marginals(lik, 0.9, 1.0, 0.95)
    assert np.all(np.isfinite(beta))
    miss = 1.0 - 0.9 * 0.95
    gated = lik > 0.0
    np.testing.assert_allclose(beta[:, 1:][gated], (0.9 * lik / miss)[gated], rtol=1e-12)
    np.testing.assert_allclose(beta[:, 0], 1.0, rtol=0, atol=1e-150)


def test_mixed_dynamic_range_in_one_cluster_matches_enumeration(path: str) -> None:
    lik = np.array([[1e-150, 2e-150, 0.0], [3.0, 0.0, 1e-100], [0.5, 0.2, 0.0]])
    np.testing.assert_allclose(jpda_marginals(lik, 0.9, 0.1, 0.9), brute(lik, 0.9, 0.1, 0.9), atol=1e-12)


def test_certain_detection_takes_the_limit_of_fewest_misses(path: str) -> None:
    # p_d * p_g == 1: a track with nothing gated is missed; two tracks sharing one
    # measurement split it by their weights; never NaN
    lik = np.array([[2.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    beta = jpda_marginals(lik, 1.0, 0.5, 1.0)
    np.testing.assert_allclose(beta, [[1 / 3, 2 / 3, 0], [2 / 3, 1 / 3, 0], [1, 0, 0]], atol=1e-15)
    # continuous: p_d just below 1 gives nearly the same
    np.testing.assert_allclose(jpda_marginals(lik, 1.0 - 1e-9, 0.5, 1.0), beta, atol=1e-6)
    rng = np.random.default_rng(11)
    for trial in range(40):
        n, m = (1 + trial % 5, 1 + trial % 7)
        lik = random_case(rng, n, m, 0.45)
        beta = jpda_marginals(lik, 1.0, 0.7, 1.0)
        assert np.all(np.isfinite(beta))
        np.testing.assert_allclose(beta, brute(lik, 1.0, 0.7, 1.0), atol=1e-12)


def test_feasible_certain_detection_assigns_every_track() -> None:
    lik = np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 2.0]])
    beta = jpda_marginals(lik, 1.0, 1.0, 1.0)
    np.testing.assert_allclose(beta[:, 0], 0.0, atol=1e-15)
    np.testing.assert_allclose(beta, brute(lik, 1.0, 1.0, 1.0), atol=1e-12)


@pytest.mark.parametrize(
    ("lik", "p_d", "lam", "p_g", "message"),
    [
        ([[0.1, -0.2]], 0.9, 1.0, 1.0, "non-negative"),
        ([[0.1, math.nan]], 0.9, 1.0, 1.0, "finite"),
        ([[math.inf, 0.1]], 0.9, 1.0, 1.0, "finite"),
        ([0.1, 0.2], 0.9, 1.0, 1.0, "2-D"),
        ([[[0.1]]], 0.9, 1.0, 1.0, "2-D"),
        ([["a"]], 0.9, 1.0, 1.0, "numeric"),
        ([[0.1]], 0.0, 1.0, 1.0, "p_detect"),
        ([[0.1]], 1.5, 1.0, 1.0, "p_detect"),
        ([[0.1]], math.nan, 1.0, 1.0, "p_detect"),
        ([[0.1]], 0.9, 0.0, 1.0, "clutter_density"),
        ([[0.1]], 0.9, -1.0, 1.0, "clutter_density"),
        ([[0.1]], 0.9, math.inf, 1.0, "clutter_density"),
        ([[0.1]], 0.9, math.nan, 1.0, "clutter_density"),
        ([[0.1]], 0.9, 1.0, 0.0, "p_gate"),
        ([[0.1]], 0.9, 1.0, 1.01, "p_gate"),
    ],
)
def test_bad_inputs_raise_value_error(lik: object, p_d: float, lam: float, p_g: float, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        jpda_marginals(lik, p_d, lam, p_g)  # type: ignore[arg-type]


def test_a_cluster_beyond_the_state_limit_is_refused_not_approximated() -> None:
    with pytest.raises(ValueError, match="too entangled"):
        jpda_marginals(np.ones((17, 17)), 0.9, 1.0)


@pytest.mark.skipif(
    importlib.util.find_spec("stonesoup") is None,
    reason="Stone Soup is an optional comparison peer: pip install stonesoup",
)
def test_equals_stone_soup_jpda_on_the_same_scenes() -> None:
    from sim_agent.benchmarks import tracking_assoc as bench

    for n_tracks, n_clutter, seed in ((1, 2, 0), (3, 2, 1), (3, 6, 2), (4, 3, 3), (5, 6, 4)):
        scene = bench.make_scene(np.random.default_rng(seed), n_tracks, n_clutter)
        tracks, detections, t1 = bench.stonesoup_inputs(scene)
        ours = bench.ours(scene)
        ehm = bench.stonesoup_associator("ehm", scene.clutter_density)
        np.testing.assert_allclose(ours, bench.stonesoup_beta(ehm, tracks, detections, t1), rtol=0, atol=1e-9)
        if n_tracks <= 4:
            brute_ss = bench.stonesoup_associator("jpda", scene.clutter_density)
            np.testing.assert_allclose(
                ours, bench.stonesoup_beta(brute_ss, tracks, detections, t1), rtol=0, atol=1e-9
            )
        assert np.count_nonzero(bench.gated_likelihoods(scene)) > n_tracks  # gates shared
