"""Articulated capsule-chain ropes and cables, and their centrelines.

SAPIEN articulations have no spherical joints, so a rope is a chain of capsule links joined by single-DoF
revolute joints whose bend axes alternate between the link's local z ("in-plane" when the rope lies on
the table) and local y ("out-of-plane"). Two consecutive joints act as a universal joint; twist about
the rope axis is not modelled (it does not matter for topology or for grasping a round capsule).

Each link is a capsule along its local +x axis centred on the link frame, so the chain's centreline is
the sequence of joint positions plus both ends: ``num_links + 1`` points, root end first. The centreline
is read from the simulated link poses every step (batched over envs), which is what the topology code
consumes; :func:`chain_centreline` computes the same points from a root pose and joint angles without
the simulator, for constructing initial states and for tests.

Stability (checked in ``tests/test_rope.py``): 24-28 links at ``sim_freq=200`` hold a Panda grasp
through lift and drag; at 100 Hz longer chains go NaN. Never teleport the root (``set_root_pose``)
during an episode: the articulation solver then fights the grasp. Joint damping and a little joint
friction remove the high-frequency wobble of light links.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import sapien
import torch
from mani_skill.utils.structs import Articulation, Pose
from mani_skill.utils.structs.types import GPUMemoryConfig, SimConfig

if TYPE_CHECKING:
    from mani_skill.envs.scene import ManiSkillScene

MAX_LINKS = 64  # PhysX articulations support at most 64 links.

# Joint frames: a SAPIEN revolute joint turns about the x axis of its frame. These rotations map that
# x axis onto the link's z axis (in-plane bend) and y axis (out-of-plane bend).
_Q_AXIS_Z = np.array([np.sqrt(0.5), 0.0, -np.sqrt(0.5), 0.0])  # rot_y(-90deg): x -> z
_Q_AXIS_Y = np.array([np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)])  # rot_z(+90deg): x -> y


@dataclass
class RopeConfig:
    """Geometry and physics of a capsule-chain rope (SI units: m, kg/m^3, N*m/rad, N*m*s/rad)."""

    num_links: int = 26
    link_length: float = 0.035
    """Centre-to-centre distance of consecutive links (= joint spacing); total length is
    ``num_links * link_length``."""
    radius: float = 0.011
    density: float = 600.0
    joint_limit: float = 1.2
    """Bend limit of every joint, rad, symmetric."""
    joint_damping: float = 0.02
    joint_friction: float = 0.002
    joint_stiffness: float = 0.0
    """Elastic bending stiffness towards the straight shape (0 = limp rope; > 0 for a stiffer cable)."""
    static_friction: float = 1.2
    dynamic_friction: float = 1.0
    restitution: float = 0.0
    self_collision: bool = False
    """Collisions between non-adjacent links. Off by default: it costs contacts and stability, and the
    tasks never need the rope to knot on itself."""
    color: Sequence[float] = field(default_factory=lambda: (0.85, 0.45, 0.1, 1.0))
    tip_color: Sequence[float] | None = None
    """Colour of the last link (the tip), so the tip is visible in images; None = same as ``color``."""

    def __post_init__(self):
        if not 2 <= self.num_links <= MAX_LINKS:
            raise ValueError(f"num_links must be in [2, {MAX_LINKS}], got {self.num_links}")
        if self.link_length <= 0 or self.radius <= 0:
            raise ValueError(f"link_length and radius must be > 0, got {self.link_length}, {self.radius}")
        if self.radius * 2 > self.link_length * 1.5:
            raise ValueError("radius too large for link_length: neighbouring capsules would overlap heavily")
        if self.joint_limit <= 0 or self.joint_limit > np.pi:
            raise ValueError(f"joint_limit must be in (0, pi], got {self.joint_limit}")

    @property
    def length(self) -> float:
        return self.num_links * self.link_length

    @property
    def num_joints(self) -> int:
        return self.num_links - 1

    def joint_axes(self) -> list[str]:
        """Bend axis of each joint in link coordinates: joint j (between links j and j+1) is 'z' for even j."""
        return ["z" if j % 2 == 0 else "y" for j in range(self.num_joints)]


class Rope:
    """A built rope: the ManiSkill articulation plus batched centreline helpers.

    ``centreline()`` is ``[B, num_links + 1, 3]`` (root end first, tip end last) in world frame.
    """

    def __init__(self, articulation: Articulation, config: RopeConfig, fixed_root: bool):
        self.articulation = articulation
        self.config = config
        self.fixed_root = fixed_root
        self.scene = articulation.scene
        self._links = articulation.links
        if len(self._links) != config.num_links:
            raise RuntimeError(f"built {len(self._links)} links, expected {config.num_links}")
        self._gpu_index: torch.Tensor | None = None

    # -- state ---------------------------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return self.articulation.device

    @property
    def num_links(self) -> int:
        return self.config.num_links

    def link_poses(self) -> torch.Tensor:
        """Raw link poses ``[B, num_links, 7]`` (xyz + wxyz) in world frame, one gather on the GPU."""
        if self.scene.gpu_sim_enabled:
            if self._gpu_index is None:
                self._gpu_index = torch.stack([l._body_data_index for l in self._links], dim=1)
            raw = self.scene.px.cuda_rigid_body_data.torch()[self._gpu_index, :7]
            if self.scene.parallel_in_single_scene:
                raw = raw.clone()
                raw[..., :3] -= self.scene.scene_offsets[self.articulation._scene_idxs][:, None]
            return raw
        per_env = list(zip(*[l._objs for l in self._links]))
        out = np.empty((len(per_env), len(self._links), 7), dtype=np.float32)
        for e, objs in enumerate(per_env):  # CPU sim: one env per process, ~2 us a link
            for k, o in enumerate(objs):
                pose = o.entity_pose
                out[e, k, :3], out[e, k, 3:] = pose.p, pose.q
        return torch.from_numpy(out).to(self.device)

    def centreline(self, link_poses: torch.Tensor | None = None) -> torch.Tensor:
        """World centreline ``[B, num_links + 1, 3]`` from the link poses: both ends and every joint.

        Pass ``link_poses`` (from :meth:`link_poses`) to reuse one read of the simulator in a step.
        """
        poses = self.link_poses() if link_poses is None else link_poses
        return centreline_from_link_poses(poses, self.config.link_length)

    def tip(self, link_poses: torch.Tensor | None = None) -> torch.Tensor:
        """Free-end position ``[B, 3]`` (end of the last link)."""
        poses = (self.link_poses() if link_poses is None else link_poses)[:, -1]
        return poses[:, :3] + 0.5 * self.config.link_length * _quat_x_axis(poses[:, 3:])

    def link_directions(self, link_poses: torch.Tensor | None = None) -> torch.Tensor:
        """Unit capsule axes ``[B, num_links, 3]`` (root -> tip direction of each link)."""
        poses = self.link_poses() if link_poses is None else link_poses
        return _quat_x_axis(poses[..., 3:])

    def link_positions(self) -> torch.Tensor:
        """Link centres ``[B, num_links, 3]`` (grasp points)."""
        return self.link_poses()[..., :3]

    def is_finite(self, link_poses: torch.Tensor | None = None) -> torch.Tensor:
        """``[B]`` bool: every link pose and joint state is finite (a blown-up chain shows NaN/inf)."""
        poses = self.link_poses() if link_poses is None else link_poses
        ok = torch.isfinite(poses).flatten(1).all(1)
        qpos, qvel = self.articulation.get_qpos(), self.articulation.get_qvel()
        ok = ok & torch.isfinite(qpos).all(1).to(ok.device) & torch.isfinite(qvel).all(1).to(ok.device)
        return ok

    def set_configuration(self, root_pose: Pose, qpos: torch.Tensor):
        """Place the rope at rest: root link pose ``[b, 7]`` and joint angles ``[b, num_joints]``.

        Only for episode resets (see the module docstring). ``root_pose`` is the pose of link 0's frame
        (capsule centre, capsule along +x). A fixed-root cable keeps its root where it was built unless
        ``root_pose`` moves it here, at reset time.
        """
        if qpos.shape[-1] != self.config.num_joints:
            raise ValueError(f"qpos has {qpos.shape[-1]} joints, rope has {self.config.num_joints}")
        if not torch.isfinite(qpos).all() or not torch.isfinite(root_pose.raw_pose).all():
            raise ValueError("rope configuration contains NaN/inf")
        art = self.articulation
        art.set_root_pose(root_pose)
        art.set_qpos(qpos)
        art.set_qvel(torch.zeros_like(qpos))
        if not self.fixed_root:
            zeros = torch.zeros((qpos.shape[0], 3), device=qpos.device)
            art.set_root_linear_velocity(zeros)
            art.set_root_angular_velocity(zeros)

    def set_rest_shape(self, qpos: torch.Tensor) -> None:
        """Drive targets ``[b, num_joints]`` the joint stiffness pulls towards (a cable's memory of its shape)."""
        art = self.articulation
        if self.scene.gpu_sim_enabled:
            idx = torch.arange(self.config.num_joints, device=self.device)
            art.set_joint_drive_targets(qpos, joint_indices=idx)
        else:
            art.set_joint_drive_targets(qpos, joints=art.active_joints)


def build_rope(
    scene: ManiSkillScene,
    config: RopeConfig,
    name: str,
    initial_pose: sapien.Pose | None = None,
    fix_root_link: bool = False,
    scene_idxs: Sequence[int] | None = None,
) -> Rope:
    """Build the capsule chain in every env (or ``scene_idxs``) and return a :class:`Rope`.

    ``fix_root_link=True`` anchors link 0 in the world (Cable Threading's cable); the pose it is anchored at
    can still be changed at reset with :meth:`Rope.set_configuration`.
    """
    c = config
    builder = scene.create_articulation_builder()
    builder.disable_self_collisions = not c.self_collision
    material = sapien.pysapien.physx.PhysxMaterial(c.static_friction, c.dynamic_friction, c.restitution)
    half = c.link_length / 2
    # Cylinder half-length: neighbouring capsules overlap by one radius around each joint, so the rope
    # has no gaps at bends (a finger cannot slip between links). Adjacent links never collide in PhysX.
    cyl_half = max(half - c.radius * 0.5, 1e-4)
    render_mat = sapien.render.RenderMaterial(base_color=list(c.color), roughness=0.6)
    tip_mat = sapien.render.RenderMaterial(base_color=list(c.tip_color or c.color), roughness=0.6)
    axes = c.joint_axes()
    parent = None
    for i in range(c.num_links):
        lb = builder.create_link_builder(parent)
        lb.set_name(f"link_{i}")
        lb.add_capsule_collision(radius=c.radius, half_length=cyl_half, material=material, density=c.density)
        lb.add_capsule_visual(
            radius=c.radius, half_length=cyl_half, material=tip_mat if i == c.num_links - 1 else render_mat
        )
        if parent is not None:
            q_axis = _Q_AXIS_Z if axes[i - 1] == "z" else _Q_AXIS_Y
            lb.set_joint_name(f"joint_{i - 1}")
            lb.set_joint_properties(
                "revolute",
                limits=[[-c.joint_limit, c.joint_limit]],
                pose_in_parent=sapien.Pose(p=[half, 0, 0], q=q_axis),
                pose_in_child=sapien.Pose(p=[-half, 0, 0], q=q_axis),
                friction=c.joint_friction,
                damping=c.joint_damping,
            )
        parent = lb
    builder.set_initial_pose(initial_pose if initial_pose is not None else sapien.Pose(p=[0, 0, 0.5]))
    if scene_idxs is not None:
        builder.set_scene_idxs(scene_idxs)
    art = builder.build(name=name, fix_root_link=fix_root_link)
    for joint in art.active_joints:
        joint.set_drive_properties(stiffness=c.joint_stiffness, damping=c.joint_damping)
        joint.set_friction(c.joint_friction)
    return Rope(art, c, fixed_root=fix_root_link)


# -- simulator-free geometry ----------------------------------------------------------------------------
def _quat_x_axis(q: torch.Tensor) -> torch.Tensor:
    """First column of the rotation matrix of wxyz quaternions ``[..., 4]`` -> ``[..., 3]``."""
    w, x, y, z = q.unbind(-1)
    return torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], dim=-1)


