"""TopoBoxPickup-v1: lift a box behind a rack by hooking both grippers through its side handles."""

from __future__ import annotations

import itertools

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.actor import Actor
from mani_skill.utils.structs.pose import Pose

from topovla_ms.topology import VirtualLoop

from .scene import TopoBimanualEnv, forward_gripper_rot

__all__ = ["TopoBoxPickupEnv"]


def _yaw_quat(yaw: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(yaw)
    return torch.stack([torch.cos(yaw / 2), z, z, torch.sin(yaw / 2)], -1)


@register_env("TopoBoxPickup-v1", max_episode_steps=250)
class TopoBoxPickupEnv(TopoBimanualEnv):
    """
    **Task Description:**
    A box stands behind a rack (a gate of two posts and a crossbar in the y-z plane). Each side wall of
    the box carries a rectangular handle loop, outside the posts, whose opening faces the robots. Both
    arms reach forward outside their post, pass the gripper through their handle opening, close it and
    lift together: the handle's top bar rests on the closed fingers (hook lift). The virtual loop is
    left arm -> left handle -> box -> right handle -> right arm -> bases; the obstacle loop is the rack
    closed through the table. The correct signature is h* = 0 (no arm threaded through the gate).

    **Randomizations:**
    - rack size: post half-spacing in ``rack_half_widths`` and crossbar height in ``rack_heights`` (one
      pre-built rack per combination; the drawn one is placed, the others parked under the floor);
    - rack x position, box x/y position and yaw;
    - robot configuration: each TCP starts at a random point in front of its base (IK), gripper forward;
    - with probability ``mismatch_prob`` the right TCP starts *through the gate* (between the posts,
      below the crossbar, past the gate plane), i.e. h^v_0 = 1: it must retract and go around the post.

    **Success Conditions:**
    - the box is lifted at least ``lift_height`` above its start, h^v = h* = 0, and each TCP is inside
      its handle opening region (checked in the handle frame) with the gripper closed.
    """

    h_star = 0
    task_name = "box_pickup"
    # L_t as data: arm chains run base -> TCP, the box path left handle -> box centre -> right handle;
    # virtual edges join each TCP to its handle and the two bases.
    loop_spec = VirtualLoop(
        paths=("left_arm", "box", "right_arm"),
        pairings=(("left_arm:end", "box:start"), ("box:end", "right_arm:end"), ("right_arm:start", "left_arm:start")),
    )
    # The robots stand on pedestals behind the table's edge, 0.5 m below its top: a Panda can point its
    # gripper (nearly) horizontally forward only with the TCP ~0.5 m or more above its base (joint 6
    # limit), and the handles sit 0.14 m above the table. The approach is tilted down by
    # ``approach_pitch`` for joint-limit margin (IK sweep: >= 0.2 rad on every joint over the workspace).
    robot_base_x = -0.05
    robot_base_z = -0.5
    table_half_size = (0.47, 0.8, 0.025)
    table_center_x = 0.53
    approach_pitch = 0.2
    # front-above view: gate, box, handles and both arms' passage through (or around) the gate are visible
    scene_camera_eye = (1.0, -0.3, 1.1)
    scene_camera_target = (0.3, 0.0, 0.05)
    instruction = "pass both grippers through the box handles from outside the rack posts and lift the box"

    # rack (gate) geometry
    rack_half_widths = (0.11, 0.13, 0.15)
    rack_heights = (0.32, 0.38)
    post_half = 0.01
    gate_x_range = (0.34, 0.38)
    # box and handles (box frame: x toward the robots' forward, handles on the +-y walls)
    box_half_size = (0.06, 0.11, 0.10)
    box_gap_range = (0.17, 0.20)  # box centre x minus gate x
    box_y_range = (-0.02, 0.02)
    box_yaw_range = (-0.08, 0.08)
    box_density = 80.0
    bar_half = 0.01  # half thickness of the handle bars (y for the outer bar, z for top/bottom)
    bar_half_depth = 0.01  # half depth along x of every handle bar
    handle_outer_y = 0.36  # centre of the outer vertical bar, |y| in the box frame
    handle_bottom_z = -0.025  # centre of the bottom bar, box frame
    handle_top_z = 0.09  # centre of the top bar, box frame (opening 0.095 m tall)
    handle_grasp_y = 0.29  # |y| of the grasp point inside the opening (outer part, away from the posts)
    # success
    lift_height = 0.08
    grasp_depth_range = (-0.02, 0.05)  # accepted TCP x in the handle frame
    gripper_closed_qpos = 0.015  # mean finger joint below this counts as closed
    # colours
    rack_rgba = (0.35, 0.36, 0.40, 1.0)
    box_rgba = (0.80, 0.45, 0.15, 1.0)
    handle_rgba = (0.15, 0.35, 0.75, 1.0)

    def __init__(self, *args, mismatch_prob: float = 0.0, lift_height: float | None = None, **kwargs):
        if not 0.0 <= mismatch_prob <= 1.0:
            raise ValueError(f"mismatch_prob must be in [0, 1], got {mismatch_prob}")
        self.mismatch_prob = float(mismatch_prob)
        if lift_height is not None:
            self.lift_height = float(lift_height)
        super().__init__(*args, **kwargs)

    # ------------------------------------------------------------------ loading
    def _load_task(self, options: dict):
        self._rack_specs = list(itertools.product(self.rack_half_widths, self.rack_heights))
        self.racks: list[Actor] = []
        for k, (p, zc) in enumerate(self._rack_specs):
            per_env = []
            for i in range(self.num_envs):
                b = self.scene.create_actor_builder()
                mat = sapien.render.RenderMaterial(base_color=self.rack_rgba)
                h = self.post_half
                for sign in (1.0, -1.0):
                    post = sapien.Pose([0, sign * p, zc / 2])
                    b.add_box_collision(post, half_size=[h, h, zc / 2])
                    b.add_box_visual(post, half_size=[h, h, zc / 2], material=mat)
                bar = sapien.Pose([0, 0, zc])
                b.add_box_collision(bar, half_size=[h, p + h, h])
                b.add_box_visual(bar, half_size=[h, p + h, h], material=mat)
                b.initial_pose = sapien.Pose([0, 0, -5.0 - k])
                b.set_scene_idxs([i])
                per_env.append(b.build_kinematic(name=f"rack{k}_{i}"))
            rack = Actor.merge(per_env, name=f"rack{k}")
            self.register_dr_actor(rack, self.rack_rgba)
            self.racks.append(rack)

        boxes = []
        hx, hy, hz = self.box_half_size
        for i in range(self.num_envs):
            b = self.scene.create_actor_builder()
            body_mat = sapien.render.RenderMaterial(base_color=self.box_rgba)
            b.add_box_collision(half_size=[hx, hy, hz], density=self.box_density)
            b.add_box_visual(half_size=[hx, hy, hz], material=body_mat)
            hmat = sapien.render.RenderMaterial(base_color=self.handle_rgba)
            for sign in (1.0, -1.0):
                for pose, half in self._handle_bars(sign):
                    b.add_box_collision(pose, half_size=half, density=self.box_density)
                    b.add_box_visual(pose, half_size=half, material=hmat)
            b.initial_pose = sapien.Pose([0.6, 0, hz])
            b.set_scene_idxs([i])
            boxes.append(b.build(name=f"box_{i}"))
        self.box = Actor.merge(boxes, name="box")
        self.register_dr_actor(self.box, self.box_rgba)

    def _handle_bars(self, sign: float):
        """(pose, half_size) of the three bars of one handle in the box frame (the wall closes the loop)."""
        hy = self.box_half_size[1]
        d, t = self.bar_half_depth, self.bar_half
        y_in, y_out = hy, self.handle_outer_y + t
        yc, ylen = sign * (y_in + y_out) / 2, (y_out - y_in) / 2
        zb, zt = self.handle_bottom_z, self.handle_top_z
        return [
            (sapien.Pose([0, yc, zt]), [d, ylen, t]),
            (sapien.Pose([0, yc, zb]), [d, ylen, t]),
            (sapien.Pose([0, sign * self.handle_outer_y, (zt + zb) / 2]), [d, t, (zt - zb) / 2 + t]),
        ]

    # ------------------------------------------------------------------ episode init
    def _initialize_task(self, env_idx: torch.Tensor, options: dict):
        b = len(env_idx)
        dev = self.device
        if not hasattr(self, "rack_half_width"):
            n = self.num_envs
            self.rack_half_width = torch.zeros(n, device=dev)
            self.rack_height = torch.zeros(n, device=dev)
            self.gate_x = torch.zeros(n, device=dev)
            self.box_start_z = torch.zeros(n, device=dev)
            self.mismatched = torch.zeros(n, dtype=torch.bool, device=dev)
            self.rack_index = torch.zeros(n, dtype=torch.long, device=dev)
        k = torch.randint(len(self._rack_specs), (b,), device=dev)
        specs = torch.tensor(self._rack_specs, dtype=torch.float32, device=dev)
        gx = self.gate_x_range[0] + torch.rand(b, device=dev) * (self.gate_x_range[1] - self.gate_x_range[0])
        self.rack_index[env_idx] = k
        self.rack_half_width[env_idx] = specs[k, 0]
        self.rack_height[env_idx] = specs[k, 1]
        self.gate_x[env_idx] = gx
        for j, rack in enumerate(self.racks):
            chosen = (k == j)[:, None]
            p = torch.where(
                chosen,
                torch.stack([gx, torch.zeros_like(gx), torch.zeros_like(gx)], -1),
                torch.tensor([0.0, 0.0, -5.0 - j], device=dev).expand(b, 3),
            )
            rack.set_pose(Pose.create_from_pq(p, torch.tensor([1.0, 0, 0, 0], device=dev).expand(b, 4)))

        u = lambda lo_hi: lo_hi[0] + torch.rand(b, device=dev) * (lo_hi[1] - lo_hi[0])
        bx = gx + u(self.box_gap_range)
        by = u(self.box_y_range)
        yaw = u(self.box_yaw_range)
        bz = torch.full((b,), self.box_half_size[2], device=dev)
        # setters get [b] rows: on the GPU sim ManiSkill's reset mask maps them onto env_idx
        self.box.set_pose(Pose.create_from_pq(torch.stack([bx, by, bz], -1), _yaw_quat(yaw)))
        self.box.set_linear_velocity(torch.zeros((b, 3), device=dev))
        self.box.set_angular_velocity(torch.zeros((b, 3), device=dev))
        self.box_start_z[env_idx] = bz

        # Robot start: TCP at a random point in front of the gate and outside the posts, gripper forward.
        y0 = self.robot_base_y
        for a, sign in enumerate((1.0, -1.0)):
            tgt = torch.stack([gx - u((0.08, 0.18)), sign * (y0 + u((-0.06, 0.06))), u((0.18, 0.32))], -1)
            rot = forward_gripper_rot(b, dev, u((-0.15, 0.15)), self.approach_pitch, right_arm=a == 1)
            self._set_arm_tcp(a, env_idx, tgt, rot)

        prob = float(options.get("mismatch_prob", self.mismatch_prob))
        forced = options.get("mismatch")
        if not 0.0 <= prob <= 1.0:
            raise ValueError(f"options['mismatch_prob'] must be in [0, 1], got {prob}")
        if forced is not None:
            flat = (
                forced.reshape(-1).tolist()
                if hasattr(forced, "reshape")
                else (list(forced) if isinstance(forced, (list, tuple)) else [forced])
            )
            if not all(isinstance(x, (bool, np.bool_)) for x in flat):
                raise ValueError(f"options['mismatch'] must be a bool or a list of bools, got {forced!r}")
            mism = torch.as_tensor(forced, dtype=torch.bool, device=dev).reshape(-1)
            if mism.numel() not in (1, b):
                raise ValueError(
                    f"options['mismatch'] must be one bool or {b} bools (one per reset env), got {mism.numel()}"
                )
            mism = mism.expand(b).clone()
        else:
            mism = torch.rand(b, device=dev) < prob
        self.mismatched[env_idx] = mism
        if mism.any():
            # Right TCP through the gate: between the posts, below the crossbar, past the gate plane,
            # the hand turned toward the reach direction (a +x gripper cannot reach there).
            p_, zc = specs[k, 0], specs[k, 1]
            tgt = torch.stack(
                [
                    gx + u((0.05, 0.09)),
                    -(p_ - 0.06) + torch.rand(b, device=dev) * (p_ - 0.05),
                    0.12 + torch.rand(b, device=dev) * (zc - 0.13 - 0.12),
                ],
                -1,
            )
            base = self.right_agent.robot.pose.p[env_idx]
            yaw = torch.atan2(tgt[:, 1] - base[:, 1], tgt[:, 0] - base[:, 0])
            rot = forward_gripper_rot(b, dev, yaw, self.approach_pitch, right_arm=True)
            self._set_arm_tcp(1, env_idx, tgt, rot, mask=mism)

    def set_state_dict(self, state: dict, env_idx: torch.Tensor | None = None):
        """Also re-derive the rack parameters from the restored rack poses (replays, ``reset_to_env_states``).

        ``mismatched`` is not part of the physics state: it keeps describing the last sampled start.
        """
        super().set_state_dict(state, env_idx)
        self._sync_rack_from_poses()

    def _sync_rack_from_poses(self) -> None:
        """Which pre-built rack stands at the gate (the others are parked below z = -1), per env."""
        if not hasattr(self, "rack_half_width"):
            return
        pos = torch.stack([r.pose.p for r in self.racks], 0)  # [K, B, 3]
        placed = pos[..., 2] > -1.0
        if not bool(placed.any(0).all()):
            raise RuntimeError("no rack stands at the gate in the restored state")
        k = placed.float().argmax(0)
        specs = torch.tensor(self._rack_specs, dtype=torch.float32, device=self.device)
        self.rack_index[:] = k
        self.rack_half_width[:] = specs[k, 0]
        self.rack_height[:] = specs[k, 1]
        self.gate_x[:] = pos[k, torch.arange(pos.shape[1], device=self.device), 0]

    # ------------------------------------------------------------------ geometry queries (batched)
    def _box_frame(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Box position ``[B, 3]`` and rotation matrix ``[B, 3, 3]`` (explicit formula: this runs every step)."""
        if not self.gpu_sim_enabled:  # CPU sim: sapien computes the matrices, ~10x cheaper than torch ops
            m = torch.from_numpy(np.stack([o.pose.to_transformation_matrix() for o in self.box._objs]))
            m = m.to(device=self.device, dtype=torch.float32)
            return m[:, :3, 3], m[:, :3, :3]
        pose = self.box.pose
        w, x, y, z = pose.q.unbind(-1)
        rot = torch.stack(
            [
                torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
            ],
            -2,
        )
        return pose.p, rot

    def _local_points(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Opening centres and grasp points ``[2, 3]`` each, in the box frame (left, right); built once."""
        if getattr(self, "_local_cache", None) is None:
            hy, yo = self.box_half_size[1], self.handle_outer_y - self.bar_half
            yc, zc = (hy + yo) / 2, (self.handle_bottom_z + self.handle_top_z) / 2
            g = self.handle_grasp_y
            self._local_cache = (
                torch.tensor([[0.0, yc, zc], [0.0, -yc, zc]], device=self.device),
                torch.tensor([[0.0, g, zc], [0.0, -g, zc]], device=self.device),
            )
        return self._local_cache

    def _box_points(self, local: torch.Tensor) -> torch.Tensor:
        p, rot = self._box_frame()
        return local.to(p) @ rot.transpose(1, 2) + p[:, None]

    def handle_frames(self) -> tuple[torch.Tensor, torch.Tensor]:
        """World positions ``[B, 2, 3]`` of the (left, right) handle opening centres, and the box quaternion
        ``[B, 4]``."""
        return self._box_points(self._local_points()[0]), self.box.pose.q

    def grasp_points(self) -> torch.Tensor:
        """World positions ``[B, 2, 3]`` where each TCP should sit in its opening (outer part, bar depth 0)."""
        return self._box_points(self._local_points()[1])

    def tcp_in_handle_frame(self) -> torch.Tensor:
        """TCP positions ``[B, 2, 3]`` in each handle's frame (origin at the opening centre, box axes, y mirrored
        for right)."""
        p, rot = self._box_frame()
        centres = self._local_points()[0] @ rot.transpose(1, 2) + p[:, None]
        rel = (self.ee_poses()[..., :3] - centres) @ rot  # world -> box axes
        rel[:, 1, 1] = -rel[:, 1, 1]  # mirror the right handle so "outward" is +y for both
        return rel

    def grasp_in_handle(self) -> torch.Tensor:
        """``[B, 2]`` bool: TCP inside the handle opening region (between the bars, at bar depth)."""
        rel = self.tcp_in_handle_frame()
        hy, yo = self.box_half_size[1], self.handle_outer_y - self.bar_half
        half_open_y = (yo - hy) / 2
        half_open_z = (self.handle_top_z - self.handle_bottom_z) / 2 - self.bar_half
        lo, hi = self.grasp_depth_range
        return (
            (rel[..., 0] > lo)
            & (rel[..., 0] < hi)
            & ((rel[..., 1]).abs() < half_open_y)
            & (rel[..., 2].abs() < half_open_z + 0.005)
        )

    def gripper_closed(self) -> torch.Tensor:
        """``[B, 2]`` bool: mean finger joint below ``gripper_closed_qpos``."""
        return torch.stack(
            [a.robot.get_qpos()[:, 7:9].mean(-1) < self.gripper_closed_qpos for a in self.agent.agents], -1
        )

    # rack loop corner k = (x, sy_k * p, sz_k * zc) + (0, 0, oz_k): post, crossbar, post, through the table
    _RACK_SIGNS = (
        (1.0, -1.0, 0.0),
        (1.0, -1.0, 1.0),
        (1.0, 1.0, 1.0),
        (1.0, 1.0, 0.0),
        (1.0, 1.0, 0.0),
        (1.0, -1.0, 0.0),
    )
    _RACK_OFFSETS = ((0.0, 0.0, 0.0),) * 4 + ((0.0, 0.0, -0.1),) * 2

    def rack_loop(self) -> torch.Tensor:
        """Obstacle loop ``O [B, 6, 3]``: post, crossbar, other post, closed through the table (z < 0)."""
        signs, offsets = self._loop_constants()[1:]
        xpz = torch.stack([self.gate_x, self.rack_half_width, self.rack_height], -1)  # [B, 3]
        return torch.addcmul(offsets, xpz[:, None], signs)  # exact: factors are 0 / +-1

    def _loop_constants(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Box-frame box path ``[3, 3]`` (left opening centre, box centre, right opening centre) and the rack
        loop's sign / offset patterns ``[6, 3]``; geometry constants, built once per device."""
        cache = getattr(self, "_loop_const_cache", None)
        if cache is None or cache[0].device != torch.device(self.device):
            centres = self._local_points()[0]
            box_path = torch.stack([centres[0], torch.zeros_like(centres[0]), centres[1]])
            cache = self._loop_const_cache = (
                box_path,
                torch.tensor(self._RACK_SIGNS, device=self.device),
                torch.tensor(self._RACK_OFFSETS, device=self.device),
            )
        return cache

    def virtual_loop(self) -> torch.Tensor:
        """``L_t [B, 19, 3]``: left chain -> left handle -> box -> right handle -> right chain -> bases."""
        p, rot = self._box_frame()
        # the three box-path points in one product (the box centre row is 0 @ R^T + p = p exactly)
        box = self._loop_constants()[0] @ rot.transpose(1, 2) + p[:, None]
        arms = self.arm_chains()
        return self.loop_spec.assemble({"left_arm": arms[0], "box": box, "right_arm": arms[1]})

    def _hv_loops(self):
        return self.virtual_loop(), self.rack_loop()

    # ------------------------------------------------------------------ evaluation / reward
    def _evaluate_task(self, hv):
        lifted_by = self.box.pose.p[:, 2] - self.box_start_z
        in_handle = self.grasp_in_handle()
        closed = self.gripper_closed()
        held = in_handle & closed
        is_lifted = lifted_by >= self.lift_height
        hv_ok = (hv.hv == self.h_star) & hv.valid
        return dict(
            success=is_lifted & held.all(-1) & hv_ok,
            is_lifted=is_lifted,
            lifted_by=lifted_by,
            in_handle=in_handle,
            grasp_held=held,
            mismatched=self.mismatched.clone(),
        )

    def compute_dense_reward(self, obs, action, info):
        """Staged: approach each handle (from outside the posts), insert, then lift; 0..5."""
        rel = self.tcp_in_handle_frame()
        reach = (1 - torch.tanh(5 * torch.linalg.norm(rel, dim=-1))).mean(-1)
        inserted = info["in_handle"].float().mean(-1)
        lift = torch.clamp(info["lifted_by"] / self.lift_height, 0, 1)
        both_in = info["in_handle"].all(-1)
        reward = reach + inserted + 2 * lift * both_in.float()
        reward = torch.where(info["hv_correct"], reward, reward * 0.5)
        return torch.where(info["success"], torch.full_like(reward, 5.0), reward)

    def compute_normalized_dense_reward(self, obs, action, info):
        return self.compute_dense_reward(obs, action, info) / 5.0

    def _get_obs_extra(self, info: dict):
        obs = super()._get_obs_extra(info)
        if "state" in self.obs_mode:
            centres, _ = self.handle_frames()
            obs.update(
                box_pose=self.box.pose.raw_pose,
                handle_centres=centres.flatten(1),
                rack=torch.stack([self.gate_x, self.rack_half_width, self.rack_height], -1),
            )
        return obs

    def handle_target_rotation(self) -> torch.Tensor:
        """TCP rotations ``[B, 2, 3, 3]`` (left, right) facing the handle openings, turned by the box yaw."""
        q = self.box.pose.q
        yaw = 2 * torch.atan2(q[:, 3], q[:, 0])
        return torch.stack(
            [forward_gripper_rot(len(q), self.device, yaw, self.approach_pitch, right_arm=r) for r in (False, True)], 1
        )
