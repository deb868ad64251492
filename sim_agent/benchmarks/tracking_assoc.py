"""JPDA association side by side with Stone Soup: ``python -m sim_agent.benchmarks.tracking_assoc``.

Random scenes of the worst case for association (issue 14): tracks within 1.5 m of each
other so their gates overlap, a 2-D constant-velocity model, a position measurement,
P_D = 0.9, P_G = 0.99, clutter uniform around the cluster at a known density. Per scene
and method, the CPU time (``time.process_time`` over repeats) of one association call:

* ``stonesoup_ehm``, ``stonesoup_ehm2``: Stone Soup's ``JPDAwithEHM.associate()`` and
  ``JPDAwithEHM2.associate()`` (its fast exact JPDAs; prediction, gating and likelihoods in
  its ``PDAHypothesiser`` included);
* ``stonesoup_jpda``: Stone Soup's brute-force ``JPDA.associate()``, on scenes whose joint
  hypothesis count predicts under ~3 s;
* ``ours``: our prediction, gating and likelihoods in numpy (:func:`gated_likelihoods`) and
  :func:`agent.estimation.tracking.jpda_marginals`: the same work as ``associate()``.

``max_diff`` is the largest absolute difference of a marginal from ``stonesoup_ehm``'s on the
same scene. Stone Soup is the optional comparison peer (``pip install stonesoup``), never
imported by ``agent/``. Writes ``--out`` (CSV: cell, method, median and p90 ms, max diff,
scenes, speed-up over EHM and over the faster of EHM and EHM2 by median) and a PNG beside
it (log-scale time per cell and method). The brute force's scenes are those under its
limit, so its median leans low where ``n`` is short of the others'.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import functools
import math
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agent.estimation.tracking import jpda_marginals

CELLS = ((1, 2), (3, 2), (3, 6), (5, 2), (5, 6), (6, 2), (8, 8))  # (tracks, clutter per scan)
P_DETECT = 0.9
P_GATE = 0.99  # a 9.21 chi^2 gate in 2-D
CLUSTER_M = 1.5  # tracks start within a disc of this diameter, so the gates overlap
MARGIN_M = 0.5  # clutter falls in the cluster's box grown by this much
DT_S = 0.1  # one laser scan
Q_M2_S3 = 0.5  # CV acceleration noise diffusion per axis (people start and stop)
R_M = 0.1  # measurement noise standard deviation per axis
POS_SD_M = 0.25  # track position standard deviation before the prediction
VEL_SD_M_S = 0.4  # track velocity standard deviation
BRUTE_LIMIT = 40_000  # joint-hypothesis product above which the brute force takes > ~3 s
METHODS = ("stonesoup_ehm", "stonesoup_ehm2", "stonesoup_jpda", "ours")
REPEATS = {"stonesoup_ehm": 2, "stonesoup_ehm2": 2, "stonesoup_jpda": 1, "ours": 20}


@dataclass(frozen=True, slots=True)
class Scene:
    """Tracks before prediction (means (n, 4) as [x, vx, y, vy], covariances (n, 4, 4)),
    one scan's measurements (m, 2) and the clutter density (per m^2)."""

    means: NDArray[np.float64]
    covs: NDArray[np.float64]
    z: NDArray[np.float64]
    clutter_density: float


def cv_model(dt_s: float = DT_S) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """F and Q of the 2-D constant-velocity model, state [x, vx, y, vy]."""
    f1 = np.array([[1.0, dt_s], [0.0, 1.0]])
    q1 = Q_M2_S3 * np.array([[dt_s**3 / 3, dt_s**2 / 2], [dt_s**2 / 2, dt_s]])
    z2 = np.zeros((2, 2))
    return np.block([[f1, z2], [z2, f1]]), np.block([[q1, z2], [z2, q1]])


H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
R = R_M**2 * np.eye(2)


