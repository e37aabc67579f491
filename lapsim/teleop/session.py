"""The deterministic core of a teleoperation run: input events in, physics and a demonstration out.

:class:`TeleopRun` advances the task scene on a fixed clock: one control tick is ``round(1 / (rate *
dt))`` physics steps (``task.control_rate``, 100 Hz for every task), whatever the wall clock does. In each
tick it feeds the raw device events that arrived for that tick to the device decoders
(:mod:`lapsim.teleop.devices`), handles the session actions, moves the active arm's tip target by the
hand's displacement mapped from the endoscope camera's frame into the task frame and divided by the
motion scaling (3:1 by default), solves the existing IK (:class:`lapsim.sim.kinematics.ArmIK`; position
and orientation for 6-DOF arms, position for the trainer's 4-DOF instruments), sets the jaw, and steps
the physics, sampling the recorded fields at the task's rate as :func:`lapsim.tasks.base.perform` does.
While the clutch is held the tool ignores the hand.

The recorded master pose of each arm is the device's own pose, the integral of the hand displacements
it drove that arm with (clutched ones included, as a master's handle moves while clutched), in the
camera frame; subtask labels come from :class:`lapsim.teleop.labels.SubtaskDetector`, events from the
scene's proxies. Since the run depends on nothing but the events and their ticks, re-feeding a run's
logged events (:func:`replay_input`) gives the same demonstration, byte for byte.
"""

from __future__ import annotations

import re
from pathlib import Path

import mujoco
import numpy as np

from lapsim import __version__, geometry
from lapsim.demos import MANIFEST_NAME, Demonstration, build_manifest, demo_to_arrays, read_manifest, write_manifest
from lapsim.errors import LapsimError
from lapsim.io import atomic_write_bytes, atomic_write_json, load_json, npz_bytes
from lapsim.record.produce import joint_units
from lapsim.sim.kinematics import ArmIK
from lapsim.sim.robots import JAW_JOINTS
from lapsim.tasks import get_task
from lapsim.tasks.base import Sampler
from lapsim.teleop.bindings import Bindings, bindings_from, default_bindings
from lapsim.teleop.devices import DeviceState, KeyboardDecoder, check_event_data, device_class
from lapsim.teleop.labels import SubtaskDetector

INPUT_FORMAT = "lapsim-teleop-input"
INPUT_VERSION = 1
ENDS = ("save", "closed")  # how a stored run ended: saved with its key, or recovered when the window closed
DEFAULT_SCALE = 3.0
SCALES = (1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 8.0, 10.0)
MIN_SAMPLES = 3
MAX_RUN_SECONDS = 7200.0  # a teleoperated run (one demonstration) lasts minutes; a stored log past this is damaged
SUBJECT_RE = re.compile(r"[A-Za-z0-9_.\-]{1,64}")
CAMERA = "endoscope"


class DeviceMaster:
    """The operator-side pose of one arm for :class:`lapsim.tasks.base.Sampler`: what the device integrated."""

    def __init__(self):
        self.pos = np.zeros(3)
        self.rot = np.eye(3)
        self.clutch = False

    def reset(self, tip_pos, tip_quat, shaft_dir) -> None:
        self.pos = np.zeros(3)
        self.rot = np.eye(3)
        self.clutch = False

    def move(self, twist: np.ndarray) -> None:
        self.pos = self.pos + twist[:3]
        if np.any(twist[3:]):
            self.rot = _rotvec(twist[3:]) @ self.rot

    def update(self, tip_pos, tip_quat, shaft_dir, dt, automatic=False):
        return self.pos.copy(), geometry.mj_mat2quat(self.rot), bool(self.clutch)


def _rotvec(w: np.ndarray) -> np.ndarray:
    a = float(np.linalg.norm(w))
    return np.eye(3) if a < 1e-15 else geometry.axis_angle_matrix(np.asarray(w) / a, a)


def check_subject(name: str) -> str:
    if not isinstance(name, str) or not SUBJECT_RE.fullmatch(name):
        raise LapsimError(f"--subject {name!r}: 1-64 letters, digits, '_', '-' or '.'")
    return name


