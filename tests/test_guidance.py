"""Guidance toward the GMR mean (lapsim.envs.guidance): the force law against hand-computed values, the info
fields, and the claim of the feature: a biased scripted trainee guided by the GMR of a few recorded tissue
divisions ends closer to the learned motion and succeeds more often than the same trainee without guidance."""

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import lapsim.envs  # noqa: F401  (registers the ids)
from lapsim.envs.guidance import GuidanceWrapper, ScriptedTrainee
from lapsim.errors import LapsimError
from lapsim.learn.gmr import GMRModel

#: joint-target bias of the trainee (rad, m), joint order left/{pitch,yaw,insertion,roll,handle}, right/...:
#: enough to make the scripted grasp and cut miss (a few millimetres at the tips)
BIAS = np.array([0.03, -0.03, 0.004, 0.0, 0.0, -0.03, 0.03, 0.004, 0.0, 0.0])

pytestmark = pytest.mark.xdist_group("recorded_set")  # one worker records the shared set (conftest.py)


@pytest.fixture(scope="module")
def models(recorded_set):
    ds = recorded_set("tissue_division", 5)  # the shared recorded set (conftest.py)
    return {arm: GMRModel().fit_demoset(ds, arm=arm, space="joint") for arm in ds.arms}


class _ConstantModel:
    """A stand-in GMR with a known mean and covariance (for the force law)."""

    def __init__(self, names, mean, cov, t):
        self.dim_names_ = list(names)
        self.t_ = np.asarray(t, dtype=float)
        self._mean = np.asarray(mean, dtype=float)
        self._cov = np.asarray(cov, dtype=float)

    def predict(self, t):
        t = np.asarray(t, dtype=float)
        return np.repeat(self._mean[None], t.size, 0), np.repeat(self._cov[None], t.size, 0)


def _episode(models, stiffness, seed):
    env = gymnasium.make("lapsim/TissueDivision-v0", jitter=False)
    w = GuidanceWrapper(env, models, stiffness=stiffness)
    trainee = ScriptedTrainee(w, subject="S1", seed=100 + seed, bias=BIAS)
    obs, info = w.reset(seed=seed)
    devs = [info["guidance_deviation"]]
    while True:
        obs, _, terminated, truncated, info = w.step(trainee(obs))
        devs.append(info["guidance_deviation"])
        if terminated or truncated or (trainee.finished and info["time"] > 1.0):
            break
    w.close()
    return bool(info["success"]), float(np.mean(devs)), info


def test_guided_trainee_is_closer_and_succeeds_more_often(models):
    unguided = [_episode(models, 0.0, s) for s in range(3)]
    guided = [_episode(models, 5.0, s) for s in range(3)]
    dev_u = np.mean([d for _, d, _ in unguided])
    dev_g = np.mean([d for _, d, _ in guided])
    n_u = sum(ok for ok, _, _ in unguided)
    n_g = sum(ok for ok, _, _ in guided)
    assert dev_g < 0.6 * dev_u, (dev_g, dev_u)
    assert n_g > n_u, (n_g, n_u)
    info = guided[0][2]
    assert set(info["guidance_deviation_per_joint"]) == set(lapsim.envs.LapsimEnv("tissue_division").joint_names)
    assert info["guidance_mahalanobis"] >= 0.0 and np.isfinite(info["guidance_mahalanobis"])


