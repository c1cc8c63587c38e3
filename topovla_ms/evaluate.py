"""Closed-loop prompted evaluation: the paper's deployment loop, its baselines, and the reports.

At every policy update: render the scene camera once, call `f_hv(o)`, then `f_way(o, l, h^v_hat, h*)`, draw
the prompt, let the VLA produce a chunk of `H_a` actions, execute all of them, repeat; a trial ends at the
step limit or as soon as the task succeeds. Methods:

- `base`:    the VLA fine-tuned on D_nominal, raw observations.
- `peek`:    PEEK's VLM predicts a path and masking points; the masked, path-drawn image goes to its VLA
             (both trained on D_nominal). `peek-train`: the same with both trained on D_train.
- `ours`:    our VLM's h^v and waypoints drawn as arrows; the VLA fine-tuned on D_train.
- `ours-noprompt`: ours' VLA on raw images, no VLM (separates the prompts' effect from the extra data's).
- `ours-gt`: as `ours` with the simulator's h^v and planner/oracle waypoints (`gt_prompts.py`), an upper
             bound on the VLM.
- `oracle`:  the privileged scripted expert (an upper bound on the whole stack).

Trials are seeded (`seed + i`, from the split's block in `topovla_ms.splits`: `split: val` while tuning,
`test` for reported runs) and identical across methods. Every policy update is logged per trial
(`TrialResult.updates`: step, true h^v, predicted h^v, prompt kind drawn, waypoint error in pixels against
the reference prompt where one exists; see docs/evaluation.md). On `physx_cuda` the envs of a method run as one
batch; on the CPU, trials go to `spawn`ed worker processes (one torch thread each) that keep their env and
models between trials. Every finished batch of trials is appended to `trials.jsonl`, so a crashed run
re-run into the same folder only evaluates the missing trials.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
import torch

from topovla_ms.config import add_set_argument
from topovla_ms.report import TrialResult, write_report

Method = Literal["base", "peek", "peek-train", "ours", "ours-noprompt", "ours-gt", "oracle"]
METHODS: tuple[str, ...] = get_args(Method)
PEEK_METHODS = ("peek", "peek-train")
VLM_METHODS = ("ours", *PEEK_METHODS)
_TRIALS_FILE = "trials.jsonl"
_KEY_FILE = "trials_key.json"
# EvalConfig fields that do not change a trial's outcome (left out of the trial log's key)
_NOT_IN_KEY = ("trials", "workers", "videos", "video_fps", "torch_threads")


@dataclass
class EvaluateStage:
    """What the pipeline's ``evaluate`` section adds to an `EvalConfig`: the methods to run (their checkpoints
    come from the stages). Typed, so the loader names an unknown method and lists `METHODS`."""

    methods: list[Method] = field(default_factory=lambda: ["base", "peek", "ours"])


@dataclass
class MethodSpec:
    """What a method needs, as paths so that it can be shipped to worker processes."""

    name: str
    vla: str | None = None  # checkpoint dir of the VLA (not used by "oracle")
    vlm: str | None = None  # checkpoint dir of the VLM (ours: h^v + waypoints; peek: path + mask points)

    def __post_init__(self) -> None:
        if self.name not in METHODS:
            raise ValueError(f"unknown method {self.name!r}; choose from {METHODS}")
        if self.name != "oracle" and not self.vla:
            raise ValueError(f"method {self.name!r} needs a VLA checkpoint")
        if self.name in VLM_METHODS and not self.vlm:
            raise ValueError(f"method {self.name!r} needs a VLM checkpoint")
        if self.vla is not None:
            self.vla = str(self.vla)
        if self.vlm is not None:
            self.vlm = str(self.vlm)

    def check_checkpoints(self) -> None:
        """Fail before any rollout: each checkpoint exists, names a known model type, and is the right kind."""
        from topovla_ms.learners.checkpoint import read_config
        from topovla_ms.learners.factory import spec as policy_spec

        for kind, path in (
            ("vla", self.vla if self.name != "oracle" else None),
            ("vlm", self.vlm if self.name in VLM_METHODS else None),
        ):
            if path is None:
                continue
            if not Path(path).exists():
                raise FileNotFoundError(f"{kind.upper()} checkpoint {path} of method {self.name!r} does not exist")
            name = read_config(path)["type"]  # FileNotFoundError / ValueError for non-checkpoints
            s = policy_spec(name)
            if s.kind != kind:
                raise ValueError(
                    f"method {self.name!r}: {path} is a {s.kind.upper()} ({name}), expected a {kind.upper()}"
                )


@dataclass
class EvalConfig:
    """One evaluation run (the `evaluate` section of a pipeline preset)."""

    task: str = "box_pickup"
    trials: int = 10
    split: str = "val"  # "val" (tuning) or "test" (reported runs); seed blocks in topovla_ms.splits
    seed: int | None = None  # first trial seed; None: the split's first (val 100,000, test 2,000,000)
    mismatch_prob: float = 0.5  # share of starts with h^v_0 != h* (tasks with TaskSpec.mismatched_starts)
    max_steps: int | None = None  # env steps per trial; None: the env's own limit
    sim_backend: str = "physx_cpu"
    num_envs: int = 1  # > 1 only on physx_cuda
    workers: int = 1  # CPU processes
    image_size: int = 224  # scene camera resolution the policies were trained at
    videos: int = 2  # trials per method saved as mp4 (frames at policy updates, prompts overlaid)
    video_fps: float | None = None  # None: real time (control_freq / the VLA's chunk size; oracle: / 10)
    domain_randomization: bool = False
    torch_threads: int = 1  # per process; tiny policies are fastest single-threaded, workers split the cores
    gt_prompts: dict = field(default_factory=dict)  # GTPromptConfig overrides for ours-gt
    env_kwargs: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        from topovla_ms.tasks import TASKS

        if self.task not in TASKS:
            raise ValueError(f"unknown task {self.task!r}; choose from {sorted(TASKS)}")
        if self.trials < 0 or self.workers < 1 or self.num_envs < 1 or self.videos < 0 or self.torch_threads < 1:
            raise ValueError("trials >= 0, workers >= 1, num_envs >= 1, videos >= 0 and torch_threads >= 1 required")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        if self.image_size < 8:
            raise ValueError(f"image_size must be >= 8, got {self.image_size}")
        if not 0.0 <= self.mismatch_prob <= 1.0:
            raise ValueError(f"mismatch_prob must be in [0, 1], got {self.mismatch_prob}")
        if self.num_envs > 1 and self.sim_backend not in ("physx_cuda", "physx_cpu"):
            raise ValueError("num_envs > 1 needs sim_backend='physx_cuda', or 'physx_cpu' (ManiSkill's CPU vector env)")
        if self.num_envs > 1 and self.sim_backend == "physx_cpu" and self.workers > 1:
            raise ValueError("on physx_cpu, num_envs > 1 already runs one process per env; use workers=1")
        from topovla_ms import splits

        if self.seed is None:
            self.seed = splits.first_seed("evaluate", self.split)
        splits.check_seeds("evaluate", self.split, int(self.seed), self.trials)

    def key(self) -> dict:
        """The fields that determine trial outcomes: a trial log is only reused under the same key."""
        d = asdict(self)
        for k in _NOT_IN_KEY:
            d.pop(k)
        return d


# --------------------------------------------------------------------------------------------------------
# Environments and methods


def make_env(cfg: EvalConfig, num_envs: int = 1):
    """The task env through the dataset layer's factory (`collect.make_env`: flat [B, 14] actions, no obs);
    `num_envs > 1` on physx_cpu: ManiSkill's CPU vector env, one process per env (`topovla_ms.vector_env`)."""
    if num_envs > 1 and cfg.sim_backend == "physx_cpu":
        from topovla_ms.vector_env import make_cpu_vector_env

        return make_cpu_vector_env(cfg, num_envs)
    from topovla_ms.collect import CollectConfig
    from topovla_ms.collect import make_env as make_task_env
    from topovla_ms.tasks import task_spec

    kwargs: dict[str, Any] = {"num_envs": int(num_envs), **task_spec(cfg.task).env_kwargs(cfg.mismatch_prob)}
    if cfg.max_steps is not None:
        kwargs["max_episode_steps"] = int(cfg.max_steps)
    kwargs.update(cfg.env_kwargs)
    return make_task_env(
        CollectConfig(
            task=cfg.task,
            image_size=(cfg.image_size, cfg.image_size),
            sim_backend=cfg.sim_backend,
            domain_randomization=cfg.domain_randomization,
            env_kwargs=kwargs,
            progress=False,
        )
    )


