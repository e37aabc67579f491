"""CollaborationWrapper's executor (the physics-confirmed takeover): a recognised completion is put off while
the executor says "wait", taken over with the executor's own joint targets on "now", and skipped on "past".
Driven like tests/test_collaboration.py: the synthetic recognizer, the agent that closes psm1's jaw at
T_CLOSE; the executor here is a stand-in that moves psm1's first joint by a known amount."""

import numpy as np
import pytest

from lapsim.envs import LapsimEnv
from lapsim.envs.collaboration import CollaborationWrapper
from lapsim.errors import LapsimError
from lapsim.tasks.base import Command
from test_collaboration import RATE, T_CLOSE, _Agent, _motion, recognizer  # noqa: F401 (the fixture)

STEP = 0.002  # rad per control step of the stand-in's motion
N_STEPS = 50


class _Executor:
    def __init__(self, env, answer_until: float, answer: str):
        self.env, self.until, self.answer = env, answer_until, answer
        self.asked, self.started = [], []

    def ready(self, scene, pair):
        self.asked.append(scene.time)
        return self.answer if scene.time < self.until else "now"

    def start(self, scene, pair, arm, poses, duration):
        self.started.append((scene.time, pair, arm, poses.shape))
        q0 = scene.targets(arm).copy()

        def gen():
            for k in range(1, N_STEPS + 1):
                q = q0.copy()
                q[0] += STEP * k
                yield Command(targets={arm: q}, label=2 * pair + 1)
        return gen()


def _drive(w, env, seconds):
    agent = _Agent(env)
    infos = []
    for _ in range(int(seconds * env.control_rate)):
        _, _, _, _, info = w.step(agent(env.scene.time))
        infos.append(info)
    return infos


def test_wait_puts_the_trigger_off_and_the_executor_drives_the_arm(recognizer):  # noqa: F811
    env = LapsimEnv("pin_transfer", jitter=False)
    hold_until = T_CLOSE + 2.0  # the recognizer fires about 1 s after the closure; the physics says wait
    ex = _Executor(env, hold_until, "wait")
    w = CollaborationWrapper(env, [recognizer], [_motion()], "psm1", motion_rate=RATE, executor=ex)
    w.reset(seed=0)
    infos = _drive(w, env, T_CLOSE + 4.0)
    assert ex.asked and min(ex.asked) < hold_until and w.refused > 0
    assert len(ex.started) == 1
    t_start, pair, arm, shape = ex.started[0]
    assert t_start >= hold_until and pair == 0 and arm == "psm1" and shape[1] == 7
    assert w.triggers == [(pytest.approx(t_start), 1)]
    # the executor's targets were played, one per control step: psm1's first joint moved by N_STEPS * STEP
    # (the agent meanwhile only held it), then the arm held and control came back after settle
    auto = [i for i in infos if i["mode"] == "automatic"]
    assert len(auto) == pytest.approx(N_STEPS + 1 + round(w.settle * env.control_rate), abs=2)
    assert infos[-1]["mode"] == "manual" and w.last_automated == 1
    j0 = env.arm_slices["psm1"].start
    q_end = env.targets()[j0]
    w.close()
    env2 = LapsimEnv("pin_transfer", jitter=False)
    env2.reset(seed=0)
    assert q_end == pytest.approx(env2.targets()[j0] + N_STEPS * STEP, abs=1e-6)
    env2.close()


def test_past_skips_the_pair(recognizer):  # noqa: F811
    env = LapsimEnv("pin_transfer", jitter=False)
    ex = _Executor(env, np.inf, "past")
    w = CollaborationWrapper(env, [recognizer], [_motion()], "psm1", motion_rate=RATE, executor=ex)
    w.reset(seed=0)
    _drive(w, env, T_CLOSE + 2.5)
    assert ex.asked and not ex.started and w.triggers == [] and w.skipped == [0] and w.pair == 1
    w.close()


def test_executor_needs_both_methods(recognizer):  # noqa: F811
    env = LapsimEnv("pin_transfer", jitter=False)
    with pytest.raises(LapsimError, match="executor must have ready"):
        CollaborationWrapper(env, [recognizer], [_motion()], "psm1", motion_rate=RATE, executor=object())
    env.close()
