"""Algorithm 1 of the paper: h^v-aware demonstration generation (D_corr and D_cont).

For each task instance the base policy runs in closed loop; every `perturb_every` steps the state x_t
is saved and

1. `perturb_state`: Gaussian noise on the active TCP position, a low-level EE controller moves there
   (not recorded); unreachable targets and states in contact with the scene are discarded;
2. if h^v(x~) != h*, `correct_signature`: candidate Cartesian targets around the active TCP (plus
   task-informed ones), a JT-RRT plan to each in the sphere/primitive model of the scene, each plan
   executed in the simulator from x~ (state saved/restored), kept if it ends with h^v = h* without
   scene contact; the shortest TCP path wins and is replayed with the recorder -> one D_corr episode;
3. `continue_task` from the corrected state x+: the base policy runs toward the next subgoal; if it
   gets there keeping h*, nothing is added; else the IK EE controller drives both TCPs to the subgoal
   and, if that reaches it keeping h*, it is recorded -> one D_cont episode;

then x_t is restored and the nominal rollout goes on. Recorded episodes carry `source`
("correction" / "continuation"), prompt kinds and image waypoints of the EE path (the prompts). Their
`success` flags mark the segment's own goal (h* reached; subgoal reached with h* kept), so the loader's
`success_only` filter keeps exactly the usable ones.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import statistics
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from mani_skill.utils import gym_utils

from topovla_ms.config import add_set_argument, load_config, to_dict
from topovla_ms.data.loader import GRIPPER_DIMS

_NOT_IN_KEY = ("episodes", "out", "resume", "progress", "torch_threads")
_KEY_DEFAULTS = {
    "correction_rotation": "planned",
    "idle_arm": "hold",
    "continue_to": "subgoal",
    "tail_steps": 150,
}  # in the dataset key only where not the default


# Box Pickup correction queries take 7-300 iterations (median ~20) at ~60-90 iterations/s on a quiet
# core (BENCHMARKS.md, "Planning"); 400 leaves margin and makes a plan a function of its seed alone.
RRT_DEFAULTS: dict[str, Any] = {"max_iters": 400, "time_limit_s": 60.0}


@dataclass
class AugmentConfig:
    """Settings of one `topovla augment` run."""

    task: str = "box_pickup"
    policy: str = "oracle"  # "oracle" (scripted, with `oracle_noise`) or a VLA checkpoint path
    out: str = "runs/data/box_pickup_augment"
    episodes: int = 4  # task instances; instance i resets with seed + i
    seed: int = 10_000
    oracle_noise: float = 0.05  # action noise of the oracle standing in for pi_base
    max_steps: int | None = None  # per nominal rollout; None: the env's limit
    perturb_every: int = 10  # perturb every k-th state of the nominal rollout
    perturb_std: float | None = None  # m; None: the task's (TaskSpec.perturb_std)
    active_arm: int | None = None  # None: the task's (TaskSpec.active_arm)
    perturb_steps: int = 25
    perturb_tol: float = 0.02  # m: a perturbation target not reached this closely counts as unreachable
    contact_tol: float = 2e-3  # m of interpenetration that counts as a collision
    num_candidates: int = 6  # CorrectSignature candidate targets
    num_random_candidates: int | None = None  # of those, random around the TCP (None: half); the rest task-informed
    candidate_std: float = 0.08  # m, spread of the random candidates around the active TCP
    collision_margin: float = 0.005
    # "planned": track the planned joint path's TCP poses (the wrist turns as the path turns it; the goal
    # orientation is the task's, TaskSpec.correction_orientation). "hold": keep the active arm's current TCP
    # orientation, goal and path, so a correction turns the wrist no more than the nominal data does.
    correction_rotation: str = "planned"
    # The other (idle) arm during a correction. "hold": it keeps its pose. "subgoal": it moves toward its
    # next oracle subgoal at the oracle's speed, as the oracle's own mismatched-start demonstrations do
    # (Box Pickup: the arm on the right side heads for its pre-grasp while the other goes around its post),
    # so a correction does not leave the arms in a pairing the lockstep nominal data never shows.
    idle_arm: str = "hold"
    # JTRRTConfig overrides. Default: bounded by iterations (~5 s quiet), not the clock, so that D_corr
    # depends on the seed only and not on the machine's load; the 60 s wall-clock limit is a safety net.
    rrt: dict[str, Any] = field(default_factory=dict)
    # torch intra-op threads while augmenting: results are bitwise reproducible for a fixed count (a
    # different count changes float rounding, and closed-loop rollouts amplify it); 1 is also fastest here.
    torch_threads: int = 1
    continue_steps: int = 60
    # How far a D_cont episode goes. "subgoal" (the paper's ContinueTask): to the next subgoal. "end": on
    # from there with the task's scripted oracle to its end (both arms in lockstep through the rest of the
    # script), kept only where the task succeeds; the frames past the subgoal are unprompted, as the
    # ground-truth prompter leaves them. Why: a correction's D_cont ends before any of the task's later
    # phases, so the only examples of them start from nominal pairings of the arms (Box Pickup: lifts
    # after a correction fail with one arm in its handle and the other short of its own). Where pi_base
    # reaches the subgoal itself there is no D_cont episode either way.
    continue_to: str = "subgoal"
    tail_steps: int = 150  # cap on the oracle's steps past the subgoal (continue_to: end)
    max_corrections_per_episode: int = 3
    mismatch_prob: float = 0.5  # tasks with mismatched starts (TaskSpec.mismatched_starts): P(h^v_0 != h*)
    image_size: tuple[int, int] = (224, 224)
    sim_backend: str = "physx_cpu"
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    resume: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        from topovla_ms.tasks import TASKS

        if self.task not in TASKS:
            raise ValueError(f"unknown task {self.task!r}; known: {sorted(TASKS)}")
        if self.episodes < 0 or self.perturb_every < 1 or self.num_candidates < 1 or self.torch_threads < 1:
            raise ValueError("episodes >= 0, perturb_every >= 1, num_candidates >= 1 and torch_threads >= 1 required")
        if self.active_arm not in (None, 0, 1):
            raise ValueError(f"active_arm must be 0, 1 or None, got {self.active_arm}")
        if self.correction_rotation not in ("planned", "hold"):
            raise ValueError(f"correction_rotation must be 'planned' or 'hold', got {self.correction_rotation!r}")
        if self.idle_arm not in ("hold", "subgoal"):
            raise ValueError(f"idle_arm must be 'hold' or 'subgoal', got {self.idle_arm!r}")
        if self.continue_to not in ("subgoal", "end"):
            raise ValueError(f"continue_to must be 'subgoal' or 'end', got {self.continue_to!r}")
        if self.continue_steps < 1 or self.tail_steps < 1:
            raise ValueError("continue_steps >= 1 and tail_steps >= 1 required")
        from topovla_ms.config import check_fields
        from topovla_ms.planning.rrt import JTRRTConfig

        check_fields(JTRRTConfig, self.rrt, "rrt")  # the planner's keys and types (kept as given: the data's key)
        if self.policy != "oracle" and not Path(self.policy).exists():
            raise FileNotFoundError(f"policy checkpoint {self.policy} not found (or use policy='oracle')")

    @property
    def spec(self):
        """The task's :class:`~topovla_ms.tasks.TaskSpec`."""
        from topovla_ms.tasks import task_spec

        return task_spec(self.task)

    def task_default(self, key: str) -> Any:
        """This config's ``key`` where set, else the task's (``active_arm``, ``perturb_std``, ``touch_ok``)."""
        v = getattr(self, key, None)
        return getattr(self.spec, key) if v is None else v