def episode_horizon(env: Any, max_steps: int | None = None) -> int:
    """Env steps per trial: `max_steps`, else the env's TimeLimit (ManiSkill keeps it on the wrapper)."""
    if max_steps is not None:
        return int(max_steps)
    from mani_skill.utils import gym_utils

    limit = gym_utils.find_max_episode_steps_value(env)
    if limit is None:
        raise ValueError("the env has no max_episode_steps; set EvalConfig.max_steps")
    return int(limit)


class _Prompter:
    """Turns an observation into the image the method's VLA sees, counts the VLM's h^v hits and logs every
    policy update (`updates[i]`: one dict per update of env `i`, fields as `report.TrialResult.updates`)."""

    def __init__(self, spec: MethodSpec, env: Any, gt_config: dict | None = None):
        from topovla_ms import peek, prompts

        self.spec = spec
        self.prompts = prompts
        self.peek = peek
        self.vlm = None
        if spec.name in VLM_METHODS:
            from topovla_ms.learners.factory import load_policy

            self.vlm = load_policy(spec.vlm, kind="vlm")
        self.gt = None
        if spec.name == "ours-gt":
            from topovla_ms.gt_prompts import GroundTruthPrompter, GTPromptConfig

            self.gt = GroundTruthPrompter(env, GTPromptConfig(**(gt_config or {})))
        n = env.unwrapped.num_envs
        self.calls = torch.zeros(n, dtype=torch.long)  # per env: h^v predictions with a well-defined label
        self.hits = torch.zeros(n, dtype=torch.long)
        self.kind_counts = torch.zeros(n, 3, dtype=torch.long)  # per env: updates shown none/correction/continuation
        self.updates: list[list[dict]] = [[] for _ in range(n)]
        self.step = 0  # env step of the current update (set by `rollout`)

    def reset(self, env: Any, seeds: Sequence[int]) -> None:
        self.calls.zero_()
        self.hits.zero_()
        self.kind_counts.zero_()
        self.updates = [[] for _ in range(len(self.updates))]
        if self.gt is not None:
            self.gt.reset(env, int(seeds[0]))

    def __call__(self, env: Any, rgb: torch.Tensor, instruction: Sequence[str], info: dict) -> torch.Tensor:
        P = self.prompts
        u = env.unwrapped
        n = rgb.shape[0]
        labelled = "hv" in info  # the task envs always label; simulator-free stand-ins may not
        hv = info["hv"].long().cpu().reshape(-1) if labelled else torch.zeros(n, dtype=torch.long)
        valid = info["hv_valid"].bool().cpu().reshape(-1) if labelled else torch.zeros(n, dtype=torch.bool)
        h_star = torch.full((n,), int(u.h_star), dtype=torch.long)
        hv_hat: torch.Tensor | None = None
        waypoints: Sequence[torch.Tensor] | None = None
        kinds = torch.zeros(n, dtype=torch.long)
        if self.spec.name in ("base", "ours-noprompt"):
            shown = rgb
        elif self.spec.name in PEEK_METHODS:
            paths, mask_points = self.vlm.predict_peek(rgb, instruction)
            shown = torch.stack(
                [torch.as_tensor(self.peek.draw_peek(rgb[i], paths[i], mask_points[i])) for i in range(n)]
            )
        else:
            if self.spec.name == "ours":
                hv_hat = self.vlm.predict_hv(rgb, instruction).long().cpu().reshape(-1)
                self.calls += valid.long()  # ill-defined labels (loop touching the obstacle) are not scored
                self.hits += (valid & (hv_hat == hv)).long()
                waypoints = self.vlm.predict_waypoints(rgb, instruction, hv_hat, h_star)
                kinds = P.prompt_kind_for(hv_hat, h_star)
            else:  # ours-gt
                waypoints, kinds = self.gt(env, info)
            lengths = torch.tensor([len(w) for w in waypoints], dtype=torch.long)
            kinds = torch.where(lengths > 0, kinds.long(), int(P.PromptKind.NONE))
            self.kind_counts[torch.arange(len(kinds)), kinds] += 1
            shown = _draw_batch(P, rgb, waypoints, kinds)
        errors = (
            _reference_errors(env, hv, h_star, waypoints, rgb.shape[1:3])
            if self.spec.name == "ours" and labelled
            else [None] * n
        )
        self.updates += [[] for _ in range(n - len(self.updates))]  # a caller batching more images than envs
        for i in range(n):
            self.updates[i].append(
                {
                    "step": int(self.step),
                    "hv": int(hv[i]) if labelled else None,
                    "hv_valid": bool(valid[i]),
                    "hv_pred": None if hv_hat is None else int(hv_hat[i]),
                    "kind": None if self.spec.name in ("base", "ours-noprompt", *PEEK_METHODS) else int(kinds[i]),
                    "waypoint_error_px": None if errors[i] is None else round(float(errors[i]), 2),
                }
            )
        return shown

    def stats(self, i: int) -> dict:
        """What env `i` was shown in the last rollout (analysis: did the prompts fire when they should?)."""
        d = dict(zip(("none", "correction", "continuation"), self.kind_counts[i].tolist()))
        if self.gt is not None:
            d.update(plans=self.gt.plans, plan_failures=self.gt.plan_failures)
        return d


