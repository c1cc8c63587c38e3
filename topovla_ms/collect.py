"""`topovla collect`: record the scripted oracle's episodes into a dataset folder (D_nominal).

Episode `i` always uses seed `seed + i` and is written atomically as `ep_{i:06d}.h5/.json`, so a killed
run resumed with `--resume` skips the finished episodes and produces the same dataset as an uninterrupted
run. Failed oracle episodes are listed in the manifest (counted, and not redone on resume) but not stored
unless `keep_failed` is set; loaders only read successful episodes by default.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from topovla_ms.config import add_set_argument, load_config, to_dict

_FIELDS_NOT_IN_DATASET_KEY = ("episodes", "out", "resume", "progress", "on_error", "max_initial_errors")


@dataclass
class CollectConfig:
    """Settings of one collection run (YAML presets in configs/collect/)."""

    task: str = "box_pickup"  # a key of topovla_ms.tasks.TASKS
    episodes: int = 10
    out: str = "runs/data/box_pickup_nominal"
    seed: int = 0  # episode i uses seed + i
    domain_randomization: bool = False
    resume: bool = False
    image_size: tuple[int, int] = (224, 224)  # (H, W) of the recorded scene-camera images
    max_steps: int | None = None  # per episode; None: the env's max_episode_steps
    keep_failed: bool = False  # also store failed episodes (never part of D_nominal)
    record_env_states: bool = True
    obs_mode: str = "none"  # the recorder renders the scene camera itself; no sensor obs needed
    sim_backend: str = "physx_cpu"
    env_kwargs: dict[str, Any] = field(default_factory=dict)  # extra gym.make kwargs
    progress: bool = True
    # what an exception inside an episode (oracle, physics NaN, ...) does: "skip" counts the episode as failed
    # and goes on, except when the first `max_initial_errors` episodes of a run all raise (a bug, not bad luck);
    # "raise" stops at once
    on_error: str = "skip"
    max_initial_errors: int = 3

    def __post_init__(self) -> None:
        if self.on_error not in ("raise", "skip"):
            raise ValueError(f"on_error must be 'raise' or 'skip', got {self.on_error!r}")
        if self.episodes < 0:
            raise ValueError(f"episodes must be >= 0, got {self.episodes}")
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ValueError(f"image_size must be (H, W) with positive entries, got {self.image_size}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")


def dataset_key(cfg: CollectConfig) -> dict:
    """The part of the config that determines the episodes' contents (checked on --resume)."""
    d = to_dict(cfg)
    for k in _FIELDS_NOT_IN_DATASET_KEY:
        d.pop(k, None)
    return d


def make_env(cfg: CollectConfig):
    """`gym.make` the task env for recording (one CPU env, flat action space)."""
    from topovla_ms.tasks import make_env as make_task_env

    kwargs: dict[str, Any] = dict(
        num_envs=1,
        obs_mode=cfg.obs_mode,
        sim_backend=cfg.sim_backend,
        domain_randomization=bool(cfg.domain_randomization),
    )
    kwargs.update(cfg.env_kwargs)
    return make_task_env(cfg.task, image_size=cfg.image_size, **kwargs)


def make_oracle(env):
    from topovla_ms.planning.oracle import make_oracle as _make

    return _make(env)


@dataclass
class CollectSummary:
    out: str
    attempted: int  # episodes run in this call
    skipped: int  # already in the manifest (resume)
    successes: int  # in this call
    failures: int
    seconds: float
    episodes_per_minute: float
    rows: list[dict] = field(default_factory=list)  # per episode of this call: index, seed, success, length, seconds
    total_successful: int = 0  # in the whole dataset after this call
    total_episodes: int = 0


