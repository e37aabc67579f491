"""What the trainer task scenes show (issue 10): the ``endoscope`` camera as a laparoscope (fov about 70
degrees, a light on its lens shining along its axis, in the camera's body), an ``overview`` camera, no
checkerboard floor in the endoscope image, the drawn organs visual-only, and the object of every subtask
visible in the endoscope image throughout an oracle run, checked with MuJoCo's segmentation rendering
(object type and id per pixel).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from lapsim.sim import load_scene  # noqa: E402

SCENES = ("laptrainer_tissue_division", "laptrainer_clip_deployment")
W, H = 160, 120
GEOM, TENDON, FLEX, SKIN = (int(mujoco.mjtObj.mjOBJ_GEOM), int(mujoco.mjtObj.mjOBJ_TENDON), int(mujoco.mjtObj.mjOBJ_FLEX),
                             int(mujoco.mjtObj.mjOBJ_SKIN))


def _segment(renderer: mujoco.Renderer, data: mujoco.MjData, camera: str) -> np.ndarray:
    renderer.update_scene(data, camera=camera)
    return renderer.render()


def _pixels(seg: np.ndarray, objects: set[tuple[int, int]]) -> int:
    keys = seg[..., 1].astype(np.int64) * 1_000_000 + seg[..., 0]
    wanted = np.array([t * 1_000_000 + i for t, i in objects], dtype=np.int64)
    return int(np.isin(keys, wanted).sum())


def _duct(model: mujoco.MjModel, duct) -> set[tuple[int, int]]:
    out = {(TENDON, model.tendon(t).id) for t in duct.link_tendons}
    return out | {(GEOM, model.geom(f"{v}_geom").id) for v in duct.vertex_bodies}


def _gallbladder(model: mujoco.MjModel, tissue: dict) -> set[tuple[int, int]]:
    drawn = (SKIN, mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SKIN, "gallbladder_visual"))
    if "membrane" in tissue:  # the wall and the drawn organ skinned on it
        return {(FLEX, mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, tissue["membrane"].name)), drawn}
    return {drawn, (GEOM, model.geom("gallbladder").id)}


@pytest.mark.parametrize("name", SCENES)
def test_endoscope_is_a_laparoscope_with_its_own_light_and_there_is_an_overview(name):
    scene = load_scene(name)
    m, d = scene.model, scene.data
    mujoco.mj_forward(m, d)
    cam, ov = m.camera("endoscope"), m.camera("overview")
    assert 65.0 <= float(cam.fovy[0]) <= 75.0
    light = m.light("endoscope_light")
    assert m.light_bodyid[light.id] == m.cam_bodyid[cam.id]  # moves with the scope
    view = -d.cam_xmat[cam.id].reshape(3, 3)[:, 2]
    assert np.linalg.norm(d.light_xpos[light.id] - d.cam_xpos[cam.id]) < 1e-9
    assert float(d.light_xdir[light.id] @ view) > 0.999
    # a laparoscope through the top plate: the lens under the plate, the scope's tube through a port in it
    top = m.geom("top_plate")
    assert d.cam_xpos[cam.id][2] < d.geom_xpos[top.id][2] - 0.03
    assert view[2] < -0.8, "looks down on the organs"
    assert ov.id != cam.id and float(ov.fovy[0]) >= 45.0


@pytest.mark.parametrize("name", SCENES)
def test_no_checkerboard_floor_in_the_endoscope_image(name):
    scene = load_scene(name)
    m, d = scene.model, scene.data
    mujoco.mj_forward(m, d)
    with mujoco.Renderer(m, H, W) as r:
        r.enable_segmentation_rendering()
        seg = _segment(r, d, "endoscope")
    floor = _pixels(seg, {(GEOM, m.geom("floor").id)})
    platform = _pixels(seg, {(GEOM, m.geom("platform").id)})
    assert floor < 0.08 * W * H, f"floor fills {floor / (W * H):.1%} of the image"
    assert platform > 0.3 * W * H
    # the floor's texture is a plain board: no two-colour checker pattern (its pixels spread little)
    assert _texture_spread(m, "floor") < 15.0


def _texture_spread(m: mujoco.MjModel, geom: str) -> float:
    """The largest per-channel standard deviation (0-255) of the pixels of a geom's RGB texture."""
    mat = m.geom_matid[m.geom(geom).id]
    tex = m.mat_texid[mat, int(mujoco.mjtTextureRole.mjTEXROLE_RGB)]
    assert mat >= 0 and tex >= 0, geom
    start, n = m.tex_adr[tex], m.tex_width[tex] * m.tex_height[tex] * m.tex_nchannel[tex]
    return float(m.tex_data[start:start + n].astype(float).reshape(-1, m.tex_nchannel[tex])[:, :3].std(axis=0).max())


