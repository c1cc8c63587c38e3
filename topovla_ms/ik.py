"""The one inverse-kinematics iteration of the project: damped least squares projected onto joint limits.

Two callers, one loop. The tasks' reset placer (:class:`topovla_ms.tasks.scene.PandaIK`) runs it from one
seed per env with a null-space pull toward that seed, so the seed chooses the elbow; the planner's search
(:func:`topovla_ms.planning.ik.solve_ik`) runs it from many seeds per query with a per-iteration step cap
and ranks what converged. pytorch-kinematics supplies the Panda's FK and Jacobian but not a usable IK (its
solver's "converged" Panda solutions violate the joint limits), so the projection onto the limits happens
inside every iteration: iterates are always feasible. The loop lives in the simulator-free core because
``tasks/`` must not import the privileged ``planning/`` side; it knows nothing about the robot beyond the
``fk`` / ``jacobian`` callables and the limits.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

__all__ = ["damped_least_squares_ik", "small_angle_rotation_error"]


def small_angle_rotation_error(R_target: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Axis-angle ``[..., 3]`` of ``R -> R_target`` in its small-angle form (the vee of the skew part).

    Accurate near convergence and cheaper than the exact log map; the reset placer uses it.
    """
    r = R_target @ R.transpose(-1, -2)
    return 0.5 * torch.stack(
        [r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1
    )


def damped_least_squares_ik(
    fk: Callable[[torch.Tensor], tuple[torch.Tensor, Any]],
    jacobian: Callable[[torch.Tensor, Any], torch.Tensor],
    q: torch.Tensor,
    lower: torch.Tensor,
    upper: torch.Tensor,
    target_pos: torch.Tensor,
    target_rot: torch.Tensor | None,
    rotation_error: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    *,
    iterations: int,
    damping: float,
    rot_weight: float,
    pos_tol: float,
    rot_tol: float,
    seeds_per_query: int = 1,
    early_stop: bool = True,
    max_step: float | None = None,
    posture_gain: float = 0.0,
) -> torch.Tensor:
    """Iterate ``q [N, n]`` toward ``target_pos [N, 3]`` (and ``target_rot [N, 3, 3]``, or ``None`` for
    position only); returns the last iterate, always within ``[lower, upper]``.

    ``fk(q) -> (tcp [N, 4, 4], aux)`` and ``jacobian(q, aux) -> [N, 6, n]`` (rows: linear, angular) give
    the chain; ``aux`` lets a backend reuse its FK pass for the Jacobian. Every 4th iteration the loop stops
    once each query (``seeds_per_query`` consecutive rows) has a row within ``pos_tol`` / ``rot_tol``
    (``early_stop=False`` runs every iteration: for callers that accept a row on more than the tolerances).
    ``max_step`` caps ``|dq|_inf`` per iteration (keeps the linearisation valid from far seeds).
    ``posture_gain > 0`` adds a null-space pull toward the start ``q`` for the first half of the
    iterations, then lets the task converge alone; it needs the explicit pseudo-inverse for the projector,
    so only then is ``(J J^T + lambda^2 I)^-1`` formed instead of solved.
    """
    if iterations < 1 or damping <= 0 or (max_step is not None and max_step <= 0):
        raise ValueError("iterations must be >= 1 and damping, max_step positive")
    n, rows = q.shape[-1], 3 if target_rot is None else 6
    dt, dev = q.dtype, q.device
    w = torch.ones(rows, dtype=dt, device=dev)
    w[3:] = rot_weight
    lam2_eye = (damping**2) * torch.eye(rows, dtype=dt, device=dev)
    posture = q.clone() if posture_gain > 0 else None
    for it in range(iterations):
        tcp, aux = fk(q)
        err = target_pos - tcp[:, :3, 3]
        done = err.norm(dim=-1) <= pos_tol
        if target_rot is not None:
            rot_err = rotation_error(target_rot, tcp[:, :3, :3])
            done = done & (rot_err.norm(dim=-1) <= rot_tol)
            err = torch.cat([err, rot_err], dim=-1)
        if early_stop and it % 4 == 3 and bool(done.reshape(-1, seeds_per_query).any(-1).all()):
            break
        err = err * w
        jac = jacobian(q, aux)[:, :rows] * w[:, None]
        jjt = jac @ jac.transpose(1, 2) + lam2_eye
        if posture is None:
            dq = (jac.transpose(1, 2) @ torch.linalg.solve(jjt, err[..., None]))[..., 0]
        else:
            pinv = jac.transpose(1, 2) @ torch.linalg.inv(jjt)
            dq = (pinv @ err[..., None])[..., 0]
            if it < iterations // 2:  # secondary task in the null space: stay near the seed posture
                null = torch.eye(n, dtype=dt, device=dev) - pinv @ jac
                dq = dq + (null @ (posture_gain * (posture - q))[..., None])[..., 0]
        if max_step is not None:
            dq = dq * (max_step / dq.abs().amax(-1, keepdim=True).clamp_min(1e-12)).clamp(max=1.0)
        q = torch.maximum(torch.minimum(q + dq, upper), lower)
    return q
