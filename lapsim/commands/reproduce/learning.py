"""``lapsim reproduce EXPERIMENT``: the papers' result tables rebuilt on lapsim's demonstration sets, with the
papers' own figures printed beside ours.

Experiments (each registered in :data:`EXPERIMENTS` with its argument adder and handler, so that the command
line wires them all with :func:`add_reproduce_arguments`, and other packages can add theirs beside):

- ``gmm-table`` -- Table 1 and Table 2 of the IRAS trainer paper (000): for the left and right instruments,
  the RMS error of Eq. 14 (rotational joints in degrees; translations in mm as well) of GMM/GMR with motion
  primitives from adaptive mean shift, from k-means with the same K, from fixed-bandwidth mean shift with the
  same h0, and from adaptive mean shift without PCA; with K and h0. Each instrument is modelled on its own
  joints (pitch, yaw, insertion, roll, handle), as the paper's left and right models. The error is measured
  as the paper does (in-sample, against the DTW-aligned demonstrations the model was fitted on), over several
  random subsets of the demonstrations (mean and standard deviation), and also on the demonstrations each
  subset leaves out (held-out: each aligned to the model by DTW, then scored). The shipped tissue-division set
  gives the main rows, the clip-deployment sets extra rows.
- ``keypoints`` -- the key-point paper's (001) comparison: the pipeline with PCA (Gen-1) and without it (Gen-2,
  the earlier method), the cumulative RMSE of Fig. 4/5 (each generalized trajectory against every
  demonstration, each demonstration against the others; linear time scaling to the average length, as the
  paper) and the per-step processing times of Table 1, over repeated runs (mean and standard deviation).

Numbers are what comes out of our data; nothing is tuned to reach the paper's.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from lapsim.demos import shipped_sets_dir
from lapsim.errors import LapsimError
from lapsim.io import atomic_write_bytes, json_ready

__all__ = ["EXPERIMENTS", "PAPER_GMM", "PAPER_KEYPOINTS", "add_reproduce_arguments", "add_gmm_table_arguments",
           "run_gmm_table", "gmm_table", "format_gmm_table", "add_keypoints_arguments", "run_keypoints",
           "keypoints_table", "format_keypoints_table", "shipped_set"]


# ---- the papers' own figures ---------------------------------------------------------------------------
PAPER_GMM = {
    "source": "000_f6df704dfe16cc98 (IRAS trainer, GMM/GMR), Tables 1 and 2, text of Sect. Experiments",
    "set": "tissue division, 22 demonstrations, 8.3 Hz",
    "rms_rotational_deg": {  # (left, right)
        "adaptive": (3.05, 3.08), "kmeans": (3.08, 3.66), "fixed": (3.13, 3.19), "adaptive_no_pca": (3.14, 3.77)},
    "K": {"adaptive": (8, 13), "kmeans": (8, 13), "fixed": (6, 14), "adaptive_no_pca": (None, None)},
    "h0": (10.97, 9.95),
}
PAPER_KEYPOINTS = {
    "source": "001_5d13be90498edefe (key points + discrete HMM), Table 1, Fig. 4/5",
    "experiments": {"1": "12 trajectories, 6-D tool pose (painting)", "2": "5 trajectories, 6-D tool pose"},
    "stage_times_s": {  # (experiment 1, experiment 2), mean and sd of ten MATLAB runs, with PCA
        "preprocessing": ((11.607, 1.759), (4.274, 0.648)),
        "initial_keypoints": ((9.434, 2.016), (3.537, 1.048)),
        "hmm_discretization": ((29.189, 3.66), (7.274, 1.107)),
        "hmm_training_inference": ((19.325, 8.706), (15.556, 13.64)),
        "dtw_alignment": ((84.854, 22.954), (21.167, 4.89)),
        "weighting_interpolation": ((0.789, 0.342), (0.788, 0.209)),
    },
    "total_s": {"with_pca": (155.198, 52.597), "earlier_method_without_pca": (404.045, 245.726)},
    "cumulative_rmse": "Fig. 4/5 (values only drawn): Gen-1 (with PCA) lowest, below Gen-2 (earlier method) "
                       "and below every demonstration",
}

GMM_METHODS = ("adaptive", "kmeans", "fixed", "adaptive_no_pca")
GMM_LABELS = {"adaptive": "Adaptive mean shift", "kmeans": "K-means (same K)", "fixed": "Fixed bandwidth (h0)",
              "adaptive_no_pca": "Adaptive, without PCA"}
KP_STAGES = ("preprocessing", "initial_keypoints", "hmm_discretization", "hmm_training_inference", "dtw_alignment",
             "weighting_interpolation")


def shipped_set(name: str) -> Path:
    """The path of a shipped demonstration set (``demos/NAME`` of the repository)."""
    return shipped_sets_dir() / name


def _progress(msg: str, enabled: bool) -> None:
    if enabled:
        print(msg, file=sys.stderr, flush=True)


def _mean_sd(values) -> dict:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return {"mean": None, "sd": None, "n": 0}
    return {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if v.size > 1 else 0.0, "n": int(v.size)}


def _fmt(ms: dict | None, digits: int = 2) -> str:
    if not ms or ms.get("mean") is None:
        return "-"
    if ms.get("n", 1) > 1:
        return f"{ms['mean']:.{digits}f} +- {ms['sd']:.{digits}f}"
    return f"{ms['mean']:.{digits}f}"



def _prepare_out(out) -> Path | None:
    if out is None:
        return None
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise LapsimError(f"{out}: exists and is not a folder (--out needs a folder)")
    parent = out.parent if str(out.parent) else Path(".")
    if not out.exists() and not parent.is_dir():
        raise LapsimError(f"{out}: cannot create the output folder, {parent} does not exist")
    out.mkdir(exist_ok=True)
    return out


def _write_json(path: Path, obj) -> None:
    atomic_write_bytes(path, (json.dumps(json_ready(obj), indent=2, allow_nan=False) + "\n").encode("utf-8"))


def _load(path, what: str):
    from lapsim.commands.learn import load_demoset

    p = Path(path)
    if not p.exists():
        raise LapsimError(f"{p}: the {what} set is missing (record it with 'lapsim record', or pass another "
                          "folder with --demos)")
    return load_demoset(p)


# ================================================================================ gmm-table

def _gmm_fit_all(X, L, T, names, units, seed: int) -> tuple[dict, dict]:
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):  # k-means and BLAS on tiny problems: threads only oversubscribe the cores
        return _gmm_fit_all_inner(X, L, T, names, units, seed)


def _gmm_fit_all_inner(X, L, T, names, units, seed: int) -> tuple[dict, dict]:
    """The four models; a fit that fails is recorded as its error message (k-means and fixed bandwidth need
    the adaptive fit's K and h0, so they fail with it)."""
    from lapsim.learn.gmr import GMRModel

    out: dict[str, Any] = {}
    times: dict[str, float | None] = {}
    t0 = time.perf_counter()
    try:
        a = GMRModel(primitives="adaptive", pca=True, random_state=seed).fit(X, L, times=T, names=names, units=units)
    except LapsimError as exc:
        msg = f"adaptive fit failed: {exc}"
        return {m: msg for m in GMM_METHODS}, {m: None for m in GMM_METHODS}
    out["adaptive"], times["adaptive"] = a, time.perf_counter() - t0
    for key, kw in (("kmeans", dict(primitives="kmeans", n_components=a.K_)),
                    ("fixed", dict(primitives="fixed", bandwidth=a.h0_)),
                    ("adaptive_no_pca", dict(primitives="adaptive", pca=False))):
        t0 = time.perf_counter()
        try:
            out[key] = GMRModel(random_state=seed, **kw).fit(X, L, times=T, names=names, units=units)
            times[key] = time.perf_counter() - t0
        except LapsimError as exc:
            out[key], times[key] = f"{key} fit failed: {exc}", None
    return out, times


def gmm_table(sets: Sequence[tuple[str, str | Path]], *, n_subsets: int = 5, leave_out: int = 4, seed: int = 0,
              figures_dir: Path | None = None, progress: bool = False) -> dict:
    """Table 1 and 2 of the IRAS paper on ``sets`` ((label, folder) pairs; the first is the main set).

    For every set: ``n_subsets`` random subsets of ``M - leave_out`` demonstrations (all of them, once, when
    ``leave_out`` is 0 or the set is too small), each instrument fitted by the four methods; the RMS of Eq. 14
    in-sample (rotational deg, translation mm) and on the left-out demonstrations, K and h0; mean and sd over
    the subsets; the paper's figures beside; and whether the paper's ordering holds."""
    from lapsim.learn.adapters import demoset_arrays
    from lapsim.learn.metrics import align_to_model, rms_report

    if isinstance(n_subsets, bool) or int(n_subsets) < 1:
        raise LapsimError(f"gmm-table: the number of subsets must be >= 1, got {n_subsets!r}")
    if int(leave_out) < 0:
        raise LapsimError(f"gmm-table: --leave-out must be >= 0, got {leave_out!r}")
    rng = np.random.default_rng(seed)
    result: dict[str, Any] = {"experiment": "gmm-table", "paper": PAPER_GMM, "seed": int(seed),
                              "n_subsets": int(n_subsets), "leave_out": int(leave_out), "sets": []}
    t_all = time.perf_counter()
    for si, (label, path) in enumerate(sets):
        ds = _load(path, label)
        M = len(ds)
        lo = int(leave_out) if M - int(leave_out) >= 3 else 0
        n_sub = int(n_subsets) if lo > 0 else 1
        subsets = [np.sort(rng.choice(M, M - lo, replace=False)) for _ in range(n_sub)] if lo else [np.arange(M)]
        arms = list(ds.arms)
        rows: dict[str, dict[str, dict[str, list]]] = {
            m: {a: {"rot": [], "lin": [], "rot_held": [], "lin_held": [], "K": [], "h0": [], "fit_s": []}
                for a in arms} for m in GMM_METHODS}
        per_subset = []
        arm_data = {}
        for arm in arms:
            d = demoset_arrays(ds, arm=arm, space="joint")
            arm_data[arm] = (d.arrays, d.labels, d.times, d.names, d.units)
        _progress(f"gmm-table: {label} ({ds.task}, {M} demonstrations, {n_sub} subset(s) of {M - lo})", progress)
        for s_i, idx in enumerate(subsets):
            held = np.setdiff1d(np.arange(M), idx)
            entry = {"train": [int(i) for i in idx], "held_out": [int(i) for i in held], "arms": {}}
            for arm in arms:
                X, L, T, names, units = arm_data[arm]
                models, fit_s = _gmm_fit_all([X[i] for i in idx], [L[i] for i in idx], [T[i] for i in idx],
                                             names, units, seed + s_i)
                entry["arms"][arm] = {}
                for m, model in models.items():
                    if isinstance(model, str):
                        row = rows[m][arm]
                        for key in row:
                            row[key].append(None)
                        entry["arms"][arm][m] = {"error": model}
                        continue
                    mean, cov = model.predict()
                    r = rms_report(mean, model.aligned_, names, units)
                    rh = None
                    if held.size:
                        al = np.stack([align_to_model(model, X[i], L[i]) for i in held])
                        rh = rms_report(mean, al, names, units)
                    row = rows[m][arm]
                    row["rot"].append(r["rotational_deg"])
                    row["lin"].append(r["translation_mm"])
                    row["rot_held"].append(None if rh is None else rh["rotational_deg"])
                    row["lin_held"].append(None if rh is None else rh["translation_mm"])
                    row["K"].append(model.K_)
                    row["h0"].append(model.h0_)
                    row["fit_s"].append(fit_s[m])
                    entry["arms"][arm][m] = {"rotational_deg": r["rotational_deg"], "translation_mm": r["translation_mm"],
                                             "held_out_rotational_deg": None if rh is None else rh["rotational_deg"],
                                             "held_out_translation_mm": None if rh is None else rh["translation_mm"],
                                             "K": model.K_, "h0": model.h0_, "fit_s": fit_s[m]}
                    if figures_dir is not None and s_i == 0 and m == "adaptive":
                        from lapsim.learn.figures import gmr_figure

                        png = gmr_figure(model.t_, mean, cov, model.priors_, model.means_, model.covariances_,
                                         names, units, aligned=model.aligned_,
                                         title=f"{label}: {arm} instrument, adaptive mean shift, K = {model.K_}")
                        atomic_write_bytes(figures_dir / f"gmm_fig6_{label}_{arm}.png", png)
                _progress(f"  subset {s_i + 1}/{n_sub}, {arm}: " + ", ".join(
                    f"{m} {entry['arms'][arm][m]['rotational_deg']:.2f} deg (K={entry['arms'][arm][m]['K']})"
                    if "error" not in entry["arms"][arm][m] else f"{m} FAILED" for m in GMM_METHODS), progress)
            per_subset.append(entry)
        summary = {m: {a: {"rotational_deg": _mean_sd(rows[m][a]["rot"]), "translation_mm": _mean_sd(rows[m][a]["lin"]),
                           "held_out_rotational_deg": _mean_sd(rows[m][a]["rot_held"]),
                           "held_out_translation_mm": _mean_sd(rows[m][a]["lin_held"]),
                           "K": _mean_sd(rows[m][a]["K"]), "h0": _mean_sd(rows[m][a]["h0"]),
                           "fit_s": _mean_sd(rows[m][a]["fit_s"])} for a in arms} for m in GMM_METHODS}
        ordering = _gmm_ordering(rows, arms)
        result["sets"].append({"label": label, "path": str(ds.path), "task": ds.task, "robot": ds.robot,
                               "complete": ds.complete, "n_demos": M, "subset_size": M - lo, "n_subsets": n_sub, "arms": arms,
                               "summary": summary, "ordering": ordering, "per_subset": per_subset})
    result["wall_s"] = time.perf_counter() - t_all
    main = result["sets"][0]["ordering"]
    result["verdict"] = _gmm_verdict(result["sets"][0]["label"], main)
    if figures_dir is not None:
        _gmm_bars(result, figures_dir)
    return result


def _gmm_ordering(rows, arms) -> dict:
    """Each comparison of the paper, per arm: on the mean in-sample RMS, and in how many subsets (paired)."""
    checks = {"adaptive < kmeans": ("adaptive", "kmeans"), "adaptive < fixed": ("adaptive", "fixed"),
              "with PCA < without PCA": ("adaptive", "adaptive_no_pca")}
    out = {}
    for name, (a, b) in checks.items():
        out[name] = {}
        for arm in arms:
            pairs = [(x, y) for x, y in zip(rows[a][arm]["rot"], rows[b][arm]["rot"]) if x is not None and y is not None]
            ra = np.asarray([x for x, _ in pairs], dtype=np.float64)
            rb = np.asarray([y for _, y in pairs], dtype=np.float64)
            if not pairs:
                out[name][arm] = {"holds_on_mean": False, "subsets_where_it_holds": 0, "n_subsets": 0,
                                  "difference_deg": None}
                continue
            out[name][arm] = {"holds_on_mean": bool(ra.mean() < rb.mean()),
                              "subsets_where_it_holds": int(np.sum(ra < rb)), "n_subsets": int(ra.size),
                              "difference_deg": float(rb.mean() - ra.mean())}
    return out


def _gmm_verdict(label: str, ordering: dict) -> str:
    parts, n_hold, n_all = [], 0, 0
    for name, per_arm in ordering.items():
        bits = []
        for arm, r in per_arm.items():
            n_all += 1
            n_hold += r["holds_on_mean"]
            bits.append(f"{arm} {'holds' if r['holds_on_mean'] else 'does NOT hold'} "
                        f"({r['subsets_where_it_holds']}/{r['n_subsets']} subsets)")
        parts.append(f"{name}: " + ", ".join(bits))
    overall = ("holds in full" if n_hold == n_all else "does not hold at all" if n_hold == 0
               else f"holds only in part ({n_hold} of {n_all} comparisons)")
    return f"On {label}, the paper's ordering {overall}. " + "; ".join(parts) + "."


def _gmm_bars(result: dict, figures_dir: Path) -> None:
    from lapsim.learn.figures import _figure, _png

    for s in result["sets"]:
        arms = s["arms"]
        fig = _figure(8.0, 3.6)
        ax = fig.subplots()
        width = 0.8 / len(GMM_METHODS)
        for j, m in enumerate(GMM_METHODS):
            means = [s["summary"][m][a]["rotational_deg"]["mean"] for a in arms]
            sds = [s["summary"][m][a]["rotational_deg"]["sd"] for a in arms]
            x = np.arange(len(arms)) + (j - (len(GMM_METHODS) - 1) / 2) * width
            ax.bar(x, means, width, yerr=sds, label=GMM_LABELS[m], capsize=3)
            paper = PAPER_GMM["rms_rotational_deg"][m]
            if s is result["sets"][0]:
                ax.plot(x[: len(paper)], paper[: len(arms)], "k_", ms=14, mew=2)
        ax.set_xticks(np.arange(len(arms)))
        ax.set_xticklabels(arms)
        ax.set_ylabel("RMS, rotational joints (deg)")
        ax.set_title(f"{s['label']}: Eq. 14 RMS, mean +- sd over {s['n_subsets']} subsets"
                     + (" (black: paper)" if s is result["sets"][0] else ""), fontsize=9)
        ax.legend(fontsize=7)
        fig.tight_layout()
        atomic_write_bytes(figures_dir / f"gmm_table_{s['label']}.png", _png(fig))


def format_gmm_table(result: dict) -> str:
    """The tables as text: ours (mean +- sd) beside the paper's, per instrument."""
    lines = []
    for si, s in enumerate(result["sets"]):
        arms = s["arms"]
        main = si == 0
        head = f"{s['label']} ({s['task']}, {s['n_demos']} demonstrations; {s['n_subsets']} subset(s) of " \
               f"{s['subset_size']})" + ("" if s["complete"] else " -- INCOMPLETE set (its recording is unfinished)")
        lines.append(head)
        lines.append("-" * len(head))
        cols = ["method"] + [f"{a}: ours in-sample deg" for a in arms] + ([f"{a}: paper" for a in arms[:2]] if main else []) \
            + [f"{a}: held-out deg" for a in arms] + [f"{a}: ours mm" for a in arms] + [f"{a}: K" for a in arms]
        table = [cols]
        for m in GMM_METHODS:
            r = [GMM_LABELS[m]]
            r += [_fmt(s["summary"][m][a]["rotational_deg"]) for a in arms]
            if main:
                r += [f"{v:.2f}" for v in PAPER_GMM["rms_rotational_deg"][m][: len(arms)]]
            r += [_fmt(s["summary"][m][a]["held_out_rotational_deg"]) for a in arms]
            r += [_fmt(s["summary"][m][a]["translation_mm"]) for a in arms]
            r += [_fmt(s["summary"][m][a]["K"], 1) for a in arms]
            table.append(r)
        widths = [max(len(row[i]) for row in table) for i in range(len(cols))]
        for row in table:
            lines.append("  ".join(c.ljust(w) for c, w in zip(row, widths)))
        h0 = ", ".join(f"{a} {_fmt(s['summary']['adaptive'][a]['h0'], 3)}" for a in arms)
        k_ad = ", ".join(f"{a} {_fmt(s['summary']['adaptive'][a]['K'], 1)}" for a in arms)
        lines.append(f"h0 (plug-in, standardized latent units): {h0}" +
                     (f"   paper: left {PAPER_GMM['h0'][0]}, right {PAPER_GMM['h0'][1]} (its latent units)" if main else ""))
        lines.append(f"K (adaptive): {k_ad}" + (f"   paper: left {PAPER_GMM['K']['adaptive'][0]}, right "
                                                f"{PAPER_GMM['K']['adaptive'][1]}; fixed bandwidth 6 / 14" if main else ""))
        for name, per_arm in s["ordering"].items():
            lines.append(f"  {name}: " + ", ".join(
                f"{a} {'yes' if r['holds_on_mean'] else 'no'} ({r['subsets_where_it_holds']}/{r['n_subsets']}, "
                + (f"diff {r['difference_deg']:+.3f} deg)" if r["difference_deg"] is not None else "no fit)")
                for a, r in per_arm.items()))
        lines.append("")
    lines.append("in-sample: Eq. 14 against the training demonstrations DTW-aligned to the reference demonstration "
                 "(the paper's measure); held-out: the left-out demonstrations DTW-aligned to the model's own mean "
                 "(which favours the model: the two columns are not comparable with each other).")
    lines.append(result["verdict"])
    return "\n".join(lines)


def _default_gmm_sets(demos, extra, no_extra: bool) -> tuple[list[tuple[str, Path]], list[str]]:
    notes = []
    main = Path(demos) if demos else shipped_set("tissue_division")
    sets = [(main.name or "main", main)]
    if no_extra:
        return sets, notes
    if extra:
        sets += [(Path(e).name, Path(e)) for e in extra]
    else:
        for name in ("clip_deployment_s2", "clip_deployment_s3"):
            p = shipped_set(name)
            if p.is_dir():
                sets.append((name, p))
            else:
                notes.append(f"extra set {p} not found; skipped")
    return sets, notes


def add_gmm_table_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--demos", default=None, metavar="DIR",
                        help="main set (default: the shipped demos/tissue_division)")
    parser.add_argument("--extra", action="append", default=None, metavar="DIR",
                        help="extra sets as extra rows (repeatable; default: the shipped clip_deployment_s2 and "
                             "clip_deployment_s3 where present)")
    parser.add_argument("--no-extra", action="store_true", help="the main set only")
    parser.add_argument("--subsets", type=int, default=5,
                        help="random subsets of the demonstrations (default: %(default)s; --quick: 2)")
    parser.add_argument("--leave-out", type=int, default=4,
                        help="demonstrations each subset leaves out, scored held-out (default: %(default)s, i.e. "
                             "18 of 22)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the subsets and the fits (default: %(default)s)")
    parser.add_argument("--out", default="reproduce-out", metavar="DIR",
                        help="folder for gmm_table.json and the figures (default: %(default)s)")
    parser.add_argument("--quick", action="store_true", help="2 subsets on the main set, 1 on the extra sets")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