def make_scene(rng: np.random.Generator, n_tracks: int, n_clutter: int) -> Scene:
    """Tracks within ``CLUSTER_M``, each detected with P_D at its predicted measurement's
    spread, plus ``n_clutter`` uniform clutter measurements in the cluster's box + margin."""
    radius = CLUSTER_M / 2 * np.sqrt(rng.random(n_tracks))  # uniform in the disc
    angle = rng.uniform(0.0, 2 * np.pi, n_tracks)
    heading = rng.uniform(0.0, 2 * np.pi, n_tracks)
    speed = rng.uniform(0.3, 1.2, n_tracks)
    means = np.stack(
        [
            radius * np.cos(angle),
            speed * np.cos(heading),
            radius * np.sin(angle),
            speed * np.sin(heading),
        ],
        axis=1,
    )
    covs = np.tile(np.diag([POS_SD_M**2, VEL_SD_M_S**2] * 2), (n_tracks, 1, 1))
    f, q = cv_model()
    pred = means @ f.T
    s = H @ (f @ covs @ f.T + q) @ H.T + R
    detected = rng.random(n_tracks) < P_DETECT
    z_true = [rng.multivariate_normal(H @ pred[i], s[i]) for i in range(n_tracks) if detected[i]]
    lo = pred[:, [0, 2]].min(axis=0) - MARGIN_M
    hi = pred[:, [0, 2]].max(axis=0) + MARGIN_M
    clutter = rng.uniform(lo, hi, (n_clutter, 2))
    z = np.concatenate([np.reshape(z_true, (-1, 2)), clutter])
    z = z[rng.permutation(len(z))]
    density = max(n_clutter, 1) / float(np.prod(hi - lo))
    return Scene(means, covs, z, density)


def gated_likelihoods(scene: Scene, p_gate: float = P_GATE) -> NDArray[np.float64]:
    """Our prediction, chi^2 gate and Gaussian pdf of every innovation: (n, m), 0 outside.

    The gate is the chi^2 quantile with 2 degrees of freedom, ``-2 ln(1 - P_G)`` in closed
    form (what Stone Soup's ``chi2.ppf(P_G, 2)`` evaluates)."""
    f, q = cv_model()
    pred = scene.means @ f.T
    cov = f @ scene.covs @ f.T + q
    s = H @ cov @ H.T + R  # (n, 2, 2)
    det = s[:, 0, 0] * s[:, 1, 1] - s[:, 0, 1] * s[:, 1, 0]
    s_inv = np.stack([s[:, 1, 1], -s[:, 0, 1], -s[:, 1, 0], s[:, 0, 0]], axis=1)
    s_inv = s_inv.reshape(-1, 2, 2) / det[:, None, None]
    v = scene.z[None, :, :] - (pred @ H.T)[:, None, :]  # (n, m, 2)
    d2 = np.einsum("nmi,nij,nmj->nm", v, s_inv, v)
    pdf = np.exp(-0.5 * d2) / (2 * np.pi * np.sqrt(det))[:, None]
    return np.where(d2 <= -2.0 * math.log(1.0 - p_gate), pdf, 0.0)


def ours(scene: Scene) -> NDArray[np.float64]:
    """Our whole association step on a scene: likelihoods, then exact marginals."""
    return jpda_marginals(gated_likelihoods(scene), P_DETECT, scene.clutter_density, P_GATE)


def stonesoup_associator(kind: str, clutter_density: float) -> Any:
    """Stone Soup's ``JPDAwithEHM`` (``kind='ehm'``), ``JPDAwithEHM2`` (``'ehm2'``) or
    ``JPDA`` (``'jpda'``) on the same models."""
    from stonesoup.dataassociator.probability import JPDA, JPDAwithEHM, JPDAwithEHM2
    from stonesoup.hypothesiser.probability import PDAHypothesiser
    from stonesoup.models.measurement.linear import LinearGaussian
    from stonesoup.models.transition.linear import (
        CombinedLinearGaussianTransitionModel,
        ConstantVelocity,
    )
    from stonesoup.predictor.kalman import KalmanPredictor
    from stonesoup.updater.kalman import KalmanUpdater

    transition = CombinedLinearGaussianTransitionModel([ConstantVelocity(Q_M2_S3), ConstantVelocity(Q_M2_S3)])
    measurement = LinearGaussian(ndim_state=4, mapping=(0, 2), noise_covar=R)
    hypothesiser = PDAHypothesiser(
        predictor=KalmanPredictor(transition),
        updater=KalmanUpdater(measurement),
        clutter_spatial_density=clutter_density,
        prob_detect=P_DETECT,
        prob_gate=P_GATE,
    )
    return {"ehm": JPDAwithEHM, "ehm2": JPDAwithEHM2, "jpda": JPDA}[kind](hypothesiser)


