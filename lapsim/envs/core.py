"""The gymnasium environment of the lapsim tasks: :class:`LapsimEnv`.

One environment class serves the four tasks (``task=`` one of :func:`lapsim.tasks.task_names`); the
registered ids (:mod:`lapsim.envs`) only bind the task and the time limit.

**Actions** ``Box(-1, 1, (n_actuated,), float32)``: one entry per actuated joint, in the order of
``env.joint_names`` (arm by arm, each arm's joints in the scene's order, the jaw/handle last). The action
moves the position targets of the joint servos: ``target <- clip(target + action * action_scale,
joint range)``, once per control step; the targets start at the joint positions of the ready pose.
``action_scale`` (rad or m per control step, per joint) defaults to ``DEFAULT_SPEED`` (rad/s for
hinges, m/s for slides, a separate speed for the jaws) divided by the control rate: at the default
100 Hz, 0.04 rad, 1 mm and 0.05 rad (jaw) per step -- enough for the tasks' scripted operators, whose
largest command change is 0.03 rad, 0.6 mm and 0.03 rad per 10 ms. A finite action outside [-1, 1] is
clipped into it; an action of the wrong shape, or with NaN or infinity, raises
:class:`lapsim.errors.LapsimError` naming the problem (nothing is stepped).

**Observations** ``Box(float64)``; ``env.obs_layout`` maps each part to its slice:

- ``qpos``: actuated joint positions (rad / m), ``joint_names`` order;
- ``qvel``: their velocities (rad/s / m/s);
- ``tip_pos/<arm>``: tool-tip position in the task frame (m), per arm;
- ``tip_quat/<arm>``: tool-tip orientation in the task frame, unit quaternion (w, x, y, z), w >= 0;
- ``jaw``: jaw opening per arm (rad; 0 closed);
- ``features``: the task features of :mod:`lapsim.envs.features` (``env.feature_names``);
- ``phase``: ``[progress, milestones]``: the progress potential in [0, 1] and the number of task
  milestones reached (0 .. ``env.n_milestones``).

The bounds are finite and far outside anything a stable simulation reaches (joint ranges widened by
10 %, 100 rad/s, 10 m/s, 1 m); values are clipped into them.

**Reward** ``progress(s') - progress(s) + success_bonus * [success reached in this step]``: a dense
potential-based shaping of task progress computed from the physics state (see
:mod:`lapsim.envs.features`), so an episode's return is ``progress_final - progress_initial`` plus the
bonus if it succeeds.

**Episode end** ``terminated`` when the task's own success check holds, or when the physics goes
unstable (NaN or a MuJoCo warning): then ``info["unstable"] = True`` with ``info["unstable_reason"]``
(the MuJoCo warning or ``"nan"``) and ``info["message"]``, the reward is 0, the observation is the last
valid one, and the scene is not stepped again. ``truncated`` comes from gymnasium's ``TimeLimit``
(``max_episode_steps`` of the registration: the task's ``max_duration`` at the control rate). A step
after the episode ended, or before the first reset, raises :class:`gymnasium.error.ResetNeeded`.

**info** (reset and step): ``success``, ``progress``, ``milestones``, ``events`` (this step's
:class:`lapsim.demos.Event` list), ``time`` (simulated s), ``jitter_seed`` (the scene's perturbation
seed, None for the nominal scene); on instability also ``unstable``, ``unstable_reason``, ``message``.

**Reset** ``reset(seed=...)`` is reproducible: with ``jitter=True`` the scene's tissue and prop
positions are perturbed with a seed drawn from the environment's ``np_random`` (the scene is rebuilt,
about 0.1-0.2 s); ``options={"jitter_seed": k}`` asks for the scene ``task.make_scene(k)`` itself
(``None``: the nominal scene). With ``jitter=False`` the nominal scene is reused.

**Render** with ``render_mode="rgb_array"``: the endoscope image, uint8 ``(height, width, 3)``.

Hooks for wrappers (guidance, collaboration): ``env.scene`` (the live :class:`lapsim.sim.scene.Scene`,
replaced at a jittered reset: read it after ``reset``), ``env.task``, ``env.episode`` (a counter bumped at
every reset), ``env.joint_names`` with ``env.arm_slices`` (arm -> slice of the action / joint vectors),
``env.qpos_index`` / ``env.dof_index`` (where those joints sit in ``data.qpos`` / ``data.qvel`` and
``data.qfrc_applied``), :meth:`LapsimEnv.targets` / :meth:`LapsimEnv.action_for_targets` (absolute
joint targets <-> actions; the step saturates at ``action_scale``), :meth:`LapsimEnv.evaluate`, and
``env.substep_callback``: a callable ``f(scene)`` run before every physics step of a control step
(e.g. to write ``scene.data.qfrc_applied``; the env never writes ``qfrc_applied`` itself; a reset
clears it).
"""

