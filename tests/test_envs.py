"""The gymnasium environments (lapsim.envs): registration, check_env with no warning, spaces, actions,
reproducible resets, rewards and termination, faults, task progress against the physics, policies and
vector environments."""

import warnings

import gymnasium
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import lapsim.envs
from lapsim.envs import ENV_IDS
from lapsim.envs.core import DEFAULT_SPEED, LapsimEnv
from lapsim.envs.policies import OraclePolicy, ReplayPolicy, run_episode
from lapsim.errors import LapsimError
from lapsim.tasks import get_task


def _make(env_id, **kw):
    return gymnasium.make(env_id, **kw)


def _feature(env, obs, name):
    base = env.unwrapped
    return float(obs[base.obs_layout["features"]][base.feature_names.index(name)])


def _to_task(scene, p_world):
    R = scene.data.site_xmat[scene.task_site].reshape(3, 3)
    return R.T @ (np.asarray(p_world) - scene.data.site_xpos[scene.task_site])


# ------------------------------------------------------------------------------------ registration
def test_ids_registered_with_the_tasks_time_limits():
    assert set(ENV_IDS) == {"lapsim/TissueDivision-v0", "lapsim/ClipDeployment-v0", "lapsim/PinTransfer-v0",
                            "lapsim/RunningSuture-v0"}
    for env_id, (task, steps) in ENV_IDS.items():
        spec = gymnasium.spec(env_id)
        assert spec.entry_point == "lapsim.envs.core:LapsimEnv"
        assert spec.kwargs["task"] == task
        t = get_task(task)
        assert steps == round(t.max_duration * t.control_rate)
        assert spec.max_episode_steps == steps
    lapsim.envs.register_envs()  # a second registration is a no-op


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_check_env_passes_without_warning(env_id):
    env = _make(env_id)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert [str(w.message) for w in caught] == []
    base = env.unwrapped
    scene = base.scene
    n = scene.n_actuated
    assert base.action_space == gymnasium.spaces.Box(-1.0, 1.0, (n,), np.float32)
    # the layout tiles the observation in the documented order and sizes
    sizes = {"qpos": n, "qvel": n, "jaw": len(scene.arms), "features": len(base.feature_names), "phase": 2}
    for arm in scene.arms:
        sizes[f"tip_pos/{arm}"] = 3
        sizes[f"tip_quat/{arm}"] = 4
    assert {k: v.stop - v.start for k, v in base.obs_layout.items()} == sizes
    stops = sorted((v.start, v.stop) for v in base.obs_layout.values())
    assert stops[0][0] == 0 and all(a[1] == b[0] for a, b in zip(stops, stops[1:]))
    assert stops[-1][1] == base.observation_space.shape[0]
    assert np.all(np.isfinite(base.observation_space.low)) and np.all(np.isfinite(base.observation_space.high))
    env.close()


