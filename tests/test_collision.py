"""Sphere model and primitive collision checks against configurations known to collide or be free."""

import json

import numpy as np
import pytest
import torch

from topovla_ms.planning import collision as C
from topovla_ms.planning.collision import (
    Box,
    Capsule,
    CollisionChecker,
    CollisionConfig,
    CollisionWorld,
    RobotSpheres,
    Sphere,
)
from topovla_ms.planning.kinematics import LINK_NAMES, PandaKinematics, panda_urdf_path


@pytest.fixture(scope="module")
def kin():
    return PandaKinematics()


def test_spheres_cover_fresh_surface_samples_of_every_link():
    import trimesh

    spheres = RobotSpheres(dtype=torch.float64)
    geo = C._link_collision_geometry(panda_urdf_path())
    for li, name in enumerate(LINK_NAMES):
        if name not in geo:
            continue
        hull = C._link_mesh(geo[name]).convex_hull
        pts, _ = trimesh.sample.sample_surface(hull, 4000, seed=123)
        sel = spheres.link_index == li
        c, r = spheres.centers[sel].numpy(), spheres.radii[sel].numpy()
        gap = (np.linalg.norm(pts[:, None] - c[None], axis=-1) - r).min(1)
        assert gap.max() <= 2e-3, f"{name}: surface point {gap.max() * 1000:.1f} mm outside the spheres"


def test_primitive_signed_distances():
    w = CollisionWorld(
        [
            Sphere((0, 0, 0), 0.1),
            Capsule((1, 0, 0), (1, 0, 1), 0.05),
            Box((0, 2, 0), (0.1, 0.2, 0.3), (0.7071068, 0, 0, 0.7071068)),
        ]
    )
    p = torch.tensor([[0.3, 0, 0], [1.2, 0, 0.5], [1.0, 0, 1.1], [0, 2, 0], [0.0, 2.0, 0.5], [0.25, 2.0, 0.0]])
    d = w.signed_distance_all(p)
    assert d[0, 0].item() == pytest.approx(0.2, abs=1e-6)
    assert d[1, 1].item() == pytest.approx(0.15, abs=1e-6)
    assert d[2, 1].item() == pytest.approx(0.05, abs=1e-6)
    assert d[3, 2].item() == pytest.approx(-0.1, abs=1e-6)  # inside: distance to the nearest face
    assert d[4, 2].item() == pytest.approx(0.2, abs=1e-6)
    assert d[5, 2].item() == pytest.approx(0.05, abs=1e-6)  # box turned 90 deg about z: x half is 0.2
    assert w.names == ["sphere", "capsule", "box"]
    assert CollisionWorld().signed_distance(p).isinf().all()


def test_known_free_and_colliding_configurations(kin):
    rest = kin.rest_qpos
    free = CollisionChecker(kin)
    assert not free.in_collision(rest)
    tcp = kin.tcp_pose(rest)[:3, 3].tolist()
    blocked = CollisionChecker(kin, CollisionWorld([Box(tcp, (0.02, 0.02, 0.02), name="block")]))
    assert blocked.in_collision(rest)
    far = CollisionChecker(kin, CollisionWorld([Box((tcp[0] + 0.5, tcp[1], tcp[2]), (0.02, 0.02, 0.02))]))
    assert not far.in_collision(rest)
    # elbow folded onto the base: a self-collision the sphere model must see
    folded = torch.tensor(
        [0.0, 1.7, 0.0, -3.0, 0.0, 3.7, 0.0]
    )  # shoulder down, elbow fully folded: hand on the upper arm
    assert free.spheres.self_clearance(free.spheres.world_centers(kin.forward(folded).link_poses)) < 0
    assert free.in_collision(folded)
    no_self = CollisionChecker(kin, config=CollisionConfig(self_collision=False))
    assert not no_self.in_collision(folded)
    # outside the joint limits counts as colliding
    assert free.in_collision(kin.upper + 0.1)