def test_force_law_matches_hand_computation():
    env = lapsim.envs.LapsimEnv("tissue_division", jitter=False)
    names = ["left/pitch", "left/yaw", "left/insertion", "left/roll", "left/handle"]
    mean = np.array([0.05, -0.04, 0.01, 0.2, 0.3])
    sd = np.array([0.01, 0.02, 0.002, 0.05, 0.1])
    cov = np.diag(sd ** 2)
    model = _ConstantModel(names, mean, cov, [0.0, 1.0])
    w = GuidanceWrapper(env, {"left": model}, stiffness=2.0, max_force=1.0, min_ratio=0.1)
    obs, info = w.reset(seed=0)
    scene = env.scene
    q = scene.data.qpos[env.qpos_index[:5]].copy()
    # the per-joint error and its Mahalanobis distance over the guided joints (the handle is not guided)
    e = q - mean
    assert info["guidance_deviation_per_joint"]["left/handle"] == pytest.approx(e[4])
    assert info["guidance_deviation"] == pytest.approx(np.linalg.norm(e[:4]))
    assert info["guidance_mahalanobis"] == pytest.approx(np.sqrt(np.sum((e[:4] / sd[:4]) ** 2)))
    # a constant diagonal covariance: the normalised precision is the identity, so K = 2 kp per joint
    scene.data.qvel[:] = 0.0
    w._substep(scene)
    kp = np.array([38.1, 38.1, 550.0, 0.31])
    limit = np.array([10.0, 10.0, 25.0, 0.5])
    expected = np.clip(2.0 * kp * (mean[:4] - q[:4]), -limit, limit)
    np.testing.assert_allclose(scene.data.qfrc_applied[env.dof_index[:4]], expected, rtol=1e-9, atol=1e-12)
    assert scene.data.qfrc_applied[env.dof_index[4]] == 0.0  # the handle
    assert np.all(scene.data.qfrc_applied[env.dof_index[5:]] == 0.0)  # the right arm has no model


def test_stiffness_follows_the_inverse_covariance():
    env = lapsim.envs.LapsimEnv("tissue_division", jitter=False)
    names = ["right/pitch", "right/yaw", "right/insertion", "right/roll", "right/handle"]
    sd_tight = np.array([0.01, 0.01, 0.001, 0.05, 0.1])

    class Varying(_ConstantModel):
        def predict(self, t):
            t = np.asarray(t, dtype=float)
            scale = 1.0 + 9.0 * t  # spread grows tenfold from t = 0 to t = 1
            cov = np.stack([np.diag((sd_tight * s) ** 2) for s in scale])
            return np.repeat(self._mean[None], t.size, 0), cov

    model = Varying(names, np.zeros(5), None, np.linspace(0.0, 1.0, 11))
    w = GuidanceWrapper(env, {"right": model}, stiffness=1.0, min_ratio=0.001)
    g = w.guides["right"]
    kp = np.array([38.1, 38.1, 550.0, 0.31])
    np.testing.assert_allclose(np.diagonal(g.at(0.0)[1]), kp, rtol=1e-9)  # tightest: the full stiffness
    np.testing.assert_allclose(np.diagonal(g.at(1.0)[1]), kp / 100.0, rtol=1e-9)  # 10x the spread: 1/100
    # clamped to the model's time span, monotone in between
    np.testing.assert_allclose(g.at(5.0)[1], g.at(1.0)[1])
    k = [np.diagonal(g.at(t)[1])[0] for t in np.linspace(0, 1, 6)]
    assert all(a > b for a, b in zip(k, k[1:]))


def test_spaces_unchanged_and_check_env_clean():
    env = lapsim.envs.LapsimEnv("tissue_division", jitter=False)
    model = _ConstantModel(["left/pitch", "left/yaw"], [0.0, 0.0], np.diag([1e-4, 1e-4]), [0.0, 1.0])
    w = GuidanceWrapper(env, {"left": model})
    assert w.action_space == env.action_space and w.observation_space == env.observation_space
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(w, skip_render_check=True)
    # gymnasium always notes that a wrapper is not the unwrapped env; nothing else may be said
    assert [str(c.message) for c in caught if "different from the unwrapped" not in str(c.message)] == []


def test_bad_arguments_are_refused():
    env = lapsim.envs.LapsimEnv("tissue_division", jitter=False)
    model = _ConstantModel(["left/pitch"], [0.0], [[1e-4]], [0.0, 1.0])
    with pytest.raises(LapsimError, match="stiffness"):
        GuidanceWrapper(env, {"left": model}, stiffness=-1.0)
    with pytest.raises(LapsimError, match="unknown arm"):
        GuidanceWrapper(env, {"psm1": model})
    bad = _ConstantModel(["left/elbow"], [0.0], [[1e-4]], [0.0, 1.0])
    with pytest.raises(LapsimError, match="not joints"):
        GuidanceWrapper(env, {"left": bad})
