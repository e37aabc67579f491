"""Human-machine collaboration (lapsim.envs.collaboration, lapsim.commands.reproduce.hmc_table).

The wrapper is driven on the pin-transfer scene by a scripted agent whose manual subtask ends with a jaw
closure; the recognizer is fitted on synthetic observations in which the manual subtask has the jaw open and
the automated one closed (ground truth by construction), and the learned motion is a known displacement and
turn. Checked: no trigger while the jaw is open, the trigger within a bounded delay after the closure, the
motion executed relative to the tip at take-over (Eq. 4) whatever the agent commands meanwhile, control handed
back afterwards, the info fields, the spaces unchanged; the builder on a synthetic demonstration set; the HMC
table's bookkeeping on hand-made runs."""

import warnings
from types import SimpleNamespace

from gymnasium.utils.env_checker import check_env

import numpy as np
import pytest

from lapsim.envs import LapsimEnv
from lapsim.envs.collaboration import CollaborationWrapper, build_collaboration, physics_observation
from lapsim.commands.reproduce.hmc_table import PAPER, _DeferredEnd, _summary, format_hmc_table, path_length
from lapsim.errors import LapsimError
from lapsim import geometry as quat
from lapsim.learn.recognition import CompletionRecognizer

RATE = 40.0
JAW_OPEN, JAW_CLOSED = 0.6, 0.05
T_CLOSE = 2.5  # s: the agent closes the jaw (the end of its manual subtask)
SHIFT = np.array([0.015, -0.01, 0.008])  # m: the learned displacement
TURN = np.deg2rad(20.0)  # rad about the task z axis: the learned turn


def _synthetic_obs(rng, n, jaw):
    o = np.zeros((n, 14))
    o[:, :6] = rng.normal(0.0, 0.01, (n, 6))  # psm1 velocities: uninformative
    o[:, 6] = jaw + rng.normal(0.0, 0.02, n)
    o[:, 13] = 0.3  # psm2's jaw, constant
    return o


@pytest.fixture(scope="module")
def recognizer():
    rng = np.random.default_rng(0)
    manual = [_synthetic_obs(rng, int(rng.integers(70, 90)), JAW_OPEN) for _ in range(4)]
    auto = [_synthetic_obs(rng, int(rng.integers(35, 45)), JAW_CLOSED) for _ in range(4)]
    return CompletionRecognizer(rate=RATE).fit(manual, auto)


def _motion():
    n = 41
    s = np.linspace(0.0, 1.0, n)
    m = np.zeros((n, 7))
    m[:, :3] = s[:, None] * SHIFT
    half = 0.5 * TURN * s
    m[:, 3] = np.cos(half)
    m[:, 6] = np.sin(half)
    return m


class _Agent:
    """Opens the jaw of psm1, holds, closes it at T_CLOSE; otherwise pushes psm1's first joint (an action the
    automation must override)."""

    def __init__(self, env):
        self.env = env
        self.jaw = env.scene.joint_index("psm1", "jaw")

    def __call__(self, t, push=0.0):
        env = self.env
        q = env.targets()[env.arm_slices["psm1"]].copy()
        q[self.jaw] = JAW_OPEN if t < T_CLOSE else JAW_CLOSED
        a = env.action_for_targets({"psm1": q})
        a[env.arm_slices["psm1"].start] = push
        return a