def test_edge_through_obstacle_is_rejected(kin):
    q0 = kin.rest_qpos.clone()
    q1 = q0.clone()
    q1[0] = 1.2
    mid = q0.clone()
    mid[0] = 0.6
    p = kin.tcp_pose(mid)[:3, 3].tolist()
    cc = CollisionChecker(kin, CollisionWorld([Sphere(p, 0.03, "ball")]))
    assert not cc.in_collision(torch.stack([q0, q1])).any()
    assert not cc.edges_free(q0[None], q1[None]).item()
    assert not cc.path_free(torch.stack([q0, q1]))


def test_ignored_obstacles_and_links(kin):
    rest = kin.rest_qpos
    tcp = kin.tcp_pose(rest)[:3, 3].tolist()
    # the TCP lies between the open fingers: an object held there does not collide with the hand...
    assert not CollisionChecker(kin, CollisionWorld([Sphere(tcp, 0.01, "held_object")])).in_collision(rest)
    hand = kin.forward(rest).link_poses[LINK_NAMES.index("panda_hand"), :3, 3].tolist()
    w = CollisionWorld([Sphere(hand, 0.01, "held_object")])  # ...one inside the hand does
    assert CollisionChecker(kin, w).in_collision(rest)
    assert not CollisionChecker(kin, w, config=CollisionConfig(ignore_obstacles=("held_object",))).in_collision(rest)
    with pytest.raises(ValueError):
        CollisionChecker(kin, w, config=CollisionConfig(ignore_world_links=("nope",)))


def test_other_arm_obstacles_enclose_its_spheres(kin):
    rs = RobotSpheres()
    q = kin.rest_qpos
    coarse = CollisionWorld(rs.as_obstacles(kin, q, coarse=True))
    assert len(coarse) == len(rs.link_index.unique())
    c = rs.world_centers(kin.forward(q).link_poses)
    # each sphere centre is at least its radius inside the capsule of its link
    d = coarse.signed_distance(c)
    assert (d <= -rs.radii + 1e-5).all()


def test_corrupt_or_missing_sphere_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError):
        RobotSpheres(str(bad))
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({"links": {"panda_link1": {"centers": [[0, 0, 0]], "radii": [-1]}}}))
    with pytest.raises(ValueError):
        RobotSpheres(str(wrong))
    with pytest.raises(FileNotFoundError):
        RobotSpheres(str(tmp_path / "missing.json"))


def test_primitive_validation():
    with pytest.raises(ValueError):
        CollisionWorld([Sphere((0, 0, float("nan")), 0.1)])
    with pytest.raises(ValueError):
        CollisionWorld([Box((0, 0, 0), (-0.1, 0.1, 0.1))])
    with pytest.raises(TypeError):
        CollisionWorld(["box"])


@pytest.mark.sim
def test_sim_contacts_agree_with_sphere_model():
    gym = pytest.importorskip("gymnasium")
    import mani_skill.envs  # noqa: F401

    env = gym.make("PickCube-v1", num_envs=1, obs_mode="state", control_mode="pd_joint_pos")
    try:
        env.reset(seed=0)
        u = env.unwrapped
        robot = u.agent.robot
        kin = PandaKinematics(robot.pose.raw_pose[0])
        q_rest = robot.get_qpos()[0, :7].clone()
        # Push the hand down through the table top (z = 0 in PickCube): shoulder and elbow forward.
        q_down = q_rest.clone()
        q_down[1] += 0.9
        path = torch.stack([q_rest + (q_down - q_rest) * t for t in torch.linspace(0, 1, 10)])
        q_before = robot.get_qpos().clone()
        res = C.verify_path_in_sim(env, 0, path, ignore_bodies=("cube",))
        assert not res.ok and res.first_contact_index is not None and res.first_contact_index > 0
        assert any("table" in other for _, other, _ in res.contacts)
        # state restored
        assert torch.allclose(robot.get_qpos(), q_before)
        assert C.verify_path_in_sim(env, 0, q_rest[None], ignore_bodies=("cube",)).ok
        # the (conservative) sphere model also sees the first contacting state
        table = CollisionWorld([Box((-0.12 + 1.209 / 2, 0, -0.5), (1.209 / 2, 2.418 / 2, 0.5), name="table")])
        cc = CollisionChecker(kin, table, config=CollisionConfig(margin=0.0))
        assert cc.in_collision(path[res.first_contact_index])
        assert not cc.in_collision(q_rest)
    finally:
        env.close()
