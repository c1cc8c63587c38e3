"""TopoCableThreading-v1: thread an anchored cable's tip through a ring and bring it to a goal."""

from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from .ring import RingConfig, build_ring, ring_axis, ring_centreline
from .rope import (
    Rope,
    RopeConfig,
    build_rope,
    chain_centreline,
    rope_sim_config,
    take_eval_link_poses,
)
from .rope_pulling import rope_materials, set_arm_top_down, top_down_rot
from .scene import TopoBimanualEnv

__all__ = ["TopoCableThreadingEnv", "lift_closure"]


def lift_closure(cable: torch.Tensor, height: float) -> torch.Tensor:
    """Close an anchor->tip centreline ``[B, K, 3]`` through the air: tip up, over, down to the anchor.

    Returns ``[B, K + 2, 3]`` (the last edge, from above the anchor down to the anchor, is implied by the
    polyline being closed). The vertical edges are parallel to a vertical ring's plane and the top edge
    runs above everything, so the closing path never pierces the ring's disc: the linking number counts
    only the cable's own passes through the ring.
    """
    up_tip = cable[:, -1:].clone()
    up_tip[..., 2] = height
    up_anchor = cable[:, :1].clone()
    up_anchor[..., 2] = height
    return torch.cat([cable, up_tip, up_anchor], dim=1)