# ------------------------------------------------------------------------------------ observation, reset
def test_observation_parts_match_the_physics_and_reset_is_reproducible():
    env = _make("lapsim/TissueDivision-v0")
    base = env.unwrapped
    obs1, info1 = env.reset(seed=7)
    obs2, info2 = env.reset(seed=7)
    assert np.array_equal(obs1, obs2) and info1["jitter_seed"] == info2["jitter_seed"] is not None
    obs3, info3 = env.reset(seed=8)
    assert info3["jitter_seed"] != info1["jitter_seed"]
    assert not np.allclose(obs1[base.obs_layout["features"]], obs3[base.obs_layout["features"]])
    # the env's scene is the task's own scene for that jitter seed (tissue placed identically)
    ref = get_task("tissue_division").make_scene(info3["jitter_seed"])
    duct = ref.spec.tissue["duct"].bind(ref.model)
    live = base.scene.spec.tissue["duct"].bind(base.scene.model)
    assert np.allclose(duct.points(ref.data), live.points(base.scene.data))
    # parts read straight from MuJoCo
    s = base.scene
    lay = base.obs_layout
    def qpos(name):
        a = mujoco.mj_name2id(s.model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
        return s.data.qpos[s.model.jnt_qposadr[s.model.actuator_trnid[a, 0]]]

    assert np.allclose(obs3[lay["qpos"]], [qpos(f"{a}/{j}") for a in s.arms for j in s.joint_names[a]])
    for arm in s.arms:
        sid = mujoco.mj_name2id(s.model, mujoco.mjtObj.mjOBJ_SITE, f"{arm}/tip")
        assert np.allclose(obs3[lay[f"tip_pos/{arm}"]], _to_task(s, s.data.site_xpos[sid]))
        quat = obs3[lay[f"tip_quat/{arm}"]]
        assert abs(np.linalg.norm(quat) - 1.0) < 1e-9 and quat[0] >= 0
    assert np.allclose(obs3[lay["jaw"]], [qpos(f"{a}/handle") for a in s.arms])
    assert obs3[lay["phase"]][1] == 0.0 and 0.0 <= obs3[lay["phase"]][0] < 0.25
    # the nominal scene on request, and without jitter
    _, info = env.reset(seed=1, options={"jitter_seed": None})
    assert info["jitter_seed"] is None
    with pytest.raises(LapsimError, match="unknown option"):
        env.reset(options={"bogus": 1})
    env.close()
    plain = LapsimEnv("tissue_division", jitter=False)
    a, _ = plain.reset(seed=1)
    b, _ = plain.reset(seed=2)
    assert np.array_equal(a, b)
    plain.close()


def test_actions_are_scaled_target_increments_clipped_into_the_ranges():
    env = LapsimEnv("pin_transfer", jitter=False)
    env.reset(seed=0)
    n = env.n_actuated
    kinds = ["jaw" if j.endswith(("/jaw", "/handle")) else "slide" if j.endswith("/insertion") else "hinge"
             for j in env.joint_names]
    assert np.allclose(env.action_scale, [DEFAULT_SPEED[k] / 100.0 for k in kinds])
    for k in (0, 2, n - 1):
        before = env.targets()
        a = np.zeros(n, dtype=np.float32)
        a[k] = 0.5
        env.step(a)
        expected = before.copy()
        expected[k] += 0.5 * env.action_scale[k]
        assert np.allclose(env.targets(), expected, atol=1e-7)
    # beyond [-1, 1] the action saturates
    before = env.targets()
    a = np.zeros(n)
    a[1] = -7.0
    env.step(a)
    assert np.isclose(env.targets()[1], before[1] - env.action_scale[1], atol=1e-7)
    # pushing the insertion up for long ends at its upper limit, not beyond
    k = env.joint_names.index("psm2/insertion")
    hi = env.scene.joint_range("psm2")[2, 1]
    a = np.zeros(n)
    a[k] = 1.0
    for _ in range(int(np.ceil(hi / env.action_scale[k])) + 5):
        env.step(a)
    assert env.targets()[k] == pytest.approx(hi)
    # action_for_targets inverts the increment within one step's reach
    goal = env.targets() + 0.3 * env.action_scale * np.sign(np.arange(n) % 2 - 0.5)
    goal = np.clip(goal, *np.vstack([env.scene.joint_range(x) for x in env.arms]).T)
    env.step(env.action_for_targets(goal))
    assert np.allclose(env.targets(), goal, atol=1e-7)
    env.close()


def test_invalid_actions_and_out_of_order_calls_get_clear_errors():
    env = LapsimEnv("tissue_division", jitter=False)
    with pytest.raises(gymnasium.error.ResetNeeded):
        env.step(np.zeros(env.n_actuated))
    env.reset(seed=0)
    t0 = env.scene.time
    bad = np.zeros(env.n_actuated)
    bad[3] = np.nan
    with pytest.raises(LapsimError, match=r"entry 3 \(left/roll\).*not a finite"):
        env.step(bad)
    with pytest.raises(LapsimError, match=r"shape \(10,\)"):
        env.step(np.zeros(9))
    with pytest.raises(LapsimError, match="must be 10 numbers"):
        env.step("forward")
    assert env.scene.time == t0  # nothing was stepped
    for kw, msg in (({"control_rate": 333.0}, "does not divide"), ({"action_scale": [1.0, 2.0]}, "action_scale"),
                    ({"render_mode": "human"}, "render_mode"), ({"width": 5000}, "offscreen buffer")):
        with pytest.raises(LapsimError, match=msg):
            LapsimEnv("tissue_division", **kw)
    with pytest.raises(LapsimError, match="unknown task"):
        LapsimEnv("knot_tying")
    env.close()
    env.close()  # closing twice is allowed


def test_instability_ends_the_episode_with_the_reason():
    env = LapsimEnv("tissue_division", jitter=False)
    obs0, _ = env.reset(seed=0)
    env.scene.data.qvel[:] = 1e12  # MuJoCo flags this (bad qvel) and the scene reports it
    obs, reward, terminated, truncated, info = env.step(np.zeros(env.n_actuated))
    assert terminated and not truncated and reward == 0.0
    assert info["unstable"] is True and info["unstable_reason"] and "unstable" in info["message"]
    assert info["success"] is False
    assert np.array_equal(obs, obs0) and np.all(np.isfinite(obs))
    with pytest.raises(gymnasium.error.ResetNeeded):
        env.step(np.zeros(env.n_actuated))
    obs, info = env.reset(seed=0)
    assert np.array_equal(obs, obs0)
    env.step(np.zeros(env.n_actuated))
    env.close()


def test_control_rate_and_substep_callback():
    env = LapsimEnv("clip_deployment", control_rate=50.0, jitter=False)
    assert env.frame_skip == 10 and env.control_dt == pytest.approx(0.02)
    assert env.metadata["render_fps"] == 50
    j = env.joint_names.index("left/pitch")
    assert env.action_scale[j] == pytest.approx(DEFAULT_SPEED["hinge"] / 50.0)
    env.reset(seed=0)
    calls = []
    env.substep_callback = lambda scene: calls.append(scene.time)
    _, _, _, _, info = env.step(np.zeros(env.n_actuated))
    assert len(calls) == 10 and info["time"] == pytest.approx(0.02)
    assert np.allclose(np.diff(calls), env.scene.timestep)
    # a generalized force written by the callback (as a guidance wrapper would) moves the joint its way
    pitch = []
    for torque in (0.0, 0.05):
        env.reset(seed=0)

        def push(scene, torque=torque):
            scene.data.qfrc_applied[env.dof_index[j]] = torque

        env.substep_callback = push
        for _ in range(10):
            obs, *_ = env.step(np.zeros(env.n_actuated))
        pitch.append(obs[env.obs_layout["qpos"]][j])
    assert pitch[1] > pitch[0] + 1e-4
    env.close()


def test_render_gives_the_endoscope_image():
    env = _make("lapsim/PinTransfer-v0", render_mode="rgb_array", width=160, height=120)
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8
    assert img.std() > 5.0  # a scene, not a blank frame
    env.close()
    quiet = LapsimEnv("pin_transfer", jitter=False)
    quiet.reset(seed=0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert quiet.render() is None
    assert caught and "render_mode" in str(caught[0].message)
    quiet.close()


# ------------------------------------------------------------------------------------ whole episodes
def test_oracle_divides_the_duct_and_progress_follows_the_physics():
    env = _make("lapsim/TissueDivision-v0")
    policy = OraclePolicy(env, "S1", seed=0)
    obs, info = env.reset(seed=0)
    p0 = info["progress"]
    rewards, progress, divided, held, milestones, cut_step = [], [p0], [], [], [], None
    step = 0
    live = env.unwrapped.scene
    duct = live.spec.tissue["duct"].bind(live.model)
    task = get_task("tissue_division")
    while True:
        obs, r, terminated, truncated, info = env.step(policy(obs))
        assert info["success"] == task.success(live) == terminated
        # tension and strain as the tissue model itself reports them
        assert _feature(env, obs, "duct_tension") == pytest.approx(duct.tension(live.data), abs=1e-9)
        assert _feature(env, obs, "duct_stretch") == pytest.approx(duct.stretch(live.data), abs=1e-9)
        milestones.append(info["milestones"])
        rewards.append(r)
        progress.append(info["progress"])
        divided.append(_feature(env, obs, "duct_divided"))
        held.append(_feature(env, obs, "left_holds_duct"))
        if cut_step is None and any(e.kind == "cut" for e in info["events"]):
            cut_step = step
        step += 1
        if terminated or truncated:
            break
    scene = env.unwrapped.scene
    assert terminated and not truncated and info["success"] and policy.failure is None
    assert get_task("tissue_division").success(scene)
    assert cut_step is not None and progress[cut_step + 1] > progress[cut_step] and progress[-1] == 1.0
    # the divided feature switches exactly when a link equality went off (read from MuJoCo)
    duct = scene.spec.tissue["duct"].bind(scene.model)
    assert not scene.data.eq_active[duct.eq_ids].all()
    assert divided[cut_step] == 1.0 and not any(divided[:cut_step])
    grasp_step = next(i for i, h in enumerate(held) if h)
    assert min(progress[grasp_step + 1:]) >= 0.25 > max(progress[:grasp_step + 1])
    # stretched (tension >= 0.8 N while held) before the cut: the second milestone
    assert 2 in milestones[grasp_step:cut_step] and milestones[cut_step] >= 3 and milestones[-1] == 4
    # the reward telescopes: return = progress gained + the success bonus
    assert sum(rewards) == pytest.approx(progress[-1] - p0 + 1.0, abs=1e-9)
    with pytest.raises(gymnasium.error.ResetNeeded):
        env.unwrapped.step(np.zeros(env.action_space.shape))
    env.close()


def test_oracle_places_a_pin_and_its_distance_drops_below_5_mm():
    env = _make("lapsim/PinTransfer-v0")
    policy = OraclePolicy(env, "S2", seed=3)
    obs, info = env.reset(seed=3)
    scene = env.unwrapped.scene
    t = scene.spec.tissue
    pins = ("pin1", "pin2", "pin3")
    start = [_feature(env, obs, f"{p}_to_target") for p in pins]
    assert min(start) > 0.02  # all in the East rack, centimetres from N/W/S
    assert info["milestones"] == 0
    grasped = None
    for _ in range(3000):
        obs, r, terminated, truncated, info = env.step(policy(obs))
        if grasped is None and _feature(env, obs, "pin1_held") == 1.0:
            grasped = info
        if any(e.kind == "pin_placed" for e in info["events"]):
            break
        assert not (terminated or truncated)
    placed = [e.detail for e in info["events"] if e.kind == "pin_placed"]
    assert placed == ["pin1:N"]
    assert grasped is not None and grasped["milestones"] == 1 and grasped["progress"] >= 1 / 6
    body = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_BODY, t["pin_bodies"]["pin1"])
    foot = _to_task(scene, scene.data.xpos[body])
    d = float(np.linalg.norm(foot - np.asarray(t["targets"]["N"])))
    assert d < 0.005
    assert _feature(env, obs, "pin1_to_target") == pytest.approx(d, abs=1e-9)
    assert _feature(env, obs, "pin1_placed") == 1.0 and _feature(env, obs, "pin1_held") == 0.0
    assert [_feature(env, obs, f"{p}_to_target") for p in pins[1:]] == pytest.approx(start[1:], abs=1e-3)
    assert info["milestones"] == 2 and info["progress"] >= 2 / 6 and not info["success"]
    env.close()


def _run_until(env, policy, seed, kind, max_steps):
    obs, info = env.reset(seed=seed)
    first = info
    task = env.unwrapped.task
    for k in range(max_steps):
        obs, r, terminated, truncated, info = env.step(policy(obs))
        assert info["success"] == task.success(env.unwrapped.scene)
        if any(e.kind == kind for e in info["events"]):
            return first, obs, info, k
        assert not (terminated or truncated)
    raise AssertionError(f"no {kind} event in {max_steps} steps")


def test_clip_deployment_grasp_of_the_wall_is_a_milestone():
    env = _make("lapsim/ClipDeployment-v0")
    policy = OraclePolicy(env, "S1", seed=1)
    first, obs, info, _ = _run_until(env, policy, 1, "grasp", 2000)
    scene = env.unwrapped.scene
    grasped = next(e for e in info["events"] if e.kind == "grasp").detail.split("target=")[1]
    assert grasped in scene.spec.tissue["membrane"].free_vertex_bodies
    assert first["milestones"] == 0 and info["milestones"] == 1
    assert _feature(env, obs, "left_holds_wall") == 1.0 and _feature(env, obs, "clip_attached") == 0.0
    assert info["progress"] >= 1 / 3 > first["progress"]
    env.close()


def test_running_suture_first_stitch_is_a_milestone():
    env = _make("lapsim/RunningSuture-v0")
    policy = OraclePolicy(env, "S1", seed=0)
    first, obs, info, _ = _run_until(env, policy, 0, "stitch_done", 3000)
    assert [e.detail for e in info["events"] if e.kind == "stitch_done"] == ["0"]
    assert first["milestones"] == 0 and info["milestones"] == 1 and _feature(env, obs, "passes") == 1.0
    assert info["progress"] >= 1 / 3 > first["progress"]
    # the distances now refer to stitch 1's entry hole (read the sites from MuJoCo)
    scene = env.unwrapped.scene
    m, d = scene.model, scene.data
    tip = d.site_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, scene.spec.tissue["needle"]["tip_site"])]
    entry1 = d.site_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, scene.spec.tissue["pad"]["entry_holes"][1])]
    assert _feature(env, obs, "tip_to_entry") == pytest.approx(float(np.linalg.norm(tip - entry1)), abs=1e-9)
    env.close()