def stonesoup_inputs(scene: Scene) -> tuple[list[Any], list[Any], datetime.datetime]:
    """The scene as Stone Soup tracks (states at t0) and detections (at t0 + DT_S)."""
    from stonesoup.models.measurement.linear import LinearGaussian
    from stonesoup.types.detection import Detection
    from stonesoup.types.state import GaussianState
    from stonesoup.types.track import Track

    t0 = datetime.datetime(2026, 1, 1)
    t1 = t0 + datetime.timedelta(seconds=DT_S)
    measurement = LinearGaussian(ndim_state=4, mapping=(0, 2), noise_covar=R)
    tracks = [
        Track([GaussianState(mean.reshape(4, 1), cov, timestamp=t0)])
        for mean, cov in zip(scene.means, scene.covs, strict=True)
    ]
    detections = [Detection(zj.reshape(2, 1), timestamp=t1, measurement_model=measurement) for zj in scene.z]
    return tracks, detections, t1


def stonesoup_beta(
    associator: Any, tracks: Sequence[Any], detections: Sequence[Any], t1: datetime.datetime
) -> NDArray[np.float64]:
    """Run ``associate()`` and lay its hypotheses' probabilities out as our ``beta``."""
    result = associator.associate(set(tracks), set(detections), t1)
    return stonesoup_matrix(result, tracks, detections)


def stonesoup_matrix(result: Any, tracks: Sequence[Any], detections: Sequence[Any]) -> NDArray[np.float64]:
    """Per track, the missed-detection hypothesis in column 0, detection j in column j + 1."""
    column = {id(d): j + 1 for j, d in enumerate(detections)}
    beta = np.zeros((len(tracks), len(detections) + 1))
    for i, track in enumerate(tracks):
        for hyp in result[track]:
            beta[i, column[id(hyp.measurement)] if hyp else 0] = float(hyp.probability)
    return beta


def _cpu_ms(call: Callable[[], object], repeats: int) -> float:
    """CPU ms per call, averaged over ``repeats`` calls."""
    start = time.process_time()
    for _ in range(repeats):
        call()
    return (time.process_time() - start) * 1e3 / repeats


def run_cell(n_tracks: int, n_clutter: int, seeds: int) -> list[dict[str, Any]]:
    """Time every method on ``seeds`` scenes of one cell; one row per method."""
    times: dict[str, list[float]] = {m: [] for m in METHODS}
    diffs: dict[str, float] = dict.fromkeys(METHODS, 0.0)
    for seed in range(seeds):
        rng = np.random.default_rng([14, n_tracks, n_clutter, seed])
        scene = make_scene(rng, n_tracks, n_clutter)
        tracks, detections, t1 = stonesoup_inputs(scene)
        ehm = stonesoup_associator("ehm", scene.clutter_density)
        reference = stonesoup_beta(ehm, tracks, detections, t1)
        associate = functools.partial(ehm.associate, set(tracks), set(detections), t1)
        times["stonesoup_ehm"].append(_cpu_ms(associate, REPEATS["stonesoup_ehm"]))
        ehm2 = stonesoup_associator("ehm2", scene.clutter_density)
        beta_ehm2 = stonesoup_beta(ehm2, tracks, detections, t1)
        diffs["stonesoup_ehm2"] = max(diffs["stonesoup_ehm2"], float(np.abs(beta_ehm2 - reference).max()))
        associate = functools.partial(ehm2.associate, set(tracks), set(detections), t1)
        times["stonesoup_ehm2"].append(_cpu_ms(associate, REPEATS["stonesoup_ehm2"]))
        beta = ours(scene)
        diffs["ours"] = max(diffs["ours"], float(np.abs(beta - reference).max()))
        times["ours"].append(_cpu_ms(functools.partial(ours, scene), REPEATS["ours"]))
        joint = math.prod(1 + int(n) for n in np.count_nonzero(gated_likelihoods(scene), axis=1))
        if joint <= BRUTE_LIMIT:
            brute = stonesoup_associator("jpda", scene.clutter_density)
            start = time.process_time()
            beta_brute = stonesoup_beta(brute, tracks, detections, t1)
            times["stonesoup_jpda"].append((time.process_time() - start) * 1e3)
            diffs["stonesoup_jpda"] = max(
                diffs["stonesoup_jpda"], float(np.abs(beta_brute - reference).max())
            )
    ehm_median = statistics.median(times["stonesoup_ehm"])
    fastest = min(ehm_median, statistics.median(times["stonesoup_ehm2"]))
    rows = []
    for method in METHODS:
        t = times[method]
        if not t:
            continue
        median = statistics.median(t)
        rows.append(
            {
                "cell": f"{n_tracks}x{n_clutter}",
                "tracks": n_tracks,
                "clutter": n_clutter,
                "method": method,
                "median_ms": round(median, 4),
                "p90_ms": round(float(np.percentile(t, 90)), 4),
                "max_diff": f"{diffs[method]:.3g}",
                "n": len(t),
                "speedup_vs_ehm": round(ehm_median / median, 1),
                "speedup_vs_fastest_exact": round(fastest / median, 1),
            }
        )
    return rows


