"""Small demonstration sets for the export tests: shipped demonstrations cut short (an exported episode is
one frame per 10 ms control step, so a whole demonstration is thousands of steps)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from lapsim.demos import load_demo, read_manifest, save_demo, shipped_sets_dir


def short_set(tmp_path, name="tissue_division", n_files=2, samples=17):
    """A copy of the shipped set ``name``: its first ``n_files`` demonstrations cut to ``samples`` samples."""
    src = shipped_sets_dir() / name
    dst = tmp_path / f"{name}_short"
    dst.mkdir()
    m = read_manifest(src)
    m["files"] = m["files"][:n_files]
    for f in m["files"]:
        d = load_demo(src / f["name"], tuple(m["joint_names"]), tuple(m["arms"]))
        T = len(d)
        cut = {k.name: getattr(d, k.name)[:samples] for k in dataclasses.fields(d)
               if isinstance(getattr(d, k.name), np.ndarray) and getattr(d, k.name).shape[:1] == (T,)}
        end = float(d.t[samples - 1])
        short = dataclasses.replace(d, **cut, events=[e for e in d.events if e.time <= end])
        save_demo(dst / f["name"], short, tuple(m["joint_names"]), tuple(m["arms"]), precision="float32")
        f["n_samples"] = samples
    (dst / "manifest.json").write_text(json.dumps(m))
    return dst
