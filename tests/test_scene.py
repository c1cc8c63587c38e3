"""Shared scene (TopoBimanualEnv) behaviour, exercised through TopoBoxPickup-v1 on physx_cpu."""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
import pytest
import torch

import topovla_ms.tasks as tasks
from topovla_ms.tasks.scene import PandaIK, TopoBimanualEnv, forward_gripper_rot

pytestmark = pytest.mark.sim


def _make(**kw):
    kw.setdefault("obs_mode", "state")
    return gym.make("TopoBoxPickup-v1", sim_backend="physx_cpu", num_envs=1, **kw)


@pytest.fixture(scope="module")
def env():
    e = _make()
    yield e
    e.close()


def _physics_state(env) -> torch.Tensor:
    """Env state without the camera mount (a kinematic actor DR moves; kept in states so replays re-render)."""
    d = env.unwrapped.get_state_dict()
    parts = [v for k, v in d["actors"].items() if k != "scene_camera_mount"] + list(d["articulations"].values())
    return torch.cat([p.clone() for p in parts], -1)


def test_task_registry_and_names(env):
    assert tasks.TASKS["box_pickup"] == "TopoBoxPickup-v1"
    assert set(tasks.TASKS) == {"box_pickup", "cable_threading", "rope_pulling"}
    assert tasks.task_name_of(env) == "box_pickup"
    assert tasks.task_name_of(env.unwrapped) == "box_pickup"
    with pytest.raises(ValueError, match="not a topovla task"):
        tasks.task_name_of(object())
    u = env.unwrapped
    assert isinstance(u, TopoBimanualEnv)
    assert isinstance(u.instruction, str) and len(u.instruction) > 10
    assert u.h_star == 0
    assert set(u.control_mode.values()) == {"pd_ee_delta_pose"}


def test_robot_state_and_ee_poses(env):
    env.reset(seed=0)
    u = env.unwrapped
    s, ee = u.robot_state(), u.ee_poses()
    assert s.shape == (1, 32) and s.dtype == torch.float32
    assert ee.shape == (1, 2, 7)
    torch.testing.assert_close(ee[:, 0], u.left_agent.tcp.pose.raw_pose)
    torch.testing.assert_close(ee[:, 1], u.right_agent.tcp.pose.raw_pose)
    torch.testing.assert_close(s[:, :9], u.left_agent.robot.get_qpos())
    torch.testing.assert_close(s[:, 18:32], ee.flatten(1))
    # agent 0 is the left arm (+y), agent 1 the right arm (-y)
    assert u.left_agent.robot.pose.p[0, 1] > 0 > u.right_agent.robot.pose.p[0, 1]


def test_seeded_reset_is_deterministic(env):
    env.reset(seed=11)
    a = _physics_state(env)
    env.reset(seed=12)
    b = _physics_state(env)
    env.reset(seed=11)
    c = _physics_state(env)
    torch.testing.assert_close(a, c)
    assert not torch.allclose(a, b)


def test_flat_and_dict_actions_agree(env):
    act = torch.rand(1, 14) * 2 - 1
    env.reset(seed=3)
    for _ in range(3):
        env.step(act)
    flat = _physics_state(env)
    env.reset(seed=3)
    for _ in range(3):
        env.step({"panda-0": act[:, :7], "panda-1": act[:, 7:]})
    torch.testing.assert_close(flat, _physics_state(env))
    with pytest.raises(ValueError, match="last dim 14"):
        env.step(torch.zeros(1, 13))
    with pytest.raises(ValueError, match="NaN"):
        env.step(torch.full((1, 14), float("nan")))


def test_random_actions_stay_finite(env):
    env.reset(seed=5)
    gen = torch.Generator().manual_seed(0)
    for _ in range(25):
        obs, rew, term, trunc, info = env.step(torch.rand(1, 14, generator=gen) * 2 - 1)
    assert torch.isfinite(_physics_state(env)).all()
    assert torch.isfinite(obs).all() and torch.isfinite(rew).all()
    for key in ("hv", "hv_value", "hv_valid", "hv_correct", "success", "ever_hv_correct"):
        assert info[key].shape == (1,), key
    assert info["hv"].dtype == torch.long and info["hv_valid"].dtype == torch.bool