def test_running_suture_reward_follows_the_reach_for_the_needle():
    """Random actions earn a non-zero reward (the potential rewards reaching for the needle), and while no
    tool holds it the progress is 0.3 closeness of the nearer jaw gap to the needle's grip site (from MuJoCo)."""
    env = _make("lapsim/RunningSuture-v0")
    env.reset(seed=3)
    scene = env.unwrapped.scene
    m, d = scene.model, scene.data
    sid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n) for n in ("psm1/grasp", "psm2/grasp", "needle/grasp")]
    env.action_space.seed(3)
    rewards = []
    for _ in range(400):
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        rewards.append(r)
        jaw = min(np.linalg.norm(d.site_xpos[sid[k]] - d.site_xpos[sid[2]]) for k in (0, 1))
        assert _feature(env, obs, "jaw_to_needle") == pytest.approx(float(jaw), abs=1e-9)
        if info["milestones"] == 0 and not _feature(env, obs, "right_holds_needle") \
                and not _feature(env, obs, "left_holds_needle"):
            assert info["progress"] == pytest.approx(0.3 * max(0.0, 1 - jaw / 0.08) / 3, abs=1e-9)
    assert np.count_nonzero(rewards) > 50
    env.close()


def test_replay_of_recorded_targets_reproduces_the_performance():
    env = LapsimEnv("tissue_division")
    policy = OraclePolicy(env, "S1", seed=2)
    _, info = env.reset(seed=5)
    times, targets, tips = [], [], []
    grasp_time = None
    for _ in range(1500):
        _, _, _, _, info = env.step(policy())
        times.append(info["time"])
        targets.append(env.targets())
        tips.append(env.scene.tip_pose("left")[0])
        if grasp_time is None and any(e.kind == "grasp" for e in info["events"]):
            grasp_time = info["time"]
        if grasp_time is not None and info["time"] > grasp_time + 0.2:
            break
    assert grasp_time is not None
    replay = ReplayPolicy(env, {"t": np.array(times), "q": np.array(targets)})
    result = run_episode(env, replay, seed=5, max_steps=len(times))
    replayed = [e.time for e in result.events if e.kind == "grasp"]
    assert replayed and abs(replayed[0] - grasp_time) <= 0.02
    assert np.allclose(env.targets(), targets[-1], atol=1e-6)
    assert np.linalg.norm(env.scene.tip_pose("left")[0] - tips[-1]) < 2e-4
    # a per-arm trajectory; the other arm holds its ready pose
    env.reset(seed=5)
    right0 = env.scene.targets("right")
    one_arm = ReplayPolicy(env, {"t": np.array(times[:50]), "q": {"left": np.array(targets[:50])[:, :5]}})
    for _ in range(50):
        env.step(one_arm())
    assert np.allclose(env.scene.targets("right"), right0)
    assert np.allclose(env.scene.targets("left"), targets[49][:5], atol=1e-6)
    for bad, msg in (({"t": [0.0, 0.0], "q": np.zeros((2, 10))}, "strictly increasing"),
                     ({"t": [0.0, 1.0], "q": np.zeros((2, 9))}, r"shape \(2, 10\)"),
                     ({"t": [0.0, 1.0], "q": {"middle": np.zeros((2, 5))}}, "unknown arm"),
                     ({"t": [0.0, 1.0], "q": np.full((2, 10), np.nan)}, "NaN"), ({"q": np.zeros((2, 10))}, "no 't'")):
        with pytest.raises(LapsimError, match=msg):
            ReplayPolicy(env, bad)
    env.close()