@dataclass
class AugmentCounts:
    instances: int = 0
    perturbations: int = 0
    discarded: int = 0  # unreachable or in contact
    mismatches: int = 0
    corrections: int = 0
    corrections_failed: int = 0
    base_continued: int = 0  # pi_base reached the subgoal itself: no D_cont episode needed
    continuations: int = 0
    continuations_failed: int = 0
    correction_seconds: list[float] = field(default_factory=list)

    @classmethod
    def merged(cls, parts: list[Mapping[str, Any]]) -> AugmentCounts:
        """The sum of per-instance counts (as saved in augment_progress.json)."""
        total = cls()
        for part in parts:
            for k, v in part.items():
                if k in cls.__dataclass_fields__:
                    setattr(total, k, getattr(total, k) + (list(v) if isinstance(v, list) else v))
        return total

    def summary(self) -> dict[str, Any]:
        d = {k: v for k, v in to_dict(self).items() if k != "correction_seconds"}
        s = self.correction_seconds
        d["correction_seconds_median"] = round(statistics.median(s), 3) if s else None
        d["correction_seconds_mean"] = round(sum(s) / len(s), 3) if s else None
        return d


# ---------------------------------------------------------------------------------------------- env helpers
def make_env(cfg: AugmentConfig):
    from topovla_ms.tasks import make_env as make_task_env

    kwargs: dict[str, Any] = dict(num_envs=1, obs_mode="none", sim_backend=cfg.sim_backend)
    kwargs.update(cfg.env_kwargs)
    return make_task_env(cfg.task, image_size=cfg.image_size, mismatch_prob=cfg.mismatch_prob, **kwargs)