def _reference_errors(
    env: Any, hv: torch.Tensor, h_star: torch.Tensor, waypoints: Sequence[torch.Tensor], image_hw: tuple[int, int]
) -> list[float | None]:
    """Per env, the waypoint error (pixels, `vlm_eval.polyline_error_px`) of the drawn prompt against the
    reference prompt, where one exists: where the simulator's h^v != h* (a correction is due), the arrow from
    the active TCP to the subgoal a scripted oracle would pursue from this state (what `ours-gt` falls back
    to). Read-only: the oracle is reset at the current state, the simulator is not stepped. None elsewhere or
    where the drawn prompt is empty."""
    from topovla_ms.planning.oracle import make_oracle
    from topovla_ms.prompts import Camera, continuation_waypoints
    from topovla_ms.tasks import task_name_of, task_spec
    from topovla_ms.vlm_eval import polyline_error_px

    out: list[float | None] = [None] * len(waypoints)
    due = [i for i in range(len(waypoints)) if int(hv[i]) != int(h_star[i]) and len(waypoints[i])]
    u = env.unwrapped
    if not due or not (hasattr(u, "ee_poses") and hasattr(u, "scene_camera_params")):
        return out  # nothing due, or no privileged geometry (a simulator-free stand-in env)
    arm = task_spec(task_name_of(env)).active_arm
    tracker = make_oracle(env)
    tracker.reset(env)
    goal = tracker.next_subgoal_targets(env)[:, arm, :3].cpu().double()
    tcp = u.ee_poses()[:, arm, :3].cpu().double()
    params = u.scene_camera_params()
    for i in due:
        cam = Camera.from_params({k: v[i].cpu() for k, v in params.items()}, tuple(image_hw))
        ref = continuation_waypoints(tcp[i], goal[i], cam)
        if ref.shape[0]:
            out[i] = polyline_error_px(
                torch.as_tensor(waypoints[i]).reshape(-1, 2).float(), ref.float(), tuple(image_hw)
            )
    return out