def centreline_from_link_poses(link_poses: torch.Tensor, link_length: float) -> torch.Tensor:
    """``[B, N, 7]`` link poses -> ``[B, N + 1, 3]`` centreline (start of link 0, joints, end of link N-1).

    Joint j is taken as the midpoint of link j's end and link j+1's start, which averages away the small
    joint-drift of the articulation solver.
    """
    if link_poses.ndim != 3 or link_poses.shape[-1] != 7:
        raise ValueError(f"link_poses must be [B, N, 7], got {tuple(link_poses.shape)}")
    p = link_poses[..., :3]
    ax = _quat_x_axis(link_poses[..., 3:]) * (0.5 * link_length)
    starts, ends = p - ax, p + ax
    joints = 0.5 * (ends[:, :-1] + starts[:, 1:])
    return torch.cat([starts[:, :1], joints, ends[:, -1:]], dim=1)


def _axis_angle_matrix(axis: str, angle: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    o, z = torch.ones_like(angle), torch.zeros_like(angle)
    if axis == "z":
        rows = [c, -s, z, s, c, z, z, z, o]
    else:  # y
        rows = [c, z, s, z, o, z, -s, z, c]
    return torch.stack(rows, dim=-1).reshape(*angle.shape, 3, 3)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """wxyz quaternions ``[..., 4]`` -> rotation matrices ``[..., 3, 3]``."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    m = torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return m.reshape(*q.shape[:-1], 3, 3)


def chain_centreline(root_pose: torch.Tensor, qpos: torch.Tensor, config: RopeConfig) -> torch.Tensor:
    """Forward kinematics of the chain: root pose ``[B, 7]`` + joint angles ``[B, J]`` -> ``[B, N+1, 3]``."""
    if qpos.shape[-1] != config.num_joints:
        raise ValueError(f"qpos has {qpos.shape[-1]} joints, rope has {config.num_joints}")
    rot = quat_to_matrix(root_pose[:, 3:])
    half = 0.5 * config.link_length
    centre = root_pose[:, :3]
    pts = [centre - half * rot[..., 0]]
    for j, axis in enumerate(config.joint_axes()):
        joint = centre + half * rot[..., 0]
        pts.append(joint)
        rot = rot @ _axis_angle_matrix(axis, qpos[:, j])
        centre = joint + half * rot[..., 0]
    pts.append(centre + half * rot[..., 0])
    return torch.stack(pts, dim=1)


def planar_qpos(bends: torch.Tensor, config: RopeConfig) -> torch.Tensor:
    """Joint angles for a rope lying flat: ``bends [B, J_z]`` go to the in-plane (z) joints, 0 elsewhere.

    ``J_z = ceil(num_joints / 2)``; values are clipped to the joint limit.
    """
    jz = (config.num_joints + 1) // 2
    if bends.shape[-1] != jz:
        raise ValueError(f"bends must have {jz} entries (in-plane joints), got {bends.shape[-1]}")
    q = torch.zeros((*bends.shape[:-1], config.num_joints), dtype=bends.dtype, device=bends.device)
    q[..., 0::2] = bends.clamp(-config.joint_limit, config.joint_limit)
    return q


def smooth_random_bends(
    n: int,
    config: RopeConfig,
    max_total_turn: float,
    generator: torch.Generator | None = None,
    device=None,
) -> torch.Tensor:
    """Random smooth in-plane bends ``[n, J_z]`` whose summed absolute turn is at most ``max_total_turn`` rad.

    A low-frequency curvature profile (two random sine modes) gives gentle S- and C-shapes like a rope
    dropped on a table, rather than a random-walk zig-zag.
    """
    jz = (config.num_joints + 1) // 2
    s = torch.linspace(0, 1, jz, device=device)
    kw = dict(generator=generator, device=device)
    a = torch.rand((n, 2), **kw) * 2 - 1
    phase = torch.rand((n, 2), **kw) * 2 * np.pi
    curv = a[:, :1] * torch.sin(np.pi * s + phase[:, :1]) + 0.5 * a[:, 1:] * torch.sin(2 * np.pi * s + phase[:, 1:])
    total = curv.abs().sum(-1, keepdim=True).clamp_min(1e-6)
    scale = torch.rand((n, 1), **kw) * max_total_turn
    return curv / total * scale


# ---------------------------------------------------------------------------------------------------------
# Pieces the rope tasks share.


def rope_sim_config() -> SimConfig:
    """Sim settings of a task with a held rope: 200 Hz (a 24-28 link chain held through lift and drag is
    stable there, not at 100 Hz; see the module docstring) and GPU contact buffers sized for long chains."""
    return SimConfig(
        sim_freq=200,
        control_freq=20,
        gpu_memory_config=GPUMemoryConfig(
            found_lost_pairs_capacity=2**25, max_rigid_patch_count=2**19, max_rigid_contact_count=2**21
        ),
    )


def take_eval_link_poses(env, rope: Rope) -> torch.Tensor:
    """The rope's link poses for ``env._evaluate_task``: the read its ``_hv_loops`` stored in
    ``env._eval_link_poses`` during this ``evaluate()`` (one link-pose read per evaluate), else a fresh read.
    The stored read is cleared, so a later evaluate never sees stale poses."""
    poses = getattr(env, "_eval_link_poses", None)
    if poses is None:
        poses = rope.link_poses()
    env._eval_link_poses = None
    return poses