@dataclass
class Snapshot:
    """Everything needed to return to a state: the env's state dict, its step counter, policy copies."""

    state: dict
    elapsed: torch.Tensor
    extras: dict


def snapshot(env, **extras) -> Snapshot:
    """The env's state (`TopoBimanualEnv.snapshot_state`) plus deep copies of `extras` (policy state)."""
    state, elapsed = env.unwrapped.snapshot_state()
    return Snapshot(state, elapsed, {k: copy.deepcopy(v) for k, v in extras.items()})


def restore(env, snap: Snapshot) -> dict:
    """Set the env back to `snap`; returns the `info` of the restored state (h^v etc.)."""
    return env.unwrapped.restore_state(snap.state, snap.elapsed)


def arm_contacts(
    env, arm: int, touch_ok: tuple[str, ...] = (), penetration_tol: float = 2e-3
) -> list[tuple[str, str, float]]:
    """Contacts of `arm`'s links with anything but the actors named in `touch_ok` (`TopoBimanualEnv.arm_contacts`)."""
    return env.unwrapped.arm_contacts(arm, touch_ok, penetration_tol)


def _hv(info) -> int:
    return int(torch.as_tensor(info["hv"]).reshape(-1)[0])


def _hv_ok(info, h_star: int) -> bool:
    valid = bool(torch.as_tensor(info.get("hv_valid", True)).reshape(-1)[0])
    return _hv(info) == h_star and valid


# ---------------------------------------------------------------------------------------------- policies
class BasePolicy:
    """pi_base behind one call, `step(env) -> info` (one env step), for the oracle or a VLA checkpoint."""

    def __init__(self, cfg: AugmentConfig, env, generator: torch.Generator):
        from topovla_ms.planning.oracle import make_oracle

        self.cfg = cfg
        self.vla = None
        self.oracle = None
        self._chunk: list[torch.Tensor] = []
        if cfg.policy == "oracle":
            self.oracle = make_oracle(env, noise_std=cfg.oracle_noise, generator=generator)
        else:
            from topovla_ms.learners.factory import load_policy

            self.vla = load_policy(cfg.policy, kind="vla")

    def reset(self, env) -> None:
        self._chunk = []
        if self.oracle is not None:
            self.oracle.reset(env)
        else:
            self.vla.reset()

    def action(self, env) -> torch.Tensor:
        if self.oracle is not None:
            return self.oracle.act(env)
        if not self._chunk:
            from topovla_ms.policies import PolicyObservation

            u = env.unwrapped
            obs = PolicyObservation(
                rgb=u.render_scene_rgb().cpu(), state=u.robot_state().float().cpu(), instruction=[u.instruction]
            )
            self._chunk = list(self.vla.act(obs)[0])
        return self._chunk.pop(0)[None]

    @property
    def done(self) -> bool:
        return bool(self.oracle is not None and bool(torch.as_tensor(self.oracle.done).all()))


