"""Low-level end-effector control of one arm through the env's `pd_ee_delta_pose` actions.

Algorithm 1 needs three motions that are not policy rollouts: PerturbState moves the active TCP to a
noisy target, CorrectSignature executes a planned joint path, and ContinueTask's fallback drives the TCPs
to the next subgoal. All three go through `drive_tcp`, which steps the env with the oracle's
`CartesianController` (ManiSkill's own IK turns each delta into joint targets) while the other arm holds
its pose, and reports every step to an optional callback so the caller can record it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from .oracle import CartesianController, CartesianControllerConfig, quat_angle

StepCallback = Callable[[torch.Tensor, dict, torch.Tensor, torch.Tensor], None]  # (action, info, term, trunc)


@dataclass
class DriveResult:
    reached: bool  # the last waypoint was reached within tolerance
    steps: int
    info: dict | None  # info of the last env step (None when no step was taken)
    tcp_path: torch.Tensor = field(default_factory=lambda: torch.zeros(0, 3))  # [steps + 1, 3] world TCP of `arm`
    terminated: bool = False


def gripper_commands(env) -> torch.Tensor:
    """`[B, 2]` gripper actions that keep each gripper as it is: -1 (closed) where the fingers are
    closed on something, +1 where they are open -- so holding an object keeps squeezing it."""
    u = env.unwrapped
    q = torch.stack([a.robot.get_qpos()[:, 7:9].mean(-1) for a in u.agent.agents], -1)
    return torch.where(q < 0.03, -torch.ones_like(q), torch.ones_like(q))


def _step_arm(
    env,
    ctrl: CartesianController,
    arm: int,
    pose: torch.Tensor,
    hold: torch.Tensor,
    grip: torch.Tensor,
    path: list,
    on_step: StepCallback | None,
) -> tuple[dict, bool]:
    """One control step driving `arm` toward `pose [7]` while the other arm holds `hold [7]`; appends the
    arm's new TCP position to `path`. Returns (info, terminated)."""
    u = env.unwrapped
    target = torch.empty(2, 7)
    target[arm], target[1 - arm] = pose, hold
    action = ctrl(env, target[None].to(u.device), grip[None].to(u.device))
    _, _, term, trunc, info = env.step(action)
    path.append(u.ee_poses()[0, arm, :3].cpu())
    if on_step is not None:
        on_step(action, info, term, trunc)
    return info, bool(torch.as_tensor(term).any())


def _step_toward(cur: torch.Tensor, target: torch.Tensor, speed: float) -> torch.Tensor:
    """`[7]` pose at most `speed` m from `cur [7]` toward `target [7]`, with the target's orientation (the
    controller bounds the rotation per step)."""
    d = target[:3] - cur[:3]
    n = float(d.norm())
    out = target.clone()
    if n > speed:
        out[:3] = cur[:3] + d * (speed / n)
    return out


def _at_pose(u, arm: int, pose: torch.Tensor, pos_tol: float, rot_tol: float) -> bool:
    cur = u.ee_poses()[0].cpu()
    return bool((cur[arm, :3] - pose[:3]).norm() <= pos_tol and quat_angle(cur[arm, 3:], pose[3:]) <= rot_tol)


def drive_tcp(
    env,
    arm: int,
    waypoints: torch.Tensor,
    *,
    gripper: torch.Tensor | None = None,
    other_targets: torch.Tensor | None = None,
    pos_tol: float = 0.01,
    rot_tol: float = 0.15,
    waypoint_tol: float = 0.02,
    max_steps: int = 60,
    controller: CartesianControllerConfig | None = None,
    on_step: StepCallback | None = None,
    stop: Callable[[dict], bool] | None = None,
) -> DriveResult:
    """Drive `arm`'s TCP (env 0 of a single-env task) through `waypoints [K, 7]` (world xyz + wxyz).

    Intermediate waypoints count as passed within `waypoint_tol`; the last one needs `pos_tol` and
    `rot_tol`. The other arm tracks `other_targets [7]` (default: its pose when called). Stops early when
    `stop(info)` is true or the env terminates.
    """
    u = env.unwrapped
    if int(getattr(u, "num_envs", 1)) != 1:
        raise ValueError("drive_tcp drives a single env")
    if arm not in (0, 1):
        raise ValueError(f"arm must be 0 (left) or 1 (right), got {arm}")
    wp = torch.as_tensor(waypoints, dtype=torch.float32).reshape(-1, 7)
    if wp.shape[0] == 0 or not torch.isfinite(wp).all():
        raise ValueError("waypoints must be a non-empty finite [K, 7] tensor")
    ctrl = CartesianController(controller)
    start = u.ee_poses()[0].clone().cpu()
    hold = start[1 - arm] if other_targets is None else torch.as_tensor(other_targets, dtype=torch.float32).reshape(7)
    grip = (
        gripper_commands(env)[0].cpu() if gripper is None else torch.as_tensor(gripper, dtype=torch.float32).reshape(2)
    )
    k, steps, info = 0, 0, None
    path = [start[arm, :3]]
    terminated = False
    while steps < max_steps:
        cur = u.ee_poses()[0].cpu()
        last = k == wp.shape[0] - 1
        d = (cur[arm, :3] - wp[k, :3]).norm()
        if last:
            if d <= pos_tol and quat_angle(cur[arm, 3:], wp[k, 3:]) <= rot_tol:
                return DriveResult(True, steps, info, torch.stack(path), terminated)
        elif d <= waypoint_tol:
            k += 1
            continue
        info, terminated = _step_arm(env, ctrl, arm, wp[k], hold, grip, path, on_step)
        steps += 1
        if terminated or (stop is not None and stop(info)):
            break
    return DriveResult(_at_pose(u, arm, wp[-1], pos_tol, rot_tol), steps, info, torch.stack(path), terminated)