class TeleopRun:
    """One task scene driven by input events, tick by tick (see the module's docstring)."""

    def __init__(self, task_name: str, *, seed: int | None = None, subject: str = "human",
                 device: str = "keyboard", scale: float = DEFAULT_SCALE, bindings: Bindings | None = None):
        self.task = get_task(task_name)
        self.bindings = bindings or default_bindings()
        self.subject = check_subject(subject)
        device_class(device)  # checks the name
        self.device = device
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not 1.0 <= float(scale) <= 10.0:
            raise LapsimError(f"--scale {scale!r}: the motion scaling must be a number in [1, 10]")
        self.initial_scale = float(scale)
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32):
            raise LapsimError(f"--seed {seed!r}: must be an integer in [0, 2**32)")
        self.seed = seed
        self.scene = self.task.make_scene(seed)
        s = self.scene
        self.n_ctrl = max(1, int(round(1.0 / (self.task.control_rate * s.timestep))))
        self.dt_ctrl = self.n_ctrl * s.timestep
        self.camera = mujoco.mj_name2id(s.model, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA)
        if self.camera < 0:
            raise LapsimError(f"scene {s.name!r}: no camera {CAMERA!r} to drive the tools in")
        self.iks = {a: ArmIK(s.model, a, "task", restarts=0, max_iter=40, tol_pos=2e-5) for a in s.arms}
        self.orient = {a: len(ik.joint_names) >= 6 for a, ik in self.iks.items()}
        self._cols = {}
        for a in s.arms:
            names = s.joint_names[a]
            self._cols[a] = (np.array([names.index(j.split("/", 1)[1]) for j in self.iks[a].joint_names]),
                             names.index(next(j for j in JAW_JOINTS if j in names)))
        self.arm_order = tuple(s.arms)
        first = getattr(self.task, "arm", None)
        self.first_arm = first if first in s.arms else s.arms[-1]
        self.reset()

    # ------------------------------------------------------------------------------------------ state
    def reset(self) -> None:
        s = self.scene
        s.reset()
        self.tick_index = 0
        self.label = 0
        self.next_sample = 0.0
        self.active = self.first_arm
        self.scale = self.initial_scale
        self.clutch = False
        self.log: list[dict] = []
        self.decoders = {"keyboard": KeyboardDecoder(self.bindings)}
        if self.device != "keyboard":
            self.decoders[self.device] = device_class(self.device).decoder()
        self._dev_jaw = {k: 0.0 for k in self.decoders}
        self.masters = {a: DeviceMaster() for a in s.arms}
        self.sampler = Sampler(s, self.masters)
        self.sampler.update_masters(0.0, {})
        self.detector = SubtaskDetector(self.task, s)
        self.target_pos, self.target_rot, self.jaw = {}, {}, {}
        for a in s.arms:
            p, q = s.tip_pose(a)
            self.target_pos[a], self.target_rot[a] = p, geometry.mj_quat2mat(q)
            lo, hi = self._jaw_range(a)
            self.jaw[a] = float(np.clip((s.jaw(a) - lo) / (hi - lo), 0.0, 1.0))
        self.finished = None

    def _jaw_range(self, arm: str) -> tuple[float, float]:
        lo, hi = self.scene.joint_range(arm)[self._cols[arm][1]]
        return float(lo), float(hi)

    def camera_rotation(self) -> np.ndarray:
        """The endoscope camera's axes in the task frame (columns: x right, y up, z toward the viewer)."""
        d = self.scene.data
        return self.scene.to_task_mat(d.cam_xmat[self.camera].reshape(3, 3))

    @property
    def time(self) -> float:
        return self.tick_index * self.dt_ctrl

    # ------------------------------------------------------------------------------------------- tick
    def tick(self, events: list[dict]) -> tuple[str, ...]:
        """Advance one control tick with the raw ``events`` that arrived for it: dicts with ``source``,
        ``data`` and optionally ``wall`` (s since the run started: logged, never used).

        Returns the session actions of this tick; after ``save`` or ``discard`` the run does not step
        (``finished`` says which) and :meth:`demonstration` gives the saved one."""
        if self.finished:
            raise LapsimError("this run is finished; reset it first")
        by_source: dict[str, list[dict]] = {k: [] for k in self.decoders}
        for ev in events:
            source, data = ev["source"], ev["data"]
            if source not in by_source:
                raise LapsimError(f"input event of unknown source {source!r} (this run reads "
                                  f"{', '.join(self.decoders)})")
            by_source[source].append(data)
            entry = {"tick": self.tick_index, "source": source, "data": data}
            if ev.get("wall") is not None:
                entry["wall"] = round(float(ev["wall"]), 6)
            self.log.append(entry)
        states = {k: dec.feed(by_source[k], self.dt_ctrl) for k, dec in self.decoders.items()}
        actions = tuple(b for st in states.values() for b in st.buttons)
        for act in actions:
            if act in ("save", "discard"):
                self.finished = act
                return actions
            if act == "switch_arm":
                i = self.arm_order.index(self.active)
                self.active = self.arm_order[(i + 1) % len(self.arm_order)]
            elif act in ("scale_up", "scale_down"):
                k = int(np.searchsorted(SCALES, self.scale))
                self.scale = SCALES[min(k + 1, len(SCALES) - 1)] if act == "scale_up" else SCALES[max(k - 1, 0)]
        self._drive(states)
        self._advance()
        return actions

    def _drive(self, states: dict[str, DeviceState]) -> None:
        s, arm = self.scene, self.active
        twist = np.sum([st.twist for st in states.values()], axis=0)
        self.clutch = any(st.clutch for st in states.values())
        for a in s.arms:
            self.masters[a].clutch = self.clutch and a == arm
        self.masters[arm].move(twist)
        jaw = self.jaw[arm]
        for k, st in states.items():
            jaw += st.jaw - self._dev_jaw[k]
            self._dev_jaw[k] = st.jaw
        self.jaw[arm] = float(np.clip(jaw, 0.0, 1.0))
        moved = False
        if not self.clutch and np.any(twist):
            R = self.camera_rotation()
            new_pos = self.target_pos[arm] + R @ twist[:3] / self.scale
            new_rot = _rotvec(R @ twist[3:]) @ self.target_rot[arm] if self.orient[arm] else self.target_rot[arm]
            res = self.iks[arm].solve(new_pos, geometry.mj_mat2quat(new_rot) if self.orient[arm] else None,
                                      q0=s.targets(arm)[self._cols[arm][0]], data=s.data)
            if res.pos_err <= 1e-3 and res.rot_err <= 0.02:  # reachable: take it; else the target stays
                self.target_pos[arm], self.target_rot[arm] = new_pos, new_rot
                self._q = res.q
                moved = True
        q = s.targets(arm)
        if moved:
            q[self._cols[arm][0]] = self._q
        lo, hi = self._jaw_range(arm)
        q[self._cols[arm][1]] = lo + self.jaw[arm] * (hi - lo)
        s.set_targets(arm, q, clip=True)

    def _advance(self) -> None:
        s = self.scene
        dt = s.timestep
        remaining = self.n_ctrl
        while remaining > 0:
            if s.time + 0.5 * dt >= self.next_sample:
                self.label = self.detector.update()
                self.sampler.sample(self.label)
                self.next_sample += 1.0 / self.task.rate
            n = min(remaining, max(1, int(np.ceil((self.next_sample - s.time) / dt - 0.5))))
            s.step(n)
            remaining -= n
        self.sampler.update_masters(self.dt_ctrl, {})
        self.tick_index += 1

    # ------------------------------------------------------------------------------------ the outcome
    def criteria(self) -> dict[str, bool]:
        return self.task.criteria(self.scene)

    def demonstration(self, name: str, index: int) -> Demonstration:
        s = self.scene
        arrays = self.sampler.arrays()
        if arrays["t"].shape[0] < MIN_SAMPLES:
            raise LapsimError(f"the run is {self.time:.2f} s long: too short to save (at least "
                              f"{MIN_SAMPLES / self.task.rate:.2f} s)")
        meta = {"task": self.task.name, "robot": self.task.robot, "scene": s.name, "scene_hash": s.scene_hash,
                "subject": self.subject, "rate": float(self.task.rate), "control_rate": float(self.task.control_rate),
                "physics_timestep": s.timestep, "lapsim_version": __version__, "jitter_seed": self.seed,
                "seed": self.seed, "index": int(index), "teleop": {"device": self.device, "scale": self.initial_scale,
                                                                  "ticks": self.tick_index,
                                                                  "input": f"{name}.input.json"}}
        return Demonstration(events=list(s.events), success=bool(self.task.success(s)), meta=meta, name=name,
                             joint_names=tuple(s.actuated_joint_names), arms=tuple(s.arms), **arrays)

    def input_record(self, name: str, index: int) -> dict:
        """The run's raw input, enough to re-drive it (:func:`replay_input`)."""
        return {"format": INPUT_FORMAT, "version": INPUT_VERSION, "task": self.task.name, "seed": self.seed,
                "subject": self.subject, "device": self.device, "scale": self.initial_scale, "name": name,
                "index": int(index), "control_dt": self.dt_ctrl, "ticks": self.tick_index,
                "end": self.finished, "events": list(self.log), "bindings": self.bindings.to_json()}


