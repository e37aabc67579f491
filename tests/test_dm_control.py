"""The dm_control interface of the tasks (lapsim.envs.dm_control): dm_env's own conformance checks per
task, specs equal to the gymnasium spaces, the same observations as the gymnasium environment, and
reproducible episodes."""

from __future__ import annotations

import dataclasses
import unittest

import dm_env
import numpy as np
import pytest
from dm_control.rl import control
from dm_env import test_utils

from lapsim.envs import dm_control as lapsim_dm
from lapsim.envs.core import LapsimEnv
from lapsim.errors import LapsimError


def _conformance(task: str):
    class Conformance(test_utils.EnvironmentTestMixin, unittest.TestCase):
        """dm_env's contract; a 50 ms time limit so that the action sequence reaches episode ends."""

        def make_object_under_test(self):
            return lapsim_dm.load(task, seed=0, time_limit=0.05)

        def make_action_sequence(self):
            rng = np.random.default_rng(0)
            spec = self.environment.action_spec()
            for _ in range(12):
                yield rng.uniform(spec.minimum, spec.maximum, spec.shape).astype(spec.dtype)

    Conformance.__name__ = Conformance.__qualname__ = f"TestConformance_{task}"
    return Conformance


for _task in lapsim_dm.TASKS:
    globals()[f"TestConformance_{_task}"] = _conformance(_task)
del _task


@pytest.mark.parametrize("task", lapsim_dm.TASKS)
def test_specs_are_the_gymnasium_spaces(task):
    env = lapsim_dm.load(task, seed=0)
    gym = LapsimEnv(task)
    assert isinstance(env, control.Environment) and isinstance(env, dm_env.Environment)
    a = env.action_spec()
    assert a.shape == gym.action_space.shape and a.dtype == gym.action_space.dtype == np.float32
    np.testing.assert_array_equal(np.broadcast_to(a.minimum, a.shape), gym.action_space.low)
    np.testing.assert_array_equal(np.broadcast_to(a.maximum, a.shape), gym.action_space.high)
    assert a.name.split("\t") == list(gym.joint_names)
    spec = env.observation_spec()
    assert list(spec) == list(gym.obs_layout)
    assert all(s.dtype == gym.observation_space.dtype == np.float64 for s in spec.values())
    np.testing.assert_array_equal(np.concatenate([s.minimum for s in spec.values()]), gym.observation_space.low)
    np.testing.assert_array_equal(np.concatenate([s.maximum for s in spec.values()]), gym.observation_space.high)
    assert sum(s.shape[0] for s in spec.values()) == gym.observation_space.shape[0]
    # the physics is the scene's own model and data
    assert env.physics.model.ptr is env.task.env.scene.model and env.physics.data.ptr is env.task.env.scene.data
    assert env.physics.timestep() * env.task.env.frame_skip == pytest.approx(env.task.env.control_dt)
    env.close()
    gym.close()


def _flat(ts) -> np.ndarray:
    return np.concatenate(list(ts.observation.values()))


def test_same_observations_and_rewards_as_gymnasium():
    """Seeded alike, the dm_control environment and the gymnasium one go through the same states."""
    env = lapsim_dm.load("tissue_division", seed=5)
    gym = LapsimEnv("tissue_division")
    obs, _ = gym.reset(seed=5)
    ts = env.reset()
    np.testing.assert_array_equal(_flat(ts), obs)
    rng = np.random.default_rng(1)
    for _ in range(10):
        action = rng.uniform(-1, 1, gym.action_space.shape).astype(np.float32)
        obs, reward, terminated, truncated, _ = gym.step(action)
        ts = env.step(action)
        np.testing.assert_array_equal(_flat(ts), obs)
        assert ts.reward == reward and ts.discount == 1.0 and not terminated
    flat = lapsim_dm.load("tissue_division", seed=5, flat_observation=True).reset().observation
    np.testing.assert_array_equal(flat["observations"], gym.reset(seed=5)[0])
    # the scene's own state is what the physics' named views read
    scene = env.task.env.scene
    np.testing.assert_array_equal(env.physics.named.data.qpos["left/pitch"], scene.joint_positions("left")[:1])


def test_same_seed_same_episodes_other_seed_differs():
    def episodes(seed):
        env = lapsim_dm.load("clip_deployment", seed=seed, time_limit=0.03)
        out = []
        rng = np.random.default_rng(2)
        for _ in range(2):  # two episodes: the second reset draws another jitter from the same generator
            ts = env.reset()
            out.append(_flat(ts))
            while not ts.last():
                ts = env.step(rng.uniform(-1, 1, env.action_spec().shape).astype(np.float32))
                out.append(_flat(ts))
        assert ts.discount == 1.0  # the time limit, not a termination
        return out, env.task.env

    a, env_a = episodes(3)
    b, _ = episodes(3)
    c, _ = episodes(4)
    assert len(a) == len(b) == 2 * 4
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a[0], c[0])  # another jitter of the tissue: other features
    assert not np.array_equal(a[0], a[4])  # the second episode is another jittered scene
    assert env_a._jitter_seed is not None


def test_success_ends_the_episode_with_discount_zero():
    env = lapsim_dm.load("pin_transfer", seed=0)
    env.reset()
    gym = env.task.env
    real = gym._progress_def.evaluate
    gym._progress_def.evaluate = lambda: dataclasses.replace(real(), progress=1.0)  # as if the task succeeded
    ts = env.step(np.zeros(env.action_spec().shape, np.float32))
    assert ts.last() and ts.discount == 0.0 and env.task.info["success"]
    assert ts.reward == pytest.approx(1.0 - real().progress + gym.success_bonus)
    assert env.step(np.zeros(env.action_spec().shape, np.float32)).first()


def test_bad_arguments_name_the_problem():
    with pytest.raises(LapsimError, match="pin_transfer"):
        lapsim_dm.load("pin_trasnfer")
    with pytest.raises(LapsimError, match="seed"):
        lapsim_dm.load("pin_transfer", seed=-1)
    with pytest.raises(LapsimError, match="time_limit"):
        lapsim_dm.load("pin_transfer", time_limit=0.0)
    env = lapsim_dm.load("pin_transfer", seed=0)
    env.reset()
    with pytest.raises(LapsimError, match="shape"):
        env.step(np.zeros(3, np.float32))
