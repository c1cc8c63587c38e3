"""Scripted expert for TopoCableThreading-v1: thread with the right arm, hand over, pull with the left."""

from __future__ import annotations

import torch

from .controllers import gripper_commands
from .oracle import ScriptedOracle, register_oracle

__all__ = ["CableThreadingOracle"]


@register_oracle("cable_threading")
class CableThreadingOracle(ScriptedOracle):
    """The paper's sequence, both arms in one subgoal list (the idle arm holds its pose):

    ``align`` (right: the held tip on the ring axis, just before the ring plane), ``thread`` (right: push
    the tip along the axis until it sticks out past the ring), ``left_pre`` / ``left_descend`` (left:
    above / onto the tip link on the far side), ``left_close``, ``right_release``, ``right_retract``
    (right: back along the cable, away from the ring), ``pull`` (left: tip to the goal, the cable
    sliding through the ring), ``settle``.

    Wrist orientations are frozen at their reset values (the task starts both grippers pointing down
    with the fingers across the ring axis), so only positions are planned; targets that follow the cable
    (the tip link) are re-read from the simulator each step.
    """

    subgoal_names = [
        "align",
        "thread",
        "left_pre",
        "left_descend",
        "left_close",
        "right_release",
        "right_retract",
        "pull",
        "settle",
    ]
    pos_tol = 0.008
    rot_tol = 0.15
    max_subgoal_steps = 60
    align_gap = 0.025
    """Tip this far before the ring plane when aligned."""
    thread_clearance = 0.035
    """The right TCP stops this far before the ring plane (the fingers stay clear of the tube)."""
    droop = 0.006
    """The protruding tip sags a few mm; aim the TCP this much above the ring axis."""
    hover = 0.07
    retract_back = 0.10
    retract_up = 0.05
    close_steps = 8
    release_steps = 6
    settle_steps = 5
    fast, slow = 0.015, 0.008

    def reset(self, env) -> None:
        u = env.unwrapped
        if getattr(u, "task_name", "") != "cable_threading":
            raise ValueError(f"CableThreadingOracle drives TopoCableThreading-v1, got {type(u).__name__}")
        ee = u.ee_poses()
        self._start = ee.clone()
        c = u.cable_config
        self._protrude = (c.num_links - 1 - u.grasp_link + 0.5) * c.link_length
        self._thread_pos = ee[:, 1, :3].clone()
        self._left_grasp = ee[:, 0, :3].clone()
        super().reset(env)

    def start_subgoal(self, env) -> torch.Tensor:
        """Where an oracle started from the current state picks up: ``align`` while the tip is in front of
        the ring; once it has passed through the ring (a correction threaded it), ``left_pre``, or later
        phases by the grippers: ``right_release`` once the left fingers hold the cable, ``right_retract``
        once the right ones have let go. Every reset starts at ``align``.

        Algorithm 1's continuation and the ground-truth continuation arrows reset an oracle after a
        correction; starting such an oracle at ``align`` would pull the threaded cable back out.
        """
        u = env.unwrapped
        k = {n: i for i, n in enumerate(self.subgoal_names)}
        centre, axis, _ = self._frames(u)
        rel = u.cable.link_positions()[:, -1] - centre
        along = (rel * axis).sum(-1)
        lateral = (rel - along[:, None] * axis).norm(dim=-1)
        threaded = (along > 0) & (lateral < u.ring_config.radius - u.ring_config.tube_radius)
        grip = gripper_commands(env)  # [B, 2]: -1 where the fingers are closed (on the cable)
        left_holds, right_open = grip[:, 0] < 0, grip[:, 1] > 0
        idx = torch.full_like(along, k["left_pre"], dtype=torch.long)
        idx = torch.where(left_holds, k["right_release"], idx)
        idx = torch.where(left_holds & right_open, k["right_retract"], idx)
        return torch.where(threaded, idx, torch.zeros_like(idx))

    def _frames(self, u):
        centre = u.ring.pose.p
        axis = u.ring_axis()
        up = torch.zeros_like(axis)
        up[:, 2] = 1.0
        return centre, axis, up

    def subgoal_targets(self, env, index: torch.Tensor):
        u = env.unwrapped
        b = index.shape[0]
        centre, axis, up = self._frames(u)
        start = self._start
        k = {n: i for i, n in enumerate(self.subgoal_names)}
        on_axis = centre + up * self.droop
        align = on_axis - axis * (self._protrude + self.align_gap)
        thread = on_axis - axis * self.thread_clearance
        tip_link = u.cable.link_positions()[:, -1]
        ee = u.ee_poses()
        # poses latched on entering a subgoal: where the right TCP ended threading (it holds there while
        # the left grasps) and where the left TCP closed (it holds there until the pull)
        entering = self._steps == 0
        self._thread_pos = torch.where((entering & (index == k["left_pre"]))[:, None], ee[:, 1, :3], self._thread_pos)
        self._left_grasp = torch.where((entering & (index == k["left_close"]))[:, None], ee[:, 0, :3], self._left_grasp)
        right_hold = self._thread_pos
        retract = self._thread_pos - axis * self.retract_back + up * self.retract_up
        goal_tcp = u.goal_pos - axis * (0.5 * u.cable_config.link_length)  # tip link centre -> tip on goal

        left = start[:, 0, :3].clone()
        right = start[:, 1, :3].clone()
        i = index[:, None]
        right = torch.where(i == k["align"], align, right)
        right = torch.where(i == k["thread"], thread, right)
        right = torch.where((i >= k["left_pre"]) & (i <= k["right_release"]), right_hold, right)
        right = torch.where(i >= k["right_retract"], retract, right)
        left = torch.where(i == k["left_pre"], tip_link + up * self.hover, left)
        left = torch.where(i == k["left_descend"], tip_link, left)
        left = torch.where((i >= k["left_close"]) & (i <= k["right_retract"]), self._left_grasp, left)
        left = torch.where(i >= k["pull"], goal_tcp, left)

        target = torch.stack([left, right], 1)
        target = torch.cat([target, start[..., 3:]], -1)
        grip = torch.ones((b, 2), device=index.device)
        grip[:, 1] = torch.where(index < k["right_release"], -1.0, 1.0)
        grip[:, 0] = torch.where(index >= k["left_close"], -1.0, 1.0)
        return target, grip

    def reached(self, env, index: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        k = {n: i for i, n in enumerate(self.subgoal_names)}
        timed = torch.full_like(index, 10**6)
        timed = torch.where(index == k["left_close"], self.close_steps, timed)
        timed = torch.where(index == k["right_release"], self.release_steps, timed)
        timed = torch.where(index == k["settle"], self.settle_steps, timed)
        is_timed = timed < 10**6
        cur = env.unwrapped.ee_poses()
        pos_ok = torch.linalg.norm(cur[..., :3] - target[..., :3], dim=-1) < self.pos_tol
        # only the arm that moves in a subgoal has to arrive; the holding one may lag by a few mm
        mover = torch.where((index == k["align"]) | (index == k["thread"]) | (index == k["right_retract"]), 1, 0)
        moved_ok = pos_ok.gather(1, mover[:, None])[:, 0]
        return torch.where(is_timed, self._steps >= timed, moved_ok)

    def speed(self, env, index: torch.Tensor) -> torch.Tensor:
        k = {n: i for i, n in enumerate(self.subgoal_names)}
        s = torch.full((index.shape[0], 2), self.fast, device=index.device)
        slow = (index == k["thread"]) | (index == k["left_descend"]) | (index == k["pull"])
        return torch.where(slow[:, None], torch.full_like(s, self.slow), s)


# ---------------------------------------------------------------------------------------------- task spec
def planning_world(env, arm: int):
    """Collision world of the ring (capsule segments), its post and the other arm for planning `arm` (env 0)."""
    from .collision import Box
    from .worlds import ring_primitives, scene_world_from_env

    u = env.unwrapped
    rc = u.ring_config
    pose = u.ring.pose.raw_pose[0].cpu()
    axis = u.ring_axis()[0].cpu()
    c = pose[:3]
    prims = ring_primitives(c, axis, rc.radius, rc.tube_radius, rc.num_segments)
    h = float(c[2] - rc.radius - rc.tube_radius) / 2
    if h > 0:
        prims.append(Box((float(c[0]), float(c[1]), h), (rc.post_half_width,) * 2 + (h,), name="ring_post"))
    return scene_world_from_env(env, prims, 0, planning_agent=arm)


def correction_candidates(env, arm: int, n: int, gen: torch.Generator) -> torch.Tensor:
    """`[n, 3]` TCP targets that translate the held cable so that its *tip* ends 3-7 cm past the ring
    plane, centred in the ring (the TCP itself stays in front: the tip protrudes ~0.13 m beyond the fingers)."""
    u = env.unwrapped
    U = lambda a, b, k: a + (b - a) * torch.rand(k, generator=gen)
    tcp = u.ee_poses()[0, arm, :3].cpu()
    c = u.ring.pose.raw_pose[0, :3].cpu()
    axis = u.ring_axis()[0].cpu()
    tip = u.cable.link_poses()[0, -1, :3].cpu()
    along = float((tip - c) @ axis)
    side = -1.0 if along > 0 else 1.0  # toward the other side of the ring plane
    lateral = (tip - c) - along * axis
    depth = U(0.03, 0.07, n)[:, None]
    return tcp + (side * depth - along) * axis - lateral + 0.005 * torch.randn(n, 3, generator=gen)


def correction_orientation(env, arm: int) -> torch.Tensor:
    """The current TCP orientation: the held tip is pushed along the ring axis, and turning the gripper
    would swing the cable."""
    return env.unwrapped.ee_poses()[0, arm, 3:].cpu().clone()


def _spec():
    from topovla_ms.tasks.spec import TaskSpec

    return TaskSpec(
        name="cable_threading",
        env_id="TopoCableThreading-v1",
        oracle=CableThreadingOracle,
        planning_world=planning_world,
        correction_candidates=correction_candidates,
        correction_orientation=correction_orientation,
        active_arm=1,
        perturb_std=0.03,
        touch_ok=("cable",),
        mismatched_starts=False,
    )


SPEC = _spec()
