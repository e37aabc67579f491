"""Guidance of a trainee toward the learned motion (paper 000, "Conclusion": the trained motion model is used
by the robot to guide the trainee).

:class:`GuidanceWrapper` wraps a lapsim environment (gymnasium wrapper; spaces unchanged). Before every
physics step it writes joint-space guidance forces into ``data.qfrc_applied`` at the guided joints of each
arm, pulling them toward the GMR mean of that arm's joint trajectory at the current episode time:

    f(t) = K(t) (mu(t) - q) - B(t) qdot,         clipped per joint to +- max_force * (actuator force limit)

- ``mu(t)``, ``Sigma(t)``: the GMR mean and covariance (:meth:`lapsim.learn.gmr.GMRModel.predict`) at the model
  time ``time_scale * t`` (t: simulated seconds since the reset), clamped to the model's time span, linearly
  interpolated from a grid computed once (the model's own time base).
- ``K(t)``: a stiffness that grows where the demonstrations agree and relaxes where they vary. With ``s_j`` the
  smallest GMR standard deviation of joint j over the time span, the precision in those units
  ``P~(t) = S Sigma(t)^-1 S`` (``S = diag(s)``) is 1 on the diagonal at the time where joint j is tightest and
  smaller wherever the demonstrations spread; its eigenvalues are clipped to ``[min_ratio, 1]`` (normalised and
  bounded) and ``K(t) = G P~(t) G`` with ``G = diag(sqrt(k_max))``, ``k_max_j = stiffness * kp_j`` (``kp_j``: the
  position gain of joint j's servo). K is symmetric positive definite: the force is the gradient of a quadratic
  potential, so the guidance is passive.
- ``B(t)``: damping ``2 damping_ratio sqrt(K_jj M_jj)`` per joint (``M_jj``: ``model.dof_M0``).

The gripper joints (``handle``/``jaw``) are not guided unless ``guide_gripper=True``; their deviation is still
reported. ``stiffness=0`` applies no force and still reports (an unguided baseline measured the same way).

``info`` (reset and step) gains:

- ``guidance_deviation``: Euclidean norm of the joint-space error ``q - mu(t)`` over the guided joints (rad and m
  mixed, as the joint vector is);
- ``guidance_deviation_per_joint``: ``{joint name: q_j - mu_j(t)}`` for every modelled joint;
- ``guidance_mahalanobis``: ``sqrt(sum over arms of (q - mu)' Sigma^-1 (q - mu))`` over the guided joints (the
  marginal covariance of those joints);
- ``guidance_force``: norm of the applied joint forces (N m and N mixed) at the last physics step;
- ``guidance_time``: the model time used.

Also a scripted trainee (:class:`ScriptedTrainee`): the task's oracle with a constant bias added to its joint
targets and optional smooth noise, to show what the guidance does.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import gymnasium
import numpy as np

from lapsim.envs.policies import OraclePolicy, _unwrapped
from lapsim.errors import LapsimError
from lapsim.sim.robots import JAW_JOINTS

_GRIPPERS = JAW_JOINTS


class _ArmGuide:
    """Precomputed guidance of one arm: grids of mu, K, the guided precision, over the model time base."""

    def __init__(self, base, arm: str, model, stiffness, max_force: float, min_ratio: float, damping_ratio: float,
                 guide_gripper: bool):
        self.arm = arm
        if not hasattr(model, "predict") or not hasattr(model, "t_"):
            raise LapsimError(f"GuidanceWrapper: the model for arm {arm!r} is not a fitted GMRModel")
        names = list(getattr(model, "dim_names_", []) or [])
        sl = base.arm_slices[arm]
        arm_joints = list(base.joint_names[sl])
        if not names:
            names = arm_joints
        missing = [n for n in names if n not in base.joint_names]
        if missing:
            raise LapsimError(f"GuidanceWrapper: the model for arm {arm!r} has dimension(s) {', '.join(missing)} that "
                              f"are not joints of the environment ({', '.join(base.joint_names)}); fit it with "
                              f"space='joint' on a set of this task")
        self.names = names
        self.env_index = np.array([base.joint_names.index(n) for n in names])  # into the env's joint vector
        self.guided = np.array([guide_gripper or n.split("/", 1)[-1] not in _GRIPPERS for n in names])
        if not self.guided.any():
            raise LapsimError(f"GuidanceWrapper: arm {arm!r} has no joint to guide")
        t = np.asarray(model.t_, dtype=np.float64)
        mean, cov = model.predict(t)
        if mean.shape[1] != len(names):
            raise LapsimError(f"GuidanceWrapper: the model for arm {arm!r} predicts {mean.shape[1]} dimensions, its "
                              f"names list {len(names)}")
        self.t = t
        self.mean = mean
        g = np.flatnonzero(self.guided)
        self.g = g
        cg = cov[:, g][:, :, g]
        var = np.maximum(np.diagonal(cg, axis1=1, axis2=2), 1e-18)
        s = np.sqrt(var.min(axis=0))  # the tightest spread of each guided joint
        m = base.scene.model
        dof = base.dof_index[self.env_index[g]]
        acts = [_actuator_of(m, n) for n in np.asarray(names)[g]]
        kp = np.abs(m.actuator_gainprm[acts, 0])
        st = np.asarray(stiffness, dtype=np.float64)
        k_max = (st if st.ndim == 0 else st[self.env_index[g]]) * kp
        self.force_limit = float(max_force) * np.abs(m.actuator_forcerange[acts]).max(axis=1)
        self.force_limit = np.where(self.force_limit > 0, self.force_limit, np.inf)
        G = np.sqrt(np.maximum(k_max, 0.0))
        K = np.empty_like(cg)
        prec = np.empty_like(cg)
        for i in range(t.size):
            c = 0.5 * (cg[i] + cg[i].T) + 1e-15 * np.eye(len(g))
            p = np.linalg.inv(c)
            prec[i] = 0.5 * (p + p.T)
            pn = s[:, None] * prec[i] * s[None, :]
            lam, V = np.linalg.eigh(0.5 * (pn + pn.T))
            lam = np.clip(lam, min_ratio, 1.0)
            K[i] = G[:, None] * ((V * lam) @ V.T) * G[None, :]
        self.K = K
        self.prec = prec
        self.M = np.asarray(m.dof_M0[dof], dtype=np.float64)
        self.damping_ratio = float(damping_ratio)
        self.dof = dof
        self.qadr = base.qpos_index[self.env_index]

    def at(self, tm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = self.t
        if t.size == 1 or tm <= t[0]:
            return self.mean[0], self.K[0], self.prec[0]
        if tm >= t[-1]:
            return self.mean[-1], self.K[-1], self.prec[-1]
        i = int(np.searchsorted(t, tm, side="right") - 1)
        f = (tm - t[i]) / (t[i + 1] - t[i])
        return ((1 - f) * self.mean[i] + f * self.mean[i + 1], (1 - f) * self.K[i] + f * self.K[i + 1],
                (1 - f) * self.prec[i] + f * self.prec[i + 1])

    def force(self, data, tm: float) -> np.ndarray:
        mu, K, _ = self.at(tm)
        q = data.qpos[self.qadr[self.g]]
        qd = data.qvel[self.dof]
        b = 2.0 * self.damping_ratio * np.sqrt(np.maximum(np.diagonal(K), 0.0) * self.M)
        f = K @ (mu[self.g] - q) - b * qd
        return np.clip(f, -self.force_limit, self.force_limit)

    def measure(self, data, tm: float) -> tuple[np.ndarray, float]:
        mu, _, prec = self.at(tm)
        e = data.qpos[self.qadr] - mu
        eg = e[self.g]
        return e, float(max(eg @ prec @ eg, 0.0))


def _actuator_of(model, joint_name: str) -> int:
    import mujoco

    a = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, joint_name)
    if a < 0:
        raise LapsimError(f"GuidanceWrapper: no actuator {joint_name!r} in the scene")
    return int(a)


class GuidanceWrapper(gymnasium.Wrapper):
    """Guidance forces toward the GMR mean (see the module docstring).

    Args:
        env: a lapsim environment (``gymnasium.make("lapsim/TissueDivision-v0")`` or a wrapper of one).
        model: a fitted :class:`lapsim.learn.gmr.GMRModel` in joint space (its ``dim_names_`` are joint names
            of the env, e.g. ``left/pitch``), or ``{arm: model}``.
        stiffness: the largest guidance stiffness as a fraction of each joint's servo gain (a number, or one per
            actuated joint in ``joint_names`` order); 0 applies no force.
        max_force: the guidance force limit as a fraction of each joint's actuator force limit.
        arms: which arms to guide (default: every arm that has a model).
        min_ratio: the floor of the normalised precision eigenvalues (how much stiffness is left where the
            demonstrations vary most), in (0, 1].
        damping_ratio: damping of the guidance spring per joint.
        time_scale: model time per episode second (1: the episode's clock is the model's).
        guide_gripper: also guide the handle/jaw joints.
    """

    def __init__(self, env, model, stiffness: float | Sequence[float] = 5.0, max_force: float = 0.5,
                 arms: Sequence[str] | None = None, *, min_ratio: float = 0.2, damping_ratio: float = 0.7,
                 time_scale: float = 1.0, guide_gripper: bool = False):
        super().__init__(env)
        base = _unwrapped(env)
        self.base = base
        if isinstance(model, Mapping):
            models = dict(model)
        else:
            names = list(getattr(model, "dim_names_", []) or [])
            arm_of = {n.split("/", 1)[0] for n in names}
            if len(arm_of) != 1:
                raise LapsimError("GuidanceWrapper: give {arm: model} (the model's dimensions name no single arm)")
            models = {arm_of.pop(): model}
        for arm in models:
            if arm not in base.arm_slices:
                raise LapsimError(f"GuidanceWrapper: unknown arm {arm!r}; the env's arms: {', '.join(base.arms)}")
        if arms is not None:
            unknown = [a for a in arms if a not in models]
            if unknown:
                raise LapsimError(f"GuidanceWrapper: no model for arm(s) {', '.join(unknown)}")
            models = {a: models[a] for a in arms}
        if not models:
            raise LapsimError("GuidanceWrapper: no arm to guide")
        st = np.asarray(stiffness, dtype=np.float64)
        if st.ndim == 0:
            ok = np.isfinite(st) and st >= 0
        else:
            ok = st.shape == (base.n_actuated,) and np.all(np.isfinite(st)) and np.all(st >= 0)
        if not ok:
            raise LapsimError(f"GuidanceWrapper: stiffness must be a non-negative number or {base.n_actuated} of them "
                              f"(fractions of the servo gains), got {stiffness!r}")
        for name, v, lo in (("max_force", max_force, 0.0), ("damping_ratio", damping_ratio, 0.0),
                            ("time_scale", time_scale, 0.0)):
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= lo):
                raise LapsimError(f"GuidanceWrapper: {name} must be a non-negative number, got {v!r}")
        if not (isinstance(min_ratio, (int, float)) and 0 < min_ratio <= 1):
            raise LapsimError(f"GuidanceWrapper: min_ratio must be in (0, 1], got {min_ratio!r}")
        self.stiffness = st
        self.max_force = float(max_force)
        self.time_scale = float(time_scale)
        self._params = dict(stiffness=st, max_force=float(max_force), min_ratio=float(min_ratio),
                            damping_ratio=float(damping_ratio), guide_gripper=bool(guide_gripper))
        self.models = models
        self.guides = {arm: _ArmGuide(base, arm, m, **self._params) for arm, m in models.items()}
        self._scene_id = id(base.scene)
        self._previous_callback = base.substep_callback
        base.substep_callback = self._substep
        self._last_force = 0.0
        self.enabled = bool(np.any(st > 0))

    # -------------------------------------------------------------------------------------- physics
    def _refresh(self) -> None:
        base = self.base
        if id(base.scene) != self._scene_id:  # a jittered reset built a new scene: re-read the indices
            self.guides = {arm: _ArmGuide(base, arm, m, **self._params) for arm, m in self.models.items()}
            self._scene_id = id(base.scene)

    def model_time(self, t: float | None = None) -> float:
        """The model time of episode time ``t`` (default: now)."""
        t = self.base.scene.time if t is None else float(t)
        return self.time_scale * t

    def _substep(self, scene) -> None:
        if self._previous_callback is not None:
            self._previous_callback(scene)
        if not self.enabled:
            return
        tm = self.model_time(scene.time)
        total = 0.0
        for g in self.guides.values():
            f = g.force(scene.data, tm)
            scene.data.qfrc_applied[g.dof] = f
            total += float(f @ f)
        self._last_force = float(np.sqrt(total))

    def _measure(self) -> dict[str, Any]:
        data = self.base.scene.data
        tm = self.model_time()
        per_joint: dict[str, float] = {}
        sq, mahal = 0.0, 0.0
        for g in self.guides.values():
            e, d2 = g.measure(data, tm)
            for name, v in zip(g.names, e):
                per_joint[name] = float(v)
            sq += float(e[g.g] @ e[g.g])
            mahal += d2
        return {"guidance_deviation": float(np.sqrt(sq)), "guidance_deviation_per_joint": per_joint,
                "guidance_mahalanobis": float(np.sqrt(mahal)), "guidance_force": float(self._last_force),
                "guidance_time": float(tm)}

    # ------------------------------------------------------------------------------------------ API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._refresh()
        self._last_force = 0.0
        info = dict(info)
        info.update(self._measure())
        return obs, info

    def step(self, action):
        self._refresh()
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        info.update(self._measure())
        return obs, reward, terminated, truncated, info

    def close(self):
        if self.base.substep_callback == self._substep:
            self.base.substep_callback = self._previous_callback
        super().close()


class ScriptedTrainee(OraclePolicy):
    """A scripted trainee: the task's oracle (:class:`OraclePolicy`) whose joint targets carry a constant
    ``bias`` (a vector in the env's ``joint_names`` order, or ``{arm: vector}``; rad / m) plus, optionally, smooth
    random noise of standard deviation ``noise`` (one number or one per joint; a sum of slow sinusoids drawn
    from ``noise_seed``)."""

    def __init__(self, env, subject="S1", seed: int | None = 0, variability: bool = True, bias=None,
                 noise: float | Sequence[float] = 0.0, noise_seed: int = 0):
        super().__init__(env, subject=subject, seed=seed, variability=variability)
        base = self.env
        b = np.zeros(base.n_actuated)
        if isinstance(bias, Mapping):
            for arm, v in bias.items():
                if arm not in base.arm_slices:
                    raise LapsimError(f"ScriptedTrainee: unknown arm {arm!r}; arms: {', '.join(base.arms)}")
                b[base.arm_slices[arm]] = np.asarray(v, dtype=np.float64)
        elif bias is not None:
            b = np.asarray(bias, dtype=np.float64).reshape(-1)
            if b.shape != (base.n_actuated,):
                raise LapsimError(f"ScriptedTrainee: bias must have {base.n_actuated} entries, got {b.shape[0]}")
        if not np.all(np.isfinite(b)):
            raise LapsimError("ScriptedTrainee: bias must be finite")
        self.bias = b
        sd = np.broadcast_to(np.asarray(noise, dtype=np.float64), (base.n_actuated,)).copy()
        rng = np.random.default_rng(noise_seed)
        self._nf = rng.uniform(0.05, 0.4, (3, base.n_actuated))
        self._nph = rng.uniform(0, 2 * np.pi, (3, base.n_actuated))
        self._namp = sd * np.sqrt(2.0 / 3.0)

    def targets(self, cmd) -> dict:
        """The oracle's targets plus the bias and the slow noise at the present time."""
        env = self.env
        t = env.scene.time
        offset = self.bias + np.sum(self._namp * np.sin(2 * np.pi * self._nf * t + self._nph), axis=0)
        return {arm: np.asarray(q, dtype=np.float64) + offset[env.arm_slices[arm]] for arm, q in cmd.targets.items()}