def collect(
    cfg: CollectConfig,
    *,
    env_factory: Callable[[CollectConfig], Any] = make_env,
    oracle_factory: Callable[[Any], Any] = make_oracle,
) -> CollectSummary:
    """Run the oracle for episodes `0..cfg.episodes-1` (those not yet in the manifest) and record them."""
    from tqdm import tqdm

    from topovla_ms.data.format import Dataset, DatasetWriter, EpisodeRecord
    from topovla_ms.data.recorder import record_oracle_episode

    writer = DatasetWriter(cfg.out, dataset_key(cfg), resume=cfg.resume)
    for i, (rec, why) in sorted(writer.redone.items()):
        print(f"collect: episode {i} ({rec.file}) failed its resume check ({why}); redoing it", file=sys.stderr)
    todo = [i for i in range(cfg.episodes) if i not in writer.done_indices]
    skipped = cfg.episodes - len(todo)
    rows: list[dict] = []
    t_start = time.perf_counter()
    if todo:
        env = env_factory(cfg)
        oracle = oracle_factory(env)
        n_errors = 0
        bar = tqdm(todo, desc=f"collect {cfg.task}", unit="ep", disable=not cfg.progress, dynamic_ncols=True)
        try:
            for i in bar:
                seed = cfg.seed + i
                t0 = time.perf_counter()
                try:
                    ep = record_oracle_episode(
                        env,
                        oracle,
                        seed=seed,
                        task=cfg.task,
                        max_steps=cfg.max_steps,
                        record_env_states=cfg.record_env_states,
                    )
                except Exception as e:
                    n_errors += 1
                    if cfg.on_error == "raise" or (n_errors == len(rows) + 1 and n_errors >= cfg.max_initial_errors):
                        raise
                    dt = time.perf_counter() - t0
                    msg = f"{type(e).__name__}: {e}"
                    tqdm.write(f"episode {i} (seed {seed}) failed with {msg}")
                    writer.add(
                        None,
                        index=i,
                        store=False,
                        record=EpisodeRecord(
                            index=i,
                            seed=seed,
                            success=False,
                            length=0,
                            source="nominal",
                            task=cfg.task,
                            file=None,
                            seconds=dt,
                            info={"error": msg[:500]},
                        ),
                    )
                    rows.append(dict(index=i, seed=seed, success=False, length=0, seconds=round(dt, 2)))
                    continue
                dt = time.perf_counter() - t0
                ep.info["index"] = i
                ok = ep.is_success
                if ok or cfg.keep_failed:
                    writer.add(ep, index=i, seconds=dt)
                else:
                    writer.add(
                        None,
                        index=i,
                        store=False,
                        record=EpisodeRecord(
                            index=i,
                            seed=seed,
                            success=False,
                            length=ep.length,
                            source=ep.source,
                            task=cfg.task,
                            file=None,
                            seconds=dt,
                        ),
                    )
                rows.append(dict(index=i, seed=seed, success=ok, length=ep.length, seconds=round(dt, 2)))
                done = len(rows)
                elapsed = time.perf_counter() - t_start
                bar.set_postfix(ok=f"{sum(r['success'] for r in rows)}/{done}", ep_per_min=f"{60 * done / elapsed:.2f}")
        finally:
            bar.close()
            env.close()
    seconds = time.perf_counter() - t_start
    total = Dataset(cfg.out).summary()
    succ = sum(r["success"] for r in rows)
    return CollectSummary(
        out=str(cfg.out),
        attempted=len(rows),
        skipped=skipped,
        successes=succ,
        failures=len(rows) - succ,
        seconds=seconds,
        episodes_per_minute=(60.0 * len(rows) / seconds) if rows and seconds > 0 else 0.0,
        rows=rows,
        total_successful=total["successful"],
        total_episodes=total["episodes"],
    )


def format_summary(s: CollectSummary) -> str:
    lines = [f"{'episode':>8} {'seed':>8} {'success':>8} {'length':>7} {'seconds':>8}"]
    for r in s.rows:
        lines.append(f"{r['index']:>8} {r['seed']:>8} {str(r['success']):>8} {r['length']:>7} {r['seconds']:>8.1f}")
    lines.append(
        f"{s.attempted} episodes run ({s.skipped} already done): {s.successes} succeeded, {s.failures} failed "
        f"(kept out of D_nominal); {s.episodes_per_minute:.2f} episodes/minute; "
        f"dataset {s.out}: {s.total_successful}/{s.total_episodes} successful"
    )
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, default=None, help="YAML preset (configs/collect/*.yaml); flags override it")
    p.add_argument("--task", default=None, help="a task name (a key of topovla_ms.tasks.TASKS)")
    p.add_argument("--episodes", type=int, default=None, help="number of episodes (indices 0..N-1)")
    p.add_argument("--out", default=None, help="dataset folder")
    p.add_argument("--seed", type=int, default=None, help="base seed: episode i uses seed + i")
    p.add_argument("--domain-randomization", action="store_true", default=None, help="randomize visuals")
    p.add_argument("--resume", action="store_true", default=None, help="continue an interrupted run in --out")
    p.add_argument("--image-size", type=int, nargs=2, default=None, metavar=("H", "W"), help="recorded image size")
    p.add_argument("--max-steps", type=int, default=None, help="step limit per episode")
    p.add_argument("--keep-failed", action="store_true", default=None, help="also store failed episodes")
    add_set_argument(p, "env_kwargs.mismatch_prob=0.1", what="CollectConfig field")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def config_from_args(args: argparse.Namespace) -> CollectConfig:
    flags = {
        "task": args.task,
        "episodes": args.episodes,
        "out": args.out,
        "seed": args.seed,
        "domain_randomization": args.domain_randomization,
        "resume": args.resume,
        "image_size": args.image_size,
        "max_steps": args.max_steps,
        "keep_failed": args.keep_failed,
    }
    overrides = {k: v for k, v in flags.items() if v is not None}
    if getattr(args, "no_progress", False):
        overrides["progress"] = False
    cfg = load_config(CollectConfig, args.config, list(args.overrides))
    return load_config(CollectConfig, {**to_dict(cfg), **overrides})


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    summary = collect(cfg)
    print(format_summary(summary), file=sys.stdout)
    return 0