def test_switches_executes_relative_to_the_tip_and_returns(recognizer):
    env = LapsimEnv("pin_transfer", jitter=False)
    w = CollaborationWrapper(env, [recognizer], [_motion()], "psm1", delta=1.0, beta=0.9, motion_rate=RATE)
    assert w.action_space == env.action_space and w.observation_space == env.observation_space
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(w, skip_render_check=True)
    # gymnasium always notes that a wrapper is not the unwrapped env; nothing else may be said
    assert [str(c.message) for c in caught if "different from the unwrapped" not in str(c.message)] == []
    obs, info = w.reset(seed=0)
    assert info["mode"] == "manual" and info["pair"] == 0 and info["subtask"] == 0
    agent = _Agent(env)
    modes, start_pose, t_trigger, t_back = [], None, None, None
    j0 = env.arm_slices["psm1"].start
    for _ in range(int(7.0 * env.control_rate)):
        t = env.scene.time
        auto_before = w.mode == "automatic"
        obs, _, terminated, truncated, info = w.step(agent(t, push=1.0 if auto_before else 0.0))
        assert w.observation_space.contains(obs)
        for key in ("mode", "theta", "theta_mean", "subtask", "pair", "triggers", "automation_progress"):
            assert key in info
        modes.append(info["mode"])
        if info["mode"] == "automatic" and t_trigger is None:
            t_trigger = info["triggers"][0][0]
            start_pose = w._plan["poses"][0].copy()
            assert info["subtask"] == 1
        if t_trigger is not None and info["mode"] == "manual" and t_back is None:
            t_back = info["time"]
            end_pos, end_quat = env.scene.tip_pose("psm1")
            break
    assert t_trigger is not None, "completion was never recognised"
    # no trigger while the jaw was open; the trigger within the averaging window (+ the jaw's travel)
    assert T_CLOSE < t_trigger <= T_CLOSE + 1.0 + 0.6
    assert info["triggers"] == [(t_trigger, 1)]
    # the take-over pose is the tip's pose at the trigger; the motion ends at T_in + T_tau, R_tau R_in
    np.testing.assert_allclose(end_pos, start_pose[:3] + SHIFT, atol=1.5e-3)
    q_goal = quat.multiply(_motion()[-1, 3:], start_pose[3:])
    assert float(quat.angle_between(end_quat, q_goal)) < np.deg2rad(2.0)
    # the motion lasted its 1 s (+ settle); control came back and the recognizer list is exhausted
    assert t_back - t_trigger == pytest.approx(1.0 + w.settle, abs=2 * env.control_dt)
    assert info["pair"] == 1 and info["subtask"] == 2 and info["theta"] is None
    assert w.last_automated == 1 and not w.ik_failures
    # the agent has control again: its push moves the joint target by one action scale
    before = env.targets()[j0]
    w.step(agent(env.scene.time, push=1.0))
    assert env.targets()[j0] == pytest.approx(min(before + env.action_scale[j0], env._ranges[j0, 1]))
    w.close()


def test_observation_is_the_recorded_layout():
    env = LapsimEnv("pin_transfer", jitter=False)
    env.reset(seed=0)
    o = physics_observation(env.scene, env.arms)
    assert o.shape == (14,)
    assert o[6] == pytest.approx(env.scene.jaw("psm1")) and o[13] == pytest.approx(env.scene.jaw("psm2"))
    env.close()


def test_bad_arguments(recognizer):
    env = LapsimEnv("pin_transfer", jitter=False)
    with pytest.raises(LapsimError, match="one recognizer and one motion"):
        CollaborationWrapper(env, [recognizer], [], "psm1")
    with pytest.raises(LapsimError, match="unknown arm"):
        CollaborationWrapper(env, [recognizer], [_motion()], "left", motion_rate=RATE)
    with pytest.raises(LapsimError, match="sampling rate"):
        CollaborationWrapper(env, [recognizer], [_motion()], "psm1")
    with pytest.raises(LapsimError, match="beta"):
        CollaborationWrapper(env, [recognizer], [_motion()], "psm1", beta=1.5, motion_rate=RATE)
    env.close()


