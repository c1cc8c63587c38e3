"""JT-RRT: finds a path around a rack post, fails cleanly, is deterministic; actions reproduce the path."""

import math

import pytest
import torch

from topovla_ms.planning.collision import Box, CollisionChecker, CollisionWorld
from topovla_ms.planning.kinematics import PandaKinematics
from topovla_ms.planning.rrt import (
    JTRRTConfig,
    JTRRTPlanner,
    ee_delta_pose_actions,
    joint_pos_actions,
    time_parameterize,
)


@pytest.fixture(scope="module")
def post_scene():
    """Right arm of the Box Pickup layout with its TCP through the gate (h^v = 1 start)."""
    import os
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
    from bench_planning import box_pickup_queries

    return box_pickup_queries(3, margin=0.005, seed=0)


def _dense_free(cc, path, start_clear):
    t = torch.linspace(0, 1, 20)
    pts = torch.cat([a + t[:, None] * (b - a) for a, b in zip(path[:-1], path[1:])])
    clear = cc.clearance(pts)
    return bool((clear >= min(start_clear, 0.0) - 1e-4).all())


def test_finds_path_around_rack_post(post_scene):
    cc, q0, goal, _ = post_scene[0]
    res = JTRRTPlanner(cc, JTRRTConfig(seed=0, time_limit_s=20)).plan(q0, goal)
    assert res.success, res.reason
    assert torch.allclose(res.path[0], q0)
    end = cc.kin.tcp_pose(res.path[-1])[:3, 3]
    assert (end - goal).norm() <= 0.01 + 1e-6
    assert _dense_free(cc, res.path, float(cc.clearance(q0)))
    # the post stands between start and goal: the TCP path is longer than the straight line
    assert res.ee_path_length() > (cc.kin.tcp_pose(q0)[:3, 3] - goal).norm()


def test_deterministic_under_seed(post_scene):
    cc, q0, goal, _ = post_scene[0]
    cfg = JTRRTConfig(seed=3, time_limit_s=60, max_iters=60)  # bounded by iterations, not by the clock
    a = JTRRTPlanner(cc, cfg).plan(q0, goal)
    b = JTRRTPlanner(cc, cfg).plan(q0, goal)
    assert a.success == b.success and a.num_nodes == b.num_nodes
    if a.success:
        assert torch.equal(a.path, b.path)


def test_impossible_query_fails_cleanly():
    kin = PandaKinematics(torch.tensor([0.0, 0, 0, 1, 0, 0, 0]))
    cc = CollisionChecker(kin)
    res = JTRRTPlanner(cc, JTRRTConfig(max_iters=15, time_limit_s=5)).plan(kin.rest_qpos, torch.tensor([2.0, 0.0, 0.5]))
    assert not res.success and res.path is None
    assert res.reason in ("iteration_limit", "time_limit") and res.goal_error > 0.5
    # a goal enclosed by a box the arm cannot enter
    wall = CollisionWorld([Box((0.6, 0.0, 0.4), (0.12, 0.12, 0.12), name="crate")])
    res = JTRRTPlanner(CollisionChecker(kin, wall), JTRRTConfig(max_iters=15, time_limit_s=5)).plan(
        kin.rest_qpos, torch.tensor([0.6, 0.0, 0.4])
    )
    assert not res.success and res.path is None


def test_start_in_collision_policy():
    kin = PandaKinematics()
    tcp = kin.tcp_pose(kin.rest_qpos)[:3, 3]
    hand_block = CollisionWorld([Box((tcp + torch.tensor([0, 0, 0.08])).tolist(), (0.03, 0.03, 0.03))])
    cc = CollisionChecker(kin, hand_block)
    assert cc.in_collision(kin.rest_qpos)
    strict = JTRRTPlanner(cc, JTRRTConfig(allow_start_in_collision=False)).plan(
        kin.rest_qpos, tcp + torch.tensor([0.0, 0.2, 0.0])
    )
    assert not strict.success and strict.reason == "start_in_collision"
    escape = JTRRTPlanner(cc, JTRRTConfig(time_limit_s=20)).plan(kin.rest_qpos, tcp + torch.tensor([0.0, 0.25, 0.0]))
    assert escape.success
    assert not cc.in_collision(escape.path[-1])


def test_oriented_goal_reached():
    kin = PandaKinematics()
    cc = CollisionChecker(kin)
    q_goal = kin.rest_qpos.clone()
    q_goal[0] += 0.6
    q_goal[5] -= 0.4
    T = kin.tcp_pose(q_goal)
    from topovla_ms.planning.kinematics import matrix_to_quat, rotation_error

    res = JTRRTPlanner(cc, JTRRTConfig(seed=1, time_limit_s=20)).plan(
        kin.rest_qpos, T[:3, 3], matrix_to_quat(T[:3, :3])
    )
    assert res.success
    Te = kin.tcp_pose(res.path[-1])
    assert (Te[:3, 3] - T[:3, 3]).norm() <= 0.01 + 1e-6
    assert rotation_error(T[:3, :3], Te[:3, :3]).norm() <= 0.1 + 1e-6


def test_time_parameterization_and_actions():
    kin = PandaKinematics(torch.tensor([-0.18, -0.35, -0.5, 1, 0, 0, 0]))
    q0 = kin.rest_qpos
    q1 = q0 + torch.tensor([0.5, -0.3, 0.2, 0.4, 0.0, -0.3, 0.2])
    path = torch.stack([q0, q1])
    traj = time_parameterize(path, kin, control_freq=20, speed=0.3, max_ee_step=0.02)
    steps = torch.cat([q0[None], traj]).diff(dim=0).abs()
    assert (steps <= 0.3 * kin.velocity_limits / 20 + 1e-6).all()
    p = kin.tcp_pose(torch.cat([q0[None], traj]))[:, :3, 3]
    assert ((p[1:] - p[:-1]).norm(dim=-1) <= 0.02 + 1e-6).all()
    assert torch.allclose(traj[-1], q1)
    ja = joint_pos_actions(traj, gripper=-1.0)
    assert ja.shape == (traj.shape[0], 8) and (ja[:, 7] == -1).all()
    ea = ee_delta_pose_actions(kin, traj, q0, gripper=1.0)
    assert ea.shape == (traj.shape[0], 7) and ea.abs().max() <= 1.0
    # integrating the position deltas (x 0.1 m) recovers the TCP displacement; the robot is unrotated
    assert torch.allclose(ea[:, :3].sum(0) * 0.1, p[-1] - p[0], atol=1e-5)
    # the rotation channel: ManiSkill applies rot = a * (-0.1) as XYZ Euler on the left
    from mani_skill.utils.geometry.rotation_conversions import euler_angles_to_matrix

    R = kin.tcp_pose(q0)[:3, :3]
    for a in ea:
        R = euler_angles_to_matrix(a[3:6] * -0.1, "XYZ") @ R
    assert torch.allclose(R, kin.tcp_pose(q1)[:3, :3], atol=1e-4)


def test_config_validation():
    with pytest.raises(ValueError):
        JTRRTConfig(goal_bias=1.5)
    with pytest.raises(ValueError):
        JTRRTConfig(goal_step="newton")
    kin = PandaKinematics()
    with pytest.raises(ValueError):
        JTRRTPlanner(CollisionChecker(kin)).plan(kin.rest_qpos, torch.tensor([math.nan, 0, 0]))
