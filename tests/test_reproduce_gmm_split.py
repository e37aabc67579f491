"""`lapsim reproduce gmm-table`'s added row: adaptive mean shift with its modes split in time
(GMRModel(split_in_time=True)) beside the paper's pipeline, with its spread over the folds and a paired
verdict against the paper's adaptive method; the paper's rows and verdict are left as they were."""

from __future__ import annotations

import math

import numpy as np

from lapsim.commands.reproduce import learning as R
from lapsim.demos import load_set

from test_reproduce import ARMS, write_set


def test_split_in_time_is_a_row_with_spread_and_verdict(tmp_path):
    from lapsim.commands.reproduce.gmm_table import GMM_ADDED
    from lapsim.learn.adapters import demoset_arrays
    from lapsim.learn.gmr import GMRModel
    from lapsim.learn.metrics import eq14_rms, paired_comparison

    path = write_set(tmp_path / "main", 6)
    res = R.gmm_table([("main", path)], folds=3, seed=4, equal_k=False)
    s = res["sets"][0]
    assert GMM_ADDED == ("adaptive_split",) and s["added_methods"] == ["adaptive_split"]
    assert s["methods"] == list(R.GMM_METHODS)  # the paper's rows unchanged
    name = "split in time < adaptive"
    for arm in ARMS:
        row = s["summary"]["adaptive_split"][arm]
        assert row["eq14_deg"]["n"] == 3 and row["eq14_deg"]["sd"] >= 0 and row["held_eq14_deg"]["n"] == 3
        for measure, key in (("in_sample", "eq14_deg"), ("held_out", "held_eq14_deg")):
            va = [e["arms"][arm]["adaptive_split"][key] for e in s["per_fold"]]
            vb = [e["arms"][arm]["adaptive"][key] for e in s["per_fold"]]
            assert s["comparisons"]["added"][measure][name][arm] == paired_comparison(va, vb)
    # the row is the split model: fold 1's right arm refitted by hand, in deg and mm as the table fits
    entry = s["per_fold"][1]
    d = demoset_arrays(load_set(path), arm="right", space="joint")
    fac = np.array([180 / math.pi if u == "rad" else 1000.0 for u in d.units])
    idx = entry["train"]
    model = GMRModel(random_state=4 + 1, pca_scale="covariance", split_in_time=True).fit(
        [d.arrays[i] * fac for i in idx], [d.labels[i] for i in idx], times=[d.times[i] for i in idx],
        names=d.names, units=["mm" if u == "m" else "deg" for u in d.units])
    rot = [i for i, u in enumerate(d.units) if u == "rad"]
    got = entry["arms"]["right"]["adaptive_split"]
    assert got["K"] == model.K_
    assert math.isclose(got["eq14_deg"], eq14_rms(model.predict()[0], model.aligned_, rot), rel_tol=1e-9)
    # the row's fit, and only it, splits in time
    from lapsim.commands.reproduce.gmm_table import _fold_fits

    X = [x * fac for x in d.arrays]
    one = _fold_fits(X, d.labels, d.times, d.names, ["mm" if u == "m" else "deg" for u in d.units], idx,
                     entry["held_out"], 5, "covariance", False, (rot, [2], 1.0, 1.0))
    assert {m: one[m]["model"].split_in_time for m in one} == {**{m: False for m in R.GMM_METHODS},
                                                               "adaptive_split": True}
    text = R.format_gmm_table(res)
    assert "Adaptive, split in time" in text
    assert f"[lapsim's addition, held-out] {name}, left:" in text
    assert res["verdict"].count("comparisons in the paper's favour") == 2  # own K, in-sample and held-out only