def _draw_batch(P: Any, rgb: torch.Tensor, waypoints: Sequence[torch.Tensor], kinds: torch.Tensor) -> torch.Tensor:
    lengths = torch.tensor([len(w) for w in waypoints], dtype=torch.long)
    kinds = torch.where(lengths > 0, kinds.long(), int(P.PromptKind.NONE))
    pmax = max(1, int(lengths.max()) if len(lengths) else 1)
    wp = torch.zeros(rgb.shape[0], pmax, 2)
    for i, w in enumerate(waypoints):
        if len(w):
            wp[i, : len(w)] = torch.as_tensor(w, dtype=torch.float32)
    return torch.as_tensor(P.draw_prompts(rgb, wp, lengths, kinds))


@dataclass
class _Method:
    spec: MethodSpec
    vla: Any = None
    prompter: _Prompter | None = None
    oracle: Any = None


def load_method(spec: MethodSpec, env: Any, gt_config: dict | None = None) -> _Method:
    """The models of a method, loaded once per process."""
    if spec.name == "oracle":
        from topovla_ms.planning.oracle import make_oracle

        return _Method(spec, oracle=make_oracle(env))
    from topovla_ms.learners.factory import load_policy

    vla = load_policy(spec.vla, kind="vla")
    prompter = _Prompter(spec, env, gt_config)  # base and ours-noprompt too: it logs every update
    return _Method(spec, vla=vla, prompter=prompter)


# --------------------------------------------------------------------------------------------------------
# Rollouts


@dataclass
class RolloutTimes:
    """Where a batch of trials spent its seconds (benchmarks/bench_evaluate.py reads these)."""

    steps: int = 0  # env steps
    updates: int = 0  # policy updates (renders)
    step_s: float = 0.0  # physics + controller + h^v evaluation inside env.step
    render_s: float = 0.0
    prompt_s: float = 0.0  # VLM calls / ground-truth planning + drawing
    policy_s: float = 0.0  # VLA inference (or the oracle's action)
    reset_s: float = 0.0
    total_s: float = 0.0