def drive_both(
    env,
    targets: torch.Tensor,
    grippers: torch.Tensor,
    *,
    pos_tol: float = 0.01,
    rot_tol: float = 0.15,
    max_steps: int = 60,
    controller: CartesianControllerConfig | None = None,
    on_step: StepCallback | None = None,
    stop: Callable[[dict], bool] | None = None,
    path_arm: int = 1,
) -> DriveResult:
    """Drive both TCPs (single env) to `targets [2, 7]` with gripper commands `grippers [2]` -- the IK
    end-effector controller of ContinueTask's fallback. `tcp_path` is arm `path_arm`'s TCP path."""
    u = env.unwrapped
    if int(getattr(u, "num_envs", 1)) != 1:
        raise ValueError("drive_both drives a single env")
    tgt = torch.as_tensor(targets, dtype=torch.float32).reshape(2, 7)
    grip = torch.as_tensor(grippers, dtype=torch.float32).reshape(2)
    if not torch.isfinite(tgt).all():
        raise ValueError("targets contain NaN or inf")
    ctrl = CartesianController(controller)
    if path_arm not in (0, 1):
        raise ValueError(f"path_arm must be 0 or 1, got {path_arm}")
    path = [u.ee_poses()[0, path_arm, :3].cpu()]
    info, steps, terminated = None, 0, False

    def at_target() -> bool:
        cur = u.ee_poses()[0].cpu()
        return bool(
            ((cur[:, :3] - tgt[:, :3]).norm(dim=-1) <= pos_tol).all()
            and (quat_angle(cur[:, 3:], tgt[:, 3:]) <= rot_tol).all()
        )

    while steps < max_steps and not at_target():
        action = ctrl(env, tgt[None].to(u.device), grip[None].to(u.device))
        _, _, term, trunc, info = env.step(action)
        steps += 1
        path.append(u.ee_poses()[0, path_arm, :3].cpu())
        if on_step is not None:
            on_step(action, info, term, trunc)
        if bool(torch.as_tensor(term).any()):
            terminated = True
            break
        if stop is not None and stop(info):
            break
    return DriveResult(at_target(), steps, info, torch.stack(path), terminated)


def track_tcp_trajectory(
    env,
    arm: int,
    poses: torch.Tensor,
    *,
    gripper: torch.Tensor | None = None,
    settle_steps: int = 20,
    pos_tol: float = 0.01,
    rot_tol: float = 0.15,
    controller: CartesianControllerConfig | None = None,
    on_step: StepCallback | None = None,
    stop: Callable[[dict], bool] | None = None,
    other_targets: torch.Tensor | None = None,
    other_speed: float = CartesianControllerConfig.max_step,
) -> DriveResult:
    """Follow a time-parameterized TCP trajectory `poses [T, 7]` (one target per control step, e.g. FK
    of `rrt.time_parameterize`), then settle on the last pose for up to `settle_steps`. `gripper [2]`:
    the gripper commands to hold (default: each gripper as it is, :func:`gripper_commands`).

    The other arm holds its pose, or with `other_targets [7]` moves toward that pose at `other_speed` m per
    step (default: the oracle's TCP speed) -- an idle arm that keeps making the task's progress.

    Commanding the next pose at every step (not "go to waypoint k until within tolerance") keeps the
    executed arm close to the planned joint path: ManiSkill's IK starts each step from the current
    joints and the targets move at a speed the arm can follow.
    """
    u = env.unwrapped
    poses = torch.as_tensor(poses, dtype=torch.float32).reshape(-1, 7)
    if poses.shape[0] == 0 or not torch.isfinite(poses).all():
        raise ValueError("poses must be a non-empty finite [T, 7] tensor")
    ctrl = CartesianController(controller or CartesianControllerConfig(max_step=0.02, max_rot_step=0.1))
    hold = u.ee_poses()[0, 1 - arm].cpu().clone()
    if other_targets is not None:
        other_targets = torch.as_tensor(other_targets, dtype=torch.float32).reshape(7)
        if not torch.isfinite(other_targets).all() or other_speed <= 0:
            raise ValueError("other_targets must be a finite [7] pose and other_speed > 0")
    grip = (
        gripper_commands(env)[0].cpu() if gripper is None else torch.as_tensor(gripper, dtype=torch.float32).reshape(2)
    )
    path = [u.ee_poses()[0, arm, :3].cpu()]
    info, steps, terminated = None, 0, False
    for t in range(poses.shape[0] + settle_steps):
        cur = u.ee_poses()[0].cpu()
        if other_targets is not None:
            hold = _step_toward(cur[1 - arm], other_targets, other_speed)
        if (
            t >= poses.shape[0]
            and (cur[arm, :3] - poses[-1, :3]).norm() <= pos_tol
            and quat_angle(cur[arm, 3:], poses[-1, 3:]) <= rot_tol
        ):
            break
        info, terminated = _step_arm(env, ctrl, arm, poses[min(t, poses.shape[0] - 1)], hold, grip, path, on_step)
        steps += 1
        if terminated or (stop is not None and stop(info)):
            break
    return DriveResult(_at_pose(u, arm, poses[-1], pos_tol, rot_tol), steps, info, torch.stack(path), terminated)
