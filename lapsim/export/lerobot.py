"""The LeRobot dataset layout, codebase version 3.0, written with pyarrow (no LeRobot needed).

The layout (LeRobot's ``LeRobotDatasetMetadata`` / ``LeRobotDataset`` v3.0)::

    meta/info.json                                  codebase_version, fps, features, path templates, totals
    meta/stats.json                                 per feature: min, max, mean, std, count, q01 q10 q50 q90 q99
    meta/tasks.parquet                              one row per task: task_index, with the task text as index
    meta/episodes/chunk-000/file-000.parquet        one row per episode: episode_index, tasks, length,
                                                    data/chunk_index, data/file_index, dataset_from_index,
                                                    dataset_to_index, meta/episodes/chunk_index,
                                                    meta/episodes/file_index, stats/<feature>/<stat>
    data/chunk-000/file-000.parquet                 one row per frame, episodes one after the other

Frames: ``observation.state`` (the environment's observation vector, float64 as its Box, names per entry),
``action`` (float32, the environment's action), ``next.reward``, ``next.done``, ``next.success``, and
LeRobot's own ``timestamp`` (frame_index / fps), ``frame_index``, ``episode_index``, ``index`` (over the
dataset) and ``task_index``. A *task* is a subtask of the lapsim task (``meta/tasks.parquet`` holds the
subtask names, made unique by :func:`task_texts`); ``task_index`` of a frame is the subtask the recorded
operator was in. lapsim's own
description of the export (environment id and kwargs, source set, joint names) is ``meta/lapsim.json``.

Videos (``lapsim export --video``): the feature ``observation.images.endoscope`` (dtype ``video``, shape
[height, width, 3], its ``info`` the codec, pixel format and fps), one MP4 per episode at
``videos/observation.images.endoscope/chunk-CCC/file-FFF.mp4`` (``video_path``; LeRobot packs episodes
into files up to a size and reads an episode's frames by its file and ``from_timestamp``, so one episode a
file, from 0 s, is a valid packing and lets each worker encode its own), located by the episode rows'
``videos/observation.images.endoscope/{chunk_index,file_index,from_timestamp,to_timestamp}``; frame k of
an episode is the camera's view of ``observation.state`` k. Its statistics are LeRobot's for images: per
channel, of pixel values scaled to [0, 1], shape [3, 1, 1]. Without videos ``video_path`` is null.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np

from lapsim.errors import LapsimError
from lapsim.export.episodes import Episode, EnvLayout

__all__ = ["CODEBASE_VERSION", "DATA_PATH", "EPISODES_PATH", "write_lerobot"]

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
VIDEO_KEY = "observation.images.endoscope"


def _features(layout: EnvLayout) -> dict:
    n_obs, n_act = len(layout.obs_names), len(layout.joint_names)
    return {
        "observation.state": {"dtype": layout.obs_dtype, "shape": [n_obs], "names": list(layout.obs_names)},
        "action": {"dtype": layout.action_dtype, "shape": [n_act], "names": list(layout.joint_names)},
        "next.reward": {"dtype": "float32", "shape": [1], "names": None},
        "next.done": {"dtype": "bool", "shape": [1], "names": None},
        "next.success": {"dtype": "bool", "shape": [1], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }


def _columns(ep: Episode, episode_index: int, start: int, fps: int) -> dict[str, np.ndarray]:
    n = len(ep)
    frame = np.arange(n, dtype=np.int64)
    return {
        "observation.state": ep.obs.astype(np.float64),
        "action": ep.actions.astype(np.float32),
        "next.reward": ep.rewards.astype(np.float32),
        "next.done": ep.dones.astype(bool),
        "next.success": ep.success.astype(bool),
        "timestamp": (frame / float(fps)).astype(np.float32),
        "frame_index": frame,
        "episode_index": np.full(n, episode_index, dtype=np.int64),
        "index": start + frame,
        "task_index": ep.label.astype(np.int64),
    }


def _arrow_table(columns: dict[str, np.ndarray]):
    import pyarrow as pa

    arrays, names = [], []
    for name, values in columns.items():
        if values.ndim == 2:  # a vector per frame: a fixed-size list (HF datasets' Sequence(length=n))
            flat = pa.array(values.reshape(-1))
            arrays.append(pa.FixedSizeListArray.from_arrays(flat, values.shape[1]))
        else:
            arrays.append(pa.array(values))
        names.append(name)
    return pa.Table.from_arrays(arrays, names=names)


def _stats(values: np.ndarray) -> dict[str, list]:
    """LeRobot's per-feature statistics over frames (axis 0), each a list of the feature's shape."""
    v = np.asarray(values)
    if v.ndim == 1:
        v = v[:, None]
    x = v.astype(np.float64)
    out = {"min": x.min(axis=0), "max": x.max(axis=0), "mean": x.mean(axis=0), "std": x.std(axis=0)}
    for q in QUANTILES:
        out[f"q{int(round(q * 100)):02d}"] = np.quantile(x, q, axis=0)
    res: dict[str, list] = {}
    for k, a in out.items():
        res[k] = [bool(b) for b in a.astype(bool)] if v.dtype == bool and k in ("min", "max") else \
            [float(b) for b in a]
    res["count"] = [int(v.shape[0])]
    return res


def _tasks_table(tasks: Sequence[str]):
    """``meta/tasks.parquet`` as pandas writes a frame indexed by ``task`` (pandas' parquet metadata spec)."""
    import pyarrow as pa

    table = pa.table({"task_index": pa.array(np.arange(len(tasks), dtype=np.int64)),
                      "task": pa.array(list(tasks), type=pa.string())})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode("utf-8")})