def rollout(
    env: Any,
    method: _Method,
    seeds: Sequence[int],
    *,
    max_steps: int | None = None,
    video_envs: int = 0,
    video_every: int = 10,
    on_step: Callable[[Any, dict], None] | None = None,
) -> tuple[list[TrialResult], list[list[np.ndarray]], RolloutTimes]:
    """Run `len(seeds)` == num_envs trials to the end; returns results, video frames of the first
    `video_envs` envs (the images the VLA saw, at its updates) and a timing breakdown. `on_step(env, info)`
    is called after every env step of the trials (not the steps a ground-truth prompter plans with)."""
    from topovla_ms.policies import PolicyObservation
    from topovla_ms.tasks import task_name_of

    u = env.unwrapped
    n = u.num_envs
    if len(seeds) != n:
        raise ValueError(f"{len(seeds)} seeds for {n} envs")
    tm = RolloutTimes()
    t_start = time.perf_counter()
    _, info = env.reset(seed=[int(s) for s in seeds] if n > 1 else int(seeds[0]))
    h_star = int(u.h_star)
    instruction = [u.instruction] * n
    horizon = episode_horizon(env, max_steps)
    hv0, valid0 = info["hv"].cpu().clone(), info["hv_valid"].cpu().clone()
    reached = (hv0 == h_star) & valid0
    success = info["success"].cpu().clone()
    length = torch.where(success, 0, horizon).long()
    frames: list[list[np.ndarray]] = [[] for _ in range(min(n, video_envs))]
    if method.vla is not None:
        method.vla.reset()
    if method.prompter is not None:
        method.prompter.reset(env, seeds)
    if method.oracle is not None:
        method.oracle.reset(env)
    tm.reset_s = time.perf_counter() - t_start

    t = 0
    while t < horizon and not bool(success.all()):
        if method.oracle is not None:
            if frames and t % video_every == 0:
                t0 = time.perf_counter()
                rgb = u.render_scene_rgb().cpu()
                tm.render_s += time.perf_counter() - t0
                for i in range(len(frames)):
                    frames[i].append(rgb[i].numpy())
            t0 = time.perf_counter()
            chunk = method.oracle.act(env).unsqueeze(1)
            tm.policy_s += time.perf_counter() - t0
        else:
            t0 = time.perf_counter()
            rgb = u.render_scene_rgb().cpu()
            t1 = time.perf_counter()
            if method.prompter is not None:
                method.prompter.step = t
            shown = method.prompter(env, rgb, instruction, info) if method.prompter is not None else rgb
            t2 = time.perf_counter()
            obs = PolicyObservation(rgb=shown, state=u.robot_state().float().cpu(), instruction=instruction)
            chunk = method.vla.act(obs)
            t3 = time.perf_counter()
            tm.render_s, tm.prompt_s, tm.policy_s = tm.render_s + t1 - t0, tm.prompt_s + t2 - t1, tm.policy_s + t3 - t2
            tm.updates += 1
            for i in range(len(frames)):
                frames[i].append(np.asarray(shown[i]))
        if chunk.ndim != 3 or chunk.shape[0] != n or chunk.shape[2] != env.action_space.shape[-1]:
            raise ValueError(
                f"method {method.spec.name!r} returned actions of shape {tuple(chunk.shape)}, "
                f"expected [{n}, H_a, {env.action_space.shape[-1]}]"
            )
        if not torch.isfinite(chunk).all():
            raise ValueError(f"method {method.spec.name!r} returned NaN/inf actions (seeds {list(seeds)}, step {t})")
        chunk = chunk.clamp(-1.0, 1.0).to(u.device)
        t0 = time.perf_counter()
        for k in range(chunk.shape[1]):
            if t >= horizon:
                break
            _, _, _, _, info = env.step(chunk[:, k])
            t += 1
            tm.steps += 1
            if on_step is not None:
                on_step(env, info)
            reached |= (info["hv"].cpu() == h_star) & info["hv_valid"].cpu()
            done_now = info["success"].cpu() & ~success
            length[done_now] = t
            success |= done_now
            if bool(success.all()):
                break
        tm.step_s += time.perf_counter() - t0
    task = task_name_of(env)
    p = method.prompter
    results = [
        TrialResult(
            method=method.spec.name,
            task=task,
            seed=int(seed),
            success=bool(success[i]),
            mismatched_start=bool(hv0[i] != h_star),
            reached_h_star=bool(reached[i]),
            length=int(length[i]),
            hv_predictions=int(p.calls[i]) if p is not None else 0,
            hv_correct_predictions=int(p.hits[i]) if p is not None else 0,
            h_star=h_star,
            updates=list(p.updates[i]) if p is not None else [],
        )
        for i, seed in enumerate(seeds)
    ]
    tm.total_s = time.perf_counter() - t_start
    return results, frames, tm