def run_gmm_table(args: argparse.Namespace) -> int:
    sets, notes = _default_gmm_sets(args.demos, args.extra, args.no_extra)
    out = _prepare_out(args.out)
    n_sub = 2 if args.quick else args.subsets
    result = gmm_table(sets[:1], n_subsets=n_sub, leave_out=args.leave_out, seed=args.seed, figures_dir=out,
                       progress=not args.quiet)
    if len(sets) > 1:
        extra = gmm_table(sets[1:], n_subsets=1 if args.quick else n_sub, leave_out=args.leave_out,
                          seed=args.seed + 1, figures_dir=None, progress=not args.quiet)
        result["sets"] += extra["sets"]
        result["wall_s"] += extra["wall_s"]
        if out is not None:
            _gmm_bars(result, out)
    result["notes"] = notes
    result["quick"] = bool(args.quick)
    text = format_gmm_table(result)
    print(text)
    for n in notes:
        print(f"note: {n}")
    if out is not None:
        _write_json(out / "gmm_table.json", result)
        print(f"written: {out / 'gmm_table.json'} and figures in {out} ({result['wall_s']:.1f} s)")
    return 0


# ================================================================================ keypoints

def keypoints_table(sets: Sequence[tuple[str, str | Path, int | None]], *, repeats: int = 5, arm: str | None = None,
                    space: str = "tip", seed: int = 0, figures_dir: Path | None = None, progress: bool = False) -> dict:
    """The key-point paper's comparison on ``sets`` ((label, folder, n demonstrations or None for all)).

    Each of ``repeats`` runs draws its demonstrations (a random subset of n when n < M) and seeds, fits the
    pipeline with PCA (Gen-1) and without (Gen-2), and records the per-stage times and the cumulative RMSE
    (positions mm and angles deg, linear time scaling)."""
    from lapsim.commands.learn import keypoint_display
    from lapsim.learn.adapters import demoset_arrays
    from lapsim.learn.keypoints import KeypointModel
    from lapsim.learn.kp_metrics import cumulative_rmse

    if isinstance(repeats, bool) or int(repeats) < 1:
        raise LapsimError(f"keypoints: the number of repeats must be >= 1, got {repeats!r}")
    rng = np.random.default_rng(seed)
    result: dict[str, Any] = {"experiment": "keypoints", "paper": PAPER_KEYPOINTS, "seed": int(seed),
                              "repeats": int(repeats), "space": space, "sets": []}
    t_all = time.perf_counter()
    for label, path, n in sets:
        ds = _load(path, label)
        a = arm if arm is not None else ds.arms[0]
        if a not in ds.arms:
            raise LapsimError(f"{ds.path}: unknown arm {a!r} (arms: {', '.join(ds.arms)})")
        M = len(ds)
        n_use = M if n is None or n >= M else int(n)
        if n_use < 2:
            raise LapsimError(f"{ds.path}: the key-point pipeline needs at least 2 demonstrations")
        data = demoset_arrays(ds, arm=a, space=space, orientation=space == "tip")
        arrays_all, units = data.arrays, data.units
        runs = []
        _progress(f"keypoints: {label} ({ds.task}, {n_use} of {M} demonstrations, arm {a}, {repeats} runs)", progress)
        for r in range(int(repeats)):
            idx = np.arange(M) if n_use == M else np.sort(rng.choice(M, n_use, replace=False))
            X = [arrays_all[i] for i in idx]
            run = {"demos": [int(i) for i in idx]}
            gens = {}
            for key, pca in (("gen1_pca", True), ("gen2_no_pca", False)):
                try:
                    model = KeypointModel(pca=pca, rate=ds.rate, random_state=seed + r).fit(X)
                except LapsimError as exc:
                    run[key] = {"error": str(exc)}
                    continue
                gens[key] = np.asarray(model.generalized_trajectory_)
                run[key] = {"timings_s": {s: float(model.timings_[s]) for s in KP_STAGES},
                            "total_s": float(model.timings_["total"]), "n_states": int(model.n_states_)}
            if len(gens) < 2:
                run["error"] = "; ".join(f"{k}: {run[k]['error']}" for k in ("gen1_pca", "gen2_no_pca")
                                         if "error" in run[k])
                runs.append(run)
                _progress(f"  run {r + 1}/{repeats}: FAILED ({run['error']})", progress)
                continue
            Xd = keypoint_display(X, space, units)
            c1 = cumulative_rmse(gens["gen1_pca"] * _display_row(units), Xd, align="linear")
            c2 = cumulative_rmse(gens["gen2_no_pca"] * _display_row(units), Xd, align="linear")
            run["cumulative_rmse"] = {"gen1_pca": c1["generalized"], "gen2_no_pca": c2["generalized"],
                                      "demos": c1["demos"]}
            run["gen1_below_every_demo"] = bool(c1["generalized"] < min(c1["demos"]))
            run["gen1_below_gen2"] = bool(c1["generalized"] < c2["generalized"])
            run["max_abs_difference_gen1_gen2"] = float(np.max(np.abs(gens["gen1_pca"] - gens["gen2_no_pca"])))
            runs.append(run)
            _progress(f"  run {r + 1}/{repeats}: Gen-1 {c1['generalized']:.1f}, Gen-2 {c2['generalized']:.1f}, "
                      f"demos {min(c1['demos']):.1f}..{max(c1['demos']):.1f}; total "
                      f"{run['gen1_pca']['total_s']:.2f} s / {run['gen2_no_pca']['total_s']:.2f} s", progress)
            if figures_dir is not None and r == 0:
                from lapsim.learn.figures import cumulative_rmse_figure

                labels = ["Gen-1", "Gen-2"] + [f"X{j + 1}" for j in range(len(X))]
                png = cumulative_rmse_figure(labels, [c1["generalized"], c2["generalized"], *c1["demos"]],
                                             highlight=["Gen-1", "Gen-2"], ylabel="cumulative RMSE (mm, deg)",
                                             title=f"{label}: cumulative RMSE (Fig. 4/5), run 1")
                atomic_write_bytes(figures_dir / f"keypoints_cumrmse_{label}.png", png)
        failures = [f"run {j + 1}: {run['error']}" for j, run in enumerate(runs) if "error" in run]
        all_runs, runs = runs, [run for run in runs if "error" not in run]
        summary = {"n_runs": len(all_runs), "n_failed": len(failures), "failures": failures}
        for key in ("gen1_pca", "gen2_no_pca"):
            summary[key] = {"stages_s": {s: _mean_sd([run[key]["timings_s"][s] for run in runs]) for s in KP_STAGES},
                            "total_s": _mean_sd([run[key]["total_s"] for run in runs]),
                            "cumulative_rmse": _mean_sd([run["cumulative_rmse"][key] for run in runs]),
                            "n_states": _mean_sd([run[key]["n_states"] for run in runs])}
        summary["demos_cumulative_rmse"] = {
            "min": _mean_sd([min(run["cumulative_rmse"]["demos"]) for run in runs]),
            "median": _mean_sd([float(np.median(run["cumulative_rmse"]["demos"])) for run in runs]),
            "max": _mean_sd([max(run["cumulative_rmse"]["demos"]) for run in runs])}
        ordering = {"gen1 < every demonstration": sum(run["gen1_below_every_demo"] for run in runs),
                    "gen1 < gen2": sum(run["gen1_below_gen2"] for run in runs), "n_runs": len(runs),
                    "gen1 identical to gen2 (max abs difference < 1e-9)":
                        sum(run["max_abs_difference_gen1_gen2"] < 1e-9 for run in runs)}
        result["sets"].append({"label": label, "path": str(ds.path), "task": ds.task, "robot": ds.robot,
                               "complete": ds.complete, "arm": a,
                               "n_demos_set": M, "n_demos_used": n_use, "rate_hz": ds.rate,
                               "lengths": [len(d) for d in ds.demos], "summary": summary, "ordering": ordering,
                               "runs": all_runs})
    result["wall_s"] = time.perf_counter() - t_all
    result["verdict"] = _kp_verdict(result)
    return result