def task_texts(subtasks: Sequence[str]) -> list[str]:
    """The task strings of ``meta/tasks.parquet``: the subtask names, which LeRobot needs unique; a name that
    occurs more than once gets `` (subtask k of K)`` on each occurrence."""
    names = [str(s) for s in subtasks]
    n = len(names)
    return [f"{s} (subtask {k + 1} of {n})" if names.count(s) > 1 else s for k, s in enumerate(names)]


def _video_feature(width: int, height: int, fps: int) -> dict:
    from lapsim.export.video import CODEC_NAME, PIX_FMT

    return {"dtype": "video", "shape": [int(height), int(width), 3], "names": ["height", "width", "channels"],
            "info": {"video.height": int(height), "video.width": int(width), "video.codec": CODEC_NAME,
                     "video.pix_fmt": PIX_FMT, "video.is_depth_map": False, "video.fps": int(fps),
                     "video.channels": 3, "has_audio": False}}


def _image_stats(path: Path, n_frames: int) -> dict[str, list]:
    """LeRobot's image statistics of one video: per channel over every pixel of every frame, in [0, 1]."""
    from lapsim.export.video import decode_frames

    frames = decode_frames(path)
    if frames.shape[0] != n_frames:
        raise LapsimError(f"{path}: {frames.shape[0]} video frames for an episode of {n_frames} steps")
    x = frames.reshape(-1, 3).astype(np.float64) / 255.0
    out = {"min": x.min(axis=0), "max": x.max(axis=0), "mean": x.mean(axis=0), "std": x.std(axis=0)}
    for q in QUANTILES:
        out[f"q{int(round(q * 100)):02d}"] = np.quantile(x, q, axis=0)
    res = {k: [[[float(c)]] for c in v] for k, v in out.items()}
    res["count"] = [int(n_frames)]
    return res


def _merge_image_stats(per_ep: list[dict]) -> dict[str, list]:
    """Dataset statistics from per-episode ones, weighted by frames (as LeRobot's aggregate_stats; its
    quantiles are the frame-weighted means of the episodes')."""
    w = np.array([s["count"][0] for s in per_ep], dtype=np.float64)
    arr = {k: np.array([np.asarray(s[k], dtype=np.float64) for s in per_ep]) for k in per_ep[0] if k != "count"}
    mean = np.tensordot(w, arr["mean"], axes=1) / w.sum()
    var = np.tensordot(w, arr["std"] ** 2 + (arr["mean"] - mean) ** 2, axes=1) / w.sum()
    out = {"min": arr["min"].min(axis=0), "max": arr["max"].max(axis=0), "mean": mean, "std": np.sqrt(var)}
    for k in arr:
        if k.startswith("q"):
            out[k] = np.tensordot(w, arr[k], axes=1) / w.sum()
    res = {k: np.asarray(v).tolist() for k, v in out.items()}
    res["count"] = [int(w.sum())]
    return res


