"""Scripted expert for TopoRopePulling-v1: alternate arms grasping the rope and pulling it back.

Built on :class:`~topovla_ms.planning.oracle.ScriptedOracle`: the subgoal list is one pull cycle

``pre_grasp -> descend -> grasp -> lift -> pull -> release -> retreat``

repeated ``MAX_CYCLES`` times (names carry the cycle number, e.g. ``pull_2``). Entering a cycle plans it
per env (batched): the arm is the other one than last cycle unless the same arm reaches strictly closer to
the tip; the grasp is the rope link nearest the tip that this arm reaches top-down; the pull ends at the
goal centre when that link is the tip link (final pull), otherwise straight back towards the robots,
which brings the tip within the other arm's reach. The idle arm waits at its home pose, and the active
arm holds still while the idle one is still withdrawing over its target. After a ``retreat`` with the tip
in the goal the oracle is done.
"""

from __future__ import annotations

import torch

from topovla_ms.tasks.rope_pulling import top_down_rot

from .oracle import ScriptedOracle, pose_from_rot, register_oracle

__all__ = ["RopePullingOracle"]

CYCLE = ("pre_grasp", "descend", "grasp", "lift", "pull", "release", "retreat")
MAX_CYCLES = 4


@register_oracle("rope_pulling")
class RopePullingOracle(ScriptedOracle):
    subgoal_names = [f"{n}_{c + 1}" for c in range(MAX_CYCLES) for n in CYCLE]
    pos_tol = 0.012
    rot_tol = 0.2
    max_subgoal_steps = 40
    reach_radius = 0.62
    """Horizontal distance from an arm's base within which it grasps top-down (the Panda reaches ~0.78)."""
    min_x = 0.14
    hover_z = 0.07
    grasp_dz = 0.0
    descend_tol = 0.005
    carry_z = 0.05
    pull_to_x = 0.22
    pull_to_y = 0.04
    """Intermediate pulls end at x = pull_to_x and y = half the grasp's y + pull_to_y towards the active
    arm: a long stroke straight back keeps the rest of the rope on the midline, in the other arm's reach."""
    home = (0.25, 0.45, 0.22)
    retreat_z = 0.12
    clearance = 0.2
    grasp_steps = 8
    release_steps = 5
    fast, pull_speed, slow = 0.035, 0.025, 0.012
    goal_margin = 0.8
    """Done once the tip is within this fraction of the goal radius."""

    def reset(self, env) -> None:
        u = env.unwrapped
        if getattr(u, "task_name", "") != "rope_pulling":
            raise ValueError(f"RopePullingOracle drives TopoRopePulling-v1, got {type(u).__name__}")
        b, dev = u.num_envs, u.device
        self._planned = torch.full((b,), -1, dtype=torch.long, device=dev)
        self.arm = torch.ones(b, dtype=torch.long, device=dev)
        pos = u.rope.link_positions()
        left_better = self._best_links(u, pos, torch.zeros_like(self.arm)) > self._best_links(u, pos, self.arm)
        self.arm = torch.where(left_better, 0, self.arm)
        self._first_arm = self.arm.clone()
        self.grasp_link = torch.zeros(b, dtype=torch.long, device=dev)
        self.grasp_rot = top_down_rot(torch.tensor([[0.0, 1.0, 0.0]], device=dev).expand(b, 3))
        self.pull_target = torch.zeros((b, 3), device=dev)
        self.final = torch.zeros(b, dtype=torch.bool, device=dev)
        self._hold = torch.zeros((b, 3), device=dev)
        super().reset(env)

    # ------------------------------------------------------------------ planning
    def _bases(self, u) -> torch.Tensor:
        return torch.stack([a.robot.pose.p for a in u.agent.agents], 1)  # [B, 2, 3]

    def _best_links(self, u, pos: torch.Tensor, arm: torch.Tensor) -> torch.Tensor:
        """Index ``[B]`` of the link nearest the tip that ``arm`` reaches top-down (-1 if none)."""
        base = self._bases(u)[torch.arange(len(arm), device=arm.device), arm]
        horiz = torch.linalg.norm(pos[..., :2] - base[:, None, :2], dim=-1)
        ok = (horiz < self.reach_radius) & (pos[..., 0] > self.min_x)
        idx = torch.arange(pos.shape[1], device=pos.device)[None].expand_as(ok)
        return torch.where(ok, idx, torch.full_like(idx, -1)).max(-1).values

    def _plan(self, u, mask: torch.Tensor, cycle: torch.Tensor) -> None:
        poses = u.rope.link_poses()
        pos = poses[..., :3]
        n = pos.shape[1]
        ar = torch.arange(len(mask), device=mask.device)
        # alternate arms, unless the arm of the last cycle reaches clearly closer to the tip
        other = 1 - self.arm
        keep = self._best_links(u, pos, self.arm) > self._best_links(u, pos, other) + 2
        switch = mask & (cycle > 0) & ~keep
        self.arm = torch.where(switch, other, self.arm)
        base = self._bases(u)[ar, self.arm]
        best = self._best_links(u, pos, self.arm)
        horiz = torch.linalg.norm(pos[..., :2] - base[:, None, :2], dim=-1)
        best = torch.where(best < 0, horiz.argmin(-1), best)
        self.grasp_link = torch.where(mask, best, self.grasp_link)
        gp = pos[ar, best]
        dirs = u.rope.link_directions(poses)[ar, best]
        self.grasp_rot = torch.where(mask[:, None, None], top_down_rot(dirs, gp - base), self.grasp_rot)
        final = best == n - 1
        self.final = torch.where(mask, final, self.final)
        sign = torch.where(self.arm == 0, 1.0, -1.0)
        inter = torch.stack(
            [
                torch.full_like(sign, self.pull_to_x),
                0.5 * gp[:, 1] + sign * self.pull_to_y,
                torch.full_like(sign, self.carry_z),
            ],
            -1,
        )
        goal = u.goal_pos.clone()
        goal[:, 2] = self.carry_z
        self.pull_target = torch.where(mask[:, None], torch.where(final[:, None], goal, inter), self.pull_target)
        self._planned = torch.where(mask, cycle, self._planned)

    # ------------------------------------------------------------------ ScriptedOracle hooks
    def subgoal_targets(self, env, index: torch.Tensor):
        u = env.unwrapped
        b, dev = index.shape[0], index.device
        cycle, step = index // len(CYCLE), index % len(CYCLE)
        need = cycle != self._planned
        if need.any():
            self._plan(u, need, cycle)
        ar = torch.arange(b, device=dev)
        link = u.rope.link_positions()[ar, self.grasp_link]
        grasp = link + torch.tensor([0.0, 0.0, self.grasp_dz], device=dev)
        hover = link.clone()
        hover[:, 2] = self.hover_z
        retreat = self.pull_target.clone()
        retreat[:, 2] = self.retreat_z + 0.03
        s = step[:, None]
        k = {n: i for i, n in enumerate(CYCLE)}
        active = hover
        active = torch.where(s == k["descend"], grasp, active)
        # closing and lifting hold the xy where the descent ended (the fingers must not chase the link)
        ee = u.ee_poses()[ar, self.arm, :3]
        self._hold = torch.where(((s == k["grasp"]) & (self._steps == 0)[:, None]), ee, self._hold)
        lift = self._hold.clone()
        lift[:, 2] = self.carry_z
        active = torch.where(s == k["grasp"], self._hold, active)
        active = torch.where(s == k["lift"], lift, active)
        active = torch.where((s == k["pull"]) | (s == k["release"]), self.pull_target, active)
        active = torch.where(s == k["retreat"], retreat, active)
        hx, hy, hz = self.home
        sign = torch.where(self.arm == 0, -1.0, 1.0)  # the *other* arm's side
        home_other = torch.stack([torch.full_like(sign, hx), sign * hy, torch.full_like(sign, hz)], -1)
        pos = torch.empty((b, 2, 3), device=dev)
        pos[ar, self.arm] = active
        pos[ar, 1 - self.arm] = home_other
        down = top_down_rot(torch.tensor([[0.0, 1.0, 0.0]], device=dev).expand(b, 3))
        rot = torch.empty((b, 2, 3, 3), device=dev)
        rot[ar, self.arm] = self.grasp_rot
        rot[ar, 1 - self.arm] = down
        closed = (step >= k["grasp"]) & (step <= k["pull"])
        grip = torch.ones((b, 2), device=dev)
        grip[ar, self.arm] = torch.where(closed, -1.0, 1.0)
        return pose_from_rot(pos, rot), grip

    def reached(self, env, index: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        u = env.unwrapped
        ar = torch.arange(index.shape[0], device=index.device)
        step = index % len(CYCLE)
        k = {n: i for i, n in enumerate(CYCLE)}
        ee = u.ee_poses()[ar, self.arm, :3]
        err = torch.linalg.norm(ee - target[ar, self.arm, :3], dim=-1)
        tol = torch.where(
            step == k["descend"], torch.full_like(err, self.descend_tol), torch.full_like(err, self.pos_tol)
        )
        ok = err < tol
        ok = torch.where(step == k["grasp"], self._steps >= self.grasp_steps, ok)
        ok = torch.where(step == k["release"], self._steps >= self.release_steps, ok)
        ok = torch.where(step == k["retreat"], ee[:, 2] > self.retreat_z, ok)
        return ok

    def speed(self, env, index: torch.Tensor) -> torch.Tensor:
        u = env.unwrapped
        b, dev = index.shape[0], index.device
        ar = torch.arange(b, device=dev)
        step = index % len(CYCLE)
        k = {n: i for i, n in enumerate(CYCLE)}
        v = torch.full((b,), self.fast, device=dev)
        v = torch.where((step == k["descend"]) | (step == k["lift"]) | (step == k["grasp"]), self.slow, v)
        v = torch.where(step == k["pull"], self.pull_speed, v)
        # wait while the idle arm is still withdrawing over the active arm's grasp point
        ee = u.ee_poses()
        link = u.rope.link_positions()[ar, self.grasp_link]
        blocked = (step == k["pre_grasp"]) & (
            torch.linalg.norm(ee[ar, 1 - self.arm, :2] - link[:, :2], dim=-1) < self.clearance
        )
        v = torch.where(blocked, torch.zeros_like(v), v)
        out = torch.full((b, 2), self.fast, device=dev)
        out[ar, self.arm] = v
        return out

    def act(self, env) -> torch.Tensor:
        self._check()
        u = env.unwrapped
        # a finished cycle with the tip in the goal ends the episode's script
        at_cycle_start = (self._index % len(CYCLE) == 0) & (self._index > 0) & (self._index < len(self.subgoal_names))
        in_goal = u.tip_to_goal() < u.goal_radius * self.goal_margin
        finish = at_cycle_start & in_goal
        if finish.any():
            self._index = torch.where(finish, torch.full_like(self._index, len(self.subgoal_names)), self._index)
        return super().act(env)


# ---------------------------------------------------------------------------------------------- task spec
def planning_world(env, arm: int):
    """Collision world of the static scene and the other arm for planning `arm` (env 0; the rope is not an obstacle)."""
    from .worlds import scene_world_from_env

    return scene_world_from_env(env, [], 0, planning_agent=arm)


def _spec():
    from topovla_ms.tasks.spec import TaskSpec

    # no task-informed correction targets (only the random ones), free orientation
    return TaskSpec(
        name="rope_pulling",
        env_id="TopoRopePulling-v1",
        oracle=RopePullingOracle,
        planning_world=planning_world,
        active_arm=1,
        perturb_std=0.04,
        touch_ok=("rope",),
        mismatched_starts=False,
    )


SPEC = _spec()