def _synthetic_set(n_demos=3):
    """Two pairs (manual, automated): psm2 moves during the automated subtasks by known displacements."""
    rng = np.random.default_rng(1)
    demos = []
    disp = {1: np.array([0.02, 0.0, 0.0]), 3: np.array([0.0, -0.03, 0.01])}
    for _ in range(n_demos):
        lens = [int(rng.integers(50, 60)), int(rng.integers(40, 50)), int(rng.integers(50, 60)), int(rng.integers(40, 50))]
        T = sum(lens)
        label = np.concatenate([np.full(n, k) for k, n in enumerate(lens)])
        pos = np.zeros((T, 2, 3))
        quats = np.tile([1.0, 0, 0, 0], (T, 2, 1))
        lin = rng.normal(0, 0.005, (T, 2, 3))
        jaw = np.full((T, 2), 0.3)
        p = np.array([0.0, 0.0, 0.05])
        for k in range(T):
            sub = label[k]
            if sub in disp:
                n = lens[sub]
                p = p + disp[sub] / n
                lin[k, 1] += disp[sub] * RATE / n
            else:
                jaw[k, 1] = 0.6 + rng.normal(0, 0.01)
            pos[k, 1] = p
        demos.append(SimpleNamespace(tip_pos=pos, tip_quat=quats, tip_linvel=lin, tip_angvel=rng.normal(0, 0.005, (T, 2, 3)),
                                     jaw=jaw, label=label, arms=("psm1", "psm2")))
    return SimpleNamespace(demos=demos, automatable=(False, True, False, True), rate=RATE, arms=("psm1", "psm2"),
                           path=None)


def test_builder_fits_one_recognizer_and_motion_per_pair():
    ds = _synthetic_set()
    m = build_collaboration(ds)
    assert m.pairs == [(0, 1), (2, 3)]
    assert m.arm_map == ["psm2", "psm2"]  # the arm that moves in the automated subtasks
    assert len(m.recognizers) == 2 and all(r.n_features_in_ == 14 for r in m.recognizers)
    np.testing.assert_allclose(m.motions[0].normalized_[-1, :3], [0.02, 0.0, 0.0], atol=1e-3)
    np.testing.assert_allclose(m.motions[1].normalized_[-1, :3], [0.0, -0.03, 0.01], atol=1e-3)
    np.testing.assert_allclose(m.motions[0].normalized_[0], [0, 0, 0, 1, 0, 0, 0], atol=1e-12)
    bad = SimpleNamespace(**{**vars(ds), "automatable": (True, False, True, False)})
    with pytest.raises(LapsimError, match="alternate"):
        build_collaboration(bad)


def test_hmc_bookkeeping():
    # path length of a known polyline; the summary's SD, reduction and delays from hand-made runs
    p = np.array([[0, 0, 0], [0.003, 0.004, 0], [0.003, 0.004, 0.012]])
    assert path_length(p) == pytest.approx(0.005 + 0.012)

    def run(master, hmc, triggers=(), n_pairs=0):
        return {"master_pos": master, "success": True, "time": 10.0, "clutch_events": 1, "wall_s": 0.1,
                "failure": None, "triggers": list(triggers), "n_pairs": n_pairs, "ik_failures": []}

    line = np.stack([np.linspace(0, 0.1, 11), np.zeros(11), np.zeros(11)], axis=1)  # 100 mm along x
    short = line / 4.0
    folds = [{"fit_s": 1.0, "manual": run(line, False),
              "hmc": run(short, True, [{"subtask": 1, "time": 3.0, "boundary": 2.0, "delay": 1.0},
                                       {"subtask": 3, "time": 5.0, "boundary": None, "delay": None}], n_pairs=3)}]
    s = _summary("pin_transfer", folds)
    assert s["reduction"] == pytest.approx(4.0)
    assert s["manual"]["sd_mm"][0] == pytest.approx(np.std(line[:, 0]) * 1e3)
    assert s["recognition"]["mean_delay_s"] == pytest.approx(1.0)
    assert s["recognition"]["early"] == 1 and s["recognition"]["missed"] == 1
    text = format_hmc_table({"pin_transfer": s, "meta": {"protocol": "loo", "wall_s": 1.0}})
    assert "55.4" in text and "x4" in text and PAPER["pin_transfer"]["master"] in text


def test_deferred_end_holds_success_back():
    class T:
        name = "pin_transfer"

        def success(self, scene):
            return True

    d = _DeferredEnd(T())
    assert d.name == "pin_transfer" and not d.success(None)
    d.allow_end = True
    assert d.success(None)
