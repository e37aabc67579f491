"""GMR fitted on the DTW paths' matched pairs (``GMRModel(rows="pairs")``, issue 11).

The barycentre alignment can return every demonstration's DTW path over the whole set; ``sample_rows`` then
makes one row per matched pair (the original sample at its barycentre sample's time), as DTW barycentre
averaging pools them and the DTW score counts them. Checked here: the paths' form against the subtask
structure (every barycentre index and every original sample matched, monotone unit steps, inside its own
subtask), the rows against a hand-written path, that the option leaves the other results unchanged, and the
generalized trajectory's score on a generated set with a known template (lapsim.learn.synthetic).
"""

from __future__ import annotations

import numpy as np
import pytest

from lapsim.errors import LapsimError
from lapsim.learn import gmr as gmr_mod
from lapsim.learn.dtw import barycentre_alignment, sample_rows
from lapsim.learn.gmr import GMRModel
from lapsim.learn.metrics import generalization_scores
from lapsim.learn.synthetic import make_demonstrations


def _warped_set(interleave: bool):
    rng = np.random.default_rng(3)
    s = np.linspace(0.0, 1.0, 200)
    base = np.stack([np.sin(2 * np.pi * s), np.cos(3 * s)], axis=1)
    X, L, T = [], [], []
    for n in (150, 200, 260):
        w = np.linspace(0.0, 1.0, n) ** rng.uniform(0.7, 1.4)
        X.append(np.stack([np.interp(w, s, base[:, k]) for k in range(2)], axis=1) + 0.01 * rng.normal(size=(n, 2)))
        lab = (w >= 0.5).astype(int)
        if interleave:  # subtask 1 also for a short stretch inside subtask 0: segments that are not contiguous
            lab[(w > 0.2) & (w < 0.25)] = 1
        L.append(lab)
        T.append(np.arange(n) / 50.0)
    return X, L, T


@pytest.mark.parametrize("interleave", [False, True])
def test_paths_match_every_sample_inside_its_subtask_and_leave_the_rest_unchanged(interleave):
    X, L, T = _warped_set(interleave)
    plain = barycentre_alignment(X, L, T)
    *same, paths = barycentre_alignment(X, L, T, return_paths=True)
    for a, b in zip(plain[:4], same[:4]):
        assert (a is None and b is None) or np.array_equal(a, b)
    for ta, tb in zip(plain[4], same[4]):
        assert np.array_equal(ta, tb)
    aligned, _, t_ref, lab, times = plain
    N = t_ref.size
    for m, p in enumerate(paths):
        assert p.ndim == 2 and p.shape[1] == 2 and p.dtype == np.int64
        # every barycentre index matched by every demonstration, every original sample matched
        assert np.array_equal(np.unique(p[:, 0]), np.arange(N))
        assert np.array_equal(np.unique(p[:, 1]), np.arange(len(X[m])))
        # a pair joins a barycentre sample and an original sample of the same subtask
        assert np.array_equal(lab[p[:, 0]], L[m][p[:, 1]])
        for k in np.unique(lab):
            q = p[lab[p[:, 0]] == k]
            own = np.nonzero(L[m] == k)[0]  # the subtask's samples (not contiguous with interleave)
            steps = np.diff(np.column_stack([q[:, 0], np.searchsorted(own, q[:, 1])]), axis=0)
            # within a subtask: a DTW path over its segment (unit steps, never back), from its first pair to its last
            assert np.all((steps >= 0) & (steps <= 1)) and np.all(steps.sum(axis=1) >= 1)
            assert q[0, 1] == own[0] and q[-1, 1] == own[-1]
            assert q[0, 0] == np.nonzero(lab == k)[0][0] and q[-1, 0] == np.nonzero(lab == k)[0][-1]
        # the sample times are the mean barycentre time a sample is matched to
        dt = t_ref[1] - t_ref[0]
        mean_i = np.bincount(p[:, 1], weights=p[:, 0].astype(float)) / np.bincount(p[:, 1])
        assert np.allclose(times[m], t_ref[0] + dt * mean_i)