# ---------------------------------------------------------------------------------------------- Algorithm 1 pieces
def perturb_state(env, cfg: AugmentConfig, gen: torch.Generator) -> tuple[bool, dict, str]:
    """Move the active TCP to a Gaussian-perturbed position (not recorded). Returns (kept, info, why)."""
    from topovla_ms.planning.controllers import drive_tcp

    u = env.unwrapped
    arm = cfg.task_default("active_arm")
    pose = u.ee_poses()[0, arm].cpu().clone()
    target = pose.clone()
    target[:3] += cfg.task_default("perturb_std") * torch.randn(3, generator=gen)
    target[2] = target[2].clamp_min(0.03)
    res = drive_tcp(env, arm, target[None], pos_tol=cfg.perturb_tol, rot_tol=math.pi, max_steps=cfg.perturb_steps)
    info = res.info if res.info is not None else u.evaluate()  # None: the target was already within tolerance
    if not res.reached:
        return False, info, "unreachable"
    if arm_contacts(env, arm, cfg.task_default("touch_ok"), cfg.contact_tol):
        return False, info, "contact"
    return True, info, "ok"


def planning_world(env, arm: int):
    """The sphere/primitive collision world of the current scene for planning `arm` (the task's hook)."""
    from topovla_ms.tasks import task_name_of, task_spec

    return task_spec(task_name_of(env)).planning_world(env, arm)


def candidate_targets(env, arm: int, cfg: AugmentConfig, gen: torch.Generator) -> torch.Tensor:
    """`[N, 3]` Cartesian targets: around the active TCP, and (the rest) where the task's h* region lies
    (`TaskSpec.correction_candidates`)."""
    from topovla_ms.tasks import task_name_of, task_spec

    u = env.unwrapped
    tcp = u.ee_poses()[0, arm, :3].cpu()
    n_rand = (
        (cfg.num_candidates + 1) // 2
        if cfg.num_random_candidates is None
        else min(cfg.num_random_candidates, cfg.num_candidates)
    )
    out = [tcp + cfg.candidate_std * torch.randn(n_rand, 3, generator=gen)]
    n_hint = cfg.num_candidates - n_rand
    if n_hint > 0:
        out.append(task_spec(task_name_of(env)).correction_candidates(env, arm, n_hint, gen).to(tcp.dtype))
    pts = torch.cat(out)
    pts[:, 2] = pts[:, 2].clamp_min(0.03)
    return pts


def candidate_orientation(env, arm: int) -> torch.Tensor | None:
    """Target TCP orientation of the candidates (`TaskSpec.correction_orientation`): None leaves it free."""
    from topovla_ms.tasks import task_name_of, task_spec

    return task_spec(task_name_of(env)).correction_orientation(env, arm)


@dataclass
class Segment:
    """An executed, not yet recorded motion: its actions from a snapshot and the TCP path it produced."""

    actions: list[torch.Tensor]
    tcp_path: torch.Tensor  # [T + 1, 3] of the prompted arm
    final_info: dict
    subgoal: torch.Tensor | None = None  # [3] continuation target of the prompted arm
    prompt_steps: int | None = None  # actions drawn with the segment's prompt (None: all); the rest unprompted

    @property
    def ee_length(self) -> float:
        p = self.tcp_path
        return float((p[1:] - p[:-1]).norm(dim=-1).sum()) if p.shape[0] > 1 else 0.0


