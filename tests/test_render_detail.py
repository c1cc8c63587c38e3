"""The CPU render path (tasks/render_detail.py): low-poly Panda visual meshes, same layout, same physics."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import topovla_ms.tasks  # noqa: F401  (registers the envs)
from topovla_ms.tasks import render_detail as rd


def _visual_dir():
    return rd._maniskill_panda_dir() / "franka_description" / "meshes" / "visual"


def _load(path):
    import trimesh

    return trimesh.load(path, force="scene", process=False)


def _surface_points(scene, n: int, seed: int = 0) -> np.ndarray:
    import trimesh

    mesh = scene.to_geometry() if hasattr(scene, "to_geometry") else scene.dump(concatenate=True)
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts)


@pytest.mark.parametrize("name", ["link0.glb", "link6.glb", "hand.glb", "finger.glb"])
def test_low_poly_meshes_keep_surface_frames_and_materials(name):
    """Each shipped mesh has far fewer faces, the same parts, node transforms and colours, and lies on the
    full mesh's surface both ways (a soup decimated without welding turns into scattered points: the
    full surface would then be far from it)."""
    from scipy.spatial import cKDTree

    full, low = _load(_visual_dir() / name), _load(rd.LOW_POLY_DIR / name)
    assert set(low.geometry) == set(full.geometry)
    for node in full.graph.nodes_geometry:
        np.testing.assert_allclose(low.graph[node][0], full.graph[node][0], atol=1e-7)
        assert low.graph[node][1] == full.graph[node][1]
    for g, mesh in full.geometry.items():
        np.testing.assert_array_equal(
            low.geometry[g].visual.material.baseColorFactor, mesh.visual.material.baseColorFactor
        )
    n_full = sum(len(m.faces) for m in full.geometry.values())
    n_low = sum(len(m.faces) for m in low.geometry.values())
    assert n_low <= 0.2 * n_full or n_full < 1000, (n_low, n_full)
    np.testing.assert_allclose(low.bounds, full.bounds, atol=2e-3)
    p_full, p_low = _surface_points(full, 4000), _surface_points(low, 4000, seed=1)
    d_low_to_full = cKDTree(_surface_points(full, 40000, seed=2)).query(p_low)[0]
    d_full_to_low = cKDTree(_surface_points(low, 40000, seed=3)).query(p_full)[0]
    # 40k samples leave ~2 mm between neighbours on link0 (the floor of this check); 1 cm ~ a 128 px pixel
    assert np.quantile(d_low_to_full, 0.95) < 3e-3 and np.quantile(d_full_to_low, 0.95) < 3e-3
    assert d_low_to_full.max() < 1.2e-2 and d_full_to_low.max() < 1.2e-2  # no part went missing or astray


def test_low_poly_arm_is_a_small_fraction_of_the_full_one():
    faces = lambda d: sum(
        len(m.faces) for f in sorted(_visual_dir().glob("*.glb")) for m in _load(d / f.name).geometry.values()
    )
    n_full, n_low = faces(_visual_dir()), faces(rd.LOW_POLY_DIR)
    assert n_full > 130000 and n_low < 0.1 * n_full, (n_low, n_full)


def test_builder_reproduces_the_shipped_mesh(tmp_path):
    counts = rd.build_low_poly_panda(tmp_path, files=("link1.glb",))
    before, after = counts["link1.glb"]
    assert before > 10000 and after <= 0.1 * before
    shipped = _load(rd.LOW_POLY_DIR / "link1.glb")
    assert after == sum(len(m.faces) for m in shipped.geometry.values())


def test_resolve_render_detail():
    assert rd.resolve_render_detail("auto", "physx_cpu") == "low"
    assert rd.resolve_render_detail("auto", "physx_cuda") == "full"
    assert rd.resolve_render_detail("full", "physx_cpu") == "full"
    assert rd.resolve_render_detail("low", "physx_cuda") == "low"
    with pytest.raises(ValueError, match="render_detail"):
        rd.resolve_render_detail("medium", "physx_cpu")


def test_low_poly_urdf_only_changes_visual_files():
    import xml.etree.ElementTree as ET

    full = ET.parse(rd._maniskill_panda_dir() / "panda_v2.urdf").getroot()
    low = ET.parse(rd.low_poly_urdf()).getroot()
    strip = lambda root: [(e.tag, {k: v for k, v in e.attrib.items() if k != "filename"}) for e in root.iter()]
    assert strip(full) == strip(low)  # same links, joints, origins, inertia, limits
    for kind in ("visual", "collision"):
        for f, lo in zip(full.iter(kind), low.iter(kind)):
            a, b = f.find("geometry/mesh"), lo.find("geometry/mesh")
            if a is None:
                continue
            path = b.get("filename")
            if kind == "visual":
                assert path.startswith(str(rd.LOW_POLY_DIR))
            else:
                assert path == str(rd._maniskill_panda_dir() / a.get("filename"))


def _make(detail, **kw):
    kw.setdefault("obs_mode", "state")
    return gym.make("TopoBoxPickup-v1", sim_backend="physx_cpu", num_envs=1, render_detail=detail, **kw)


def _robot_faces(u) -> int:
    import sapien

    n = 0
    for a in u.agent.agents:
        for link in a.robot.links:
            comp = link._objs[0].entity.find_component_by_type(sapien.render.RenderBodyComponent)
            for shape in [] if comp is None else comp.render_shapes:
                n += sum(len(p.triangles) for p in shape.parts)
    return n


@pytest.mark.sim
def test_cpu_render_path_loads_and_defaults_on_physx_cpu():
    env = _make("auto")
    try:
        u = env.unwrapped
        assert u.render_detail == "low" and tuple(u.robot_uids) == ("panda", "panda")
        assert all(a.uid == "panda" for a in u.agent.agents)
        low_faces = _robot_faces(u)
    finally:
        env.close()
    env = _make("full")
    try:
        assert env.unwrapped.render_detail == "full"
        full_faces = _robot_faces(env.unwrapped)
    finally:
        env.close()
    assert full_faces > 200000 and low_faces < 0.1 * full_faces, (low_faces, full_faces)
    with pytest.raises(ValueError, match="render_detail"):
        _make("medium")


def _physics(env) -> torch.Tensor:
    d = env.unwrapped.get_state_dict()
    return torch.cat([v.clone() for v in list(d["actors"].values()) + list(d["articulations"].values())], -1)


@pytest.mark.sim
def test_physics_identical_with_and_without_low_poly():
    gen = torch.Generator().manual_seed(0)
    actions = [torch.rand(1, 14, generator=gen) * 2 - 1 for _ in range(25)]
    traj = {}
    for detail in ("full", "low"):
        env = _make(detail)
        try:
            env.reset(seed=5)
            states = [_physics(env)]
            for a in actions:
                env.step(a)
                states.append(_physics(env))
            traj[detail] = torch.stack(states)
        finally:
            env.close()
    assert traj["full"].shape[-1] > 30
    assert not torch.equal(traj["full"][0], traj["full"][-1])  # the arms moved
    assert torch.equal(traj["full"], traj["low"])


def _dilate(mask: np.ndarray, r: int) -> np.ndarray:
    import cv2

    return cv2.dilate(mask.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)).astype(bool)


@pytest.mark.sim
def test_segmentation_masks_match_the_full_meshes():
    """Robot and object masks of the low-poly render lie within 1 px of the full-mesh render's (measured:
    robot IoU 0.993-0.995 on all three tasks, no pixel further than 1 px off)."""
    segs, ids = {}, {}
    for detail in ("full", "low"):
        env = _make(detail, camera_width=128, camera_height=128)
        try:
            env.reset(seed=2)
            u = env.unwrapped
            cam = u.scene.sensors["scene_camera"]
            u.scene.update_render(update_sensors=True, update_human_render_cameras=False)
            cam.capture()
            segs[detail] = cam.get_obs(rgb=False, depth=False, segmentation=True, position=False)["segmentation"][
                0, ..., 0
            ].numpy()
            ids[detail] = dict(
                robot=[o.entity.per_scene_id for a in u.agent.agents for link in a.robot.links for o in link._objs],
                box=[u.box._objs[0].per_scene_id],
                table=[o.per_scene_id for o in u.table._objs],
                ground=[o.per_scene_id for o in u.ground._objs],  # the low path's floor mesh is 30 m, not 100 m
            )
        finally:
            env.close()
    assert ids["full"] == ids["low"]
    for part, pid in ids["full"].items():
        full, low = np.isin(segs["full"], pid), np.isin(segs["low"], pid)
        assert full.sum() > 200, part  # the part is in view
        iou = (full & low).sum() / (full | low).sum()
        assert iou > 0.98, (part, iou)
        assert (low & ~_dilate(full, 1)).sum() == 0 and (full & ~_dilate(low, 1)).sum() == 0, part
