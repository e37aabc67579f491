"""Evaluation of a completion recognizer (paper 002, section IV): detection delay, false and missed triggers
on (manual, automated) segment pairs, and leave-one-out over pairs or over a demonstration set."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from lapsim.errors import LapsimError
from lapsim.learn.adapters import segment_pairs
from lapsim.learn.recognition import CompletionRecognizer
from lapsim.learn.sequences import check_sequences

__all__ = ["evaluate_recognition", "leave_one_out", "leave_one_out_demos"]


def evaluate_recognition(recognizer: CompletionRecognizer, manual, automated, tolerance: float = 0.5) -> dict:
    """Detection on each test pair (manual segment followed by its automated segment).

    The stream starts at the first manual sample; the labelled boundary is the first automated sample
    (index ``len(manual)``). ``delay = (detection index - boundary) / rate`` in seconds. A detection more than
    ``tolerance`` seconds before the boundary is a false trigger; no detection at all is a missed trigger.
    ``mean_delay``/``max_delay`` are over the detections that are neither (``nan`` when there is none).
    """
    recognizer._check_fitted()
    man = check_sequences(manual, "manual segments", recognizer.n_features_in_)
    aut = check_sequences(automated, "automated segments", recognizer.n_features_in_)
    if len(man) != len(aut):
        raise LapsimError(f"evaluate_recognition: {len(man)} manual segments but {len(aut)} automated segments")
    rows = []
    for k, (xm, xa) in enumerate(zip(man, aut)):
        idx = recognizer.detect(np.concatenate([xm, xa]))
        boundary = xm.shape[0]
        if idx is None:
            rows.append({"index": k, "detected": None, "boundary": boundary, "delay": None, "outcome": "missed"})
            continue
        delay = (idx - boundary) / recognizer.rate_
        outcome = "false" if delay < -tolerance else "ok"
        rows.append({"index": k, "detected": int(idx), "boundary": boundary, "delay": float(delay), "outcome": outcome})
    return _summarise(rows, tolerance)


def _summarise(rows: list[dict], tolerance: float) -> dict:
    ok = [r["delay"] for r in rows if r["outcome"] == "ok"]
    return {
        "n": len(rows),
        "n_ok": len(ok),
        "n_false": sum(r["outcome"] == "false" for r in rows),
        "n_missed": sum(r["outcome"] == "missed" for r in rows),
        "mean_delay": float(np.mean(ok)) if ok else float("nan"),
        "max_delay": float(np.max(ok)) if ok else float("nan"),
        "tolerance": float(tolerance),
        "per_sequence": rows,
    }


def leave_one_out(manual, automated, tolerance: float = 0.5, **params) -> dict:
    """Leave-one-out: for each pair k, fit a recognizer (``params``, ``rate`` required) on the others and
    detect on pair k. Returns the summary of :func:`evaluate_recognition` over all folds."""
    man = check_sequences(manual, "manual segments")
    aut = check_sequences(automated, "automated segments", man[0].shape[1] if man else None)
    if len(man) != len(aut):
        raise LapsimError(f"leave_one_out: {len(man)} manual segments but {len(aut)} automated segments")
    if len(man) < 3:
        raise LapsimError(f"leave_one_out: needs at least 3 sequence pairs (2 to train on), got {len(man)}")
    rows = []
    for k in range(len(man)):
        train = [i for i in range(len(man)) if i != k]
        rec = CompletionRecognizer(**params).fit([man[i] for i in train], [aut[i] for i in train])
        row = evaluate_recognition(rec, [man[k]], [aut[k]], tolerance)["per_sequence"][0]
        row["index"] = k
        rows.append(row)
    return _summarise(rows, tolerance)


def leave_one_out_demos(demoset, subtask: int | None = None, arms: Sequence[int | str] | None = None,
                        tolerance: float = 0.5, **params) -> dict:
    """:func:`leave_one_out` on the (manual, automated) pairs of a demonstration set (its rate by default)."""
    manual, automated, s = segment_pairs(demoset, subtask, arms)
    params.setdefault("rate", float(demoset.rate))
    out = leave_one_out(manual, automated, tolerance, **params)
    out["subtask"] = s
    return out