def correct_signature(
    env,
    cfg: AugmentConfig,
    x_tilde: Snapshot,
    h_star: int,
    gen: torch.Generator,
    gripper: torch.Tensor | None = None,
) -> Segment | None:
    """Plan + execute to each candidate; keep those ending in h*, without contact; shortest TCP path.

    ``gripper [2]``: the gripper commands held while correcting (Algorithm 1 passes
    :func:`held_gripper_commands`; default: each gripper as it is).
    """
    from topovla_ms.planning.collision import CollisionChecker, CollisionConfig
    from topovla_ms.planning.controllers import track_tcp_trajectory
    from topovla_ms.planning.ik import IKConfig, solve_ik
    from topovla_ms.planning.kinematics import matrix_to_pose7
    from topovla_ms.planning.rrt import JTRRTConfig, JTRRTPlanner, time_parameterize

    u = env.unwrapped
    arm = cfg.task_default("active_arm")
    world, kin = planning_world(env, arm)
    checker = CollisionChecker(kin, world, config=CollisionConfig(margin=cfg.collision_margin))
    q0 = u.agent.agents[arm].robot.get_qpos()[0, :7].cpu()
    best: Segment | None = None
    hold = cfg.correction_rotation == "hold"
    quat = u.ee_poses()[0, arm, 3:].cpu().clone() if hold else candidate_orientation(env, arm)
    targets = candidate_targets(env, arm, cfg, gen)
    idle_target = _subgoal_tracker(env)[2][0, 1 - arm].cpu() if cfg.idle_arm == "subgoal" else None
    moving = (arm,) if idle_target is None else (arm, 1 - arm)  # the arms whose contacts reject a plan
    # Cheap screen before planning: a target with no collision-free IK solution (inside the rack or the
    # box, out of reach) would only burn the planner's time limit. The planner itself never uses these.
    ik = solve_ik(
        kin,
        targets,
        None if quat is None else quat.expand(targets.shape[0], 4),
        q_init=q0.expand(targets.shape[0], 7),
        config=IKConfig(num_seeds=16, seed_noise=0.3, pos_tol=0.01),
        valid_fn=lambda q: checker.clearance(q) >= 0,
    )
    for k, target in enumerate(targets):
        if not bool(ik.success[k]):
            continue
        rcfg = JTRRTConfig(**{**RRT_DEFAULTS, **cfg.rrt, "seed": int(torch.randint(1 << 30, (), generator=gen))})
        plan = JTRRTPlanner(checker, rcfg).plan(q0, target, quat)
        if not plan.success:
            continue
        restore(env, x_tilde)
        actions: list[torch.Tensor] = []
        touched: list = []

        def record(a, info, term, trunc):
            actions.append(a.detach().cpu().clone())
            if any(arm_contacts(env, m, cfg.task_default("touch_ok"), cfg.contact_tol) for m in moving):
                touched.append(True)

        traj = time_parameterize(plan.path, kin, control_freq=float(u.control_freq), speed=0.2, max_ee_step=0.012)
        poses = matrix_to_pose7(kin.tcp_pose(traj))
        if hold:
            poses[:, 3:] = quat.to(poses.dtype)
        res = track_tcp_trajectory(
            env,
            arm,
            poses,
            gripper=gripper,
            pos_tol=0.02,
            rot_tol=0.3,
            on_step=record,
            stop=lambda info: bool(touched),
            other_targets=idle_target,
        )
        if res.info is None or touched or not _hv_ok(res.info, h_star):
            continue
        seg = Segment(actions, res.tcp_path, res.info)
        if best is None or seg.ee_length < best.ee_length:
            best = seg
    restore(env, x_tilde)
    return best


def held_gripper_commands(env, last_action: torch.Tensor | None) -> torch.Tensor:
    """`[2]` gripper commands a correction holds: pi_base's last ones, or before its first step the task
    oracle's first ones -- never the fingers' current opening. A mismatched start is perturbed at reset,
    before the fingers have moved, and "keep each gripper as it is" would record open-gripper commands
    where the oracle closes them (Box Pickup: the left gripper from the first step; only an arm detouring
    around a post keeps its gripper open)."""
    if last_action is None:
        return _subgoal_tracker(env)[3][0].cpu()
    g = torch.as_tensor(last_action).reshape(-1)[list(GRIPPER_DIMS)].cpu()
    return torch.where(g < 0, -1.0, 1.0)


def _subgoal_tracker(env):
    from topovla_ms.planning.oracle import make_oracle

    tracker = make_oracle(env)
    tracker.reset(env)
    idx = tracker.subgoal_index.clamp(max=len(tracker.subgoal_names) - 1)
    targets, grip = tracker.subgoal_targets(env, idx)
    return tracker, idx, targets, grip


