"""Benchmarks of the human-machine collaboration models (paper 002): the completion recognizer's online
update beside the naive peer (hmmlearn's ``score`` recomputed on the growing prefix), and the DTW temporal
curve averaging beside tslearn's DBA (``dtw_barycenter_averaging``) on the same curves, with how each cost
grows with the number and the length of the demonstrations, and on 25 human-like curves of 2 000-6 000 samples
(``--quick``: 200-600) with both mean DTW-RMSE scores relative to the linear-time mean (keys ``score``,
``peer_score``) and the distances to the known template. Synthetic seeded data; rows
``{"name", "seconds", "peer", "peer_seconds", "n", "notes"}`` (+ the scores on the generated-set row).
"""

from __future__ import annotations

import time
import warnings

import numpy as np

RATE = 40.0
D = 14


def _recognizer_data(seed: int, n: int, manual_s: float = 6.0, auto_s: float = 5.0):
    rng = np.random.default_rng(seed)
    man, aut = [], []
    for _ in range(n):
        tm = int(manual_s * RATE * rng.uniform(0.85, 1.15))
        ta = int(auto_s * RATE * rng.uniform(0.85, 1.15))
        m = rng.normal(0.0, 0.01, (tm, D))
        m[:, 0] += 0.02 * np.sin(np.linspace(0.0, 6.0, tm))
        m[:, 6] += 1.0
        a = rng.normal(0.0, 0.01, (ta, D))
        a[:, 0:3] += [0.1, 0.05, -0.05]
        man.append(m)
        aut.append(a)
    return man, aut


def _time_stream(rec, X, repeats: int) -> float:
    st = rec.stream()
    best = float("inf")
    for _ in range(repeats):
        st.reset()
        t0 = time.perf_counter()
        for o in X:
            st.update(o)
        best = min(best, (time.perf_counter() - t0) / len(X))
    return best


def _naive_prefix_score(rec, X, stride: int) -> float:
    """Mean seconds per sample of recomputing hmmlearn's forward pass over the whole prefix."""
    from hmmlearn.hmm import GMMHMM

    h = GMMHMM(n_components=rec.n_states_, n_mix=rec.n_mix, covariance_type=rec.covariance_type)
    h.n_features = rec.n_features_in_
    h.startprob_, h.transmat_ = rec.startprob_, rec.transmat_
    h.means_, h.covars_, h.weights_ = rec.means_, rec.covars_, rec.weights_
    ts = range(0, len(X), stride)
    t0 = time.perf_counter()
    for t in ts:
        h.predict_proba(X[: t + 1])
    return (time.perf_counter() - t0) / len(ts)


def _recognizer_rows(quick: bool) -> list[dict]:
    import hmmlearn.hmm  # noqa: F401  (imported before the timings: sklearn's import alone takes ~2 s)
    import sklearn.mixture  # noqa: F401

    from lapsim.learn.recognition import CompletionRecognizer

    rows = []
    configs = [(10.0, 5)] if quick else [(20.0, 5), (10.0, 5), (5.0, 5)]
    for samples_per_state, n_train in configs:
        man, aut = _recognizer_data(0, n_train + 1)
        t0 = time.perf_counter()
        rec = CompletionRecognizer(rate=RATE, samples_per_state=samples_per_state, n_iter=5,
                                   random_state=0).fit(man[:-1], aut[:-1])
        fit_s = time.perf_counter() - t0
        X = np.concatenate([man[-1], aut[-1]])
        per = _time_stream(rec, X, repeats=3 if quick else 5)
        naive = _naive_prefix_score(rec, X, stride=40 if quick else 10)
        delay = rec.detect(X)
        delay_s = None if delay is None else (delay - len(man[-1])) / RATE
        rows.append({
            "name": f"recognizer update / sample (S={rec.n_states_})",
            "seconds": per,
            "peer": "hmmlearn forward pass on the growing prefix",
            "peer_seconds": naive,
            "n": int(len(X)),
            "notes": (f"D={D}, n_mix=2, S0={rec.n_states_manual_}, S1={rec.n_states_auto_}; target <= 100 us; "
                      f"peer cost grows with t (mean over a {len(X)}-sample sequence); fit {fit_s:.2f} s on "
                      f"{n_train} pairs (5 EM iterations); detection delay {delay_s} s"),
        })
    return rows


