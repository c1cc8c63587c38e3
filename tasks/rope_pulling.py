"""TopoRopePulling-v1: pull a rope whose tip lies beyond reach into a goal region, alternating arms."""

from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from .rope import (
    Rope,
    RopeConfig,
    build_rope,
    planar_qpos,
    rope_sim_config,
    smooth_random_bends,
    take_eval_link_poses,
)
from .scene import TopoBimanualEnv

__all__ = ["TopoRopePullingEnv", "far_obstacle_loop", "top_down_rot"]


def top_down_rot(heading: torch.Tensor, forward: torch.Tensor | None = None) -> torch.Tensor:
    """TCP rotations ``[B, 3, 3]`` pointing down with the fingers closing across a horizontal ``heading [B, 3]``.

    Of the two yaw solutions the one whose TCP x axis points along ``forward`` (default +x world; pass the
    direction from the arm's base to the target) is chosen, which keeps the wrist near the Panda's ready
    pose instead of asking for a half-turn.
    """
    h = heading.clone()
    h[..., 2] = 0
    h = h / h.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    if forward is None:
        forward = torch.zeros_like(h)
        forward[..., 0] = 1.0
    flip = (h * forward).sum(-1, keepdim=True) > 0
    h = torch.where(flip, -h, h)  # x_tcp = -h must point along `forward`
    z = torch.zeros_like(h)
    z[..., 2] = -1.0
    y = torch.stack([-h[..., 1], h[..., 0], torch.zeros_like(h[..., 0])], -1)
    x = torch.cross(y, z, dim=-1)
    return torch.stack([x, y, z], dim=-1)


def set_arm_top_down(
    env: TopoBimanualEnv,
    agent_index: int,
    env_idx: torch.Tensor,
    pos: torch.Tensor,
    rot: torch.Tensor,
    exact: bool = False,
) -> torch.Tensor:
    """Place an arm's TCP at ``pos [b, 3]`` with rotation ``rot [b, 3, 3]`` (world) through the base IK.

    The base class adds ``robot_init_qpos_noise`` to the IK solution (robot-configuration randomization);
    ``exact=True`` skips that noise, for an arm that must start *on* an object (a grasp), where a 1 cm
    error drops it. Returns the IK position error ``[b]``.
    """
    if not exact:
        return env._set_arm_tcp(agent_index, env_idx, pos, rot)
    noise = env.robot_init_qpos_noise
    env.robot_init_qpos_noise = 0.0
    try:
        return env._set_arm_tcp(agent_index, env_idx, pos, rot)
    finally:
        env.robot_init_qpos_noise = noise


def far_obstacle_loop(batch: int, device, depth: float = -5.0) -> torch.Tensor:
    """A small square ``[B, 4, 3]`` far below the floor: a loop nothing in the scene can link with."""
    sq = torch.tensor(
        [[-0.05, -0.05, depth], [0.05, -0.05, depth], [0.05, 0.05, depth], [-0.05, 0.05, depth]], device=device
    )
    return sq[None].expand(batch, 4, 3)