def test_domain_randomization_changes_pixels_not_physics():
    plain, dr = _make(), _make(domain_randomization=True)
    try:
        plain.reset(seed=21)
        dr.reset(seed=21)
        torch.testing.assert_close(_physics_state(plain), _physics_state(dr))
        img_plain = plain.unwrapped.render_scene_rgb().float()
        img_dr = dr.unwrapped.render_scene_rgb().float()
        assert img_plain.shape == img_dr.shape == (1, 224, 224, 3)
        assert (img_plain - img_dr).abs().mean() > 10.0
        # re-drawn each episode, reproducibly per seed
        dr.reset(seed=22)
        img_dr2 = dr.unwrapped.render_scene_rgb().float()
        assert (img_dr2 - img_dr).abs().mean() > 5.0
        dr.reset(seed=21)
        torch.testing.assert_close(dr.unwrapped.render_scene_rgb().float(), img_dr)
        # the camera moved, and its parameters say so
        e0 = plain.unwrapped.scene_camera_params()["extrinsic_cv"]
        e1 = dr.unwrapped.scene_camera_params()["extrinsic_cv"]
        assert not torch.allclose(e0, e1)
    finally:
        plain.close()
        dr.close()


def test_texture_dr_paints_patterns_reproducibly_and_keeps_physics():
    """texture_prob=1 draws the same colours as texture_prob=0 (same generator stream) plus patterns: the
    image differs, has more edges, and the textures swap per episode (SAPIEN ignores a texture first set
    after the first render, which is why every DR material carries one from load time)."""
    from topovla_ms.tasks.scene import DomainRandomizationConfig

    flat = _make(domain_randomization=DomainRandomizationConfig(enabled=True, texture_prob=0.0))
    tex = _make(domain_randomization=DomainRandomizationConfig(enabled=True, texture_prob=1.0))
    try:

        def look(env, seed):
            env.reset(seed=seed)
            return env.unwrapped.render_scene_rgb()[0].float()

        def edges(img):
            return (img[1:] - img[:-1]).abs().mean() + (img[:, 1:] - img[:, :-1]).abs().mean()

        a_flat, a_tex = look(flat, 5), look(tex, 5)
        torch.testing.assert_close(_physics_state(flat), _physics_state(tex))
        assert (a_flat - a_tex).abs().mean() > 3.0
        assert edges(a_tex) > edges(a_flat)
        b_tex = look(tex, 6)
        assert (b_tex - a_tex).abs().mean() > 5.0
        torch.testing.assert_close(look(tex, 5), a_tex)  # swapped back exactly
    finally:
        flat.close()
        tex.close()


def test_texture_patterns_and_config_checks():
    from topovla_ms.tasks.appearance import TEXTURE_KINDS, pattern, textured_rgba
    from topovla_ms.tasks.scene import DomainRandomizationConfig

    for kind in TEXTURE_KINDS:
        p = pattern(np.random.default_rng(0), 32, kind)
        assert p.shape == (32, 32) and p.dtype == np.float32
        assert p.min() >= 0.0 and p.max() <= 1.0 and p.std() > 0.05, kind
    img = textured_rgba(
        np.random.default_rng(1), np.array([0.2, 0.4, 0.6, 1.0], np.float32), 16, TEXTURE_KINDS, (0.5, 0.5)
    )
    assert img.shape == (16, 16, 4) and img.dtype == np.uint8 and (img[..., 3] == 255).all()
    np.testing.assert_array_equal(
        img,
        textured_rgba(
            np.random.default_rng(1), np.array([0.2, 0.4, 0.6, 1.0], np.float32), 16, TEXTURE_KINDS, (0.5, 0.5)
        ),
    )
    with pytest.raises(ValueError, match="unknown texture kind"):
        pattern(np.random.default_rng(0), 8, "marble")
    with pytest.raises(ValueError, match="texture_prob"):
        DomainRandomizationConfig(texture_prob=1.5)
    with pytest.raises(ValueError, match="texture_kinds"):
        DomainRandomizationConfig(texture_kinds=("marble",))


