"""Rope builder and ring: geometry without the simulator, and grasp/lift/drag stability in a small scene."""

import numpy as np
import pytest
import torch

from topovla_ms.tasks.ring import RingConfig, ring_axis, ring_centreline, ring_local_centreline
from topovla_ms.tasks.rope import (
    RopeConfig,
    centreline_from_link_poses,
    chain_centreline,
    planar_qpos,
    smooth_random_bends,
)


def _yaw_pose(xyz, yaw):
    return torch.tensor([[*xyz, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]], dtype=torch.float32)


# ---------------------------------------------------------------- simulator-free geometry
def test_config_validation():
    with pytest.raises(ValueError):
        RopeConfig(num_links=65)
    with pytest.raises(ValueError):
        RopeConfig(radius=0.05, link_length=0.03)
    with pytest.raises(ValueError):
        RingConfig(radius=0.01, tube_radius=0.008)
    cfg = RopeConfig(num_links=5)
    assert cfg.joint_axes() == ["z", "y", "z", "y"]
    assert cfg.length == pytest.approx(5 * cfg.link_length)


def test_straight_chain_fk():
    cfg = RopeConfig(num_links=6, link_length=0.04)
    root = _yaw_pose([0.1, 0.2, 0.3], np.pi / 2)  # chain along +y
    pts = chain_centreline(root, torch.zeros(1, cfg.num_joints), cfg)
    assert pts.shape == (1, 7, 3)
    expected_y = 0.2 - 0.02 + 0.04 * torch.arange(7)
    torch.testing.assert_close(pts[0, :, 1], expected_y.float(), atol=1e-6, rtol=0)
    torch.testing.assert_close(pts[0, :, 0], torch.full((7,), 0.1), atol=1e-6, rtol=0)


def test_planar_bends_keep_rope_flat_and_turn_heading():
    cfg = RopeConfig(num_links=9)
    bends = torch.zeros(1, 4)
    bends[0, 0] = 1.0  # first in-plane joint turns the rest of the chain by +1 rad about z
    pts = chain_centreline(_yaw_pose([0, 0, 0.01], 0.0), planar_qpos(bends, cfg), cfg)
    torch.testing.assert_close(pts[0, :, 2], torch.full((10,), 0.01), atol=1e-6, rtol=0)
    d = pts[0, -1] - pts[0, -2]
    torch.testing.assert_close(d / d.norm(), torch.tensor([np.cos(1.0), np.sin(1.0), 0.0]).float(), atol=1e-5, rtol=0)
    # bends beyond the joint limit are clipped, not silently exceeded
    assert planar_qpos(torch.full((1, 4), 3.0), cfg).max() == pytest.approx(cfg.joint_limit)
    # segment lengths are the link length everywhere
    seg = (pts[0, 1:] - pts[0, :-1]).norm(dim=-1)
    torch.testing.assert_close(seg, torch.full((9,), cfg.link_length), atol=1e-6, rtol=0)


def test_out_of_plane_joint_lifts_chain():
    cfg = RopeConfig(num_links=3)
    q = torch.tensor([[0.0, -0.5]])  # joint 1 bends about local y: negative angle lifts +x towards +z
    pts = chain_centreline(_yaw_pose([0, 0, 0], 0.0), q, cfg)
    assert pts[0, -1, 2] > 0.01


def test_centreline_from_link_poses_matches_fk():
    cfg = RopeConfig(num_links=12)
    g = torch.Generator().manual_seed(0)
    q = torch.rand((3, cfg.num_joints), generator=g) - 0.5
    root = _yaw_pose([0, 0, 0.2], 0.3).repeat(3, 1)
    pts = chain_centreline(root, q, cfg)
    # rebuild link poses from the points (centre = midpoint, x axis along the segment, roll irrelevant)
    centres = 0.5 * (pts[:, 1:] + pts[:, :-1])
    x = pts[:, 1:] - pts[:, :-1]
    x = x / x.norm(dim=-1, keepdim=True)
    # quaternion rotating +x onto x (shortest arc)
    w = 1 + x[..., 0]
    v = torch.stack([torch.zeros_like(w), -x[..., 2], x[..., 1]], -1)
    quat = torch.cat([w[..., None], v], -1)
    quat = quat / quat.norm(dim=-1, keepdim=True)
    back = centreline_from_link_poses(torch.cat([centres, quat], -1), cfg.link_length)
    torch.testing.assert_close(back, pts, atol=1e-5, rtol=0)
    with pytest.raises(ValueError):
        centreline_from_link_poses(torch.zeros(2, 3, 6), 0.03)