def _display_row(units) -> np.ndarray:
    from lapsim.learn.figures import display_factors

    return display_factors(units)[0][None, :]


def _kp_verdict(result: dict) -> str:
    parts = []
    for s in result["sets"]:
        o = s["ordering"]
        n = o["n_runs"]
        parts.append(f"{s['label']}: Gen-1 below every demonstration in {o['gen1 < every demonstration']}/{n} runs, "
                     f"below Gen-2 in {o['gen1 < gen2']}/{n} (identical to Gen-2 in "
                     f"{o['gen1 identical to gen2 (max abs difference < 1e-9)']}/{n})"
                     + (f", {s['summary']['n_failed']} of {s['summary']['n_runs']} runs failed"
                        if s["summary"]["n_failed"] else ""))
    holds = all(s["ordering"]["n_runs"] > 0 and s["ordering"]["gen1 < every demonstration"] == s["ordering"]["n_runs"]
                and s["ordering"]["gen1 < gen2"] == s["ordering"]["n_runs"] for s in result["sets"])
    return ("The paper's ordering (Gen-1 < Gen-2 and Gen-1 < every demonstration) "
            + ("holds on our data. " if holds else "does NOT hold on our data. ") + "; ".join(parts) + ".")


def format_keypoints_table(result: dict) -> str:
    lines = []
    p = PAPER_KEYPOINTS
    for s in result["sets"]:
        # beside the paper's experiment closest in size (experiment 1: 12 trajectories, experiment 2: 5)
        exp = "2" if abs(s["n_demos_used"] - 5) < abs(s["n_demos_used"] - 12) else "1"
        head = (f"{s['label']} ({s['task']}, {s['robot']}, arm {s['arm']}, {s['n_demos_used']} of {s['n_demos_set']} "
                f"demonstrations, {result['space']} space; beside the paper's experiment {exp}, the closest in size)"
                + ("" if s["complete"] else " -- INCOMPLETE set (its recording is unfinished)"))
        lines += [head, "-" * len(head)]
        g1, g2 = s["summary"]["gen1_pca"], s["summary"]["gen2_no_pca"]
        rows = [["step", "ours with PCA (s)", "ours without PCA (s)", f"paper exp. {exp} with PCA (s)"]]
        for st in KP_STAGES:
            pm, psd = p["stage_times_s"][st][int(exp) - 1]
            rows.append([st, _fmt(g1["stages_s"][st], 3), _fmt(g2["stages_s"][st], 3), f"{pm:.3f} +- {psd:.3f}"])
        rows.append(["total", _fmt(g1["total_s"], 3), _fmt(g2["total_s"], 3),
                     f"{p['total_s']['with_pca'][int(exp) - 1]:.3f} (earlier method "
                     f"{p['total_s']['earlier_method_without_pca'][int(exp) - 1]:.3f})"])
        widths = [max(len(r[c]) for r in rows) for c in range(4)]
        lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
        d = s["summary"]["demos_cumulative_rmse"]
        lines.append(f"cumulative RMSE (mm, deg): Gen-1 {_fmt(g1['cumulative_rmse'], 1)}, Gen-2 "
                     f"{_fmt(g2['cumulative_rmse'], 1)}; demonstrations min {_fmt(d['min'], 1)}, median "
                     f"{_fmt(d['median'], 1)}, max {_fmt(d['max'], 1)}")
        lines.append(f"HMM states: {_fmt(g1['n_states'], 1)}   paper: {p['cumulative_rmse']}")
        for f in s["summary"]["failures"]:
            lines.append(f"failed: {f}")
        lines.append("")
    lines.append(result["verdict"])
    return "\n".join(lines)


