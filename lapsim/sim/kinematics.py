"""Forward and inverse kinematics of the instrument tips, for any compiled lapsim model.

Works on every model that follows the naming contract (the bare da Vinci scene, task scenes that add
props, the laptrainer): joints ``{arm}/{joint}``, sites ``{arm}/rcm``, ``{arm}/shaft``, ``{arm}/tip``
and a world-fixed ``task`` site as the task coordinate frame.

Forward kinematics reads the poses MuJoCo already computed in ``data`` (run ``mujoco.mj_forward`` or
``mujoco.mj_kinematics`` first). Inverse kinematics (:class:`ArmIK`, :func:`solve_ik`) is damped least
squares on ``mj_jacSite`` of ``{arm}/tip`` over that arm's joints (the gripper joint excluded), with
joint limits kept by clamping and an active set, on its own :class:`mujoco.MjData`: the simulation's
data is only ever read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from lapsim import geometry
from lapsim.errors import LapsimError
from lapsim.sim.robots import JAW_JOINTS

#: Joints that open and close the instrument: never used by the IK.
GRIPPER_JOINTS: tuple[str, ...] = JAW_JOINTS

_HINGE = int(mujoco.mjtJoint.mjJNT_HINGE)
_SLIDE = int(mujoco.mjtJoint.mjJNT_SLIDE)


def _names(model: mujoco.MjModel, objtype: mujoco.mjtObj, count: int) -> list[str]:
    return [mujoco.mj_id2name(model, objtype, i) or "" for i in range(count)]


def site_id(model: mujoco.MjModel, site: str) -> int:
    """Id of the site ``site``; an unknown name raises LapsimError listing the valid ones."""
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
    if sid < 0:
        valid = [n for n in _names(model, mujoco.mjtObj.mjOBJ_SITE, model.nsite) if n]
        raise LapsimError(f"unknown site {site!r}; valid sites: {', '.join(valid) or '(none)'}")
    return sid


def arm_names(model: mujoco.MjModel) -> tuple[str, ...]:
    """The arms of a model: every prefix ``arm`` that has a site ``{arm}/tip``, in site order."""
    arms = []
    for name in _names(model, mujoco.mjtObj.mjOBJ_SITE, model.nsite):
        if name.endswith("/tip"):
            arms.append(name[: -len("/tip")])
    return tuple(arms)


def check_arm(model: mujoco.MjModel, arm: str) -> str:
    """``arm`` if the model has it, else LapsimError listing the model's arms."""
    arms = arm_names(model)
    if arm not in arms:
        raise LapsimError(f"unknown arm {arm!r}; valid arms: {', '.join(arms) or '(none)'}")
    return arm


def arm_joint_ids(model: mujoco.MjModel, arm: str, include_gripper: bool = False) -> list[int]:
    """Ids of the arm's hinge and slide joints named ``{arm}/...`` that move its tip (those on the body
    chain from ``{arm}/tip`` up to the world), in model order; without the gripper unless asked.

    Other joints in the arm's name space -- a prop's free joint, say a clip carried by the applier --
    are not the arm's kinematics and are left out.
    """
    check_arm(model, arm)
    prefix = arm + "/"
    chain = set()
    body = int(model.site_bodyid[site_id(model, f"{arm}/tip")])
    while body > 0:
        chain.add(body)
        body = int(model.body_parentid[body])
    if include_gripper:  # the jaw moves beside the tip, not above it
        for jid, name in enumerate(_names(model, mujoco.mjtObj.mjOBJ_JOINT, model.njnt)):
            if name.startswith(prefix) and name[len(prefix):] in GRIPPER_JOINTS:
                chain.add(int(model.jnt_bodyid[jid]))
    ids = []
    for jid, name in enumerate(_names(model, mujoco.mjtObj.mjOBJ_JOINT, model.njnt)):
        if not name.startswith(prefix) or int(model.jnt_bodyid[jid]) not in chain:
            continue
        if int(model.jnt_type[jid]) not in (_HINGE, _SLIDE):
            continue
        if not include_gripper and name[len(prefix):] in GRIPPER_JOINTS:
            continue
        ids.append(jid)
    return ids