@register_env("TopoRopePulling-v1", max_episode_steps=500)
class TopoRopePullingEnv(TopoBimanualEnv):
    """
    **Task Description:**
    A free rope (a chain of capsules) lies on the table, running away from the robots; its tip (the
    darker last link) lies beyond the reach of both arms. The arms alternate grasping the rope and
    pulling it towards themselves until the tip lies in the purple goal disc. No signature change is
    involved: the virtual loop is the rope centreline closed by a straight edge from tip to root, and the
    obstacle loop ``O`` is a small square far below the floor, so ``h^v = h* = 0`` always (the loop pair
    exists so the task shares the h^v bookkeeping of the others at negligible cost).

    **Randomizations:**
    - rope configuration: root position and heading on the table, smooth random in-plane bends;
    - goal disc centre within ``goal_x_range`` x ``goal_y_range`` in front of the robots;
    - robot configuration: each TCP starts at a random point above the table, gripper pointing down.

    **Success Conditions:**
    - the rope tip is within ``goal_radius`` of the goal centre (horizontally) and below ``goal_height``,
      and the rope state is finite.
    """

    h_star = 0
    task_name = "rope_pulling"
    instruction = "pull the rope with alternating arms until its tip reaches the purple goal region"

    table_center_x = 0.4  # the table reaches x = 1.05 so the far rope tip lies on it
    rope_config = RopeConfig(num_links=24, link_length=0.035, radius=0.011, tip_color=(0.35, 0.1, 0.05, 1.0))
    root_x_range = (0.10, 0.15)
    root_y_range = (-0.06, 0.06)
    heading_range = (-0.12, 0.12)
    max_total_turn = 0.5
    goal_x_range = (0.22, 0.32)
    goal_y_range = (-0.16, 0.16)
    goal_radius = 0.08
    goal_height = 0.06
    tcp_x_range = (0.22, 0.34)
    tcp_y_offset = (-0.06, 0.04)  # towards the middle is negative for the left arm (mirrored for the right)
    tcp_z_range = (0.14, 0.24)
    goal_rgba = (0.55, 0.2, 0.75, 1.0)

    @property
    def _default_sim_config(self):
        # 200 Hz: a 24-link chain held through lift and drag is stable here, not at 100 Hz.
        return rope_sim_config()

    # ------------------------------------------------------------------ loading
    def _load_task(self, options: dict):
        c = self.rope_config
        self.rope: Rope = build_rope(self.scene, c, "rope", sapien.Pose(p=[0.3, 0, c.radius + 0.002]))
        self.register_dr_materials(rope_materials(self.rope))
        b = self.scene.create_actor_builder()
        mat = sapien.render.RenderMaterial(base_color=list(self.goal_rgba))
        # SAPIEN cylinders run along x; rotate the axis to z for a flat disc.
        b.add_cylinder_visual(
            sapien.Pose(q=[np.sqrt(0.5), 0, np.sqrt(0.5), 0]), radius=self.goal_radius, half_length=0.001, material=mat
        )
        b.initial_pose = sapien.Pose(p=[0.27, 0, 0.001])
        self.goal_site = b.build_kinematic(name="goal_region")
        self.register_dr_actor(self.goal_site, self.goal_rgba)

    # ------------------------------------------------------------------ episode init
    def _initialize_task(self, env_idx: torch.Tensor, options: dict):
        b, dev, c = len(env_idx), self.device, self.rope_config
        u = lambda r: r[0] + torch.rand(b, device=dev) * (r[1] - r[0])
        yaw = u(self.heading_range)
        root = torch.zeros((b, 7), device=dev)
        root[:, 0], root[:, 1], root[:, 2] = u(self.root_x_range), u(self.root_y_range), c.radius + 0.002
        # link 0's frame is its centre: shift by half a link along the heading so the rope *end* is at root xy
        root[:, 0] += 0.5 * c.link_length * torch.cos(yaw)
        root[:, 1] += 0.5 * c.link_length * torch.sin(yaw)
        root[:, 3], root[:, 6] = torch.cos(yaw / 2), torch.sin(yaw / 2)
        bends = smooth_random_bends(b, c, self.max_total_turn, device=dev)
        self.rope.set_configuration(Pose.create(root), planar_qpos(bends, c))

        goal = torch.stack([u(self.goal_x_range), u(self.goal_y_range), torch.full((b,), 0.001, device=dev)], -1)
        # setters take one row per env being reset (ManiSkill masks the rest on the GPU)
        self.goal_site.set_pose(Pose.create_from_pq(goal))

        for a, sign in enumerate((1.0, -1.0)):
            tgt = torch.stack(
                [u(self.tcp_x_range), sign * (self.robot_base_y + u(self.tcp_y_offset)), u(self.tcp_z_range)], -1
            )
            heading = torch.zeros((b, 3), device=dev)
            heading[:, 1] = 1.0  # fingers close along x at the start: the ready pose's wrist yaw
            set_arm_top_down(self, a, env_idx, tgt, top_down_rot(heading))

    @property
    def goal_pos(self) -> torch.Tensor:
        """Goal centre ``[B, 3]``, read from the goal marker's pose so restored env states carry it."""
        return self.goal_site.pose.p

    # ------------------------------------------------------------------ topology / evaluation
    def _hv_loops(self):
        # One read of the link poses per evaluate(): _evaluate_task reuses it.
        self._eval_link_poses = self.rope.link_poses()
        loop = self.rope.centreline(self._eval_link_poses)  # closed by the straight edge tip -> root
        far = getattr(self, "_far_loop", None)  # a constant: built once per batch size / device / dtype
        if far is None or far.shape[0] != loop.shape[0] or far.device != loop.device or far.dtype != loop.dtype:
            far = self._far_loop = far_obstacle_loop(loop.shape[0], loop.device).to(loop.dtype)
        return loop, far

    def tip_to_goal(self) -> torch.Tensor:
        """Horizontal distance ``[B]`` of the rope tip from the goal centre."""
        return torch.linalg.norm(self.rope.tip()[:, :2] - self.goal_pos[:, :2], dim=-1)

    def _evaluate_task(self, hv):
        poses = take_eval_link_poses(self, self.rope)
        tip = self.rope.tip(poses)
        d = torch.linalg.norm(tip[:, :2] - self.goal_pos[:, :2], dim=-1)
        finite = self.rope.is_finite(poses)
        in_goal = (d < self.goal_radius) & (tip[:, 2] < self.goal_height) & finite
        return dict(success=in_goal & (hv.hv == self.h_star), tip_in_goal=in_goal, tip_to_goal=d, rope_finite=finite)

    def compute_dense_reward(self, obs, action, info):
        """Tip-to-goal shaping in [0, 1], plus approach of the nearer gripper to the tip; success = 2."""
        tip = self.rope.tip()
        reach = torch.linalg.norm(self.ee_poses()[..., :3] - tip[:, None], dim=-1).min(-1).values
        r = (1 - torch.tanh(4 * info["tip_to_goal"])) + 0.25 * (1 - torch.tanh(5 * reach))
        return torch.where(info["success"], torch.full_like(r, 2.0), r)

    def compute_normalized_dense_reward(self, obs, action, info):
        return self.compute_dense_reward(obs, action, info) / 2.0

    def _get_obs_extra(self, info: dict):
        obs = super()._get_obs_extra(info)
        if "state" in self.obs_mode:
            obs.update(rope_centreline=self.rope.centreline().flatten(1), goal_pos=self.goal_pos)
        return obs


def rope_materials(rope: Rope) -> list[list]:
    """Per env, the render materials of a rope's links, for :meth:`TopoBimanualEnv.register_dr_materials`.

    Articulation links are not actors, so the rope is registered by its materials. The rope is built by one
    builder for all envs, so on the GPU sim its envs share these materials (one look per episode batch).
    """
    links = rope.articulation.links
    n = max(len(link._objs) for link in links)
    per_env = []
    for e in range(n):
        mats = []
        for link in links:
            comp = link._objs[e if len(link._objs) > 1 else 0].entity.find_component_by_type(
                sapien.render.RenderBodyComponent
            )
            mats += [] if comp is None else [s.material for s in comp.render_shapes]
        per_env.append(mats)
    return per_env