def continue_task(
    env, cfg: AugmentConfig, base: BasePolicy, x_plus: Snapshot, h_star: int
) -> tuple[str, Segment | None]:
    """pi_base from x+ toward the next subgoal; if it fails, the IK EE fallback. Returns (outcome, segment)."""
    from topovla_ms.planning.controllers import drive_both

    tracker, idx, targets, grip = _subgoal_tracker(env)
    base.reset(env)
    kept = True
    for _ in range(cfg.continue_steps):
        _, _, term, trunc, info = env.step(base.action(env))
        kept &= _hv_ok(info, h_star)
        if not kept or bool(torch.as_tensor(term).any()):
            break
        if bool(tracker.reached(env, idx, targets).all()):
            restore(env, x_plus)
            return "base", None
    restore(env, x_plus)
    arm = cfg.task_default("active_arm")
    actions: list[torch.Tensor] = []
    kept_flags: list[bool] = []

    def record(a, info, term, trunc):
        actions.append(a.detach().cpu().clone())
        kept_flags.append(_hv_ok(info, h_star))

    reached = lambda: bool(tracker.reached(env, idx, targets).all())
    res = drive_both(
        env,
        targets[0].cpu(),
        grip[0].cpu(),
        pos_tol=1e-3,
        rot_tol=1e-2,
        max_steps=cfg.continue_steps,
        on_step=record,
        stop=lambda info: not kept_flags[-1] or reached(),
        path_arm=arm,
    )
    ok = reached() and all(kept_flags) and res.info is not None
    seg = Segment(actions, res.tcp_path, res.info, subgoal=targets[0, arm, :3].cpu()) if ok else None
    if seg is not None and cfg.continue_to == "end":
        seg = _oracle_tail(env, cfg, seg, h_star)
    restore(env, x_plus)
    return ("fallback" if ok else "failed"), seg


def continuation_goal(env, seg: Segment, h_star: int) -> tuple[Callable[[dict], bool], int]:
    """What a recorded continuation must end in, from the state it starts at (call before replaying): h*
    and the next subgoal reached, or for one continued to the task's end (`continue_to: end`) h* and the
    task's success; and the index of that next subgoal."""
    tracker, idx, targets, _ = _subgoal_tracker(env)
    if seg.prompt_steps is not None:
        return (lambda inf: _hv_ok(inf, h_star) and bool(torch.as_tensor(inf["success"]).all())), int(idx[0])
    return (lambda inf: _hv_ok(inf, h_star) and bool(tracker.reached(env, idx, targets).all())), int(idx[0])


def _oracle_tail(env, cfg: AugmentConfig, seg: Segment, h_star: int) -> Segment | None:
    """`seg` (just executed, at its subgoal) extended by the task's scripted oracle to its end: both arms
    through the rest of the script. None unless the task succeeds with h* kept throughout."""
    from topovla_ms.planning.oracle import make_oracle

    u = env.unwrapped
    arm = cfg.task_default("active_arm")
    oracle = make_oracle(env)
    oracle.reset(env)
    actions, path, info = list(seg.actions), [seg.tcp_path], seg.final_info
    for _ in range(cfg.tail_steps):
        a = oracle.act(env)
        _, _, term, trunc, info = env.step(a)
        actions.append(a.detach().cpu().clone())
        path.append(u.ee_poses()[0, arm, :3].cpu()[None])
        if not _hv_ok(info, h_star):
            return None
        if bool(torch.as_tensor(info["success"]).all()) or bool(torch.as_tensor(term).any()):
            break
    if not bool(torch.as_tensor(info["success"]).all()):
        return None
    return Segment(actions, torch.cat(path), info, subgoal=seg.subgoal, prompt_steps=len(seg.actions))


def record_segment(
    env,
    seg: Segment,
    start: Snapshot,
    cfg: AugmentConfig,
    *,
    source: str,
    h_star: int,
    goal_ok: Callable[[dict], bool],
    episode_info: dict,
):
    """Replay a segment's actions from `start` with the recorder on; the prompts are the TCP path's
    image waypoints. Returns the Episode, or None when the replay does not reproduce the outcome."""
    from topovla_ms.data.recorder import EpisodeRecorder
    from topovla_ms.prompts import Camera, PromptKind, WaypointConfig, continuation_waypoints, correction_waypoints

    u = env.unwrapped
    info = restore(env, start)
    wcfg = WaypointConfig()
    kind = PromptKind.CORRECTION if source == "correction" else PromptKind.CONTINUATION
    rec = EpisodeRecorder(
        u,
        task=cfg.task,
        source=source,
        record_env_states=True,
        max_waypoints=max(wcfg.max_points, wcfg.continuation_points),
    )
    rec.start(info, episode_info=[episode_info])
    cam = Camera.from_params({k: v[0].cpu() for k, v in u.scene_camera_params().items()}, cfg.image_size)
    arm = cfg.task_default("active_arm")
    prompted = len(seg.actions) if seg.prompt_steps is None else seg.prompt_steps
    for t, a in enumerate(seg.actions):
        if t >= prompted:
            rec.annotate(prompt_kind=int(PromptKind.NONE))
        elif kind == PromptKind.CORRECTION:
            w = correction_waypoints(seg.tcp_path[t:], cam, wcfg)
            rec.annotate(waypoints=[w], prompt_kind=int(kind))
        else:
            w = continuation_waypoints(u.ee_poses()[0, arm, :3].cpu(), seg.subgoal, cam, wcfg)
            rec.annotate(waypoints=[w], prompt_kind=int(kind))
        _, _, term, trunc, info = env.step(a.to(u.device))
        marked = dict(info)
        marked["success"] = torch.tensor([goal_ok(info)])  # the segment's own goal, see module docstring
        rec.step(a, marked, term, trunc)
    ep = rec.finish()[0]
    return ep if goal_ok(info) else None