# ------------------------------------------------------------------------------------ vector envs
def test_sync_and_async_vector_envs_over_four_copies():
    sync = gymnasium.vector.SyncVectorEnv([lambda: gymnasium.make("lapsim/PinTransfer-v0") for _ in range(4)])
    obs, info = sync.reset(seed=11)
    assert obs.shape == (4, sync.single_observation_space.shape[0])
    assert len(set(info["jitter_seed"].tolist())) == 4  # each copy its own perturbed scene
    for _ in range(3):
        obs, r, term, trunc, info = sync.step(sync.action_space.sample())
    assert r.shape == (4,) and np.allclose(info["time"], 0.03)
    sync.close()
    # a spawned worker imports nothing of the parent's: "module:id" makes gymnasium import lapsim.envs there
    vec = gymnasium.vector.AsyncVectorEnv(
        [lambda: gymnasium.make("lapsim.envs:lapsim/TissueDivision-v0") for _ in range(4)], context="spawn")
    try:
        obs, info = vec.reset(seed=11)
        assert obs.shape == (4, 45)
        for _ in range(3):
            obs, r, term, trunc, info = vec.step(vec.action_space.sample())
        assert np.all(np.isfinite(obs)) and np.allclose(info["time"], 0.03) and not term.any()
    finally:
        vec.close()