def test_smooth_bends_bounded():
    cfg = RopeConfig()
    g = torch.Generator().manual_seed(1)
    b = smooth_random_bends(16, cfg, max_total_turn=1.0, generator=g)
    assert b.shape == (16, (cfg.num_joints + 1) // 2)
    assert (b.abs().sum(-1) <= 1.0 + 1e-5).all()


def test_ring_centreline_orientation():
    cfg = RingConfig(radius=0.1, centreline_points=24)
    local = ring_local_centreline(cfg)
    assert local.shape == (24, 3)
    torch.testing.assert_close(local.norm(dim=-1), torch.full((24,), 0.1), atol=1e-6, rtol=0)
    # right-hand normal (sum of cross products) along +y
    n = torch.cross(local, local.roll(-1, 0), dim=-1).sum(0)
    assert n[1] > 0 and n[0].abs() < 1e-6 and n[2].abs() < 1e-6
    pose = _yaw_pose([0.5, 0.0, 0.2], np.pi / 2)  # yaw 90deg: axis +y -> -x
    world = ring_centreline(pose, cfg)
    torch.testing.assert_close(world.mean(1), pose[:, :3], atol=1e-6, rtol=0)
    torch.testing.assert_close(ring_axis(pose), torch.tensor([[-1.0, 0.0, 0.0]]), atol=1e-6, rtol=0)


# ---------------------------------------------------------------- in the simulator
@pytest.fixture(scope="module")
def rope_env():
    sapien = pytest.importorskip("sapien")
    import gymnasium as gym
    from mani_skill.envs.sapien_env import BaseEnv
    from mani_skill.utils.registration import REGISTERED_ENVS, register_env
    from mani_skill.utils.scene_builder.table import TableSceneBuilder
    from mani_skill.utils.structs.pose import Pose
    from mani_skill.utils.structs.types import SimConfig

    from topovla_ms.tasks.ring import build_ring
    from topovla_ms.tasks.rope import build_rope

    class _RopeTestEnv(BaseEnv):
        """One Panda, a table, a free rope along +x in front of it and a ring (no task logic)."""

        SUPPORTED_ROBOTS = ["panda"]

        def __init__(self, *a, freq=200, **k):
            self.freq = freq
            super().__init__(*a, robot_uids="panda", **k)

        @property
        def _default_sim_config(self):
            return SimConfig(sim_freq=self.freq, control_freq=20)

        def _load_agent(self, options):
            super()._load_agent(options, sapien.Pose(p=[-0.615, 0, 0]))

        def _load_scene(self, options):
            self.table = TableSceneBuilder(self)
            self.table.build()
            self.rope_cfg = RopeConfig()
            self.rope = build_rope(self.scene, self.rope_cfg, "rope", sapien.Pose(p=[0, 0, 0.3]))
            self.ring_cfg = RingConfig()
            self.ring = build_ring(self.scene, self.ring_cfg, "ring", sapien.Pose(p=[0.3, 0.35, 0.2]))

        def _initialize_episode(self, env_idx, options):
            self.table.initialize(env_idx)
            b = len(env_idx)
            root = torch.tensor([[-0.4, 0.0, self.rope_cfg.radius + 1e-3, 1.0, 0.0, 0.0, 0.0]]).repeat(b, 1)
            root[:, 1] += (torch.rand(b) - 0.5) * 0.04
            bends = smooth_random_bends(b, self.rope_cfg, 0.4)
            self.rope.set_configuration(Pose.create(root), planar_qpos(bends, self.rope_cfg))

        def evaluate(self):
            return {}

        def _get_obs_extra(self, info):
            return {}

        def compute_dense_reward(self, obs, action, info):
            return torch.zeros(self.num_envs)

        def compute_normalized_dense_reward(self, obs, action, info):
            return torch.zeros(self.num_envs)

    if "TopoRopeTest-v0" not in REGISTERED_ENVS:
        register_env("TopoRopeTest-v0", max_episode_steps=1000)(_RopeTestEnv)
    env = gym.make("TopoRopeTest-v0", obs_mode="state", control_mode="pd_ee_delta_pose", render_mode=None)
    yield env
    env.close()


def _goto(env, target, grip, steps=80, tol=0.004):
    u = env.unwrapped
    for _ in range(steps):
        d = target - u.agent.tcp.pose.p[0]
        a = np.zeros(7, dtype=np.float32)
        a[:3] = (d / 0.1).clamp(-0.5, 0.5).numpy()  # <= 1 m/s, a brisk but sane TCP speed
        a[6] = grip
        env.step(a[None])
        if d.norm() < tol:
            break


@pytest.mark.sim
def test_sim_centreline_matches_fk_and_ring_pose(rope_env):
    rope_env.reset(seed=0)
    u = rope_env.unwrapped
    rope = u.rope
    cl = rope.centreline()
    assert cl.shape == (1, u.rope_cfg.num_links + 1, 3)
    fk = chain_centreline(rope.articulation.root.pose.raw_pose, rope.articulation.get_qpos(), u.rope_cfg)
    torch.testing.assert_close(cl, fk, atol=1e-4, rtol=0)
    torch.testing.assert_close(rope.tip(), cl[:, -1], atol=1e-5, rtol=0)
    ring_pts = ring_centreline(u.ring.pose.raw_pose, u.ring_cfg)
    torch.testing.assert_close(ring_pts.mean(1), torch.tensor([[0.3, 0.35, 0.2]]), atol=1e-5, rtol=0)


@pytest.mark.sim
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sim_grasp_lift_swing_drag_stays_finite_and_held(rope_env, seed):
    """The issue's stability claim: at 200 Hz a Panda grasp holds the rope through lift, swing, drag."""
    rope_env.reset(seed=seed)
    u = rope_env.unwrapped
    rope = u.rope
    k = 8  # a link under the gripper's reach, rope runs along +x so the fingers (along y) pinch across it
    above = rope.link_positions()[0, k] + torch.tensor([0.0, 0.0, 0.1])
    _goto(rope_env, above, 1.0)
    _goto(rope_env, rope.link_positions()[0, k] + torch.tensor([0.0, 0.0, 0.004]), 1.0, tol=0.003)
    for _ in range(12):
        rope_env.step(np.r_[np.zeros(6), -1.0].astype(np.float32)[None])
    for delta in ([0, 0, 0.25], [0.2, 0.2, 0.0], [0, 0, -0.2], [-0.2, 0.0, 0.0]):
        _goto(rope_env, u.agent.tcp.pose.p[0] + torch.tensor(delta), -1.0)
        assert rope.is_finite().all(), f"rope went non-finite after move {delta}"
        tcp = u.agent.tcp.pose.p[0]
        gap = (rope.centreline()[0] - tcp).norm(dim=-1).min()
        slip = (rope.link_positions()[0, k] - tcp).norm()
        assert gap < 0.025, f"rope dropped after move {delta}: it is {gap:.3f} m from the TCP"
        assert slip < 0.06, f"rope slid {slip:.3f} m through the fingers after move {delta}"
    cl = rope.centreline()
    seg = (cl[0, 1:] - cl[0, :-1]).norm(dim=-1)
    # the chain stays connected: joint drift stays small relative to the link length
    assert (seg[1:-1] - u.rope_cfg.link_length).abs().max() < 0.005
