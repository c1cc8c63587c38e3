"""Kinematics and IK: FK/Jacobian agree with pytorch-kinematics and the simulator; IK respects limits."""

import numpy as np
import pytest
import torch

from topovla_ms.planning.ik import IKConfig, solve_ik
from topovla_ms.planning.kinematics import LINK_NAMES, PandaKinematics, matrix_to_quat, panda_urdf_path, quat_to_matrix


@pytest.fixture(scope="module")
def kin():
    return PandaKinematics(dtype=torch.float64)


def _random_q(kin, n, seed=0):
    g = torch.Generator().manual_seed(seed)
    return kin.lower + (kin.upper - kin.lower) * torch.rand(n, 7, generator=g, dtype=kin.dtype)


def test_fk_and_jacobian_match_pytorch_kinematics(kin, capfd):
    import pytorch_kinematics as pk

    chain = pk.build_serial_chain_from_urdf(open(panda_urdf_path(), "rb").read(), "panda_hand_tcp").to(
        dtype=torch.float64
    )
    q = _random_q(kin, 32)
    fk = kin.forward(q)
    ref = chain.forward_kinematics(q, end_only=False)
    for i, name in enumerate(LINK_NAMES[:10]):
        assert torch.allclose(fk.link_poses[:, i], ref[name].get_matrix(), atol=1e-9), name
    assert torch.allclose(kin.jacobian(q), chain.jacobian(q), atol=1e-6)


def test_base_pose_moves_every_frame(kin):
    q = _random_q(kin, 4)
    moved = PandaKinematics(torch.tensor([0.1, -0.35, -0.5, 1.0, 0, 0, 0]), dtype=torch.float64)
    d = moved.forward(q).link_poses[..., :3, 3] - kin.forward(q).link_poses[..., :3, 3]
    assert torch.allclose(d, torch.tensor([0.1, -0.35, -0.5], dtype=torch.float64).expand_as(d), atol=1e-12)


def test_quaternion_round_trip():
    R = torch.linalg.qr(torch.randn(64, 3, 3, dtype=torch.float64))[0]
    R = R * torch.det(R)[:, None, None]
    assert torch.allclose(quat_to_matrix(matrix_to_quat(R)), R, atol=1e-9)


@pytest.mark.parametrize("oriented", [False, True])
def test_ik_reaches_reachable_targets_within_limits(kin, oriented):
    q_true = _random_q(kin, 24, seed=1)
    T = kin.tcp_pose(q_true)
    cfg = IKConfig(num_seeds=16)
    res = solve_ik(kin, T[:, :3, 3], matrix_to_quat(T[:, :3, :3]) if oriented else None, config=cfg)
    assert res.success.float().mean() >= 0.95
    assert kin.within_limits(res.q).all()
    T_sol = kin.tcp_pose(res.q)
    err = (T_sol[:, :3, 3] - T[:, :3, 3]).norm(dim=-1)
    assert (err[res.success] <= cfg.pos_tol).all()


def test_ik_flags_unreachable_targets(kin):
    res = solve_ik(kin, torch.tensor([[1.5, 0.0, 0.4], [0.4, 0.0, 0.3]], dtype=torch.float64))
    assert res.success.tolist() == [False, True]
    assert res.pos_error[0] > 0.3
    assert kin.within_limits(res.q).all()


def test_ik_limits_enforced_every_iterate(kin):
    # Targets near the edge of the workspace: unconstrained DLS drives joints past their limits here.
    targets = torch.tensor(
        [[0.0, 0.0, 1.15], [-0.5, 0.0, 0.6], [0.0, -0.7, 0.2], [0.2, 0.1, 0.05]], dtype=torch.float64
    )
    res = solve_ik(kin, targets, config=IKConfig(num_seeds=32, max_step=1.0))
    assert kin.within_limits(res.q, tol=0.0).all()
    # and where it says success, the clamped configuration itself is on target
    ok = res.success
    assert ((kin.tcp_pose(res.q)[:, :3, 3] - targets).norm(dim=-1)[ok] <= 2e-3).all()


def test_ik_prefers_solution_near_q_init(kin):
    q0 = kin.rest_qpos.double()[None]
    T = kin.tcp_pose(q0)
    res = solve_ik(kin, T[:, :3, 3], matrix_to_quat(T[:, :3, :3]), q_init=q0)
    assert res.success.all() and (res.q - q0).abs().max() < 1e-2


def test_ik_rejects_bad_input(kin):
    with pytest.raises(ValueError):
        solve_ik(kin, torch.tensor([[float("nan"), 0, 0]]))
    with pytest.raises(ValueError):
        solve_ik(kin, torch.zeros(2, 4))
    with pytest.raises(ValueError):
        solve_ik(kin, torch.zeros(1, 3), torch.zeros(1, 4))
    with pytest.raises(ValueError):
        kin.forward(torch.zeros(3, 6))
    with pytest.raises(ValueError):
        IKConfig(num_seeds=0)