from __future__ import annotations

from typing import Any, Callable, Mapping

import gymnasium
import mujoco
import numpy as np
from gymnasium import spaces

from lapsim import geometry
from lapsim.envs.features import Evaluation, TaskProgress, progress_for
from lapsim.errors import LapsimError, SimulationUnstable
from lapsim.sim.robots import JAW_JOINTS
from lapsim.sim.scene import Scene
from lapsim.tasks import get_task, task_names

#: default speeds of the action scale: hinge joints (rad/s), slide joints (m/s), jaws/handles (rad/s)
DEFAULT_SPEED = {"hinge": 4.0, "slide": 0.1, "jaw": 5.0}
_JAW_JOINTS = JAW_JOINTS
_MAX_ANGULAR_VELOCITY = 100.0  # rad/s, observation bound
_MAX_LINEAR_VELOCITY = 10.0  # m/s, observation bound
_MAX_POSITION = 1.0  # m, observation bound of the tip positions (task frame)


class LapsimEnv(gymnasium.Env):
    """A lapsim task as a gymnasium environment (see the module docstring for every space and rule).

    Args:
        task: task name (``tissue_division``, ``clip_deployment``, ``pin_transfer``, ``running_suture``)
            or a task instance.
        control_rate: control steps per simulated second (Hz); default the task's ``control_rate``
            (100 Hz). Must divide the physics rate (``frame_skip = 1 / (control_rate * timestep)`` a
            whole number).
        action_scale: target increment per control step at action 1: a number for every joint or a
            sequence of ``n_actuated`` numbers (rad or m per step, jaws included); default
            ``DEFAULT_SPEED / control_rate``.
        jitter: perturb the tissue and prop positions at each reset (seeded from ``np_random``).
        render_mode: None or ``"rgb_array"``.
        width, height: image size of :meth:`render` (pixels, at most the model's offscreen buffer).
        camera: the camera :meth:`render` uses.
        success_bonus: reward added at the step the task succeeds.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 100}

    def __init__(self, task: Any = "tissue_division", *, control_rate: float | None = None,
                 action_scale: float | Any = None, jitter: bool = True, render_mode: str | None = None,
                 width: int = 320, height: int = 240, camera: str = "endoscope", success_bonus: float = 1.0):
        if isinstance(task, str):
            self.task = get_task(task)
        elif hasattr(task, "make_scene") and hasattr(task, "success") and getattr(task, "name", "") in task_names():
            self.task = task
        else:
            raise LapsimError(f"LapsimEnv: task must be one of {', '.join(task_names())} (or such a task), "
                              f"got {task!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise LapsimError(f"LapsimEnv: render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.jitter = bool(jitter)
        self.camera = str(camera)
        try:
            self.success_bonus = float(success_bonus)
        except (TypeError, ValueError):
            raise LapsimError(f"LapsimEnv: success_bonus must be a number, got {success_bonus!r}") from None
        if not np.isfinite(self.success_bonus):
            raise LapsimError(f"LapsimEnv: success_bonus must be finite, got {success_bonus!r}")

        self.scene: Scene = self.task.make_scene(None)
        self._jitter_seed: int | None = None
        scene = self.scene
        dt = scene.timestep
        rate = float(self.task.control_rate if control_rate is None else _number(control_rate, "control_rate"))
        if not (np.isfinite(rate) and 0 < rate <= 1.0 / dt + 1e-9):
            raise LapsimError(f"LapsimEnv: control_rate must be in (0, {1.0 / dt:g}] Hz (the physics rate), got {rate}")
        frame_skip = int(round(1.0 / (rate * dt)))
        if abs(frame_skip * dt * rate - 1.0) > 1e-6:
            raise LapsimError(f"LapsimEnv: control_rate {rate:g} Hz does not divide the physics rate {1.0 / dt:g} Hz "
                              f"(timestep {dt} s); try {1.0 / (max(frame_skip, 1) * dt):g} Hz")
        self.control_rate = rate
        self.frame_skip = frame_skip
        self.control_dt = frame_skip * dt
        self.metadata = dict(self.metadata, render_fps=int(round(rate)))

        try:
            width, height = int(width), int(height)
        except (TypeError, ValueError):
            raise LapsimError(f"LapsimEnv: width and height must be whole numbers of pixels, got {width!r}, "
                              f"{height!r}") from None
        vis = scene.model.vis.global_
        if not (0 < width <= vis.offwidth and 0 < height <= vis.offheight):
            raise LapsimError(f"LapsimEnv: image size {width}x{height} must be within the model's offscreen buffer "
                              f"{vis.offwidth}x{vis.offheight}")
        self.width, self.height = width, height
        if mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_CAMERA, self.camera) < 0:
            raise LapsimError(f"LapsimEnv: scene {scene.name!r} has no camera {self.camera!r}")

        self.arms = tuple(scene.arms)
        self.joint_names = tuple(scene.actuated_joint_names)
        n = len(self.joint_names)
        self.n_actuated = n
        self.arm_slices: dict[str, slice] = {}
        start = 0
        for arm in self.arms:
            k = len(scene.joint_names[arm])
            self.arm_slices[arm] = slice(start, start + k)
            start += k
        self._ranges = np.vstack([scene.joint_range(a) for a in self.arms])
        kinds = self._joint_kinds()
        self.action_scale = self._action_scale(action_scale, kinds)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(n,), dtype=np.float32)

        self._progress_def: TaskProgress = progress_for(self.task, scene)
        self.feature_names = tuple(self._progress_def.feature_names)
        self.n_milestones = int(self._progress_def.n_milestones)
        self._build_observation_space(kinds)

        self.substep_callback: Callable[[Scene], None] | None = None
        self.episode = 0
        self._needs_reset = True
        self._closed = False
        self._last_obs: np.ndarray | None = None
        self._eval: Evaluation | None = None
        self._success = False

    # ------------------------------------------------------------------------------------ set-up
    def _joint_kinds(self) -> list[str]:
        """'hinge', 'slide' or 'jaw' per actuated joint; also fills ``qpos_index`` / ``dof_index``."""
        m = self.scene.model
        kinds, qadr, dadr = [], [], []
        for name in self.joint_names:
            a = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
            if a < 0:
                raise LapsimError(f"scene {self.scene.name!r}: no actuator {name!r}")
            j = int(m.actuator_trnid[a, 0])
            qadr.append(int(m.jnt_qposadr[j]))
            dadr.append(int(m.jnt_dofadr[j]))
            if name.split("/", 1)[1] in _JAW_JOINTS:
                kinds.append("jaw")
            elif int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_SLIDE):
                kinds.append("slide")
            else:
                kinds.append("hinge")
        self.qpos_index = np.array(qadr, dtype=int)
        self.dof_index = np.array(dadr, dtype=int)
        self._tip_sites = []
        for arm in self.arms:
            sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"{arm}/tip")
            if sid < 0:
                raise LapsimError(f"scene {self.scene.name!r}: no site '{arm}/tip'")
            self._tip_sites.append(int(sid))
        return kinds

    def _action_scale(self, action_scale, kinds: list[str]) -> np.ndarray:
        n = self.n_actuated
        if action_scale is None:
            return np.array([DEFAULT_SPEED[k] / self.control_rate for k in kinds], dtype=np.float64)
        try:
            scale = np.asarray(action_scale, dtype=np.float64)
        except (TypeError, ValueError):
            raise LapsimError(f"LapsimEnv: action_scale must be a number or {n} numbers, "
                              f"got {action_scale!r}") from None
        if scale.ndim == 0:
            scale = np.full(n, float(scale))
        if scale.shape != (n,):
            raise LapsimError(f"LapsimEnv: action_scale must be a number or {n} numbers (one per joint: "
                              f"{', '.join(self.joint_names)}), got shape {scale.shape}")
        if not (np.all(np.isfinite(scale)) and np.all(scale > 0)):
            raise LapsimError("LapsimEnv: action_scale must be positive and finite for every joint")
        return scale.copy()

    def _build_observation_space(self, kinds: list[str]) -> None:
        lo_r, hi_r = self._ranges[:, 0], self._ranges[:, 1]
        margin = 0.1 * (hi_r - lo_r)
        vmax = np.array([_MAX_LINEAR_VELOCITY if k == "slide" else _MAX_ANGULAR_VELOCITY for k in kinds])
        jaw_idx = [self.arm_slices[a].start + self.scene.joint_index(a, self._jaw_name(a)) for a in self.arms]
        self._jaw_index = np.array(jaw_idx)
        parts: list[tuple[str, np.ndarray, np.ndarray]] = [("qpos", lo_r - margin, hi_r + margin),
                                                           ("qvel", -vmax, vmax)]
        for arm in self.arms:
            parts.append((f"tip_pos/{arm}", np.full(3, -_MAX_POSITION), np.full(3, _MAX_POSITION)))
            parts.append((f"tip_quat/{arm}", np.array([0.0, -1.0, -1.0, -1.0]), np.ones(4)))
        parts.append(("jaw", (lo_r - margin)[self._jaw_index], (hi_r + margin)[self._jaw_index]))
        parts.append(("features", self._progress_def.feature_low, self._progress_def.feature_high))
        parts.append(("phase", np.zeros(2), np.array([1.0, float(self.n_milestones)])))
        layout, start = {}, 0
        for name, lo, hi in parts:
            layout[name] = slice(start, start + len(lo))
            start += len(lo)
        self.obs_layout: dict[str, slice] = layout
        self._obs_low = np.concatenate([p[1] for p in parts]).astype(np.float64)
        self._obs_high = np.concatenate([p[2] for p in parts]).astype(np.float64)
        self.observation_space = spaces.Box(self._obs_low.copy(), self._obs_high.copy(), dtype=np.float64)

    def _jaw_name(self, arm: str) -> str:
        names = self.scene.joint_names[arm]
        for j in _JAW_JOINTS:
            if j in names:
                return j
        raise LapsimError(f"scene {self.scene.name!r}: arm {arm!r} has no jaw joint ({', '.join(_JAW_JOINTS)})")

    # ------------------------------------------------------------------------------------ state
    def targets(self) -> np.ndarray:
        """The current joint position targets, ``joint_names`` order (rad / m)."""
        return np.concatenate([self.scene.targets(a) for a in self.arms])

    def action_for_targets(self, targets: Mapping[str, Any] | Any) -> np.ndarray:
        """The action (float32, in [-1, 1]) that moves the joint targets toward ``targets`` (a full
        vector in ``joint_names`` order, or ``{arm: that arm's joint vector}``; arms left out hold),
        reaching them in this step when they are within one step's scale (the increment saturates)."""
        current = self.targets()
        desired = current.copy()
        if isinstance(targets, Mapping):
            for arm, q in targets.items():
                if arm not in self.arm_slices:
                    raise LapsimError(f"LapsimEnv: unknown arm {arm!r}; arms: {', '.join(self.arms)}")
                sl = self.arm_slices[arm]
                q = np.asarray(q, dtype=np.float64).reshape(-1)
                if q.shape != (sl.stop - sl.start,):
                    raise LapsimError(f"LapsimEnv: arm {arm!r} takes {sl.stop - sl.start} joint targets, "
                                      f"got {q.shape[0]}")
                desired[sl] = q
        else:
            q = np.asarray(targets, dtype=np.float64).reshape(-1)
            if q.shape != (self.n_actuated,):
                raise LapsimError(f"LapsimEnv: expected {self.n_actuated} joint targets, got {q.shape[0]}")
            desired = q
        if not np.all(np.isfinite(desired)):
            raise LapsimError("LapsimEnv: joint targets must be finite numbers")
        desired = np.clip(desired, self._ranges[:, 0], self._ranges[:, 1])
        return np.clip((desired - current) / self.action_scale, -1.0, 1.0).astype(np.float32)

    def evaluate(self) -> Evaluation:
        """Features, milestones and progress of the current physics state (no step)."""
        return self._progress_def.evaluate()

    def _observation(self, ev: Evaluation) -> np.ndarray:
        s = self.scene
        parts = [s.data.qpos[self.qpos_index], s.data.qvel[self.dof_index]]
        d = s.data
        p0, R0 = s.task_frame()
        for sid in self._tip_sites:
            pos = geometry.frame_points(p0, R0, d.site_xpos[sid])
            quat = geometry.mj_mat2quat(geometry.frame_matrices(R0, d.site_xmat[sid].reshape(3, 3)))
            if quat[0] < 0:
                quat = -quat
            parts += [pos, quat]
        parts.append(parts[0][self._jaw_index])
        parts.append(ev.features)
        parts.append(np.array([ev.progress, float(ev.milestones)]))
        obs = np.concatenate(parts).astype(np.float64)
        return np.clip(obs, self._obs_low, self._obs_high)

    def _info(self, ev: Evaluation, events: list) -> dict:
        return {"success": bool(self._success), "progress": float(ev.progress), "milestones": int(ev.milestones),
                "events": list(events), "time": float(self.scene.time), "jitter_seed": self._jitter_seed}

    # ------------------------------------------------------------------------------------ API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if self._closed:
            raise LapsimError("LapsimEnv: the environment is closed")
        options = dict(options or {})
        unknown = set(options) - {"jitter_seed"}
        if unknown:
            raise LapsimError(f"LapsimEnv.reset: unknown option(s) {', '.join(sorted(map(str, unknown)))}; "
                              "options: jitter_seed")
        if "jitter_seed" in options:
            js = options["jitter_seed"]
            if js is not None and (isinstance(js, bool) or not isinstance(js, (int, np.integer)) or js < 0):
                raise LapsimError(f"LapsimEnv.reset: option jitter_seed must be None or a non-negative int, got {js!r}")
            js = None if js is None else int(js)
        elif self.jitter:
            js = int(self.np_random.integers(0, 2 ** 31 - 1))
        else:
            js = None
        if js != self._jitter_seed:
            self.scene.close()
            self.scene = self.task.make_scene(js)
            self._jitter_seed = js
            self._progress_def = progress_for(self.task, self.scene)
            self._joint_kinds()  # the same layout; re-read the indices of the new model
        else:
            self.scene.reset()
        self.scene.data.qfrc_applied[:] = 0.0
        self.episode += 1
        ev = self._progress_def.evaluate()
        self._success = ev.progress == 1.0
        self._eval = ev
        obs = self._observation(ev)
        self._last_obs = obs
        self._needs_reset = False
        return obs.copy(), self._info(ev, [])

    def _check_action(self, action) -> np.ndarray:
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise LapsimError(f"LapsimEnv.step: the action must be {self.n_actuated} numbers, got {action!r}") from None
        if a.shape != (self.n_actuated,):
            raise LapsimError(f"LapsimEnv.step: the action must have shape ({self.n_actuated},) (one entry per joint: "
                              f"{', '.join(self.joint_names)}), got shape {a.shape}")
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            raise LapsimError(f"LapsimEnv.step: action entry {int(bad[0])} ({self.joint_names[int(bad[0])]}) is "
                              f"{a[int(bad[0])]}, not a finite number")
        return np.clip(a, -1.0, 1.0)

    def step(self, action):
        if self._closed:
            raise LapsimError("LapsimEnv: the environment is closed")
        if self._needs_reset:
            raise gymnasium.error.ResetNeeded(
                "LapsimEnv.step: the episode has ended (or never started); call reset() before step()")
        self.apply_action(action)
        events: list = []
        try:
            self.advance(self.frame_skip, events)
        except SimulationUnstable as exc:
            obs, info = self.unstable(exc, events)
            return obs, 0.0, True, False, info
        obs, reward, terminated, info = self.conclude(events)
        return obs, reward, terminated, False, info

    # The three parts of a step, for interfaces that drive the physics themselves (lapsim.envs.dm_control)
    def apply_action(self, action) -> None:
        """Check ``action`` (clipping it into [-1, 1]) and move the joint targets by it."""
        a = self._check_action(action)
        q = np.clip(self.targets() + a * self.action_scale, self._ranges[:, 0], self._ranges[:, 1])
        for arm in self.arms:
            self.scene.set_targets(arm, q[self.arm_slices[arm]])

    def advance(self, n: int, events: list) -> None:
        """``n`` physics steps (``substep_callback`` before each), their events appended to ``events``;
        raises :class:`lapsim.errors.SimulationUnstable` as the scene does."""
        if self.substep_callback is None:
            events.extend(self.scene.step(n))
        else:
            for _ in range(n):
                self.substep_callback(self.scene)
                events.extend(self.scene.step(1))

    def conclude(self, events: list) -> tuple[np.ndarray, float, bool, dict]:
        """After the physics steps of a control step: (observation, reward, terminated, info)."""
        was_success = self._success
        ev = self._progress_def.evaluate()
        self._success = ev.progress == 1.0
        reward = float(ev.progress - self._eval.progress)
        if self._success and not was_success:
            reward += self.success_bonus
        self._eval = ev
        obs = self._observation(ev)
        self._last_obs = obs
        terminated = bool(self._success)
        if terminated:
            self._needs_reset = True
        return obs.copy(), reward, terminated, self._info(ev, events)

    def unstable(self, exc: SimulationUnstable, events: list) -> tuple[np.ndarray, dict]:
        """The episode ends on an unstable physics state: (the last valid observation, info)."""
        self._needs_reset = True
        info = self._info(self._eval, events)
        info.update(success=False, unstable=True, unstable_reason=str(exc.reason or "unstable"), message=str(exc))
        return self._last_obs.copy(), info

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("LapsimEnv.render: no render_mode was given (use render_mode='rgb_array')")
            return None
        if self._closed:
            raise LapsimError("LapsimEnv: the environment is closed")
        return self.scene.render(self.camera, self.width, self.height)

    def close(self):
        if not self._closed:
            self.scene.close()
            self._closed = True

    def __repr__(self) -> str:
        return (f"LapsimEnv(task={self.task.name!r}, control_rate={self.control_rate:g}, frame_skip={self.frame_skip}, "
                f"n_actuated={self.n_actuated}, obs_dim={self.observation_space.shape[0]})")


def _number(x, what: str) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        raise LapsimError(f"LapsimEnv: {what} must be a number, got {x!r}") from None