def write_video(frames: Sequence[np.ndarray], path: Path, fps: float = 2.0) -> Path:
    """Frames (uint8 [H, W, 3]) as an H.264 mp4 via PyAV; odd sizes are cropped to even (yuv420p)."""
    from fractions import Fraction

    import av

    if not frames:
        raise ValueError("no frames to write")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    h2, w2 = h - h % 2, w - w % 2
    if h2 < 2 or w2 < 2:
        raise ValueError(f"frames of {h}x{w} pixels are too small for a video")
    tmp = path.with_name(path.stem + ".tmp.mp4")
    with av.open(str(tmp), mode="w") as container:
        stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1000))
        stream.width, stream.height, stream.pix_fmt = w2, h2, "yuv420p"
        for f in frames:
            f = np.asarray(f)
            if f.shape != (h, w, 3) or f.dtype != np.uint8:
                raise ValueError(f"video frames must all be uint8 [{h}, {w}, 3], got {f.dtype} {f.shape}")
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(f[:h2, :w2]), format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    os.replace(tmp, path)
    return path


class _Runner:
    """One process's env and loaded methods, kept across the batches of trials it is given."""

    def __init__(self, cfg: EvalConfig):
        self.cfg = cfg
        self.env: Any = None
        self.methods: dict[str, _Method] = {}

    def run(
        self, spec: MethodSpec, seeds: Sequence[int], video_seeds: Sequence[int], video_dir: str | None
    ) -> list[dict]:
        cfg = self.cfg
        if self.env is None:
            self.env = make_env(cfg, num_envs=cfg.num_envs)
        key = json.dumps(asdict(spec), sort_keys=True)
        if key not in self.methods:
            self.methods[key] = load_method(spec, self.env, cfg.gt_prompts)
        method = self.methods[key]
        batch = list(seeds)
        if len(batch) < cfg.num_envs:  # pad the last batch with extra seeds; their results are dropped
            from topovla_ms.splits import PAD_OFFSET

            batch += [batch[-1] + PAD_OFFSET + j for j in range(cfg.num_envs - len(batch))]
        want = [s in set(video_seeds) for s in batch]
        n_video = max((i + 1 for i, w in enumerate(want) if w), default=0)
        results, frames, tm = rollout(self.env, method, batch, max_steps=cfg.max_steps, video_envs=n_video)
        rows = []
        for i, r in enumerate(results[: len(seeds)]):
            if i < len(frames) and want[i] and frames[i] and video_dir:
                chunk = getattr(method.vla, "chunk_size", 10) if method.vla is not None else 10
                fps = cfg.video_fps or float(self.env.unwrapped.control_freq) / chunk
                path = write_video(frames[i], Path(video_dir) / f"{spec.name}_seed{r.seed}.mp4", fps=fps)
                # relative to the evaluation folder: still right once a pipeline stage's partial folder is
                # renamed into place, and the same in two runs of the same config (determinism check)
                r.video = f"{Path(video_dir).name}/{path.name}"
            row = asdict(r)
            row["timing"] = {
                k: (round(v / len(batch), 4) if isinstance(v, float) else v) for k, v in asdict(tm).items()
            }
            if method.prompter is not None and method.spec.name in ("ours", "ours-gt"):
                row["prompts"] = method.prompter.stats(i)
            rows.append(row)
        return rows

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None
        self.methods.clear()


_WORKER: _Runner | None = None


def _init_worker(cfg: EvalConfig) -> None:
    """Pool initializer (spawned process): `cfg.torch_threads` (1) torch threads, one env + models for all
    its trials."""
    global _WORKER
    torch.set_num_threads(cfg.torch_threads)
    _WORKER = _Runner(cfg)


def _run_job(job: tuple) -> list[dict]:
    spec, seeds, video_seeds, video_dir = job
    assert _WORKER is not None, "worker not initialised"
    return _WORKER.run(spec, seeds, video_seeds, video_dir)


# --------------------------------------------------------------------------------------------------------
# The trial log