# ---------------------------------------------------------------------------------------------- driver
def _progress_path(out: str | Path) -> Path:
    return Path(out) / "augment_progress.json"


def _read_progress(path: Path) -> dict:
    """augment_progress.json: `done` (finished instances) and `instances` (each one's counts). A missing,
    torn or old-format file (totals only) counts no instance as finished: they are redone."""
    try:
        data = json.loads(path.read_text())
        if isinstance(data.get("done"), list) and isinstance(data.get("instances"), dict):
            return {
                "done": [int(i) for i in data["done"] if str(i) in data["instances"]],
                "instances": data["instances"],
            }
    except (OSError, ValueError, AttributeError):
        pass
    return {"done": [], "instances": {}}


def run_augment(cfg: AugmentConfig, *, env_factory: Callable[[AugmentConfig], Any] = make_env) -> dict:
    """Algorithm 1 over `cfg.episodes` task instances; resumable per instance. Returns the counts."""
    from tqdm import tqdm

    from topovla_ms.data.format import DatasetWriter, atomic_write_json

    key = {k: v for k, v in to_dict(cfg).items() if k not in _NOT_IN_KEY}
    for k, v in _KEY_DEFAULTS.items():  # folders written before the option existed keep their key
        if key.get(k) == v:
            key.pop(k)
    writer = DatasetWriter(cfg.out, key, resume=cfg.resume)
    prog_file = _progress_path(cfg.out)
    progress = _read_progress(prog_file) if cfg.resume else {"done": [], "instances": {}}
    # The saved unit is the instance: it is finished once its line in augment_progress.json is written.
    # Episodes of an unfinished instance (a kill in mid-instance) and all episodes of an instance whose
    # files failed the resume check are dropped, and the instance is redone from its seed.
    done = set(progress["done"]) - {rec.info.get("instance") for rec, _ in writer.redone.values()}
    writer.discard([idx for idx, r in writer.records.items() if r.info.get("instance") not in done])
    progress = {"done": sorted(done), "instances": {k: v for k, v in progress["instances"].items() if int(k) in done}}
    atomic_write_json(prog_file, progress)
    counts = AugmentCounts.merged(list(progress["instances"].values()))
    todo = [i for i in range(cfg.episodes) if i not in done]
    if not todo:
        return {**counts.summary(), "stored": len(writer.records)}
    env = env_factory(cfg)
    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.torch_threads)
    try:
        gen = torch.Generator().manual_seed(cfg.seed)
        base = BasePolicy(cfg, env, gen)
        for i in tqdm(todo, desc=f"augment {cfg.task}", unit="inst", disable=not cfg.progress, dynamic_ncols=True):
            gen.manual_seed(cfg.seed * 7919 + i)
            own = AugmentCounts(instances=1)
            _run_instance(env, cfg, base, i, writer, own, gen)
            progress["done"] = sorted(set(progress["done"]) | {i})
            progress["instances"][str(i)] = to_dict(own)
            atomic_write_json(prog_file, progress)  # the instance is finished only from here on
            counts = AugmentCounts.merged(list(progress["instances"].values()))
    finally:
        env.close()
        torch.set_num_threads(threads)
    return {**counts.summary(), "stored": len(writer.records)}


