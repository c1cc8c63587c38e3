"""Scripted expert for TopoBoxPickup-v1: around the posts (if needed), through the handles, hook lift."""

from __future__ import annotations

import torch

from .oracle import ScriptedOracle, pose_from_rot, register_oracle

__all__ = ["BoxPickupOracle"]


@register_oracle("box_pickup")
class BoxPickupOracle(ScriptedOracle):
    """Both arms in lockstep through ``subgoal_names``; the detour subgoals only bind arms on the wrong side.

    An arm is *on the wrong side* when its TCP is past the gate plane between the posts (h^v would count
    it). For such an arm ``retract`` pulls the TCP back in front of the gate and ``around_post`` moves it
    outside its post; an arm on the right side already heads for its pre-grasp. Envs where no arm needs
    the detour start at ``pre_grasp``. Then: ``pre_grasp`` (TCP in front of the handle opening, gripper
    closed so the fingers fit through), ``insert`` (TCP inside the opening), ``close`` (settle with the
    fingers closed under the top bar), ``lift`` (both TCPs straight up together: the top bars rest on the
    fingers).
    """

    subgoal_names = ["retract", "around_post", "pre_grasp", "insert", "close", "lift"]
    pre_grasp_offset = 0.12  # m in front of the handle centre, along the box x axis
    insert_depth = 0.012  # m past the handle centre: fingertips clear the bar, the hand stays 2 cm in front
    detour_clearance = 0.07  # m in front of the gate plane while going around a post (TCP is the hand's front)
    post_clearance = 0.10  # m outside the post line
    lift_by = 0.17  # TCP rise (m): ~0.04 until the bar rests on the fingers + lift_height + margin
    lift_speed = 0.008  # m per control step while lifting, slow so both arms stay level
    insert_speed = 0.012  # m per control step through the opening
    close_steps = 6
    pre_grasp_tol = 0.005

    def reset(self, env) -> None:
        u = env.unwrapped
        self._detour = self._wrong_side(u)
        self._lift_start: torch.Tensor | None = None
        self._retract_from = u.ee_poses()[..., :3].clone()
        super().reset(env)

    def _wrong_side(self, u) -> torch.Tensor:
        """``[B, 2]`` bool: TCP past the gate plane and between the posts, below the crossbar."""
        tcp = u.ee_poses()[..., :3]
        gx, p, zc = u.gate_x[:, None], u.rack_half_width[:, None], u.rack_height[:, None]
        return (tcp[..., 0] > gx - 0.03) & (tcp[..., 1].abs() < p + 0.03) & (tcp[..., 2] < zc + 0.03)

    def start_subgoal(self, env) -> torch.Tensor:
        need = self._detour.any(-1)
        return torch.where(need, 0, self.subgoal_names.index("pre_grasp")).long()

    def subgoal_targets(self, env, index: torch.Tensor):
        u = env.unwrapped
        b, dev = u.num_envs, u.device
        centres = u.grasp_points()  # [B, 2, 3]
        rot = u.handle_target_rotation()  # [B, 2, 3, 3], approach along the box x axis
        fwd = rot[..., 2]  # TCP z axes in world [B, 2, 3]
        pre = centres - self.pre_grasp_offset * fwd
        ins = centres + self.insert_depth * fwd
        lift = ins.clone()
        lift[..., 2] += self.lift_by
        gx, p = u.gate_x[:, None], u.rack_half_width[:, None]
        side = torch.tensor([1.0, -1.0], device=dev)[None]
        retract = self._retract_from.clone()
        retract[..., 0] = (gx - self.detour_clearance).expand(b, 2)
        retract[..., 2] = retract[..., 2].clamp(0.12, None)
        around = torch.stack(
            [(gx - self.detour_clearance).expand(b, 2), side * (p + self.post_clearance), centres[..., 2]], -1
        )
        stages = torch.stack([retract, around, pre, ins, ins, lift], 0)  # [S, B, 2, 3]
        pos = stages[index, torch.arange(b, device=dev)]
        # arms on the right side go straight to their pre-grasp during the detour subgoals
        in_detour = (index < 2)[:, None] & ~self._detour
        pos = torch.where(in_detour[..., None], pre, pos)
        # detouring arms keep their current orientation while retracting, then face the handle
        target = pose_from_rot(pos, rot)
        cur_q = u.ee_poses()[..., 3:]
        keep = ((index == 0)[:, None] & self._detour)[..., None]
        target[..., 3:] = torch.where(keep, cur_q, target[..., 3:])
        grip = torch.where(index[:, None] >= 2, -1.0, 1.0).expand(b, 2).to(torch.float32)
        grip = torch.where((index[:, None] < 2) & ~self._detour, -1.0, grip)
        return target, grip

    def reached(self, env, index, target):
        cur = env.unwrapped.ee_poses()
        err = torch.linalg.norm(cur[..., :3] - target[..., :3], dim=-1).amax(-1)
        # line up tightly in front of the opening before going through it
        tight = index == self.subgoal_names.index("pre_grasp")
        ok = super().reached(env, index, target) & (~tight | (err < self.pre_grasp_tol))
        close = index == self.subgoal_names.index("close")
        return torch.where(close, ok & (self._steps >= self.close_steps) | (self._steps >= 2 * self.close_steps), ok)

    def speed(self, env, index):
        u = env.unwrapped
        s = torch.full((u.num_envs, 2), self.controller.cfg.max_step, device=u.device)
        s = torch.where(
            (index == self.subgoal_names.index("insert"))[:, None], torch.full_like(s, self.insert_speed), s
        )
        return torch.where((index == self.subgoal_names.index("lift"))[:, None], torch.full_like(s, self.lift_speed), s)


# ---------------------------------------------------------------------------------------------- task spec
def planning_world(env, arm: int):
    """Collision world of the rack, box and the other arm for planning `arm` (env 0)."""
    from .worlds import box_pickup_world_from_env

    return box_pickup_world_from_env(env, 0, planning_agent=arm)


def correction_candidates(env, arm: int, n: int, gen: torch.Generator) -> torch.Tensor:
    """`[n, 3]` targets in front of the gate, outside the rack post on `arm`'s side (where h^v = 0)."""
    u = env.unwrapped
    U = lambda a, b, k: a + (b - a) * torch.rand(k, generator=gen)
    gx, p, zc = float(u.gate_x[0]), float(u.rack_half_width[0]), float(u.rack_height[0])
    sign = 1.0 if arm == 0 else -1.0
    return torch.stack([gx - U(0.06, 0.12, n), sign * (p + U(0.07, 0.12, n)), U(0.12, min(zc - 0.04, 0.3), n)], -1)


def _spec():
    from topovla_ms.tasks.spec import TaskSpec

    # correction_orientation stays free: a Box Pickup correction is a detour of the whole arm
    return TaskSpec(
        name="box_pickup",
        env_id="TopoBoxPickup-v1",
        oracle=BoxPickupOracle,
        planning_world=planning_world,
        correction_candidates=correction_candidates,
        active_arm=1,
        perturb_std=0.05,
        touch_ok=(),
        mismatched_starts=True,
    )


SPEC = _spec()