def site_pose(
    model: mujoco.MjModel, data: mujoco.MjData, site: str, frame_site: str | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Pose of ``site`` as (position (3,), quaternion w, x, y, z (4,)).

    In the world frame, or in the frame of ``frame_site`` if given (e.g. ``"task"``). Reads
    ``data.site_xpos`` / ``data.site_xmat``: the kinematics must be up to date.
    """
    sid = site_id(model, site)
    pos = data.site_xpos[sid].copy()
    mat = data.site_xmat[sid].reshape(3, 3)
    if frame_site is not None:
        fid = site_id(model, frame_site)
        fmat = data.site_xmat[fid].reshape(3, 3)
        pos = geometry.frame_points(data.site_xpos[fid], fmat, pos)
        mat = geometry.frame_matrices(fmat, mat)
    return pos, geometry.mj_mat2quat(mat)


def tip_pose(
    model: mujoco.MjModel, data: mujoco.MjData, arm: str, frame: str | None = "task"
) -> tuple[np.ndarray, np.ndarray]:
    """Pose of ``{arm}/tip`` in the task frame (``frame=None``: in the world frame)."""
    check_arm(model, arm)
    return site_pose(model, data, f"{arm}/tip", frame)


def rotation_angle(quat_a: np.ndarray, quat_b: np.ndarray) -> float:
    """Angle (rad, in [0, pi]) of the rotation between two unit quaternions (w, x, y, z)."""
    dot = abs(float(np.dot(np.asarray(quat_a, float), np.asarray(quat_b, float))))
    return 2.0 * float(np.arccos(min(1.0, dot)))


@dataclass(frozen=True)
class IKResult:
    """Outcome of an IK solve.

    ``q`` holds the arm's joint positions in ``joint_names`` order (always inside the joint limits),
    the best found even when ``success`` is False; ``pos_err`` (m) and ``rot_err`` (rad) are its
    remaining errors (``rot_err`` is 0 for a position-only solve); ``iterations`` counts all attempts.
    """

    q: np.ndarray
    success: bool
    pos_err: float
    rot_err: float
    iterations: int
    joint_names: tuple[str, ...] = ()


class ArmIK:
    """Damped-least-squares inverse kinematics of one arm's tip site.

    Parameters: ``model`` (compiled), ``arm`` (e.g. ``"psm1"``), ``frame`` (site in which targets are
    expressed; ``None`` for the world), ``site`` (the controlled site's suffix, ``"tip"``),
    tolerances ``tol_pos`` (m) and ``tol_rot`` (rad), ``max_iter`` per attempt, ``restarts`` (extra
    attempts from seeded random starts inside the limits when the first one fails), ``seed``,
    ``damping`` (lambda of the damped least squares, in metres) and ``rot_weight`` (metres per
    radian: how rotation errors are weighed against position errors).

    The solver owns an :class:`mujoco.MjData`; a simulation's data passed to :meth:`solve` is only
    read (to take the positions of the joints the IK does not move).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        arm: str,
        frame: str | None = "task",
        *,
        site: str = "tip",
        tol_pos: float = 1e-4,
        tol_rot: float = 1e-3,
        max_iter: int = 60,
        restarts: int = 24,
        seed: int = 0,
        damping: float = 1e-4,
        rot_weight: float = 0.02,
        patience: int = 10,
    ):
        self.model = model
        self.arm = check_arm(model, arm)
        self.frame = frame
        self.site = f"{arm}/{site}"
        self._sid = site_id(model, self.site)
        self._fid = site_id(model, frame) if frame is not None else -1
        self.tol_pos = float(tol_pos)
        self.tol_rot = float(tol_rot)
        self.max_iter = int(max_iter)
        self.restarts = int(restarts)
        self.seed = int(seed)
        self.damping = float(damping)
        self.rot_weight = float(rot_weight)
        self.patience = int(patience)

        jids = arm_joint_ids(model, arm)
        if not jids:
            raise LapsimError(f"arm {arm!r} has no joints named {arm}/... to solve for")
        for jid in jids:
            if int(model.jnt_type[jid]) not in (_HINGE, _SLIDE):
                raise LapsimError(f"IK supports hinge and slide joints only; {model.joint(jid).name} is neither")
        self.joint_names: tuple[str, ...] = tuple(model.joint(j).name for j in jids)
        self._qadr = np.array([model.jnt_qposadr[j] for j in jids])
        self._dadr = np.array([model.jnt_dofadr[j] for j in jids])
        limited = np.array([bool(model.jnt_limited[j]) for j in jids])
        rng = model.jnt_range[jids]
        hinge = np.array([int(model.jnt_type[j]) == _HINGE for j in jids])
        self.lower = np.where(limited, rng[:, 0], np.where(hinge, -np.pi, -np.inf))
        self.upper = np.where(limited, rng[:, 1], np.where(hinge, np.pi, np.inf))
        # Largest change of one joint in one iteration (rad for hinges, m for slides).
        self._max_step = np.where(hinge, 0.4, 0.03)
        #: Default start: the middle of each limited joint's range, qpos0 for the others.
        self.q_neutral = np.where(limited, 0.5 * (self.lower + self.upper), model.qpos0[self._qadr])
        self._data = mujoco.MjData(model)
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self._jac = np.zeros((6, len(jids)))
        self._err = np.zeros(6)
        self._qerr = np.zeros(4)
        self._vel = np.zeros(3)

    # -- helpers -----------------------------------------------------------------------------------

    def _set_q(self, q: np.ndarray) -> None:
        self._data.qpos[self._qadr] = q
        mujoco.mj_kinematics(self.model, self._data)

    def _errors(self, p_t: np.ndarray, r_t: np.ndarray | None) -> tuple[float, float]:
        """Fill ``self._err`` (position error, then rotation error as a world-frame rotation vector)
        and return their norms (m, rad)."""
        d = self._data
        err = self._err
        np.subtract(p_t, d.site_xpos[self._sid], out=err[:3])
        pe = math.sqrt(float(err[:3] @ err[:3]))
        if r_t is None:
            return pe, 0.0
        r = d.site_xmat[self._sid].reshape(3, 3)
        mujoco.mju_mat2Quat(self._qerr, (r_t @ r.T).reshape(9))  # rotation taking the tip to the target
        mujoco.mju_quat2Vel(self._vel, self._qerr, 1.0)
        err[3:] = self._vel
        return pe, math.sqrt(float(self._vel @ self._vel))

    def _descend(self, q: np.ndarray, p_t: np.ndarray, r_t: np.ndarray | None) -> tuple[np.ndarray, float, float, int]:
        m, d = self.model, self._data
        lo, hi = self.lower, self.upper
        w = self.rot_weight
        lam2 = self.damping**2
        rows = 3 if r_t is None else 6
        jac = self._jac[:rows]
        err = self._err[:rows]
        best_cost, best_it = np.inf, 0
        pe = re = np.inf
        for it in range(1, self.max_iter + 1):
            self._set_q(q)
            pe, re = self._errors(p_t, r_t)
            if pe <= self.tol_pos and re <= self.tol_rot:
                return q, pe, re, it
            cost = pe + w * re
            if cost < 0.95 * best_cost:
                best_cost, best_it = cost, it
            elif it - best_it >= self.patience:  # stalled in a local minimum or at the limits
                return q, pe, re, it
            mujoco.mj_comPos(m, d)
            mujoco.mj_jacSite(m, d, self._jacp, self._jacr, self._sid)
            np.take(self._jacp, self._dadr, axis=1, out=self._jac[:3])
            if rows == 6:
                np.take(self._jacr, self._dadr, axis=1, out=self._jac[3:])
                self._jac[3:] *= w
                err[3:] *= w
            # damped least squares: dq = J^T (J J^T + lambda^2 I)^-1 e, by Cholesky
            a = jac @ jac.T
            a.flat[:: rows + 1] += lam2
            mujoco.mju_cholFactor(a, 0.0)
            y = np.empty(rows)
            mujoco.mju_cholSolve(y, a, err)
            dq = jac.T @ y
            pinned = ((q <= lo) & (dq < 0)) | ((q >= hi) & (dq > 0))
            if pinned.any() and not pinned.all():  # active set: re-solve without the pinned joints
                free = ~pinned
                jf = jac[:, free]
                dq = np.zeros(q.size)
                dq[free] = jf.T @ np.linalg.solve(jf @ jf.T + lam2 * np.eye(rows), err)
            scale = float(np.max(np.abs(dq) / self._max_step))
            if scale > 1.0:
                dq /= scale
            q = np.clip(q + dq, lo, hi)
        self._set_q(q)
        pe, re = self._errors(p_t, r_t)
        return q, pe, re, self.max_iter

    # -- public ------------------------------------------------------------------------------------

    def solve(
        self,
        target_pos,
        target_quat=None,
        q0=None,
        data: mujoco.MjData | None = None,
    ) -> IKResult:
        """Joint positions that put the tip at ``target_pos`` (3,) with orientation ``target_quat``
        (w, x, y, z; ``None`` for position only), both in the solver's ``frame``.

        ``q0`` is the first start (default: :attr:`q_neutral`); ``data`` (read only) gives the
        positions of all other joints (default: ``model.qpos0``). Returns an :class:`IKResult`;
        ``success`` is False, with the remaining errors, when no attempt reaches the tolerances.
        """
        p = np.asarray(target_pos, dtype=float).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise LapsimError(f"IK target_pos must be 3 finite numbers, got {target_pos!r}")
        quat = None
        if target_quat is not None:
            quat = np.asarray(target_quat, dtype=float).reshape(-1)
            norm = float(np.linalg.norm(quat)) if quat.shape == (4,) else 0.0
            if quat.shape != (4,) or not np.isfinite(norm) or norm < 1e-9:
                raise LapsimError(f"IK target_quat must be a nonzero quaternion (w, x, y, z), got {target_quat!r}")
            quat = quat / norm
        if q0 is None:
            q_start = self.q_neutral.copy()
        else:
            q_start = np.asarray(q0, dtype=float).reshape(-1)
            if q_start.shape != (len(self.joint_names),) or not np.all(np.isfinite(q_start)):
                raise LapsimError(
                    f"IK q0 must hold {len(self.joint_names)} finite joint positions ({', '.join(self.joint_names)})"
                )
            q_start = np.clip(q_start, self.lower, self.upper)

        d = self._data
        if data is not None and data.qpos.shape != d.qpos.shape:
            raise LapsimError(
                f"IK data holds {data.qpos.size} joint positions but the model has nq = {self.model.nq}: "
                "pass the MjData of the same model"
            )
        d.qpos[:] = data.qpos if data is not None else self.model.qpos0
        self._set_q(q_start)
        p_t, r_t = p, (geometry.mj_quat2mat(quat) if quat is not None else None)
        if self._fid >= 0:  # express the target in the world frame
            fpos = d.site_xpos[self._fid].copy()
            fmat = d.site_xmat[self._fid].reshape(3, 3).copy()
            p_t = fmat @ p + fpos
            if r_t is not None:
                r_t = fmat @ r_t

        rng = np.random.default_rng(self.seed)
        finite_lo = np.where(np.isfinite(self.lower), self.lower, -1.0)
        finite_hi = np.where(np.isfinite(self.upper), self.upper, 1.0)
        best = None
        total = 0
        for attempt in range(self.restarts + 1):
            start = q_start if attempt == 0 else rng.uniform(finite_lo, finite_hi)
            q, pe, re, its = self._descend(start.copy(), p_t, r_t)
            total += its
            cost = pe + self.rot_weight * re
            if best is None or cost < best[0]:
                best = (cost, q, pe, re)
            if pe <= self.tol_pos and re <= self.tol_rot:
                break
        _, q, pe, re = best
        ok = pe <= self.tol_pos and re <= self.tol_rot
        return IKResult(q=q.copy(), success=ok, pos_err=pe, rot_err=re, iterations=total, joint_names=self.joint_names)


_CACHE: dict[tuple, ArmIK] = {}
_CACHE_SIZE = 16


def solve_ik(
    model: mujoco.MjModel,
    arm: str,
    target_pos,
    target_quat=None,
    q0=None,
    frame: str | None = "task",
    tol_pos: float = 1e-4,
    tol_rot: float = 1e-3,
    max_iter: int = 60,
    data: mujoco.MjData | None = None,
    restarts: int = 24,
    seed: int = 0,
) -> IKResult:
    """One IK solve of ``{arm}/tip``: joint positions (``IKResult.q``, the arm's joints without the
    gripper, in model order) reaching ``target_pos`` / ``target_quat`` (w, x, y, z; ``None`` for
    position only) given in the ``frame`` site (``None``: world). ``data`` is read only. See
    :class:`ArmIK`; solvers are cached per model and settings."""
    key = (id(model), arm, frame, tol_pos, tol_rot, max_iter, restarts, seed)
    ik = _CACHE.get(key)
    if ik is None or ik.model is not model:
        ik = ArmIK(model, arm, frame, tol_pos=tol_pos, tol_rot=tol_rot, max_iter=max_iter, restarts=restarts, seed=seed)
        if len(_CACHE) >= _CACHE_SIZE:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = ik
    return ik.solve(target_pos, target_quat, q0=q0, data=data)