def _read_trials(path: Path) -> list[dict]:
    rows = []
    lines = path.read_text().splitlines() if path.is_file() else []
    for k, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            if k == len(lines) - 1:  # a write cut short by a crash; that trial is simply run again
                warnings.warn(f"{path}: ignoring a truncated last line", stacklevel=2)
                continue
            raise ValueError(f"{path} line {k + 1} is corrupt; delete the file to re-run all trials") from None
    return rows


def _check_key(out: Path, cfg: EvalConfig, methods: Sequence[MethodSpec]) -> None:
    """A trial log is reused only for the same outcome-determining config and the same checkpoints."""
    f = out / _KEY_FILE
    new = {"config": cfg.key(), "methods": {m.name: asdict(m) for m in methods}}
    if f.is_file():
        try:
            old = json.loads(f.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"corrupt {f}: {e}") from e
        if old.get("config") != new["config"]:
            diff = sorted(
                k
                for k in set(old.get("config", {})) | set(new["config"])
                if old.get("config", {}).get(k) != new["config"].get(k)
            )
            raise ValueError(
                f"{out} holds trials of a different evaluation config (differs in {diff}); "
                "use another output folder or delete it"
            )
        for name, m in new["methods"].items():
            if name in old.get("methods", {}) and old["methods"][name] != m:
                raise ValueError(
                    f"{out} holds {name!r} trials of other checkpoints ({old['methods'][name]}); "
                    "use another output folder or delete it"
                )
        new["methods"] = {**old.get("methods", {}), **new["methods"]}
    tmp = f.with_suffix(".tmp")
    tmp.write_text(json.dumps(new, indent=2))
    tmp.replace(f)


def evaluate(
    cfg: EvalConfig, methods: Sequence[MethodSpec], out_dir: str | Path, *, progress: bool = True
) -> dict[str, Path]:
    """Evaluate every method on the same seeds; write results.json/trials.csv/report.md/success.png/videos.

    Trials already in `out_dir/trials.jsonl` (from a crashed or shorter run with the same config) are
    not run again.
    """
    from tqdm import tqdm

    methods = list(methods)
    if not methods:
        raise ValueError("no methods to evaluate")
    names = [m.name for m in methods]
    if len(set(names)) != len(names):
        raise ValueError(f"each method may appear once, got {names}")
    for m in methods:
        m.check_checkpoints()
    if cfg.num_envs > 1 and any(m.name == "ours-gt" for m in methods):
        raise ValueError("ours-gt plans corrections in one CPU env; evaluate it with num_envs=1 (workers > 1)")
    if cfg.num_envs > 1 and cfg.sim_backend == "physx_cpu" and any(m.name == "oracle" for m in methods):
        raise ValueError("the oracle reads the simulator in-process; on physx_cpu evaluate it with num_envs=1")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _check_key(out, cfg, methods)
    seeds = [cfg.seed + i for i in range(cfg.trials)]
    log = out / _TRIALS_FILE
    finished = _read_trials(log)
    have = {(r["method"], r["seed"]) for r in finished}
    video_dir = str(out / "videos") if cfg.videos else None
    jobs = []
    for spec in methods:
        todo = [s for s in seeds if (spec.name, s) not in have]
        video_seeds = [s for s in seeds[: cfg.videos] if s in todo]
        for i in range(0, len(todo), cfg.num_envs):
            jobs.append((spec, todo[i : i + cfg.num_envs], video_seeds, video_dir))
    bar = tqdm(total=len(jobs), desc=f"evaluate {cfg.task}", unit="batch", disable=not progress)
    t0 = time.time()

    def _record(rows: list[dict]) -> None:
        with open(log, "a") as f:
            f.writelines(json.dumps(r) + "\n" for r in rows)
            f.flush()
            os.fsync(f.fileno())
        finished.extend(rows)
        bar.update(1)

    try:
        if cfg.workers > 1 and len(jobs) > 1:
            ctx = mp.get_context("spawn")
            with ctx.Pool(min(cfg.workers, len(jobs)), initializer=_init_worker, initargs=(cfg,)) as pool:
                for rows in pool.imap_unordered(_run_job, jobs):
                    _record(rows)
        elif jobs:
            runner, threads = _Runner(cfg), torch.get_num_threads()
            torch.set_num_threads(cfg.torch_threads)
            try:
                for spec, batch, video_seeds, vdir in jobs:
                    _record(runner.run(spec, batch, video_seeds, vdir))
            finally:
                runner.close()
                torch.set_num_threads(threads)
    finally:
        bar.close()
    wanted = {(m.name, s) for m in methods for s in seeds}
    rows = sorted(
        {(r["method"], r["seed"]): r for r in finished if (r["method"], r["seed"]) in wanted}.values(),
        key=lambda r: (names.index(r["method"]), r["seed"]),
    )
    trials = [TrialResult(**{k: v for k, v in r.items() if k not in ("timing", "prompts")}) for r in rows]
    from topovla_ms import splits

    meta = splits.describe("evaluate", cfg.split, int(cfg.seed), cfg.trials)
    meta.update(task=cfg.task, mismatch_prob=cfg.mismatch_prob, methods=names)
    paths = write_report(trials, out, meta=meta)
    timing = {}
    for name in names:
        ts = [r["timing"] for r in rows if r["method"] == name and "timing" in r]
        if ts:
            timing[name] = {k: round(sum(t[k] for t in ts) / len(ts), 4) for k in ts[0]}
    (out / "eval_config.json").write_text(
        json.dumps(
            {
                "config": asdict(cfg),
                "methods": [asdict(m) for m in methods],
                "seconds": round(time.time() - t0, 2),
                "seconds_per_trial": timing,
            },
            indent=2,
        )
    )
    return paths