def _project(params, x: torch.Tensor) -> torch.Tensor:
    e, k = params["extrinsic_cv"][0], params["intrinsic_cv"][0]
    cam = e[:, :3] @ x + e[:, 3]
    uv = k @ cam
    return uv[:2] / uv[2]


@pytest.mark.parametrize("dr", [False, True])
def test_camera_projection_hits_the_object(dr):
    env = _make(domain_randomization=dr, camera_width=160, camera_height=120)
    try:
        env.reset(seed=4)
        u = env.unwrapped
        params = u.scene_camera_params()
        assert params["intrinsic_cv"].shape == (1, 3, 3) and params["extrinsic_cv"].shape == (1, 3, 4)
        cam = u.scene.sensors["scene_camera"]
        u.scene.update_render(update_sensors=True, update_human_render_cameras=False)
        cam.capture()
        seg = cam.get_obs(rgb=False, depth=False, segmentation=True, position=False)["segmentation"][0, ..., 0]
        assert seg.shape == (120, 160)
        for actor, point in (
            (u.box, u.box.pose.p[0]),
            (u.racks[int(u.rack_index[0])], torch.stack([u.gate_x[0], torch.tensor(0.0), u.rack_height[0]])),
        ):
            px = _project(params, point)
            col, row = int(px[0].round()), int(px[1].round())
            assert 0 <= col < 160 and 0 <= row < 120
            assert int(seg[row, col]) == actor._objs[0].per_scene_id
    finally:
        env.close()


def test_rgb_obs_mode_and_camera_size():
    env = _make(obs_mode="rgb", camera_width=96, camera_height=64)
    try:
        obs, _ = env.reset(seed=0)
        rgb = obs["sensor_data"]["scene_camera"]["rgb"]
        assert rgb.shape == (1, 64, 96, 3) and rgb.dtype == torch.uint8
        assert rgb.float().std() > 5
    finally:
        env.close()
    with pytest.raises(ValueError, match="camera size"):
        _make(camera_width=0)
    with pytest.raises(ValueError, match="robot_uids"):
        gym.make("TopoBoxPickup-v1", sim_backend="physx_cpu", robot_uids=("panda", "fetch"))


def test_panda_ik_reaches_targets_within_limits():
    import mani_skill

    urdf = os.path.join(os.path.dirname(mani_skill.__file__), "assets/robots/panda/panda_v2.urdf")
    ik = PandaIK(urdf)
    target = torch.tensor([[0.6, 0.05, 0.62], [0.5, -0.1, 0.7]])
    rot = forward_gripper_rot(2, "cpu", pitch=0.2)
    seed = torch.tensor([[0.0, -0.2, 0.0, -2.225, 0.0, 3.596, 2.356]]).repeat(2, 1)
    q, err = ik.solve(target, rot, seed)
    assert (err < 1e-3).all()
    assert (q >= ik.low - 1e-6).all() and (q <= ik.high + 1e-6).all()
    m = ik.fk(q)
    torch.testing.assert_close(m[:, :3, :3], rot, atol=1e-2, rtol=0)
    # an unreachable target reports its error instead of pretending
    _, err = ik.solve(torch.tensor([[2.0, 0.0, 0.5]]), rot[:1], seed[:1])
    assert err.item() > 0.5


def test_forward_gripper_rot_is_a_rotation():
    r = forward_gripper_rot(3, "cpu", yaw=torch.tensor([0.0, 0.3, -0.3]), pitch=0.2, right_arm=True)
    torch.testing.assert_close(r @ r.transpose(1, 2), torch.eye(3).expand(3, 3, 3), atol=1e-6, rtol=0)
    assert np.allclose(torch.linalg.det(r).numpy(), 1.0, atol=1e-6)
    # approach axis (TCP z) points forward and slightly down
    assert (r[:, 0, 2] > 0.9).all() and (r[:, 2, 2] < 0).all()
