"""PNG figures of an assessment (``lapsim assess --figures DIR``): one per run.

Left: every metric's z against the reference (the band is the reference's +- 2 sd; bars right of 0 are
worse where the metric's sign is +1). Right: the run's tool-tip paths seen from above (task frame x-y, mm)
over the reference runs' paths. Drawn as :mod:`lapsim.learn.figures` does (Agg canvas, no pyplot state).
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from lapsim.learn.figures import _figure, _png

__all__ = ["run_figure"]


def run_figure(run: dict[str, Any], demo, reference: Sequence, signs: dict[str, int]) -> bytes:
    """The PNG of one assessed run (``run``: one entry of the report's ``runs``)."""
    keys = [k for k, m in sorted(run["metrics"].items()) if m["z"] is not None]
    z = np.array([run["metrics"][k]["z"] * signs.get(k.split(".", 1)[0], 1) for k in keys], dtype=float)
    fig = _figure(12.0, max(4.0, 0.28 * len(keys) + 1.5))
    ax = fig.add_subplot(1, 2, 1)
    y = np.arange(len(keys))
    ax.axvspan(-2.0, 2.0, color="0.85", label="reference +- 2 sd")
    colors = ["tab:red" if v > 2 else ("tab:green" if v < -2 else "tab:blue") for v in z]
    ax.barh(y, np.clip(z, -10, 10), color=colors)
    ax.set_yticks(y)
    ax.set_yticklabels(keys, fontsize=7)
    ax.set_xlim(-10, 10)
    ax.set_xlabel("z x sign (clipped at +-10; right is worse)")
    score = run["score"]
    ax.set_title(f"{run['name']}: score {score:.2f} ({run['grade']})" if score is not None else run["name"],
                 fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    ax2 = fig.add_subplot(1, 2, 2)
    A = np.asarray(demo.tip_pos).shape[1]
    for r in reference:
        p = np.asarray(r.tip_pos) * 1000.0
        for a in range(A):
            ax2.plot(p[:, a, 0], p[:, a, 1], color="0.7", lw=0.6)
    p = np.asarray(demo.tip_pos) * 1000.0
    for a in range(A):
        ax2.plot(p[:, a, 0], p[:, a, 1], lw=1.2, label=f"{demo.arms[a] if demo.arms else a}")
    ax2.set_xlabel("x (mm)")
    ax2.set_ylabel("y (mm)")
    ax2.set_aspect("equal", adjustable="datalim")
    ax2.set_title("tip paths (grey: reference runs)", fontsize=9)
    ax2.legend(fontsize=7)
    fig.tight_layout()
    return _png(fig)