# --------------------------------------------------------------------------------------------------------
# CLI: topovla evaluate


def add_arguments(p: argparse.ArgumentParser) -> None:
    # flags left unset keep the --config file's value, else EvalConfig's default (shown)
    p.add_argument("--config", type=Path, default=None, help="YAML with EvalConfig fields; flags and --set override it")
    add_set_argument(p, "gt_prompts.num_candidates=4", what="EvalConfig field")
    p.add_argument("--task", default=None, help="a task name (default: box_pickup)")
    p.add_argument(
        "--method",
        action="append",
        required=True,
        help="NAME[:VLA_CKPT[:VLM_CKPT]], repeatable, e.g. ours:runs/q/vla:runs/q/vlm or oracle",
    )
    p.add_argument("--trials", type=int, default=None, help="trials per method (default: 10)")
    p.add_argument(
        "--split",
        choices=("val", "test"),
        default=None,
        help="seed block (topovla_ms.splits): val while tuning, test for reported runs (default: val)",
    )
    p.add_argument("--seed", type=int, default=None, help="first trial seed (default: the split's first)")
    p.add_argument("--mismatch-prob", type=float, default=None, help="default: 0.5")
    p.add_argument("--workers", type=int, default=None, help="default: 1")
    p.add_argument("--num-envs", type=int, default=None, help="default: 1")
    p.add_argument("--sim-backend", default=None, help="default: physx_cpu")
    p.add_argument("--image-size", type=int, default=None, help="default: 224")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--videos", type=int, default=None, help="default: 2")
    p.add_argument("--domain-randomization", action="store_true", default=None)
    p.add_argument("--out", required=True)


def parse_method(text: str) -> MethodSpec:
    """`NAME[:VLA[:VLM]]`; a path may not contain ':'."""
    parts = text.split(":")
    if len(parts) > 3:
        raise ValueError(f"--method {text!r}: expected NAME[:VLA_CKPT[:VLM_CKPT]]")
    return MethodSpec(parts[0], *(p or None for p in parts[1:3]))


def config_from_args(args: argparse.Namespace) -> EvalConfig:
    """`--config` (YAML), then `--set KEY=VALUE`, then the flags that were given (`config.load_config`)."""
    from topovla_ms.config import load_config, parse_overrides

    flags = {
        "task": args.task,
        "trials": args.trials,
        "split": args.split,
        "seed": args.seed,
        "mismatch_prob": args.mismatch_prob,
        "workers": args.workers,
        "num_envs": args.num_envs,
        "sim_backend": args.sim_backend,
        "image_size": args.image_size,
        "max_steps": args.max_steps,
        "videos": args.videos,
        "domain_randomization": args.domain_randomization,
    }
    given = {k: v for k, v in flags.items() if v is not None}
    # one build, flags as the last overrides: defaults that depend on other fields (the first seed on
    # the split) are filled from the final values, not from a first build's (`--split test` alone)
    overrides = {**parse_overrides(list(getattr(args, "overrides", []))), **given}
    return load_config(EvalConfig, getattr(args, "config", None), overrides)


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    methods = [parse_method(m) for m in args.method]
    paths = evaluate(cfg, methods, args.out)
    print(Path(paths["markdown"]).read_text())
    print(f"results: {paths['json']}")
    return 0