def test_ik_valid_fn_filters_solutions(kin):
    T = kin.tcp_pose(kin.rest_qpos.double()[None])
    res = solve_ik(kin, T[:, :3, 3], valid_fn=lambda q: torch.zeros(q.shape[0], dtype=torch.bool))
    assert not res.success.any() and res.num_solutions.item() == 0


@pytest.mark.sim
def test_fk_matches_simulator_tcp():
    gym = pytest.importorskip("gymnasium")
    import mani_skill.envs  # noqa: F401

    env = gym.make("PickCube-v1", num_envs=1, obs_mode="state", control_mode="pd_joint_pos")
    try:
        env.reset(seed=0)
        agent = env.unwrapped.agent
        k = PandaKinematics(agent.robot.pose.raw_pose[0])
        g = torch.Generator().manual_seed(3)
        for _ in range(3):
            q = k.lower + (k.upper - k.lower) * torch.rand(7, generator=g)
            qf = agent.robot.get_qpos().clone()
            qf[0, :7] = q
            agent.robot.set_qpos(qf)
            tcp = agent.tcp.pose.raw_pose[0]
            T = k.tcp_pose(q)
            assert torch.allclose(T[:3, 3], tcp[:3], atol=1e-4)
            dq = torch.abs((matrix_to_quat(T[:3, :3]) * tcp[3:]).sum())
            assert dq > 1 - 1e-5
    finally:
        env.close()


def test_one_rest_pose_for_the_resets_and_the_planner():
    from topovla_ms.planning.kinematics import panda_rest_qpos
    from topovla_ms.tasks.scene import PANDA_REST_QPOS

    assert len(panda_rest_qpos()) == 7
    np.testing.assert_array_equal(PANDA_REST_QPOS[:7], np.float32(panda_rest_qpos()))
    assert PANDA_REST_QPOS[7:].tolist() == pytest.approx([0.04, 0.04])  # fingers open


def _dls(kin, q0, T, **kw):
    """The shared loop on the planner's kinematics, counting FK passes."""
    from topovla_ms.ik import damped_least_squares_ik

    calls = []

    def fk(q):
        calls.append(1)
        f = kin.forward(q)
        return f.tcp, f

    args = dict(iterations=60, damping=0.05, rot_weight=0.5, pos_tol=5e-4, rot_tol=5e-3) | kw
    q = damped_least_squares_ik(
        fk, kin.jacobian, q0, kin.lower, kin.upper, T[:, :3, 3], T[:, :3, :3], rotation_error_exact, **args
    )
    return q, len(calls)


def rotation_error_exact(R_target, R):
    from topovla_ms.planning.kinematics import rotation_error

    return rotation_error(R_target, R)


def test_shared_ik_loop_posture_pull_caps_and_stops(kin):
    """The one IK loop: the placer's null-space pull keeps the seed's posture, the planner's step cap bounds
    every iteration, the early stop fires once converged, and both forms of the rotation error agree."""
    from topovla_ms.ik import small_angle_rotation_error

    rest = kin.rest_qpos.expand(16, 7)
    g = torch.Generator().manual_seed(4)
    T = kin.tcp_pose(kin.clamp(rest + 0.3 * torch.randn(16, 7, generator=g, dtype=kin.dtype)))
    q_free, n_free = _dls(kin, rest.clone(), T)
    q_post, _ = _dls(kin, rest.clone(), T, posture_gain=0.1)
    for q in (q_free, q_post):
        assert (kin.tcp_pose(q)[:, :3, 3] - T[:, :3, 3]).norm(dim=-1).max() < 1e-3
        assert kin.within_limits(q).all()
    # same TCP, but the redundant joint stays nearer the seed with the pull
    assert (q_post - rest).norm(dim=-1).mean() < (q_free - rest).norm(dim=-1).mean()
    assert n_free < 60  # converged, stopped early
    _, n_all = _dls(kin, rest.clone(), T, early_stop=False)
    assert n_all == 60
    # a 0.01 rad cap cannot cover a 0.3 rad offset in 5 iterations
    q_cap, _ = _dls(kin, rest.clone(), T, iterations=5, max_step=0.01)
    assert (q_cap - rest).abs().max() <= 5 * 0.01 + 1e-9
    R = T[:, :3, :3]
    small = quat_to_matrix(
        torch.nn.functional.normalize(torch.tensor([1.0, 1e-3, -2e-3, 5e-4], dtype=kin.dtype), dim=0)
    )
    torch.testing.assert_close(
        small_angle_rotation_error(small @ R, R), rotation_error_exact(small @ R, R), atol=1e-6, rtol=0
    )
    with pytest.raises(ValueError, match="damping"):
        _dls(kin, rest.clone(), T, damping=0.0)
