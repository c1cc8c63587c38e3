"""JT-RRT: workspace-goal-directed RRT (Vande Weghe, Ferguson, Srinivasa 2007) for one Panda arm.

The tree lives in joint space; the goal is a Cartesian TCP target (position, optionally orientation).
Random extensions grow the tree toward uniform joint samples (batched: several samples per iteration,
one batched edge check); with probability `goal_bias` the node closest to the target *in workspace* is
instead extended by Jacobian-transpose steps toward it. No IK is solved for the goal, so any of the
arm's redundant solutions can be reached. Paths are shortcut, then time-parameterized into the env's
`pd_joint_pos` targets or `pd_ee_delta_pose` deltas.

Everything random draws from one `torch.Generator` seeded by the config: the same query and seed give
the same path. Runs are bounded by `max_iters` and `time_limit_s` and end in a `PlanResult` whose
`success` is False (with a reason) rather than an exception when no path is found.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import torch

from .collision import CollisionChecker
from .kinematics import FKResult, PandaKinematics, quat_to_matrix, rotation_error


@dataclass
class JTRRTConfig:
    max_iters: int = 3000  # tree-growing iterations (each adds up to `batch_size` random nodes)
    time_limit_s: float = 5.0
    max_nodes: int = 20000
    step_size: float = 0.25  # rad, joint-space L2 length of a random extension
    batch_size: int = 8  # random samples per iteration
    connect_steps: int = 4  # steps a random extension may take toward its sample (1 = classic RRT)
    goal_bias: float = 0.35  # probability that an iteration is a Jacobian-transpose goal extension
    jt_max_steps: int = 12  # JT steps per goal extension
    workspace_bias: float = 0.3  # probability of a workspace-exploration iteration (JT toward random TCP points)
    workspace_margin: float = 0.15  # m around the start/goal TCP box where exploration points are drawn
    jt_max_joint_step: float = 0.12  # rad, cap on one JT step (|dq|_2)
    goal_step: str = "dls"  # "transpose" (pure J^T e) or "dls" (damped least squares) for oriented goals
    dls_damping: float = 0.05
    nullspace_noise: float = 0.1  # rad, random null-space motion added to DLS goal steps
    nullspace_clearance_step: float = 0.05  # rad of null-space motion along the clearance gradient
    clearance_horizon: float = 0.03  # m: that motion is applied when the clearance is below this
    goal_top_k: int = 16  # half the goal extensions start from a random one of the k workspace-closest nodes
    goal_tol: float = 0.01  # m
    rot_tol: float = 0.1  # rad, only when a target orientation is given
    rot_weight: float = 0.15  # m per rad in the workspace distance
    fail_penalty: float = 0.02  # m added to a node's workspace score per failed goal extension from it
    allow_start_in_collision: bool = True  # let the arm back out of a start in contact (see `escape_slack`)
    escape_slack: float = 0.01  # m a state in contact may lose vs. its parent while escaping (floored at the start's)
    shortcut_iters: int = 80
    single_thread: bool = True  # plan with torch.set_num_threads(1) (see `plan`)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.max_iters < 1 or self.max_nodes < 2 or self.batch_size < 1:
            raise ValueError("max_iters, max_nodes and batch_size must be positive")
        if not 0.0 <= self.goal_bias <= 1.0:
            raise ValueError(f"goal_bias must be in [0, 1], got {self.goal_bias}")
        if self.goal_step not in ("dls", "transpose"):
            raise ValueError(f"goal_step must be 'dls' or 'transpose', got {self.goal_step!r}")
        if self.step_size <= 0 or self.goal_tol <= 0 or self.time_limit_s <= 0:
            raise ValueError("step_size, goal_tol and time_limit_s must be positive")


@dataclass
class PlanResult:
    success: bool
    path: torch.Tensor | None  # [K, 7] joint waypoints (shortcut), start first; None on failure
    reason: str  # "reached", "start_in_collision", "iteration_limit", "time_limit", "node_limit", ...
    iterations: int
    num_nodes: int
    time_s: float
    goal_error: float  # m (+ weighted rotation) of the best node / of the path's end
    raw_path: torch.Tensor | None = None  # before shortcutting
    ee_path: torch.Tensor | None = field(default=None, repr=False)  # [K, 3] TCP positions along `path`

    def ee_path_length(self) -> float:
        if self.ee_path is None or self.ee_path.shape[0] < 2:
            return 0.0
        return float((self.ee_path[1:] - self.ee_path[:-1]).norm(dim=-1).sum())


class JTRRTPlanner:
    """Plans one arm's joint path to a TCP target against a `CollisionChecker` (which holds the world)."""

    def __init__(self, checker: CollisionChecker, config: JTRRTConfig | None = None) -> None:
        self.checker = checker
        self.kin: PandaKinematics = checker.kin
        self.cfg = config or JTRRTConfig()

    # ---------------------------------------------------------------- helpers
    def _goal_error(self, T: torch.Tensor, p_goal: torch.Tensor, R_goal: torch.Tensor | None):
        """Workspace error vector `[N, 3|6]` and scalar distance `[N]` (rotation weighted)."""
        e = p_goal - T[..., :3, 3]
        d_pos = e.norm(dim=-1)
        if R_goal is None:
            return e, d_pos, d_pos, torch.zeros_like(d_pos)
        er = rotation_error(R_goal.expand_as(T[..., :3, :3]), T[..., :3, :3])
        d_rot = er.norm(dim=-1)
        return torch.cat([e, er], -1), d_pos + self.cfg.rot_weight * d_rot, d_pos, d_rot

    def _threshold(self, parent_clear: torch.Tensor) -> torch.Tensor:
        """Clearance a child state must keep: 0 normally; while escaping a start in contact, the parent's
        clearance minus `escape_slack` (one link may come a little closer while another backs out), never
        below the start's own."""
        thr = parent_clear.clamp(max=0)
        thr = torch.where(thr < 0, (thr - self.cfg.escape_slack).clamp(min=self._start_clear), thr)
        return thr

    def _edges_valid(self, q0: torch.Tensor, q1: torch.Tensor, thr: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Edges `q0 [K, 7] -> q1 [K, 7]` sampled at the checker's resolution. A state is valid if its
        clearance is >= `thr [K]`: 0 normally, the parent's (negative) clearance while escaping a start
        that is already in contact -- so the arm may back out of contact but never dig deeper.
        Returns (valid [K], clearance of q1 [K], FKResult of q1)."""
        res = self.checker.cfg.edge_resolution
        n = max(1, int(math.ceil(float((q1 - q0).abs().amax()) / res))) if q0.shape[0] else 1
        t = torch.linspace(0, 1, n + 1, dtype=q0.dtype)[1:]
        pts = q0[:, None] + t[None, :, None] * (q1 - q0)[:, None]
        clear, fk = self.checker.clearance(pts, return_fk=True)  # [K, n]
        ok = (clear >= thr[:, None] - 1e-6).all(-1) & self.kin.within_limits(pts).all(-1)
        end = FKResult(fk.link_poses[:, -1], fk.joint_axes[:, -1], fk.joint_origins[:, -1])
        return ok, clear[:, -1], end

    # ---------------------------------------------------------------- planning
    def plan(
        self, q_start: torch.Tensor, target_pos: torch.Tensor, target_quat: torch.Tensor | None = None
    ) -> PlanResult:
        """Grow the tree from `q_start [7]` until a node's TCP is within tolerance of the target.

        Runs with one intra-op thread (restored afterwards): the planner's tensors are small, and on a
        busy CPU multi-threaded small ops are many times slower than single-threaded ones."""
        threads = torch.get_num_threads()
        if self.cfg.single_thread and threads != 1:
            torch.set_num_threads(1)
        try:
            return self._plan(q_start, target_pos, target_quat)
        finally:
            if torch.get_num_threads() != threads:
                torch.set_num_threads(threads)

    def _plan(self, q_start: torch.Tensor, target_pos: torch.Tensor, target_quat: torch.Tensor | None) -> PlanResult:
        cfg, kin = self.cfg, self.kin
        t0 = time.perf_counter()
        q_start = kin._check_q(q_start).reshape(7)
        p_goal = torch.as_tensor(target_pos, dtype=kin.dtype).reshape(3)
        if not torch.isfinite(p_goal).all():
            raise ValueError("target_pos contains NaN or inf")
        R_goal = None
        if target_quat is not None:
            tq = torch.as_tensor(target_quat, dtype=kin.dtype).reshape(4)
            if not torch.isfinite(tq).all() or tq.norm() < 1e-6:
                raise ValueError("target_quat must be a finite non-zero wxyz quaternion")
            R_goal = quat_to_matrix(tq)
        gen = torch.Generator().manual_seed(cfg.seed)
        self._gen = gen

        def fail(reason, iters=0, n=1, err=math.inf):
            return PlanResult(False, None, reason, iters, n, time.perf_counter() - t0, err)

        if not bool(kin.within_limits(q_start)):
            return fail("start_outside_joint_limits")
        start_clear = float(self.checker.clearance(q_start))
        if start_clear < 0 and not cfg.allow_start_in_collision:
            return fail("start_in_collision")

        N = cfg.max_nodes
        nodes = torch.empty(N, 7, dtype=kin.dtype)
        parent = torch.full((N,), -1, dtype=torch.long)
        score = torch.empty(N, dtype=kin.dtype)  # workspace distance to goal
        fails = torch.zeros(N, dtype=kin.dtype)
        nodes[0] = q_start
        T0 = kin.tcp_pose(q_start)
        _, d0, dp0, dr0 = self._goal_error(T0[None], p_goal, R_goal)
        score[0] = d0[0]
        tcp = torch.empty(N, 3, dtype=kin.dtype)  # TCP position of every node (workspace nearest neighbour)
        tcp[0] = T0[:3, 3]
        clear = torch.empty(N, dtype=kin.dtype)  # clearance of every node (negative only while escaping)
        clear[0] = start_clear
        self._start_clear = min(start_clear, 0.0)
        self._tcp, self._clear = tcp, clear
        ws_lo = torch.minimum(T0[:3, 3], p_goal) - cfg.workspace_margin
        ws_hi = torch.maximum(T0[:3, 3], p_goal) + cfg.workspace_margin
        n = 1

        def reached(dp, dr):
            ok = dp <= cfg.goal_tol
            return ok & (dr <= cfg.rot_tol) if R_goal is not None else ok

        goal_node = 0 if bool(reached(dp0, dr0)[0]) else -1
        reason = "iteration_limit"
        it = 0
        lo, span = kin.lower, kin.upper - kin.lower
        while goal_node < 0 and it < cfg.max_iters:
            it += 1
            if time.perf_counter() - t0 > cfg.time_limit_s:
                reason = "time_limit"
                break
            if n + max(cfg.batch_size, cfg.jt_max_steps) >= N:
                reason = "node_limit"
                break
            r = float(torch.rand((), generator=gen))
            if r < cfg.goal_bias:
                # --- Jacobian-transpose extension from the workspace-closest node toward the goal
                ranked = score[:n] + cfg.fail_penalty * fails[:n]
                top = torch.topk(ranked, min(cfg.goal_top_k, n), largest=False).indices
                k = (
                    int(top[torch.randint(top.shape[0], (), generator=gen)])
                    if float(torch.rand((), generator=gen)) < 0.5
                    else int(top[0])
                )
                n, goal_node = self._jt_extend(
                    nodes,
                    parent,
                    score,
                    fails,
                    n,
                    torch.tensor([k]),
                    p_goal[None],
                    R_goal,
                    p_goal,
                    R_goal,
                    reached,
                    count_fails=True,
                )
            elif r < cfg.goal_bias + cfg.workspace_bias:
                # --- workspace exploration: JT steps toward random TCP points near start and goal,
                # each from the tree node whose TCP is closest to its point
                pts = ws_lo + (ws_hi - ws_lo) * torch.rand(cfg.batch_size, 3, generator=gen, dtype=kin.dtype)
                ks = torch.cdist(pts, tcp[:n]).argmin(-1)
                n, goal_node = self._jt_extend(
                    nodes,
                    parent,
                    score,
                    fails,
                    n,
                    ks,
                    pts,
                    None,
                    p_goal,
                    R_goal,
                    reached,
                )
            else:
                # --- batched random extension, "connect"-style: up to `connect_steps` steps per sample
                q_rand = lo + span * torch.rand(cfg.batch_size, 7, generator=gen, dtype=kin.dtype)
                cur = torch.cdist(q_rand, nodes[:n]).argmin(-1)
                for _ in range(cfg.connect_steps):
                    q_near = nodes[cur]
                    diff = q_rand - q_near
                    dist = diff.norm(dim=-1, keepdim=True)
                    q_new = q_near + diff * (cfg.step_size / dist.clamp_min(1e-9)).clamp(max=1.0)
                    ok, c_new, fk_new = self._edges_valid(q_near, q_new, self._threshold(clear[cur]))
                    ok &= dist[:, 0] > 1e-6
                    m = int(ok.sum())
                    if m == 0 or n + m >= N:
                        break
                    q_ok = q_new[ok]
                    Tn = fk_new.tcp[ok]
                    _, dn, dpn, drn = self._goal_error(Tn, p_goal, R_goal)
                    nodes[n : n + m], parent[n : n + m], score[n : n + m] = q_ok, cur[ok], dn
                    tcp[n : n + m], clear[n : n + m] = Tn[:, :3, 3], c_new[ok]
                    hit = reached(dpn, drn)
                    if bool(hit.any()):
                        goal_node = n + int(hit.nonzero()[0, 0])
                        n += m
                        break
                    q_rand, cur = q_rand[ok], torch.arange(n, n + m)
                    n += m
                    arrived = (q_rand - q_ok).norm(dim=-1) <= 1e-6
                    q_rand, cur = q_rand[~arrived], cur[~arrived]
                    if q_rand.shape[0] == 0:
                        break

        best_err = float(score[:n].min())
        if goal_node < 0:
            return fail(reason, it, n, best_err)
        idx = [goal_node]
        while parent[idx[-1]] >= 0:
            idx.append(int(parent[idx[-1]]))
        raw = nodes[torch.tensor(idx[::-1])].clone()
        path = self.shortcut(raw, gen)
        ee = kin.tcp_pose(path)
        _, d_end, _, _ = self._goal_error(ee[-1:], p_goal, R_goal)
        return PlanResult(True, path, "reached", it, n, time.perf_counter() - t0, float(d_end[0]), raw, ee[:, :3, 3])

    def _jt_extend(self, nodes, parent, score, fails, n, ks, p_tgt, R_tgt, p_goal, R_goal, reached, count_fails=False):
        """Batched Jacobian-transpose steps from nodes `ks [K]` toward TCP targets `p_tgt [K, 3]` (and
        `R_tgt`), adding every valid step that makes progress. The step length along J^T e is the one
        minimizing the linearized error (Buss 2004), capped at `jt_max_joint_step`. Returns (n, goal_node)."""
        cfg, kin = self.cfg, self.kin
        tcp, clear = self._tcp, self._clear
        cur = ks.clone()
        q = nodes[cur]
        goal_node = -1
        fk = kin.forward(q)
        for _ in range(cfg.jt_max_steps):
            if q.shape[0] == 0 or n + q.shape[0] >= nodes.shape[0]:
                break
            e, d, _, _ = self._goal_error(fk.tcp, p_tgt, R_tgt)
            J = kin.jacobian(q, fk)
            if R_tgt is None:
                J = J[:, :3]
                w = e
            else:
                w = torch.cat([e[:, :3], cfg.rot_weight * e[:, 3:]], -1)
                J = torch.cat([J[:, :3], cfg.rot_weight * J[:, 3:]], 1)
            if cfg.goal_step == "dls" and R_tgt is not None:
                # damped least squares: J^T (J J^T + l^2 I)^-1 e -- the transpose step preconditioned, which
                # converges on position *and* orientation where plain J^T stalls; still no IK for the goal
                JJt = J @ J.transpose(1, 2) + (cfg.dls_damping**2) * torch.eye(J.shape[1], dtype=J.dtype)
                Jpinv = J.transpose(1, 2) @ torch.linalg.inv(JJt)  # [K, 7, 6]
                dq = (Jpinv @ w.unsqueeze(-1)).squeeze(-1)
                z = torch.zeros_like(dq)
                if cfg.nullspace_noise > 0:  # a random self-motion, so retries from a blocked node differ
                    z = z + cfg.nullspace_noise * torch.randn(dq.shape, generator=self._gen, dtype=dq.dtype)
                if cfg.nullspace_clearance_step > 0:
                    # self-motion up the clearance gradient where the arm is close to something: lets the
                    # elbow/wrist move away from the table or a post while the TCP keeps converging
                    qg = q.detach().clone().requires_grad_(True)
                    with torch.enable_grad():
                        c = self.checker.clearance(qg)
                        (gc,) = torch.autograd.grad(c.sum(), qg)
                    near = (c.detach() < cfg.clearance_horizon).to(dq.dtype)[:, None]
                    z = z + near * cfg.nullspace_clearance_step * gc / gc.norm(dim=-1, keepdim=True).clamp_min(1e-9)
                dq = dq + z - (Jpinv @ (J @ z.unsqueeze(-1))).squeeze(-1)
            else:
                g = (J.transpose(1, 2) @ w.unsqueeze(-1)).squeeze(-1)  # J^T e  [K, 7]
                Jg = (J @ g.unsqueeze(-1)).squeeze(-1)
                alpha = (w * Jg).sum(-1) / (Jg * Jg).sum(-1).clamp_min(1e-12)
                dq = alpha[:, None] * g
            norm = dq.norm(dim=-1, keepdim=True)
            dq = dq * (cfg.jt_max_joint_step / norm.clamp_min(1e-12)).clamp(max=1.0)
            q_new = kin.clamp(q + dq)
            ok, c_new, fk_new = self._edges_valid(q, q_new, self._threshold(clear[cur]))
            ok &= norm[:, 0] > 1e-6
            Tn = fk_new.tcp
            _, dn, _, _ = self._goal_error(Tn, p_tgt, R_tgt)
            ok &= dn < d - 1e-5  # progress toward this target, else it is a local minimum / limit
            if count_fails:
                fails[cur[~ok]] += 1
                fails[ks[~ok]] += 1
            m = int(ok.sum())
            if m == 0:
                break
            _, dg, dpg, drg = self._goal_error(Tn[ok], p_goal, R_goal)
            nodes[n : n + m], parent[n : n + m], score[n : n + m] = q_new[ok], cur[ok], dg
            tcp[n : n + m], clear[n : n + m] = Tn[ok][:, :3, 3], c_new[ok]
            hit = reached(dpg, drg)
            if bool(hit.any()):
                return n + m, n + int(hit.nonzero()[0, 0])
            cur = torch.arange(n, n + m)
            n += m
            q, p_tgt, ks = q_new[ok], p_tgt[ok], ks[ok]
            fk = FKResult(fk_new.link_poses[ok], fk_new.joint_axes[ok], fk_new.joint_origins[ok])
            if R_tgt is not None and R_tgt.ndim == 3 and R_tgt.shape[0] > 1:
                R_tgt = R_tgt[ok]
        return n, goal_node

    def shortcut(self, path: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        """Random shortcutting: replace the stretch between two random waypoints by a straight edge
        whenever that edge is valid; endpoints never move, so the goal stays reached."""
        path = path.clone()
        for _ in range(self.cfg.shortcut_iters):
            K = path.shape[0]
            if K <= 2:
                break
            i, j = sorted(torch.randint(0, K, (2,), generator=gen).tolist())
            if j - i < 2:
                continue
            thr = self._threshold(self.checker.clearance(path[i : i + 1]))
            if bool(self._edges_valid(path[i : i + 1], path[j : j + 1], thr)[0][0]):
                path = torch.cat([path[: i + 1], path[j:]], 0)
        return path


# --------------------------------------------------------------------------------------------------
# Time parameterization and env actions
# --------------------------------------------------------------------------------------------------
def time_parameterize(
    path: torch.Tensor,
    kin: PandaKinematics,
    control_freq: float = 20.0,
    speed: float = 0.3,
    max_ee_step: float = 0.02,
) -> torch.Tensor:
    """Resample a waypoint path into one joint target per control step `[T, 7]` (start excluded).

    Each segment runs at constant velocity: the slowest of `speed` x the URDF joint velocity limits and
    `max_ee_step` metres of TCP motion per control step (so `pd_ee_delta_pose` deltas stay in range).
    """
    path = kin._check_q(path).reshape(-1, 7)
    if path.shape[0] < 2:
        return path[1:].clone()
    if control_freq <= 0 or not 0 < speed <= 1 or max_ee_step <= 0:
        raise ValueError("control_freq > 0, speed in (0, 1] and max_ee_step > 0 required")
    dq_max = speed * kin.velocity_limits / control_freq  # rad per control step
    out = []
    for a, b in zip(path[:-1], path[1:]):
        steps = int(math.ceil(float(((b - a).abs() / dq_max).max())))
        # refine until the TCP moves at most max_ee_step per step
        while True:
            steps = max(steps, 1)
            t = torch.linspace(0, 1, steps + 1, dtype=path.dtype)
            seg = a + t[:, None] * (b - a)
            p = kin.tcp_pose(seg)[:, :3, 3]
            if float((p[1:] - p[:-1]).norm(dim=-1).max()) <= max_ee_step or steps > 10000:
                break
            steps *= 2
        out.append(seg[1:])
    return torch.cat(out, 0)


def joint_pos_actions(q_targets: torch.Tensor, gripper: float | torch.Tensor = 1.0) -> torch.Tensor:
    """`pd_joint_pos` actions `[T, 8]`: absolute arm targets (not normalized) + gripper in [-1, 1]."""
    q_targets = torch.as_tensor(q_targets).reshape(-1, 7)
    g = torch.as_tensor(gripper, dtype=q_targets.dtype).expand(q_targets.shape[0]).reshape(-1, 1)
    return torch.cat([q_targets, g], -1)


def ee_delta_pose_actions(
    kin: PandaKinematics,
    q_traj: torch.Tensor,
    q_start: torch.Tensor,
    gripper: float | torch.Tensor = 1.0,
    pos_scale: float = 0.1,
    rot_scale: float = -0.1,
) -> torch.Tensor:
    """Open-loop `pd_ee_delta_pose` actions `[T, 7]` reproducing the TCP motion of a joint trajectory.

    ManiSkill 3.0.1's controller (frame `root_translation:root_aligned_body_rotation`, relative to the
    current EE pose) maps the normalized action to `pos = a[:3] * pos_upper` and `rot = a[3:6] *
    rot_lower` (XYZ Euler, applied on the left in the root frame); with the Panda config that is
    `pos_scale = 0.1` and `rot_scale = -0.1`. Deltas are computed in the robot root frame, so `kin`'s
    base pose is factored out. Clipped to [-1, 1]; use `time_parameterize` so clipping does not bind.
    """
    from mani_skill.utils.geometry.rotation_conversions import matrix_to_euler_angles

    q_all = torch.cat([kin._check_q(q_start).reshape(1, 7), kin._check_q(q_traj).reshape(-1, 7)], 0)
    T_world = kin.tcp_pose(q_all)
    T = torch.linalg.inv(kin.base) @ T_world  # root frame
    dp = (T[1:, :3, 3] - T[:-1, :3, 3]) / pos_scale
    R_delta = T[1:, :3, :3] @ T[:-1, :3, :3].transpose(-1, -2)
    drot = matrix_to_euler_angles(R_delta, "XYZ") / rot_scale
    g = torch.as_tensor(gripper, dtype=dp.dtype).expand(dp.shape[0]).reshape(-1, 1)
    return torch.cat([dp, drot, g], -1).clamp(-1, 1)