def write_lerobot(root: Path, episodes: Sequence[Episode], layout: EnvLayout, lapsim_meta: dict,
                  subtasks: Sequence[str], video: tuple[int, int] | None = None) -> dict:
    """Write ``episodes`` into the (new, empty) folder ``root``; ``subtasks``: the source set's (its labels index
    them); ``video``: (width, height) when every episode carries its endoscope MP4; returns ``info.json``'s
    content."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    fps = int(round(layout.control_rate))
    if abs(fps - layout.control_rate) > 1e-9:
        raise LapsimError(f"LeRobot export: the control rate {layout.control_rate} Hz is not a whole number of fps")
    features = _features(layout)
    data_features = list(features)
    if video is not None:
        features[VIDEO_KEY] = _video_feature(video[0], video[1], fps)
    tasks = task_texts(subtasks)
    video_stats: list[dict] = []
    limit = DATA_FILES_SIZE_IN_MB * 1024 * 1024
    files: list[list[tuple[int, dict]]] = [[]]
    size = 0
    start = 0
    ep_rows = []
    all_cols: dict[str, list] = {k: [] for k in data_features}
    for i, ep in enumerate(episodes):
        cols = _columns(ep, i, start, fps)
        nbytes = sum(c.nbytes for c in cols.values())
        if files[-1] and size + nbytes > limit:
            files.append([])
            size = 0
        files[-1].append((i, cols))
        size += nbytes
        file_no = len(files) - 1
        row = {"episode_index": i, "tasks": [tasks[k] for k in sorted(set(int(x) for x in ep.label))],
               "length": len(ep), "data/chunk_index": file_no // CHUNKS_SIZE,
               "data/file_index": file_no % CHUNKS_SIZE, "dataset_from_index": start,
               "dataset_to_index": start + len(ep), "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
        if video is not None:
            if ep.video is None:
                raise LapsimError(f"LeRobot export: episode {ep.name!r} has no video")
            vpath = root / VIDEO_PATH.format(video_key=VIDEO_KEY, chunk_index=i // CHUNKS_SIZE,
                                             file_index=i % CHUNKS_SIZE)
            vpath.parent.mkdir(parents=True, exist_ok=True)
            vpath.write_bytes(ep.video)
            row.update({f"videos/{VIDEO_KEY}/chunk_index": i // CHUNKS_SIZE,
                        f"videos/{VIDEO_KEY}/file_index": i % CHUNKS_SIZE,
                        f"videos/{VIDEO_KEY}/from_timestamp": 0.0,
                        f"videos/{VIDEO_KEY}/to_timestamp": len(ep) / float(fps)})
        for name, values in cols.items():
            for stat, v in _stats(values).items():
                row[f"stats/{name}/{stat}"] = v
            all_cols[name].append(values)
        if video is not None:
            vs = _image_stats(vpath, len(ep))
            video_stats.append(vs)
            for stat, v in vs.items():
                row[f"stats/{VIDEO_KEY}/{stat}"] = v
        ep_rows.append(row)
        start += len(ep)
    for file_no, members in enumerate(files):
        if not members:
            continue
        cols = {k: np.concatenate([c[k] for _, c in members]) for k in data_features}
        path = root / DATA_PATH.format(chunk_index=file_no // CHUNKS_SIZE, file_index=file_no % CHUNKS_SIZE)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_arrow_table(cols), path, compression="snappy")
    ep_path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    ep_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(ep_rows), ep_path, compression="snappy")
    pq.write_table(_tasks_table(tasks), root / "meta" / "tasks.parquet")
    stats = {name: _stats(np.concatenate(vals)) for name, vals in all_cols.items() if vals}
    if video_stats:
        stats[VIDEO_KEY] = _merge_image_stats(video_stats)
    n = len(episodes)
    info = {
        "codebase_version": CODEBASE_VERSION, "robot_type": layout.robot, "total_episodes": n, "total_frames": start,
        "total_tasks": len(tasks), "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB, "fps": fps, "splits": {"train": f"0:{n}"},
        "data_path": DATA_PATH, "video_path": VIDEO_PATH if video is not None else None, "features": features,
    }
    _write_json(root / "meta" / "info.json", info)
    _write_json(root / "meta" / "stats.json", stats)
    _write_json(root / "meta" / "lapsim.json", lapsim_meta)
    return info


def _write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2, allow_nan=False) + "\n", encoding="utf-8")