# ---------------------------------------------------------------------------------------------- the set
def _set_fields(run: TeleopRun) -> dict:
    s = run.scene
    names = tuple(s.actuated_joint_names)
    return dict(task=run.task.name, robot=run.task.robot, rate=float(run.task.rate), arms=tuple(s.arms),
                joint_names=names, joint_units=joint_units(names), subtasks=run.task.subtask_names,
                automatable=run.task.automatable)


def _existing(out: Path, fields: dict) -> list[dict]:
    """The file entries of the teleoperated set in ``out`` (empty for a new or empty folder)."""
    if out.exists() and not out.is_dir():
        raise LapsimError(f"{out}: exists and is not a folder")
    if not out.exists():
        parent = out.parent if str(out.parent) else Path(".")
        if not parent.is_dir():
            raise LapsimError(f"{out}: the folder {parent} does not exist")
        return []
    if not (out / MANIFEST_NAME).exists():
        strays = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
        if strays:
            raise LapsimError(f"{out}: folder is not empty and holds no {MANIFEST_NAME} ({', '.join(strays[:3])}...); "
                              f"refusing to write a set into it")
        return []
    m = read_manifest(out)
    where = out / MANIFEST_NAME
    if "teleop" not in m:
        raise LapsimError(f"{where}: this set was not written by lapsim teleop (field 'teleop' missing); "
                          f"record into another folder (nothing was changed)")
    for key, value in fields.items():
        have = m[key]
        want = list(value) if isinstance(value, tuple) else value
        if have != want:
            raise LapsimError(f"{where}: field {key!r} is {have!r} but this run has {want!r}; "
                              f"record into another folder (nothing was changed)")
    return list(m["files"])