@register_env("TopoCableThreading-v1", max_episode_steps=200)
class TopoCableThreadingEnv(TopoBimanualEnv):
    """
    **Task Description:**
    A cable is clamped to the table at one end (its root link is fixed) and rises to the right gripper,
    which holds it a few centimetres before its free tip, on the near (-axis) side of a ring standing on
    a post; the left gripper waits open on the far side. The tip must pass through the ring (right arm),
    be grasped on the far side (left arm), released by the right arm, and pulled by the left arm to the
    purple goal. Moving the tip *around* the ring can reach the goal without threading it; that is the
    mismatch the signature detects.

    Loops: ``O`` is the ring centreline, oriented so its right-hand normal is the ring's threading axis.
    ``L_t`` is the cable centreline from the anchor to the tip, closed *through the air*: tip straight up
    to ``closure_height``, across to above the anchor, down to the anchor (:func:`lift_closure`). The
    closing path never crosses the ring's disc (the ring is vertical and everything stays below
    ``closure_height``), so ``h^v`` = the signed number of times the cable itself passes through the
    ring: 0 at the start, 1 once the tip is through towards the goal side, back to 0 if it is pulled back
    out or routed around. The grasping arms are not part of ``L_t``: a straight virtual edge from a gripper
    would make the signature flip when an arm, not the cable, moves through the ring. ``h* = 1``.

    **Randomizations:**
    - ring position (x, y) and yaw of its axis around +y;
    - cable configuration: grasp point (x, y, height) relative to the ring, the tip's offset from the ring
      axis, random in-plane bends of the part lying on the table (hence the anchor position);
    - robot configuration: the right arm reaches the grasp point by IK (wrist yaw follows the cable); the
      left TCP starts at a random point on the far side of the ring.

    **Success Conditions:**
    - ``h^v = 1`` (valid), the cable tip is within ``goal_radius`` of the goal point, the tip is held by a
      closed gripper (not dropped), and the cable state is finite.
    """

    h_star = 1
    task_name = "cable_threading"
    instruction = (
        "thread the cable tip through the ring, hand it over to the left gripper and bring it to the purple goal"
    )

    table_half_size = (0.65, 1.0, 0.025)  # longer in y: the cable's clamp lies far on the right
    cable_config = RopeConfig(
        num_links=36,
        link_length=0.03,
        radius=0.009,
        joint_limit=1.2,
        joint_damping=0.03,
        joint_stiffness=0.02,
        color=(0.1, 0.1, 0.12, 1.0),
        tip_color=(0.85, 0.75, 0.1, 1.0),
    )
    table_links = 20  # links 0..19 lie on the table in a U (the slack); joint 19 (a y joint) lifts the cable
    rise_links = 10  # links 20..29 rise straight; joint 29 (a y joint) levels it at the grasp height
    grasp_link = 31  # held by the right gripper; 4.5 links (0.135 m) of cable protrude beyond it
    tip_stiffness = 1.0
    """Bending stiffness (N m/rad) of the joints beyond the grasp link: the plug end stays straight, so the
    protruding tip points where the gripper points. The rest of the cable is nearly limp."""
    u_turn_joints = (4, 14)
    """In-plane joints [lo, hi) sharing the U-turn of the table part (the cable first runs away from the
    ring, turns, and comes back: ~0.3 m of slack to pull through the ring)."""
    ring_config = RingConfig(radius=0.09, tube_radius=0.008, num_segments=20, center_height=0.2)
    ring_x_range = (0.42, 0.50)
    ring_y_range = (-0.03, 0.03)
    ring_yaw_range = (-0.15, 0.15)
    tip_gap_range = (0.03, 0.06)
    """Distance of the tip before the ring plane along the axis at the start."""
    tip_offset_range = (-0.025, 0.025)
    """Lateral and vertical offset of the grasped cable from the ring axis at the start."""
    left_tcp_ahead = (0.10, 0.16)
    left_tcp_up = (0.05, 0.10)
    goal_ahead = 0.24
    """Goal point: this far past the ring plane along the axis, at ring-centre height."""
    goal_radius = 0.06
    closure_height = 1.5
    held_distance = 0.035
    gripper_closed_qpos = 0.02
    anchor_half_size = (0.03, 0.02, 0.015)
    goal_rgba = (0.55, 0.2, 0.75, 1.0)
    anchor_rgba = (0.3, 0.3, 0.32, 1.0)

    def __init__(self, *args, **kwargs):
        c = self.cable_config
        if not (
            self.table_links % 2 == 0
            and self.rise_links % 2 == 0
            and self.table_links + self.rise_links < self.grasp_link < c.num_links - 1
        ):
            raise ValueError(
                "cable layout: table_links and rise_links must be even (their last joints bend about y) "
                "and the grasp link must lie on the level part, before the tip"
            )
        super().__init__(*args, **kwargs)

    @property
    def _default_sim_config(self):
        return rope_sim_config()

    # ------------------------------------------------------------------ loading
    def _load_task(self, options: dict):
        c = self.cable_config
        self.cable: Rope = build_rope(self.scene, c, "cable", sapien.Pose(p=[0.45, -0.7, c.radius]), fix_root_link=True)
        self.register_dr_materials(rope_materials(self.cable))
        for j in range(self.grasp_link, c.num_joints):
            self.cable.articulation.active_joints[j].set_drive_properties(self.tip_stiffness, c.joint_damping)
        self.ring = build_ring(
            self.scene, self.ring_config, "ring", sapien.Pose(p=[0.46, 0.0, self.ring_config.center_height])
        )
        self.register_dr_actor(self.ring, self.ring_config.color)
        b = self.scene.create_actor_builder()
        b.add_box_visual(
            half_size=list(self.anchor_half_size),
            material=sapien.render.RenderMaterial(base_color=list(self.anchor_rgba)),
        )
        b.initial_pose = sapien.Pose(p=[0.45, -0.7, self.anchor_half_size[2]])
        self.anchor_block = b.build_kinematic(name="cable_clamp")
        g = self.scene.create_actor_builder()
        g.add_sphere_visual(radius=0.025, material=sapien.render.RenderMaterial(base_color=list(self.goal_rgba)))
        g.initial_pose = sapien.Pose(p=[0.46, 0.25, 0.2])
        self.goal_site = g.build_kinematic(name="goal_site")
        self.register_dr_actor(self.goal_site, self.goal_rgba)

    # ------------------------------------------------------------------ episode init
    def _cable_qpos(self, b: int, rise_angle: torch.Tensor, device) -> torch.Tensor:
        """Joint angles: a U-turn with random wiggles on the table part, then lift by ``rise_angle``, level off."""
        c = self.cable_config
        q = torch.zeros((b, c.num_joints), device=device)
        zj = torch.arange(0, self.table_links - 1, 2, device=device)  # in-plane joints of the table part
        lo, hi = self.u_turn_joints
        in_u = (zj >= lo) & (zj < hi)
        # the U turns towards -x seen from the anchor (the cable then lies beyond the ring, away from the arms)
        turn = torch.where(in_u, -np.pi / in_u.sum(), 0.0).to(device)
        s = torch.linspace(0, 1, len(zj), device=device)
        amp = (torch.rand((b, 1), device=device) * 2 - 1) * 0.12
        phase = torch.rand((b, 1), device=device) * 2 * np.pi
        q[:, zj] = turn[None] + amp * torch.sin(2 * np.pi * s[None] + phase)
        q[:, self.table_links - 1] = -rise_angle
        q[:, self.table_links + self.rise_links - 1] = rise_angle
        return q

    def _initialize_task(self, env_idx: torch.Tensor, options: dict):
        b, dev, c, rc = len(env_idx), self.device, self.cable_config, self.ring_config
        u = lambda r: r[0] + torch.rand(b, device=dev) * (r[1] - r[0])
        # ring: axis = local +y turned by yaw about z
        ryaw = u(self.ring_yaw_range)
        centre = torch.stack(
            [u(self.ring_x_range), u(self.ring_y_range), torch.full((b,), rc.center_height, device=dev)], -1
        )
        rq = torch.stack([torch.cos(ryaw / 2), torch.zeros_like(ryaw), torch.zeros_like(ryaw), torch.sin(ryaw / 2)], -1)
        # setters take one row per env being reset (ManiSkill masks the rest on the GPU)
        self.ring.set_pose(Pose.create_from_pq(centre, rq))
        axis = ring_axis(torch.cat([centre, rq], -1))
        side = torch.cross(torch.tensor([0.0, 0.0, 1.0], device=dev).expand(b, 3), axis, dim=-1)  # horizontal, across

        # grasp point: tip `gap` before the ring plane, offset from the axis
        protrude = (c.num_links - 1 - self.grasp_link + 0.5) * c.link_length
        gap = u(self.tip_gap_range)
        tip_target = centre - axis * gap[:, None] + side * u(self.tip_offset_range)[:, None]
        tip_target[:, 2] += u(self.tip_offset_range)
        grasp = tip_target - axis * protrude

        # cable: shape in a local frame (root at origin heading +x), then a rigid yaw + translation
        height = grasp[:, 2] - c.radius
        rise_len = self.rise_links * c.link_length
        rise_angle = torch.asin((height / rise_len).clamp(0.1, 0.95))
        q = self._cable_qpos(b, rise_angle, dev)
        ident = torch.zeros((b, 7), device=dev)
        ident[:, 3] = 1.0
        local = chain_centreline(ident, q, c)  # root link centre at origin
        g_local = 0.5 * (local[:, self.grasp_link] + local[:, self.grasp_link + 1])
        d_local = local[:, self.grasp_link + 1] - local[:, self.grasp_link]
        yaw_local = torch.atan2(d_local[:, 1], d_local[:, 0])
        yaw_axis = torch.atan2(axis[:, 1], axis[:, 0])
        yaw = yaw_axis - yaw_local
        cy, sy = torch.cos(yaw), torch.sin(yaw)
        rot_g = torch.stack([cy * g_local[:, 0] - sy * g_local[:, 1], sy * g_local[:, 0] + cy * g_local[:, 1]], -1)
        root = torch.zeros((b, 7), device=dev)
        root[:, :2] = grasp[:, :2] - rot_g
        root[:, 2] = grasp[:, 2] - g_local[:, 2]  # = the cable radius: the table part lies on the table
        root[:, 3], root[:, 6] = torch.cos(yaw / 2), torch.sin(yaw / 2)
        self.cable.set_configuration(Pose.create(root), q)
        # the cable's rest shape is its start shape: the drives hold the rise and keep the tip straight
        self.cable.set_rest_shape(q)

        anchor = root[:, :3] - 0.5 * c.link_length * torch.stack([cy, sy, torch.zeros_like(cy)], -1)
        anchor[:, 2] = self.anchor_half_size[2]
        self.anchor_block.set_pose(Pose.create_from_pq(anchor, root[:, 3:]))

        goal = centre + axis * self.goal_ahead
        self.goal_site.set_pose(Pose.create_from_pq(goal))

        # right arm: on the cable at the grasp link, fingers closed around it
        base_r = self.right_agent.robot.pose.p[env_idx]
        rot = top_down_rot(axis, grasp - base_r)
        self.grasp_ik_error = set_arm_top_down(self, 1, env_idx, grasp, rot, exact=True)
        qr = self.right_agent.robot.get_qpos()[env_idx].clone()
        qr[:, 7:] = c.radius - 0.0015  # fingers pressed onto the cable; the first close action grips it
        self.right_agent.reset(qr)
        # left arm: open, on the far side of the ring
        left = centre + axis * u(self.left_tcp_ahead)[:, None]
        left[:, 2] += u(self.left_tcp_up)
        base_l = self.left_agent.robot.pose.p[env_idx]
        set_arm_top_down(self, 0, env_idx, left, top_down_rot(axis, left - base_l))

    @property
    def goal_pos(self) -> torch.Tensor:
        """Goal centre ``[B, 3]``, read from the goal marker's pose so restored env states carry it."""
        return self.goal_site.pose.p

    # ------------------------------------------------------------------ topology / evaluation
    def ring_loop(self) -> torch.Tensor:
        """Obstacle loop ``O [B, M, 3]``. The ring is kinematic (it moves only on reset or a state
        restore), so on the CPU sim the centreline is rebuilt only when the ring pose differs from the
        cached one; on the GPU it is recomputed (batched, and a pose comparison would sync every step)."""
        pose = self.ring.pose.raw_pose
        if self.gpu_sim_enabled:
            return ring_centreline(pose, self.ring_config)
        cache = getattr(self, "_ring_loop_cache", None)
        if cache is None or cache[0].shape != pose.shape or not torch.equal(cache[0], pose):
            cache = self._ring_loop_cache = (pose.clone(), ring_centreline(pose, self.ring_config))
        return cache[1].clone()

    def ring_axis(self) -> torch.Tensor:
        return ring_axis(self.ring.pose.raw_pose)

    def _hv_loops(self):
        self._eval_link_poses = self.cable.link_poses()
        cl = self.cable.centreline(self._eval_link_poses)
        loop = lift_closure(cl, self.closure_height)
        return loop, self.ring_loop().to(loop.dtype)

    def tip_held(self, link_poses: torch.Tensor | None = None) -> torch.Tensor:
        """``[B, 2]`` bool: each gripper is closed within ``held_distance`` of the cable's last three links."""
        poses = self.cable.link_poses() if link_poses is None else link_poses
        near_tip = poses[:, -3:, :3]  # the last three links count as "the tip"
        ee = self.ee_poses()[..., :3]
        d = torch.linalg.norm(ee[:, :, None] - near_tip[:, None], dim=-1).min(-1).values  # [B, 2]
        closed = torch.stack(
            [a.robot.get_qpos()[:, 7:9].mean(-1) < self.gripper_closed_qpos for a in self.agent.agents], -1
        )
        return (d < self.held_distance) & closed

    def _evaluate_task(self, hv):
        poses = take_eval_link_poses(self, self.cable)
        tip = self.cable.tip(poses)
        d = torch.linalg.norm(tip - self.goal_pos, dim=-1)
        finite = self.cable.is_finite(poses)
        held = self.tip_held(poses)
        threaded = (hv.hv == self.h_star) & hv.valid
        in_goal = d < self.goal_radius
        return dict(
            success=threaded & in_goal & held.any(-1) & finite,
            threaded=threaded,
            tip_in_goal=in_goal,
            tip_to_goal=d,
            tip_held=held,
            cable_finite=finite,
        )

    def compute_dense_reward(self, obs, action, info):
        """0..3: tip towards the goal (x2 once threaded) + holding the tip; success = 3."""
        r = (1 - torch.tanh(4 * info["tip_to_goal"])) * (1 + info["threaded"].float()) + 0.5 * info["tip_held"].any(
            -1
        ).float()
        return torch.where(info["success"], torch.full_like(r, 3.0), r)

    def compute_normalized_dense_reward(self, obs, action, info):
        return self.compute_dense_reward(obs, action, info) / 3.0

    def _get_obs_extra(self, info: dict):
        obs = super()._get_obs_extra(info)
        if "state" in self.obs_mode:
            obs.update(
                cable_centreline=self.cable.centreline().flatten(1),
                ring_pose=self.ring.pose.raw_pose,
                goal_pos=self.goal_pos,
            )
        return obs