@pytest.mark.parametrize("name", ["davinci_pin_transfer", "davinci_running_suture_tissue"])
def test_the_da_vinci_floor_is_a_drape_not_a_checkerboard(name):
    scene = load_scene(name)
    m = scene.model
    # the scene file's checkerboard (two colours and edge marks) spreads far more than a plain cloth
    checker = mujoco.MjSpec.from_string(
        '<mujoco><asset><texture type="2d" name="c" builtin="checker" mark="edge" rgb1="0.2 0.3 0.4" '
        'rgb2="0.1 0.2 0.3" markrgb="0.8 0.8 0.8" width="300" height="300"/><material name="c" texture="c"/>'
        '</asset><worldbody><geom name="floor" type="plane" size="1 1 1" material="c"/></worldbody></mujoco>')
    assert _texture_spread(checker.compile(), "floor") > 20.0
    assert _texture_spread(m, "floor") < 15.0 and _texture_spread(m, "platform") < 15.0
    rgb = m.tex_data[m.tex_adr[m.mat_texid[m.geom_matid[m.geom("floor").id], 1]]:][:3].astype(float)
    assert rgb[2] > rgb[0] and rgb[1] > rgb[0]  # blue-green, a drape's colour


@pytest.mark.parametrize("name", SCENES)
def test_drawn_organs_are_visual_only(name):
    m = load_scene(name).model
    body = m.body("anatomy_visual")
    geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == body.id]
    # the drawn gallbladder is a skin (no mass, no contact by construction) with the organ's material
    skin = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SKIN, "gallbladder_visual")
    assert skin >= 0 and m.skin_matid[skin] == m.material("gallbladder").id
    assert body.id == m.nbody - 1  # added last: the physical bodies keep their ids
    assert len(geoms) >= 3
    for g in geoms:
        assert m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0 and m.geom_matid[g] >= 0


#: per task, per subtask label: which object the endoscope must show
def _objects(task_name: str, model, tissue) -> dict[int, set[tuple[int, int]]]:
    duct = _duct(model, tissue["duct"])
    if task_name == "tissue_division":
        return {label: duct for label in range(7)}
    return {0: _gallbladder(model, tissue), 1: _gallbladder(model, tissue), 2: duct, 3: duct, 4: duct, 5: duct, 6: duct}


@pytest.mark.parametrize("task_name", ["tissue_division", "clip_deployment"])
def test_the_subtask_object_stays_visible_through_the_oracle_run(task_name):
    from lapsim.operators.subjects import Operator, subject
    from lapsim.tasks import get_task
    from lapsim.tasks.base import perform

    task = get_task(task_name)
    scene = task.make_scene(0)
    objects = _objects(task_name, scene.model, scene.spec.tissue)
    seen: dict[int, list[int]] = {}
    renderer = mujoco.Renderer(scene.model, H, W)
    renderer.enable_segmentation_rendering()
    inner = task.oracle

    def oracle(scene, operator):
        for k, cmd in enumerate(inner(scene, operator)):
            if k % 20 == 0 or cmd.label not in seen:
                seg = _segment(renderer, scene.data, "endoscope")
                seen.setdefault(cmd.label, []).append(_pixels(seg, objects[cmd.label]))
            yield cmd

    task.oracle = oracle
    perform(task, Operator(subject("S1"), 0), scene=scene, jitter_seed=0)
    renderer.close()
    assert sorted(seen) == list(range(len(task.subtasks)))
    for label, counts in seen.items():
        # at least 0.5 % of the image (96 pixels of 160 x 120) at every look
        assert min(counts) >= 0.005 * W * H, (task.subtask_names[label], counts)


def test_scene_hash_follows_the_physics_not_the_looks():
    """``Scene.scene_hash`` (meta.scene_hash of the recordings) changes when what is simulated changes,
    not when the scene is only drawn differently."""
    from lapsim.sim.scene import physics_hash
    from lapsim.sim.scenes import build

    def variant(change=None):
        ss = build("laptrainer_clip_deployment")
        if change:
            change(ss.spec)
        return physics_hash(ss.spec)

    base = variant()
    assert base == load_scene("laptrainer_clip_deployment").scene_hash and len(base) == 16

    def looks(spec):
        spec.material("liver").rgba = [0.1, 0.9, 0.1, 1.0]
        spec.camera("endoscope").fovy = 50.0
        spec.light("endoscope_light").diffuse = [1.0, 0.0, 0.0]
        spec.skins[0].inflate = 0.001
        spec.body("anatomy_visual").add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.01, 0, 0], contype=0,
                                             conaffinity=0, mass=0.0)
        spec.geom("duct_base").rgba = [1.0, 0.0, 0.0, 1.0]

    assert variant(looks) == base
    for physics in (lambda spec: setattr(spec.geom("duct_base"), "friction", [0.5, 0.005, 0.0001]),
                    lambda spec: setattr(spec.body("liver"), "pos", list(np.asarray(spec.body("liver").pos) + 0.001)),
                    lambda spec: spec.body("anatomy_visual").add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE,
                                                                      size=[0.01, 0, 0], contype=0, conaffinity=0),
                    lambda spec: setattr(spec.option, "timestep", 0.001)):
        assert variant(physics) != base  # friction, a place, a geom with mass, the time step