def save_run(run: TeleopRun, out_dir, *, name: str | None = None, index: int | None = None) -> Path:
    """Append the finished run to the set in ``out_dir`` (created if missing): its input log
    ``NAME.input.json``, the demonstration ``NAME.npz``, then the manifest, each written atomically.
    ``name``/``index`` (a replay) reuse the original ones. Returns the demonstration's path."""
    out = Path(out_dir)
    fields = _set_fields(run)
    files = _existing(out, fields)
    if index is None:
        index = 1 + max([int(f.get("index", -1)) for f in files], default=-1)
    if name is None:
        name = f"{run.task.name}_teleop_{index:04d}"
    if any(f["name"] == f"{name}.npz" for f in files) or (out / f"{name}.npz").exists():
        raise LapsimError(f"{out / (name + '.npz')}: exists already (nothing was overwritten)")
    demo = run.demonstration(name, index)
    payload = npz_bytes(demo_to_arrays(demo, fields["joint_names"], fields["arms"]))
    entry = {"name": f"{name}.npz", "index": int(index), "subject": run.subject, "seed": run.seed,
             "success": bool(demo.success), "n_samples": len(demo), "input": f"{name}.input.json"}
    if run.finished == "closed":  # the window closed during the run: kept, and marked
        entry["recovered"] = True
    manifest = build_manifest(**fields, files=[*files, entry],
                              extra={"complete": True, "teleop": {"runs": len(files) + 1}})
    out.mkdir(exist_ok=True)
    atomic_write_json(out / f"{name}.input.json", run.input_record(name, index))
    path = atomic_write_bytes(out / f"{name}.npz", payload)
    write_manifest(out, manifest)
    return path


