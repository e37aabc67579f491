"""Gymnasium environments of the lapsim tasks, registered on import.

>>> import gymnasium, lapsim.envs
>>> env = gymnasium.make("lapsim/TissueDivision-v0")
>>> obs, info = env.reset(seed=0)
>>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

=============================  ===================  ========================  ==================
id                             task                 robot (actuated joints)   max_episode_steps
=============================  ===================  ========================  ==================
``lapsim/TissueDivision-v0``   ``tissue_division``  laptrainer (10)           12000 (120 s)
``lapsim/ClipDeployment-v0``   ``clip_deployment``  laptrainer (10)           12000 (120 s)
``lapsim/PinTransfer-v0``      ``pin_transfer``     da Vinci, 2 PSMs (14)     12000 (120 s)
``lapsim/RunningSuture-v0``    ``running_suture``   da Vinci, 2 PSMs (14)     15000 (150 s)
=============================  ===================  ========================  ==================

``max_episode_steps`` is the task's ``max_duration`` at the default control rate (100 Hz); with
another ``control_rate`` pass a matching ``max_episode_steps`` to ``gymnasium.make``.

Keyword arguments of ``gymnasium.make`` (all optional; see :class:`lapsim.envs.core.LapsimEnv`):
``control_rate`` (Hz, default 100), ``action_scale`` (rad or m per control step at action 1, one number
or one per joint), ``jitter`` (perturb tissue and props at each reset, default True),
``render_mode`` (None or ``"rgb_array"``), ``width``/``height`` (default 320x240), ``camera`` (default
``"endoscope"``), ``success_bonus`` (default 1.0), plus gymnasium's own (``max_episode_steps`` ...).

In processes that have not imported :mod:`lapsim.envs` (e.g. the workers of
``gymnasium.vector.AsyncVectorEnv(..., context="spawn")``) write the id as
``"lapsim.envs:lapsim/TissueDivision-v0"``: gymnasium imports the module first.

The same four tasks for dm_control / dm_env users: :func:`lapsim.envs.dm_control.load` (``load("pin_transfer",
seed=0)``) returns a ``dm_control.rl.control.Environment`` whose action and observation specs are these
spaces (the observation split into its named parts), with the same reward and episode ends.

Policies that play the tasks' scripted oracles or a joint trajectory through an environment are in
:mod:`lapsim.envs.policies`; the task features and the progress potential in :mod:`lapsim.envs.features`.
"""

from __future__ import annotations

import gymnasium

from lapsim.envs.core import LapsimEnv

#: id -> (task name, max_episode_steps at the default control rate)
ENV_IDS: dict[str, tuple[str, int]] = {
    "lapsim/TissueDivision-v0": ("tissue_division", 12000),
    "lapsim/ClipDeployment-v0": ("clip_deployment", 12000),
    "lapsim/PinTransfer-v0": ("pin_transfer", 12000),
    "lapsim/RunningSuture-v0": ("running_suture", 15000),
}


def register_envs() -> None:
    """Register every lapsim id with gymnasium (done on import; registering again is a no-op)."""
    for env_id, (task, steps) in ENV_IDS.items():
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(id=env_id, entry_point="lapsim.envs.core:LapsimEnv", kwargs={"task": task},
                           max_episode_steps=steps)


register_envs()

__all__ = ["ENV_IDS", "LapsimEnv", "register_envs"]