def add_keypoints_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--demos", action="append", default=None, metavar="DIR",
                        help="sets to run, as the paper's experiments 1 and 2 (repeatable; default: the shipped "
                             "tissue_division tip poses, 12 demonstrations drawn per run, and pin_transfer, all 5)")
    parser.add_argument("--n", type=int, default=None,
                        help="demonstrations drawn per run from every --demos set (default: all)")
    parser.add_argument("--arm", default=None, help="which arm (default: each set's first)")
    parser.add_argument("--space", choices=("tip", "joint"), default="tip",
                        help="6-D tool-tip pose (default, as the paper) or the arm's joints")
    parser.add_argument("--repeats", type=int, default=5, help="runs per set (default: %(default)s; --quick: 2)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the draws and fits (default: %(default)s)")
    parser.add_argument("--out", default="reproduce-out", metavar="DIR",
                        help="folder for keypoints.json and the figures (default: %(default)s)")
    parser.add_argument("--quick", action="store_true", help="2 runs per set")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


def run_keypoints(args: argparse.Namespace) -> int:
    if args.demos:
        sets = [(Path(d).name, Path(d), args.n) for d in args.demos]
    else:
        sets = [("tissue_division", shipped_set("tissue_division"), 12 if args.n is None else args.n),
                ("pin_transfer", shipped_set("pin_transfer"), args.n)]
    out = _prepare_out(args.out)
    result = keypoints_table(sets, repeats=2 if args.quick else args.repeats, arm=args.arm, space=args.space,
                             seed=args.seed, figures_dir=out, progress=not args.quiet)
    result["quick"] = bool(args.quick)
    print(format_keypoints_table(result))
    if out is not None:
        _write_json(out / "keypoints.json", result)
        print(f"written: {out / 'keypoints.json'} and figures in {out} ({result['wall_s']:.1f} s)")
    return 0


# ================================================================================ registry

EXPERIMENTS: dict[str, tuple[Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int], str]] = {
    "gmm-table": (add_gmm_table_arguments, run_gmm_table,
                  "Tables 1 and 2 of the GMM/GMR paper: RMS of adaptive mean shift vs k-means vs fixed bandwidth, "
                  "with and without PCA, per instrument, beside the paper's"),
    "keypoints": (add_keypoints_arguments, run_keypoints,
                  "the key-point paper's cumulative RMSE (Fig. 4/5) and per-step times (Table 1), with and without "
                  "PCA, beside the paper's"),
}


def add_reproduce_arguments(subparsers) -> None:
    """Register every experiment of :data:`EXPERIMENTS` on ``subparsers`` (the sub-parsers action of
    ``lapsim reproduce``); each sets ``func`` to its handler."""
    for name, (add, run, text) in EXPERIMENTS.items():
        p = subparsers.add_parser(name, help=text, description=text[0].upper() + text[1:] + ".")
        add(p)
        p.set_defaults(func=run)