def plot(rows: Sequence[dict[str, Any]], path: Path) -> None:
    """Log-scale CPU ms per call, one bar per method, grouped by cell."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = list(dict.fromkeys(r["cell"] for r in rows))
    fig, ax = plt.subplots(figsize=(9, 4.5))
    width = 0.8 / len(METHODS)
    for k, method in enumerate(METHODS):
        xs, ys = [], []
        for c, cell in enumerate(cells):
            for r in rows:
                if r["cell"] == cell and r["method"] == method:
                    xs.append(c + (k - (len(METHODS) - 1) / 2) * width)
                    ys.append(r["median_ms"])
        ax.bar(xs, ys, width, label=method)
    ax.set_yscale("log")
    ax.set_xticks(range(len(cells)), [c.replace("x", " track(s)\n") + " clutter" for c in cells])
    ax.set_ylabel("CPU ms per association call (median)")
    ax.set_title(f"Exact JPDA association, P_D = {P_DETECT}, gates overlapping")
    ax.legend()
    ax.grid(axis="y", which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m sim_agent.benchmarks.tracking_assoc",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--seeds", type=int, default=8, help="random scenes per cell (default 8)")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("docs/benchmarks/tracking_assoc.csv"),
        help="CSV to write; the PNG goes beside it (default docs/benchmarks/tracking_assoc.csv)",
    )
    p.add_argument(
        "--cells",
        nargs="+",
        default=[f"{n}x{c}" for n, c in CELLS],
        help="cells as TRACKSxCLUTTER (default: " + " ".join(f"{n}x{c}" for n, c in CELLS) + ")",
    )
    args = p.parse_args(argv)
    try:
        import stonesoup  # noqa: F401
    except ImportError:
        print("needs Stone Soup: pip install stonesoup", file=sys.stderr)
        return 2
    rows: list[dict[str, Any]] = []
    start = time.process_time()
    for cell in args.cells:
        n_tracks, n_clutter = (int(x) for x in cell.split("x"))
        cell_rows = run_cell(n_tracks, n_clutter, args.seeds)
        rows += cell_rows
        line = ", ".join(
            f"{r['method']} {r['median_ms']:.3g} ms (x{r['speedup_vs_fastest_exact']}, diff {r['max_diff']})"
            for r in cell_rows
        )
        print(f"{cell}: {line}  [{time.process_time() - start:.0f} s CPU]", flush=True)
    print("(xN: speed-up over Stone Soup's faster exact JPDA, EHM or EHM2, by median)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    plot(rows, args.out.with_suffix(".png"))
    print(f"wrote {args.out} and {args.out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