def _run_instance(
    env, cfg: AugmentConfig, base: BasePolicy, i: int, writer, counts: AugmentCounts, gen: torch.Generator
) -> None:
    u = env.unwrapped
    seed = cfg.seed + i
    env.reset(seed=seed)
    base.reset(env)
    h_star = int(u.h_star)
    horizon = int(cfg.max_steps or gym_utils.find_max_episode_steps_value(env) or 200)
    n_corr = 0
    last_action = None
    for t in range(horizon):
        if t % cfg.perturb_every == 0 and n_corr < cfg.max_corrections_per_episode:
            x_t = snapshot(env, oracle=base.oracle, chunk=base._chunk)
            grip = held_gripper_commands(env, last_action)
            counts.perturbations += 1
            kept, info, _ = perturb_state(env, cfg, gen)
            if not kept:
                counts.discarded += 1
            elif not _hv_ok(info, h_star):
                counts.mismatches += 1
                x_tilde = snapshot(env)
                t0 = time.perf_counter()
                seg = correct_signature(env, cfg, x_tilde, h_star, gen, gripper=grip)
                if seg is None:
                    counts.corrections_failed += 1
                else:
                    meta = dict(instance=i, seed=seed, step=t, hv_start=_hv(info))
                    ep = record_segment(
                        env,
                        seg,
                        x_tilde,
                        cfg,
                        source="correction",
                        h_star=h_star,
                        goal_ok=lambda inf: _hv_ok(inf, h_star),
                        episode_info=meta,
                    )
                    counts.correction_seconds.append(time.perf_counter() - t0)
                    if ep is None:
                        counts.corrections_failed += 1
                    else:
                        counts.corrections += 1
                        n_corr += 1
                        _add(writer, ep, meta)
                        x_plus = snapshot(env)
                        outcome, cseg = continue_task(env, cfg, base, x_plus, h_star)
                        if outcome == "base":
                            counts.base_continued += 1
                        elif cseg is None:
                            counts.continuations_failed += 1
                        else:
                            goal, subgoal = continuation_goal(env, cseg, h_star)
                            cep = record_segment(
                                env,
                                cseg,
                                x_plus,
                                cfg,
                                source="continuation",
                                h_star=h_star,
                                goal_ok=goal,
                                episode_info={**meta, "subgoal": subgoal},
                            )
                            if cep is None:
                                counts.continuations_failed += 1
                            else:
                                counts.continuations += 1
                                _add(writer, cep, meta)
            restore(env, x_t)
            base.oracle, base._chunk = copy.deepcopy(x_t.extras["oracle"]), list(x_t.extras["chunk"])
        last_action = base.action(env)
        _, _, term, trunc, info = env.step(last_action)
        if bool(torch.as_tensor(term).any()) or bool(torch.as_tensor(info["success"]).any()) or base.done:
            break


def _add(writer, ep, meta: dict) -> None:
    from topovla_ms.data.format import EpisodeRecord

    rec = EpisodeRecord(
        index=writer.next_index(),
        seed=ep.seed,
        success=ep.is_success,
        length=ep.length,
        source=ep.source,
        task=ep.task,
        file=None,
        info=dict(meta),
    )
    writer.add(ep, record=rec)


# ---------------------------------------------------------------------------------------------- CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="YAML with AugmentConfig fields")
    p.add_argument("--task", help="a task name (a key of topovla_ms.tasks.TASKS)")
    p.add_argument("--policy", help="VLA checkpoint, or 'oracle'")
    p.add_argument("--out", help="dataset folder for D_corr / D_cont")
    p.add_argument("--episodes", type=int)
    p.add_argument("--seed", type=int)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    add_set_argument(p, "rrt.time_limit_s=2", what="AugmentConfig field (dotted for nested)", dest="set_overrides")
    p.add_argument("overrides", nargs="*", help="the same KEY=VALUE overrides without --set (older spelling)")


def config_from_args(args: argparse.Namespace) -> AugmentConfig:
    """`--config`, then the flags given, then `--set` / positional KEY=VALUE overrides (`config.load_config`)."""
    over = {k: getattr(args, k) for k in ("task", "policy", "out", "episodes", "seed") if getattr(args, k) is not None}
    if args.resume:
        over["resume"] = True
    if args.no_progress:
        over["progress"] = False
    cfg = load_config(AugmentConfig, args.config, over)
    sets = list(getattr(args, "set_overrides", [])) + list(args.overrides)
    if sets:
        cfg = load_config(AugmentConfig, to_dict(cfg), sets)
    return cfg


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    print(json.dumps(run_augment(cfg), indent=1))
    return 0