def _curve(s: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    pos = np.stack([0.05 * np.cos(2 * np.pi * s), 0.05 * np.sin(2 * np.pi * s), 0.03 * s], axis=1)
    rv = np.stack([0.8 * s, 0.3 * np.sin(np.pi * s), 0.2 * s], axis=1)
    return np.concatenate([pos, Rotation.from_rotvec(rv).as_quat(scalar_first=True)], axis=1)


def _warped_curves(seed: int, m: int, length: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(m):
        n = int(length * rng.uniform(0.8, 1.2))
        t = np.linspace(0.0, 1.0, n)
        a, b = rng.uniform(-0.15, 0.15, size=2)
        c = _curve(t + a * np.sin(np.pi * t) + b * np.sin(2 * np.pi * t) / 3)
        c[:, :3] += rng.normal(0.0, 2e-4, size=(n, 3))  # 0.2 mm measurement noise
        out.append(c)
    return out


def _distance_to_curve(pos: np.ndarray) -> float:
    dense = _curve(np.linspace(0.0, 1.0, 5001))[:, :3]
    d = np.sqrt(((pos[:, None, :] - dense[None, :, :]) ** 2).sum(axis=2)).min(axis=1)
    return float(np.sqrt(np.mean(d * d)))


def _averaging_rows(quick: bool) -> list[dict]:
    from lapsim.learn.averaging import CurveAverager

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # tslearn warns about optional h5py on import
            from tslearn.barycenters import dtw_barycenter_averaging
    except ImportError:  # tslearn is a benchmark peer only
        dtw_barycenter_averaging = None
    if dtw_barycenter_averaging is not None:  # compile tslearn's numba kernels outside the timings
        warm = _warped_curves(9, 2, 20)
        dtw_barycenter_averaging([c[:, :3] for c in warm], barycenter_size=20, max_iter=2)
    grid = [(5, 100), (10, 200)] if quick else [(5, 100), (10, 100), (20, 100), (10, 200), (10, 400), (20, 400)]
    rows = []
    for m, length in grid:
        curves = _warped_curves(1, m, length)
        t0 = time.perf_counter()
        model = CurveAverager().fit(curves)
        ours = time.perf_counter() - t0
        err = _distance_to_curve(model.average_[:, :3])
        peer_s, peer_err = None, None
        if dtw_barycenter_averaging is not None:
            tau = model.length_
            t0 = time.perf_counter()
            bary = dtw_barycenter_averaging([c[:, :3] for c in curves], barycenter_size=tau, max_iter=30, tol=1e-5)
            peer_s = time.perf_counter() - t0
            peer_err = _distance_to_curve(np.asarray(bary))
        rows.append({
            "name": f"curve averaging {m} x ~{length} (7-D, DTW on 3-D)",
            "seconds": ours,
            "peer": "tslearn dtw_barycenter_averaging (3-D positions)" if peer_s is not None else "tslearn missing",
            "peer_seconds": peer_s,
            "n": m * length,
            "notes": (f"{model.n_iter_} iterations, converged={model.converged_}; RMS distance of the average to the "
                      f"true curve: ours {err * 1e3:.3f} mm"
                      + ("" if peer_err is None else f", DBA {peer_err * 1e3:.3f} mm")
                      + "; cost ~ steps x M x 2 band min(T, align_samples)^2 (one banded DTW per curve per step)"),
        })
    rows.append(_generated_averaging_row(quick, dtw_barycenter_averaging))
    return rows


def _generated_averaging_row(quick: bool, dba) -> dict:
    """25 human-like curves (lapsim.learn.synthetic, 3-D, lengths n * [0.5, 1.5]: 2 000-6 000 samples in the full
    run) averaged by CurveAverager and by tslearn's DBA on the same curves, with the mean DTW-RMSE of each
    against the curves relative to the linear-time mean's (lapsim.learn.metrics), and the DTW-RMSE to the
    generator's known template."""
    from lapsim.learn.averaging import CurveAverager
    from lapsim.learn.metrics import dtw_rmse, linear_time_mean, mean_dtw_rmse
    from lapsim.learn.synthetic import make_demonstrations

    n, m = (400, 25) if quick else (4000, 25)
    dba_iter = 10 if quick else 3  # DBA costs ~30 s per iteration on the full set (one full DTW per curve)
    s = make_demonstrations(n_demos=m, n_dims=3, n_samples=n, length_spread=0.5, seed=0, rate=30.0)
    lengths = [len(d) for d in s.demos]
    t0 = time.perf_counter()
    model = CurveAverager().fit(s.demos)
    ours_s = time.perf_counter() - t0
    naive = linear_time_mean(s.demos)
    base = mean_dtw_rmse(naive, s.demos)
    ours = mean_dtw_rmse(model.average_, s.demos) / base
    row = {
        "name": f"curve averaging {m} x {min(lengths)}-{max(lengths)} (synthetic, 3-D)",
        "seconds": ours_s, "n": int(sum(lengths)),
        "score": ours, "template_dtw_rmse": dtw_rmse(model.average_, s.template),
        "naive_template_dtw_rmse": dtw_rmse(naive, s.template), "naive_dtw_rmse": base,
        "n_iter": model.n_iter_, "converged": model.converged_, "limit_cycle": model.limit_cycle_,
        "peer": "tslearn missing", "peer_seconds": None, "peer_score": None, "peer_template_dtw_rmse": None,
        "peer_max_iter": dba_iter,
    }
    notes = (f"DTW-RMSE / linear-time mean's: ours {ours:.3f} ({model.n_iter_} steps, converged="
             f"{model.converged_})")
    if dba is not None:
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            bary = np.asarray(dba(s.demos, barycenter_size=model.length_, max_iter=dba_iter, tol=1e-5))
        row["peer_seconds"] = time.perf_counter() - t0
        row["peer"] = f"tslearn dtw_barycenter_averaging (max_iter={dba_iter})"
        row["peer_score"] = mean_dtw_rmse(bary, s.demos) / base
        row["peer_template_dtw_rmse"] = dtw_rmse(bary, s.template)
        notes += f", DBA {row['peer_score']:.3f}"
    notes += (f"; DTW-RMSE to the template: ours {row['template_dtw_rmse']:.4f}"
              + ("" if dba is None else f", DBA {row['peer_template_dtw_rmse']:.4f}")
              + f", linear mean {row['naive_template_dtw_rmse']:.4f}")
    row["notes"] = notes
    return row


def run(quick: bool = False) -> list[dict]:
    """All rows of this suite (``quick``: a smaller grid for smoke runs)."""
    return _recognizer_rows(quick) + _averaging_rows(quick)


if __name__ == "__main__":  # pragma: no cover - manual use
    for row in run(quick=True):
        print(row)