# -------------------------------------------------------------------------------------------- replay
def _field(d: dict, key: str, kind, where: str, *, allow_none: bool = False):
    if key not in d:
        raise LapsimError(f"{where}: field {key!r} missing")
    v = d[key]
    if v is None and allow_none:
        return v
    if isinstance(v, bool) and kind is not bool or not isinstance(v, kind):
        raise LapsimError(f"{where}: field {key!r} is {v!r}, expected {getattr(kind, '__name__', kind)}")
    return v


def load_input(path) -> dict:
    """Read and check a run's input log (``NAME.input.json``)."""
    where = str(path)
    rec = load_json(path, expect=dict)
    if rec.get("format") != INPUT_FORMAT:
        raise LapsimError(f"{where}: field 'format' is {rec.get('format')!r}; not a lapsim teleop input log")
    if rec.get("version") != INPUT_VERSION:
        raise LapsimError(f"{where}: field 'version' is {rec.get('version')!r}; this lapsim reads {INPUT_VERSION}")
    for key, kind in (("task", str), ("subject", str), ("device", str), ("name", str), ("index", int),
                      ("ticks", int), ("end", str), ("events", list), ("scale", (int, float))):
        _field(rec, key, kind, where)
    _field(rec, "seed", int, where, allow_none=True)
    if rec["end"] not in ENDS:
        raise LapsimError(f"{where}: field 'end' is {rec['end']!r}; only saved runs ('save') and runs recovered "
                          f"when the window closed ('closed') can be replayed")
    # the keys the run was recorded with (a log without them: the default bindings)
    rec["bindings"] = bindings_from(rec["bindings"], f"{where}: field 'bindings'") if "bindings" in rec \
        else default_bindings()
    if not re.fullmatch(r"[A-Za-z0-9_.\-]{1,150}", rec["name"]) or rec["index"] < 0 or rec["ticks"] < 0:
        raise LapsimError(f"{where}: field 'name', 'index' or 'ticks' is malformed")
    last = -1
    for i, ev in enumerate(rec["events"]):
        w = f"{where}: field 'events[{i}]'"
        if not isinstance(ev, dict):
            raise LapsimError(f"{w} must be an object")
        tick = _field(ev, "tick", int, w)
        check_event_data(_field(ev, "source", str, w), _field(ev, "data", dict, w), w, rec["bindings"])
        if tick < last or tick > rec["ticks"]:
            raise LapsimError(f"{w}.tick {tick} is out of order or past the run's {rec['ticks']} ticks")
        last = tick
    return rec


def replay_input(path, out_dir=None) -> tuple[TeleopRun, Path | None]:
    """Re-drive a saved run from its input log, headless; with ``out_dir`` save it there (same name)."""
    rec = load_input(path)
    where = str(path)
    try:
        run = TeleopRun(rec["task"], seed=rec["seed"], subject=rec["subject"], device=rec["device"],
                        scale=rec["scale"], bindings=rec["bindings"])
    except LapsimError as exc:
        raise LapsimError(f"{where}: {exc}") from None
    if rec["ticks"] * run.dt_ctrl > MAX_RUN_SECONDS:
        raise LapsimError(f"{where}: field 'ticks' is {rec['ticks']} ({rec['ticks'] * run.dt_ctrl:g} s); a run "
                          f"lasts at most {MAX_RUN_SECONDS:g} s")
    events = rec["events"]
    i = 0
    closed = rec["end"] == "closed"  # recovered: the window closed after the last tick, no save event
    while run.finished is None:
        if closed and run.tick_index == rec["ticks"]:
            run.finished = "closed"
            break
        if run.tick_index > rec["ticks"]:
            raise LapsimError(f"{where}: the events never save the run within its {rec['ticks']} ticks")
        now = []
        while i < len(events) and events[i]["tick"] == run.tick_index:
            now.append(events[i])
            i += 1
        run.tick(now)
    if run.finished != rec["end"] or run.tick_index != rec["ticks"]:
        raise LapsimError(f"{where}: the events end the run with {run.finished!r} at tick {run.tick_index}, "
                          f"not with {rec['end']!r} at tick {rec['ticks']}")
    path_out = None if out_dir is None else save_run(run, out_dir, name=rec["name"], index=rec["index"])
    return run, path_out