def test_pair_rows_from_a_hand_written_path():
    t_ref = np.array([0.0, 0.1, 0.2])
    X = [np.array([[1.0], [2.0]]), np.array([[5.0], [6.0], [7.0], [8.0]])]
    paths = [np.array([[0, 0], [1, 0], [2, 1]]), np.array([[0, 0], [0, 1], [1, 2], [2, 3]])]
    aligned = np.zeros((2, 3, 1))
    V, tt, demo, pos = sample_rows(aligned, t_ref, [np.zeros(2), np.zeros(4)], X, paths)
    assert V[:, 0].tolist() == [1.0, 1.0, 2.0, 5.0, 6.0, 7.0, 8.0]  # sample 0 of demo 0 twice: two pairs
    assert tt.tolist() == [0.0, 0.1, 0.2, 0.0, 0.0, 0.1, 0.2]
    assert demo.tolist() == [0, 0, 0, 1, 1, 1, 1] and pos.tolist() == [0, 0, 1, 0, 1, 2, 3]


def test_rows_option_checked_and_a_no_op_on_the_longest_reference():
    s = make_demonstrations(5, 2, 200, seed=4)
    with pytest.raises(LapsimError, match="rows"):
        GMRModel(rows="every").fit(s.demos, rate=s.rate)
    a = GMRModel(n_components=6, primitives="kmeans").fit(s.demos, rate=s.rate)
    b = GMRModel(n_components=6, primitives="kmeans", rows="pairs").fit(s.demos, rate=s.rate)
    assert np.array_equal(a.predict()[0], b.predict()[0])


def test_pairs_rows_count_every_matched_pair_and_beat_the_naive_mean(tmp_path):
    s = make_demonstrations(8, 3, 400, seed=9, warp=0.45, n_pauses=2)
    kw = {**gmr_mod.USER_DEFAULTS, "reference": "average", "k_max": 40}
    g = GMRModel(**kw, rows="pairs").fit(s.demos, rate=s.rate)
    *_, paths = barycentre_alignment(s.demos, [np.zeros(len(x), int) for x in s.demos],
                                     [np.arange(len(x)) / s.rate for x in s.demos], scale=g.scale_,
                                     return_paths=True)
    # one row per matched pair: more rows than samples (the pauses' samples meet runs of the barycentre)
    assert g.labels_.size == sum(len(p) for p in paths) > sum(len(x) for x in s.demos)
    sc = generalization_scores(g.predict()[0], s.demos, s.template)
    assert sc["relative"] <= 0.95, sc
    assert sc["dtw_rmse"] < sc["best_demo_dtw_rmse"], sc
    assert sc["template_dtw_rmse"] < sc["naive_template_dtw_rmse"], sc
    g.save(tmp_path / "m.npz")
    back = GMRModel.load(tmp_path / "m.npz")
    assert back.rows == "pairs" and np.array_equal(back.predict()[0], g.predict()[0])


def test_bench_runs_gmr_on_the_pairs_beside_gmr_through_the_user_path(tmp_path):
    import json

    from lapsim.bench import learn_real

    s = make_demonstrations(5, 2, 150, seed=6, warp=0.45)
    csvs = []
    for i, d in enumerate(s.demos):  # in mm, as the LASA files are written
        csvs.append(tmp_path / "csv" / f"demo{i}.csv")
        csvs[-1].parent.mkdir(exist_ok=True)
        learn_real._write_csv(csvs[-1], ["t", "x", "y", "z"],
                              np.column_stack([np.arange(len(d)) / s.rate, 1e3 * d, np.zeros(len(d))]))
    mp = tmp_path / "csv" / "mapping.json"
    mp.write_text(json.dumps({"task": "gen", "robot": "hand", "time": "t", "length_unit": "mm",
                              "arms": {"hand": {"tip_position": ["x", "y", "z"]}}}))
    assert "gmr_pairs" not in learn_real.DEFAULT_METHODS
    rows = learn_real.score_user_path(csvs, mp, tmp_path / "work", {"hand": ["x", "y", "z"]},
                                      methods=("gmr", "gmr_pairs"))
    assert [r["method"] for r in rows] == ["gmr", "gmr_pairs"]
    assert all(0.0 < r["relative"] < 1.0 for r in rows), rows
    # the option reached the fitted model the user's file holds (the user default beside it)
    from lapsim.learn import load

    got = {m: load(tmp_path / "work" / f"{m}.npz").parts[0].model.rows for m in ("gmr", "gmr_pairs")}
    assert got == {"gmr": gmr_mod.USER_DEFAULTS.get("rows", "samples"), "gmr_pairs": "pairs"}
