"""`topovla eval-vlm`: the VLM's h^v-signature accuracy on unseen configurations (the paper's Table II)
and its waypoint error on held-out prompted frames.

Two halves:

- `sample_configurations` resets the task env with *held-out* seeds (the `eval_vlm` split blocks of
  `topovla_ms.splits`, disjoint from collection, augmentation and evaluation seeds), drives the arms to
  the state a Table II set asks for (`mode`: a few noisy oracle and random steps, a subgoal of an oracle
  rollout, near an h^v change, or pi_base's closed loop; see `SET_DEFAULTS`), and
  stores one short episode per configuration in the dataset format: observation 0 is the configuration
  (rendered once, labelled with the simulator's `info["hv"]` / `hv_valid`), the single action is the
  oracle's clean next action. The folder is a normal dataset (inspectable, replayable, cached: a rerun
  with the same settings reuses it, a different setting in the same folder is an error).
- `evaluate_vlm` runs a VLM checkpoint over dataset folders in batches: h^v accuracy (overall, per task,
  per true class, confusion matrix) with 95% Wilson intervals; on frames that carry waypoint labels,
  waypoint error in pixels and prompt-kind accuracy, once with the ground-truth h^v fed to the waypoint
  call and once chained as deployed, `f_way(o, l, f_hv(o), h*)`. Writes `vlm_eval.json`, `vlm_eval.md`
  (Table II layout) and `confusion.png`.

Waypoint error is the *resampled-polyline distance*: both polylines are resampled to `resample_points`
points equally spaced in arc length (`prompts.resample_polyline`, ends kept) and the corresponding points'
Euclidean distances are averaged, in pixels of the recorded image (x scaled by W, y by H). It compares
shape, direction and extent at once and needs no equal point counts. It is computed on frames where both
the label and the prediction are non-empty; frames where one of them is empty count in `empty_mismatch`.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from topovla_ms.config import add_set_argument

# configuration i resets with seed + i; the default is the val split's first (topovla_ms.splits.EVAL_VLM)
HELDOUT_SEED = 500_000
DATASET_KIND = "vlm_configurations"  # manifest config "kind" of a sample_configurations folder
GRIPPER_DIMS = (6, 13)  # flattened [left(7), right(7)] action: gripper commands are never noised
# how each Table II set drives the env from a reset before the frame is taken (SampleConfig.mode)
MODES = ("random", "subgoal", "near_switch", "policy")
# the extra held-out sets of the `eval_vlm.sets` section: their sampler defaults (overridable per set)
SET_DEFAULTS: dict[str, dict[str, Any]] = {
    # states along clean-ish oracle rollouts, configuration i stopped inside its (i mod S)-th subgoal (all covered)
    "oracle": {"mode": "subgoal", "oracle_steps": 10, "action_noise": 0.05},
    # what the VLM really sees: frames of pi_base's closed-loop rollouts, at a random step
    "rollout": {"mode": "policy", "max_steps": 150},
    # visual domain randomization (colours, textures, camera, lights) over the oracle set's states
    "dr": {"mode": "subgoal", "oracle_steps": 10, "action_noise": 0.05, "domain_randomization": True},
    # within +-near_steps env steps of where h^v changes on a mismatched-start oracle rollout: the arm just
    # inside / just outside the gate (Box Pickup)
    "near_post": {"mode": "near_switch", "near_steps": 4, "mismatch_prob": 1.0, "action_noise": 0.02},
}


@dataclass
class ResetSetConfig:
    """The sampler settings of one Table II set (`sample_configurations`' arguments, ``configurations`` = n).

    Sections are checked against these fields with `config.check_fields`: only the keys given are passed on,
    so a set's own defaults (`SET_DEFAULTS`) and then `sample_configurations`' (shown here) fill the rest,
    and an absent ``mismatch_prob`` (the task's default) stays distinct from ``null`` (no mismatch option)."""

    configurations: int = 100  # how many (configuration i resets with seed + i)
    seed: int = HELDOUT_SEED  # absent: the set's own seed sub-block of the split (topovla_ms.splits)
    image_size: int | tuple[int, int] = (224, 224)  # (H, W), or one side for a square
    mismatch_prob: float | None = 0.5  # absent: 0.5 where the task has mismatched starts, else none
    oracle_steps: int = 0
    action_noise: float = 0.1
    random_steps: int = 0
    random_scale: float = 0.5
    domain_randomization: bool = False
    env_kwargs: dict[str, Any] = field(default_factory=dict)


@dataclass
class SetConfig(ResetSetConfig):
    """One held-out Table II set (``eval_vlm.sets.<name>``): the sampler settings and how the state is reached."""

    mode: Literal[MODES] = "random"
    max_steps: int = 200
    near_steps: int = 4


@dataclass
class EvalVLMConfig(ResetSetConfig):
    """`topovla eval-vlm --config` and the pipeline's ``eval_vlm`` section: the reset set's sampler settings
    at the top level, the held-out ``sets`` (name -> `SetConfig` keys, names in `SET_DEFAULTS`), extra
    ``data`` folders, the ``split`` and the batch size."""

    task: str | None = None  # sample configurations of this task (the pipeline's task); None: only `data`
    split: Literal["val", "test"] = "val"
    data: list[str] = field(default_factory=list)  # dataset folders also evaluated (e.g. held-out episodes)
    batch_size: int = 32
    sets: dict[str, dict[str, Any] | None] = field(default_factory=dict)


@dataclass
class HvConfigurationsConfig(ResetSetConfig):
    """The pipeline's ``train_vlm.hv_configurations``: h^v-only training rows from this many random
    simulator-labelled configurations (checked with `config.check_fields`, as `ResetSetConfig`)."""

    task: str = "box_pickup"  # the pipeline's task
    configurations: int = 200
    seed: int = 300_000  # the hv_configurations seed block (topovla_ms.splits); pipeline seed k adds 10,000 k
    share: float = 0.25  # of every VLM batch (`train_vlm.HvFramesConfig.share`)


_RESET_KEYS = {f.name for f in fields(ResetSetConfig)}  # the reset set's keys at the section's top level


def check_eval_vlm_section(section: Mapping[str, Any], *, has_policy: bool = True) -> dict[str, Any]:
    """An ``eval_vlm`` section checked whole (keys and types against `EvalVLMConfig`, every set against
    `SetConfig` via `set_plan`), before any sampling; -> the section with its values typed."""
    from topovla_ms.config import check_fields

    s = check_fields(EvalVLMConfig, section)
    if s.get("task") is None:
        raise ValueError("task: the eval_vlm section needs a task")
    reset = {k: v for k, v in s.items() if k in _RESET_KEYS}
    set_plan(s["task"], reset, s.get("sets"), has_policy=has_policy)
    return s


# ------------------------------------------------------------------------------------------ sampling


@dataclass
class SampleConfig:
    """What `sample_configurations` draws; everything here determines the folder's contents."""

    task: str = "box_pickup"
    n: int = 100
    seed: int = HELDOUT_SEED  # configuration i uses seed + i
    image_size: tuple[int, int] = (224, 224)  # (H, W) of the rendered scene camera
    # probability of a mismatched start (h^v_0 != h*) per configuration, drawn from the configuration's own
    # seed and forced through the reset option `mismatch`; only for tasks with mismatched starts (Box
    # Pickup). None: the task's own default.
    mismatch_prob: float | None = 0.5
    oracle_steps: int = 0  # each configuration first runs k ~ U{0..oracle_steps} oracle steps
    action_noise: float = 0.1  # std of Gaussian noise on the oracle's arm commands (not the grippers)
    random_steps: int = 0  # then r ~ U{0..random_steps} uniform random arm commands (grippers kept as they are)
    random_scale: float = 0.5  # random arm commands are drawn from U(-scale, scale)
    domain_randomization: bool = False
    sim_backend: str = "physx_cpu"
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    # how the state is reached (MODES): "random" (above: k oracle + r random steps), "subgoal" (the oracle until
    # configuration i is inside the (i mod S)-th subgoal of its rollout, then k ~ U{0..oracle_steps} more),
    # "near_switch" (a state
    # within +-near_steps of the step where h^v changes along the oracle's rollout), "policy" (the VLA
    # `policy` in closed loop for t ~ U{0..max_steps} steps)
    mode: str = "random"
    max_steps: int = 200  # step limit of the subgoal / near_switch / policy drives
    near_steps: int = 4
    policy: str | None = None  # VLA checkpoint for mode "policy"

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.mode == "policy" and not self.policy:
            raise ValueError("mode 'policy' needs a VLA checkpoint (policy=...)")
        if self.max_steps < 1 or self.near_steps < 0:
            raise ValueError(f"max_steps >= 1 and near_steps >= 0 required, got {self.max_steps}, {self.near_steps}")
        if self.n < 1:
            raise ValueError(f"n must be >= 1 configuration, got {self.n}")
        if self.mismatch_prob is not None and not 0.0 <= float(self.mismatch_prob) <= 1.0:
            raise ValueError(f"mismatch_prob must lie in [0, 1], got {self.mismatch_prob}")
        if self.oracle_steps < 0 or self.random_steps < 0:
            raise ValueError(
                f"oracle_steps and random_steps must be >= 0, got {self.oracle_steps}, {self.random_steps}"
            )
        if self.action_noise < 0 or not 0 <= self.random_scale <= 1:
            raise ValueError(
                f"action_noise must be >= 0 and random_scale in [0, 1], got {self.action_noise}, {self.random_scale}"
            )
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ValueError(f"image_size must be (H, W) with positive entries, got {self.image_size}")
        self.image_size = (int(self.image_size[0]), int(self.image_size[1]))
        from topovla_ms import splits

        used = [splits.COLLECT_BLOCK, splits.AUGMENT_BLOCK, *splits.EVALUATE.values()]
        if any(self.seed < hi and self.seed + self.n > lo for lo, hi in used):
            import warnings

            warnings.warn(
                f"configuration seeds {self.seed}..{self.seed + self.n - 1} overlap the default collection, "
                "augmentation or evaluation seed ranges: the configurations may not be unseen",
                stacklevel=3,
            )


def _make_env(cfg: SampleConfig):
    from topovla_ms.collect import CollectConfig, make_env

    return make_env(
        CollectConfig(
            task=cfg.task,
            image_size=cfg.image_size,
            domain_randomization=cfg.domain_randomization,
            sim_backend=cfg.sim_backend,
            env_kwargs=dict(cfg.env_kwargs),
            progress=False,
        )
    )


def _make_oracle(env):
    from topovla_ms.collect import make_oracle

    return make_oracle(env)


def sample_configurations(
    task: str,
    n: int,
    seed: int = HELDOUT_SEED,
    image_size: tuple[int, int] = (224, 224),
    mismatch_prob: float | None = 0.5,
    *,
    out: str | Path,
    oracle_steps: int = 0,
    action_noise: float = 0.1,
    random_steps: int = 0,
    random_scale: float = 0.5,
    domain_randomization: bool = False,
    env_kwargs: Mapping[str, Any] | None = None,
    mode: str = "random",
    max_steps: int = 200,
    near_steps: int = 4,
    policy: str | Path | None = None,
    progress: bool = False,
    env_factory: Callable[[SampleConfig], Any] = _make_env,
    oracle_factory: Callable[[Any], Any] = _make_oracle,
    close_env: bool = True,
) -> Path:
    """Write `n` unseen, simulator-labelled configurations of `task` into the dataset folder `out`.

    Cached: configurations already in `out` (same settings) are kept, so a rerun (or a resumed one) only
    adds the missing ones. Returns `out`. A task without mismatched starts needs `mismatch_prob` None or 0
    (use `oracle_steps` to reach its other signatures, e.g. a threaded cable).
    """
    from tqdm import tqdm

    from topovla_ms.data.format import DatasetWriter
    from topovla_ms.data.recorder import EpisodeRecorder, flatten_action
    from topovla_ms.planning.controllers import gripper_commands

    if isinstance(image_size, int):
        image_size = (image_size, image_size)
    cfg = SampleConfig(
        task=task,
        n=int(n),
        seed=int(seed),
        image_size=tuple(image_size),
        mismatch_prob=mismatch_prob,
        oracle_steps=int(oracle_steps),
        action_noise=float(action_noise),
        random_steps=int(random_steps),
        random_scale=float(random_scale),
        domain_randomization=bool(domain_randomization),
        env_kwargs=dict(env_kwargs or {}),
        mode=str(mode),
        max_steps=int(max_steps),
        near_steps=int(near_steps),
        policy=str(policy) if policy else None,
    )
    out = Path(out)
    key = {"kind": DATASET_KIND, **asdict(cfg)}
    for k_, v in _MODE_DEFAULTS.items():  # folders written before the modes existed keep their key
        if key[k_] == v:
            key.pop(k_)
    writer = DatasetWriter(out, key, resume=True)  # a different config in `out` is a clear error
    todo = [i for i in range(cfg.n) if i not in writer.done_indices]
    if not todo:
        return out
    env = env_factory(cfg)
    try:
        mismatch_ok = task_has_mismatched_starts(task)
        if cfg.mismatch_prob and not mismatch_ok:
            raise ValueError(
                f"task {task!r} has no mismatched-start option; pass mismatch_prob=None (or 0) and "
                "use oracle_steps/random_steps to reach its other signatures"
            )
        oracle = oracle_factory(env)
        vla = None
        if cfg.mode == "policy":
            from topovla_ms.learners.factory import load_policy

            vla = load_policy(cfg.policy, kind="vla")
        for i in tqdm(todo, desc=f"configurations {task}", unit="cfg", disable=not progress, dynamic_ncols=True):
            t0 = time.perf_counter()
            s = cfg.seed + i
            rng = np.random.default_rng(s)  # per configuration: the folder does not depend on the order
            options: dict[str, Any] = {}
            mismatch = None
            if mismatch_ok and cfg.mismatch_prob is not None:
                mismatch = bool(rng.random() < cfg.mismatch_prob)
                options["mismatch"] = mismatch
            _, info = env.reset(seed=s, options=options)
            hv_reset = int(torch.as_tensor(info["hv"]).reshape(-1)[0])
            oracle.reset(env)
            k = int(rng.integers(0, cfg.oracle_steps + 1))
            r = int(rng.integers(0, cfg.random_steps + 1)) if cfg.mode == "random" else 0
            last = None
            done = False
            extra: dict[str, Any] = {}
            if cfg.mode != "random":
                info, done, extra = _drive(env, oracle, cfg, rng, i, info, s, options, vla)
                last = extra.pop("last_action", None)
                if cfg.mode != "subgoal":
                    k = 0
            for _ in range(0 if done else k):
                a = flatten_action(oracle.act(env)).float().reshape(1, -1)
                arm = [j for j in range(a.shape[1]) if j not in GRIPPER_DIMS]
                a[:, arm] += torch.from_numpy(rng.normal(0.0, cfg.action_noise, (1, len(arm)))).float()
                a = a.clamp(-1, 1)
                _, _, term, trunc, info = env.step(a)
                last = a
                if bool(torch.as_tensor(term).any() | torch.as_tensor(trunc).any()):
                    done = True
                    break
            for _ in range(0 if done else r):
                a = torch.from_numpy(rng.uniform(-cfg.random_scale, cfg.random_scale, (1, 14))).float()
                # keep the fingers as they are: the previous command, or at a reset the fingers' own state
                hold = last[:, list(GRIPPER_DIMS)] if last is not None else gripper_commands(env).cpu()
                a[:, list(GRIPPER_DIMS)] = hold
                _, _, term, trunc, info = env.step(a)
                last = a
                if bool(torch.as_tensor(term).any() | torch.as_tensor(trunc).any()):
                    break
            # the configuration = observation 0; one clean oracle step makes it a well-formed episode
            rec = EpisodeRecorder(
                env,
                task=task,
                source="nominal",
                record_env_states=True,
                subgoal_names=list(getattr(oracle, "subgoal_names", [])),
            )
            rec.start(
                info,
                seeds=[s],
                reset_kwargs={"options": options} if options else {},
                episode_info=[
                    {
                        "configuration": i,
                        "oracle_steps": k,
                        "random_steps": r,
                        "mismatch": mismatch,
                        "hv_at_reset": hv_reset,
                        **extra,
                    }
                ],
            )
            action = oracle.act(env)
            _, reward, term, trunc, info = env.step(action)
            rec.step(action, info, term, trunc, reward=reward)
            ep = rec.finish()[0]
            ep.info["index"] = i
            writer.add(ep, index=i, seconds=time.perf_counter() - t0)
    finally:
        if close_env:
            env.close()
    return out


_MODE_DEFAULTS = {"mode": "random", "max_steps": 200, "near_steps": 4, "policy": None}


def _oracle_step(env: Any, oracle: Any, cfg: SampleConfig, rng: np.random.Generator) -> tuple[torch.Tensor, dict, bool]:
    from topovla_ms.data.recorder import flatten_action

    a = flatten_action(oracle.act(env)).float().reshape(1, -1)
    arm = [j for j in range(a.shape[1]) if j not in GRIPPER_DIMS]
    if cfg.action_noise > 0:
        a[:, arm] += torch.from_numpy(rng.normal(0.0, cfg.action_noise, (1, len(arm)))).float()
    a = a.clamp(-1, 1)
    _, _, term, trunc, info = env.step(a)
    return a, info, bool(torch.as_tensor(term).any() | torch.as_tensor(trunc).any())


def _hv_of(info: Mapping) -> tuple[int, bool]:
    return int(torch.as_tensor(info["hv"]).reshape(-1)[0]), bool(torch.as_tensor(info["hv_valid"]).reshape(-1)[0])


def _drive(
    env: Any,
    oracle: Any,
    cfg: SampleConfig,
    rng: np.random.Generator,
    i: int,
    info: dict,
    seed: int,
    options: dict,
    vla: Any,
) -> tuple[dict, bool, dict]:
    """Drive the env from its reset to configuration `i`'s state by `cfg.mode`; returns (info, done, the
    episode-info fields that say how: subgoal / target step / ...)."""
    last = None
    if cfg.mode == "subgoal":
        names = list(getattr(oracle, "subgoal_names", [])) or ["done"]
        start = min(int(oracle.subgoal_index.reshape(-1)[0]), len(names) - 1)
        # configuration i stops inside the (i mod S')-th subgoal its rollout passes through (S' of them: a
        # nominal Box Pickup start skips retract / around_post), so every subgoal is covered
        want = start + i % (len(names) - start)
        steps = 0
        while int(oracle.subgoal_index.reshape(-1)[0]) < want and steps < cfg.max_steps:
            last, info, done = _oracle_step(env, oracle, cfg, rng)
            steps += 1
            if done:
                return info, True, {"subgoal": names[want], "drive_steps": steps, "last_action": last}
        reached = int(oracle.subgoal_index.reshape(-1)[0])
        return info, False, {"subgoal": names[min(reached, len(names) - 1)], "drive_steps": steps, "last_action": last}
    if cfg.mode == "near_switch":
        # pass 1: the oracle's rollout until h^v first changes; pass 2: replay its actions to the chosen step
        hv0, _ = _hv_of(info)
        actions, switch = [], None
        for t in range(cfg.max_steps):
            a, info, done = _oracle_step(env, oracle, cfg, rng)
            actions.append(a)
            hv, valid = _hv_of(info)
            if valid and hv != hv0:
                switch = t + 1
                break
            if done:
                break
        if switch is None:  # no change (a nominal start): the last state, labelled as it is
            return (
                info,
                False,
                {"switch_step": None, "drive_steps": len(actions), "last_action": actions[-1] if actions else None},
            )
        target = int(np.clip(switch + rng.integers(-cfg.near_steps, cfg.near_steps + 1), 0, len(actions)))
        _, info = env.reset(seed=seed, options=options)
        oracle.reset(env)
        for a in actions[:target]:
            _, _, _, _, info = env.step(a)
        return (
            info,
            False,
            {
                "switch_step": switch,
                "drive_steps": target,
                "side": "before" if target < switch else "after",
                "last_action": actions[target - 1] if target else None,
            },
        )
    # policy: pi_base in closed loop for t ~ U{0..max_steps} env steps (whole chunks, cut at t)
    from topovla_ms.policies import PolicyObservation

    u = env.unwrapped
    target = int(rng.integers(0, cfg.max_steps + 1))
    vla.reset()
    t, done = 0, False
    while t < target and not done:
        obs = PolicyObservation(
            rgb=u.render_scene_rgb().cpu(), state=u.robot_state().float().cpu(), instruction=[u.instruction]
        )
        chunk = vla.act(obs).clamp(-1, 1)
        for k in range(chunk.shape[1]):
            if t >= target:
                break
            last = chunk[:, k].float().cpu()
            _, _, term, trunc, info = env.step(chunk[:, k])
            t += 1
            if bool(torch.as_tensor(term).any() | torch.as_tensor(trunc).any()):
                done = True
                break
    return info, done, {"policy_steps": t, "last_action": last}


# ------------------------------------------------------------------------------------------ metrics


def _is_config_dataset(folder: Path) -> bool:
    try:
        return json.loads((folder / "manifest.json").read_text()).get("config", {}).get("kind") == DATASET_KIND
    except (OSError, json.JSONDecodeError, AttributeError):
        return False


def _rate(hits: int, n: int) -> dict:
    from topovla_ms.report import wilson_interval

    lo, hi = wilson_interval(int(hits), int(n))
    return {"correct": int(hits), "n": int(n), "accuracy": (hits / n) if n else float("nan"), "ci95": [lo, hi]}


def hv_metrics(true: Sequence[int], pred: Sequence[int]) -> dict:
    """Accuracy with a Wilson 95% CI, per true class, and the confusion matrix (rows true, columns
    predicted, over the sorted union of the values seen)."""
    t = np.asarray(true, np.int64).reshape(-1)
    p = np.asarray(pred, np.int64).reshape(-1)
    if t.shape != p.shape:
        raise ValueError(f"{t.size} labels but {p.size} predictions")
    labels = sorted(set(t.tolist()) | set(p.tolist()))
    index = {v: j for j, v in enumerate(labels)}
    cm = np.zeros((len(labels), len(labels)), np.int64)
    np.add.at(cm, ([index[v] for v in t], [index[v] for v in p]), 1)
    out = _rate(int((t == p).sum()), t.size)
    out["per_class"] = {
        str(c): _rate(int(((t == c) & (p == c)).sum()), int((t == c).sum())) for c in sorted(set(t.tolist()))
    }
    out["confusion"] = {"labels": labels, "matrix": cm.tolist()}
    return out


def polyline_error_px(pred: torch.Tensor, true: torch.Tensor, image_hw: tuple[int, int], points: int = 32) -> float:
    """Mean distance in pixels between two normalized polylines resampled to `points` by arc length."""
    from topovla_ms.prompts import resample_polyline

    if pred.shape[0] == 0 or true.shape[0] == 0:
        raise ValueError("both polylines need at least one point")
    scale = torch.tensor([image_hw[1], image_hw[0]], dtype=torch.float64)
    a = resample_polyline(pred.double() * scale, points)
    b = resample_polyline(true.double() * scale, points)
    return float((a - b).norm(dim=-1).mean())


def _waypoint_summary(
    errors: list[float], kind_true: list[int], kind_pred: list[int], empty_mismatch: int, labelled: int
) -> dict:
    e = np.asarray(errors, np.float64)
    kt, kp = np.asarray(kind_true, np.int64), np.asarray(kind_pred, np.int64)
    return {
        "frames": int(kt.size),
        "frames_with_waypoints": int(labelled),
        "measured": int(e.size),
        "empty_mismatch": int(empty_mismatch),  # one of label / prediction empty, the other not
        "error_px_mean": float(e.mean()) if e.size else None,
        "error_px_median": float(np.median(e)) if e.size else None,
        "prompt_kind": hv_metrics(kt, kp) if kt.size else None,
    }


def _frames(data_dirs: Sequence[str | Path], every: int) -> Iterable[tuple[Any, bool]]:
    """(VLMFrame, is_configuration) for every selected observation; configuration folders give observation 0
    of each episode only (the second observation is the same configuration one step later)."""
    from topovla_ms.data.loader import iter_frames

    for d in data_dirs:
        d = Path(d)
        if not (d / "manifest.json").is_file():
            raise FileNotFoundError(f"{d} is not a dataset folder (no manifest.json)")
        if _is_config_dataset(d):
            for f in iter_frames([d], success_only=False, include_last=False):
                yield f, True
        else:
            for f in iter_frames([d], every=every):
                yield f, False


def _batches(frames: Iterable[tuple[Any, bool]], batch_size: int) -> Iterable[list[tuple[Any, bool]]]:
    """Consecutive frames of one image shape, at most `batch_size` at a time (one stacked VLM call)."""
    batch: list = []
    for item in frames:
        if batch and (len(batch) == batch_size or batch[0][0].image.shape != item[0].image.shape):
            yield batch
            batch = []
        batch.append(item)
    if batch:
        yield batch


def evaluate_vlm(
    vlm_ckpt: str | Path | Any,
    data_dirs: str | Path | Sequence[str | Path],
    *,
    out: str | Path | None = None,
    batch_size: int = 32,
    every: int = 1,
    resample_points: int = 32,
    device: str = "cpu",
    label: str | None = None,
) -> dict:
    """h^v accuracy (overall / per task / per true class / confusion, Wilson 95% CIs) and, on frames of
    non-configuration folders (which carry waypoint labels), waypoint error and prompt-kind accuracy with
    the true h^v and with the chained prediction. `vlm_ckpt`: a checkpoint / run folder, or a `VLMPolicy`.
    Frames whose h^v label is invalid (`hv_valid` False) are counted but not scored. Writes the outputs
    into `out` when given."""
    from topovla_ms.prompts import prompt_kind_for

    if batch_size < 1 or resample_points < 2:
        raise ValueError(f"batch_size must be >= 1 and resample_points >= 2, got {batch_size}, {resample_points}")
    dirs = [data_dirs] if isinstance(data_dirs, (str, Path)) else list(data_dirs)
    if not dirs:
        raise ValueError("no data: give at least one dataset folder")
    if isinstance(vlm_ckpt, (str, Path)):
        from topovla_ms.learners.factory import load_policy

        vlm, ckpt_name = load_policy(vlm_ckpt, device=device, kind="vlm"), str(vlm_ckpt)
    else:
        vlm, ckpt_name = vlm_ckpt, type(vlm_ckpt).__name__
    t0 = time.perf_counter()
    hv_rows: dict[str, tuple[list[int], list[int]]] = {}  # task -> (true, pred), valid frames only
    wp: dict[str, dict[str, list]] = {
        m: {"err": [], "kt": [], "kp": [], "empty": [0], "lab": [0]} for m in ("gt_hv", "chained")
    }
    frames = invalid = calls = 0
    for batch in _batches(_frames(dirs, every), batch_size):
        fr = [f for f, _ in batch]
        rgb = torch.from_numpy(np.stack([f.image for f in fr]))
        instr = [f.instruction for f in fr]
        hv_true = torch.tensor([f.hv for f in fr], dtype=torch.long)
        h_star = torch.tensor([f.h_star for f in fr], dtype=torch.long)
        hv_pred = torch.as_tensor(vlm.predict_hv(rgb, instr)).long().reshape(-1).cpu()
        calls += 1
        if hv_pred.shape[0] != len(fr):
            raise ValueError(f"predict_hv returned {hv_pred.shape[0]} values for {len(fr)} images")
        frames += len(fr)
        for f, p in zip(fr, hv_pred.tolist()):
            if not f.hv_valid:
                invalid += 1
                continue
            t, q = hv_rows.setdefault(f.task, ([], []))
            t.append(f.hv)
            q.append(int(p))
        labelled = [j for j, (_, is_cfg) in enumerate(batch) if not is_cfg]
        if not labelled:
            continue
        idx = torch.tensor(labelled)
        for mode, hv_in in (("gt_hv", hv_true[idx]), ("chained", hv_pred[idx])):
            preds = vlm.predict_waypoints(rgb[idx], [instr[j] for j in labelled], hv_in, h_star[idx])
            calls += 1
            kinds = prompt_kind_for(hv_in, h_star[idx])
            acc = wp[mode]
            for n_, j in enumerate(labelled):
                f, p = fr[j], torch.as_tensor(preds[n_]).reshape(-1, 2).float()
                true_wp = torch.from_numpy(np.asarray(f.waypoints, np.float32)).reshape(-1, 2)
                acc["kt"].append(int(f.prompt_kind))
                acc["kp"].append(int(kinds[n_]) if p.shape[0] else 0)
                acc["lab"][0] += int(true_wp.shape[0] > 0)
                if p.shape[0] and true_wp.shape[0]:
                    acc["err"].append(polyline_error_px(p, true_wp, f.image.shape[:2], resample_points))
                elif bool(p.shape[0]) != bool(true_wp.shape[0]):
                    acc["empty"][0] += 1
    if frames == 0:
        raise ValueError(f"no frames in {[str(d) for d in dirs]} (empty datasets, or only unsuccessful episodes)")
    all_t = [v for t, _ in hv_rows.values() for v in t]
    all_p = [v for _, p in hv_rows.values() for v in p]
    result = {
        "checkpoint": ckpt_name,
        "label": label or Path(ckpt_name).name,
        "data": [str(d) for d in dirs],
        "frames": frames,
        "hv_invalid_frames": invalid,
        "hv": hv_metrics(all_t, all_p),
        "tasks": {task: hv_metrics(t, p) for task, (t, p) in sorted(hv_rows.items())},
        "waypoints": {
            m: _waypoint_summary(a["err"], a["kt"], a["kp"], a["empty"][0], a["lab"][0]) for m, a in wp.items()
        }
        if wp["gt_hv"]["kt"]
        else None,
        "waypoint_metric": f"resampled-polyline distance ({resample_points} arc-length points), pixels of the "
        "recorded image",
        "seconds": round(time.perf_counter() - t0, 3),
        "vlm_calls": calls,
    }
    if not all_t:
        raise ValueError(f"all {frames} frames have invalid h^v labels (hv_valid False); nothing to score")
    if out is not None:
        write_outputs(result, out)
    return result


# ------------------------------------------------------------------------------------------ outputs


def _pct(r: Mapping | None) -> str:
    if not r or r["n"] == 0:
        return "-"
    lo, hi = r["ci95"]
    return f"{100 * r['accuracy']:.0f} [{100 * lo:.0f}, {100 * hi:.0f}] (n={r['n']})"


def markdown_table(result: Mapping) -> str:
    """Table II's layout (rows: tasks; column: the VLM), plus per-class and waypoint tables."""
    from topovla_ms.report import TASK_LABELS

    name = result["label"]
    title = (
        "**Table II. VLM prediction accuracy (%) for the virtual h^v-signature on unseen configurations, "
        "95% Wilson CI**"
    )
    lines = [title, ""]
    if result.get("split"):
        sp = result["split"]
        lines += [f"Split: **{sp['split']}** (configuration seeds {sp['first_seed']}..{sp['last_seed']}).", ""]
    lines += [f"| Task | {name} |", "|---|---|"]
    for task, m in result["tasks"].items():
        lines.append(f"| {TASK_LABELS.get(task, task)} | {_pct(m)} |")
    if len(result["tasks"]) > 1:
        lines.append(f"| All | {_pct(result['hv'])} |")
    lines += ["", "**h^v accuracy per true class**", "", "| Task | true h^v | accuracy |", "|---|---|---|"]
    for task, m in result["tasks"].items():
        for c, r in m["per_class"].items():
            lines.append(f"| {TASK_LABELS.get(task, task)} | {c} | {_pct(r)} |")
    wp = result.get("waypoints")
    if wp:
        lines += [
            "",
            f"**Waypoints ({result['waypoint_metric']})**",
            "",
            "| h^v fed to f_way | mean px | median px | measured / labelled | empty mismatch | prompt-kind accuracy |",
            "|---|---|---|---|---|---|",
        ]
        for mode, label in (("gt_hv", "ground truth"), ("chained", "predicted (chained)")):
            w = wp[mode]
            fmt = lambda x: "-" if x is None else f"{x:.1f}"
            lines.append(
                f"| {label} | {fmt(w['error_px_mean'])} | {fmt(w['error_px_median'])} | "
                f"{w['measured']} / {w['frames_with_waypoints']} | {w['empty_mismatch']} | "
                f"{_pct(w['prompt_kind'])} |"
            )
    lines += [
        "",
        (
            f"{result['frames']} frames ({result['hv_invalid_frames']} with invalid h^v labels not scored) "
            f"from {', '.join(result['data'])}; checkpoint {result['checkpoint']}."
        ),
    ]
    return "\n".join(lines) + "\n"


def confusion_plot(result: Mapping, path: str | Path) -> Path:
    """One confusion-matrix panel per task (counts, rows = true h^v)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from topovla_ms.report import TASK_LABELS

    tasks = list(result["tasks"])
    fig, axes = plt.subplots(1, len(tasks), figsize=(3.6 * len(tasks), 3.3), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        m = result["tasks"][task]
        labels, cm = m["confusion"]["labels"], np.asarray(m["confusion"]["matrix"])
        ax.imshow(cm, cmap="Blues", vmin=0)
        for (r, c), v in np.ndenumerate(cm):
            ax.text(c, r, str(v), ha="center", va="center", color="white" if v > cm.max() / 2 else "black")
        ax.set_xticks(range(len(labels)), labels)
        ax.set_yticks(range(len(labels)), labels)
        ax.set_xlabel("predicted h^v")
        ax.set_ylabel("true h^v")
        ax.set_title(f"{TASK_LABELS.get(task, task)}: {100 * m['accuracy']:.0f}%")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_outputs(result: Mapping, out: str | Path) -> dict[str, Path]:
    """`vlm_eval.json`, `vlm_eval.md`, `confusion.png` in `out`."""
    from topovla_ms.data.format import atomic_write_json

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "vlm_eval.json", "markdown": out / "vlm_eval.md", "plot": out / "confusion.png"}
    atomic_write_json(paths["json"], _nan_to_none(result))
    paths["markdown"].write_text(markdown_table(result))
    confusion_plot(result, paths["plot"])
    return paths


def _nan_to_none(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {k: _nan_to_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_nan_to_none(v) for v in x]
    return None if isinstance(x, float) and math.isnan(x) else x


# ------------------------------------------------------------------------------------------ Table II sets


def recipe_label(vlm_dir: str | Path) -> str:
    """How the VLM was trained, read from its pipeline stage folder: the paper's recipe (D_train only) or
    the extended one (plus simulator-labelled configurations, `train_vlm.hv_configurations`)."""
    if (Path(vlm_dir) / "hv_configs" / "manifest.json").is_file():
        return "extended recipe: D_train + simulator-labelled configurations"
    return "paper recipe: D_train only"


def run_sets(
    vlm: str | Path | Any,
    task: str,
    out: str | Path,
    *,
    split: str = "val",
    reset: Mapping[str, Any] | None = None,
    sets: Mapping[str, Mapping[str, Any] | None] | None = None,
    data: Sequence[str | Path] = (),
    batch_size: int = 32,
    policy: str | Path | None = None,
    label: str | None = None,
    progress: bool = False,
) -> dict:
    """Table II on `split`: the reset-state set (`reset`: sample_configurations settings, as before) and the
    held-out `sets` (names in `SET_DEFAULTS`, each `{configurations: n, ...overrides}`), each sampled into
    `out/<set>/configs` from its own seed sub-block (`splits.first_seed("eval_vlm", split, set)`) and scored
    per class. The reset set's outputs stay in `out/` (vlm_eval.json/md, confusion.png); each other set's in
    `out/<set>/`; all of them in `out/table2.json` and `out/table2.md`. Returns the table2 dict."""
    out = Path(out)
    results: dict[str, dict] = {}
    envs: dict[str, Any] = {}  # sets with the same env settings share one env (building one costs ~30 s)

    def env_factory(c: SampleConfig) -> Any:
        key = json.dumps(
            [c.task, c.image_size, c.domain_randomization, c.sim_backend, c.env_kwargs], sort_keys=True, default=str
        )
        if key not in envs:
            envs[key] = _make_env(c)
        return envs[key]

    plan = set_plan(task, reset, sets, has_policy=policy is not None)
    try:
        _run_plan(plan, vlm, task, out, split, data, batch_size, policy, label, progress, env_factory, results)
    finally:
        for env in envs.values():
            env.close()
    table = {
        "split": split,
        "task": task,
        "label": label or results["reset"]["label"],
        "sets": {
            k: {
                "split": v["split"],
                "frames": v["frames"],
                "hv_invalid_frames": v["hv_invalid_frames"],
                "hv": v["hv"],
                "tasks": v["tasks"],
            }
            for k, v in results.items()
        },
    }
    from topovla_ms.data.format import atomic_write_json

    atomic_write_json(out / "table2.json", _nan_to_none(table))
    (out / "table2.md").write_text(sets_markdown(table))
    return table


def _run_plan(plan, vlm, task, out, split, data, batch_size, policy, label, progress, env_factory, results) -> None:
    from topovla_ms import splits

    jobs = []
    for name, cfg in plan.items():  # every set's seeds are checked before anything is sampled
        cfg = dict(cfg)
        n = int(cfg.pop("configurations", 100))
        first = splits.first_seed("eval_vlm", split, name)
        seed = int(cfg.pop("seed", first))
        splits.check_seeds("eval_vlm", split, seed, n)
        if first <= seed < first + splits.VLM_SET_WIDTH and seed + n > first + splits.VLM_SET_WIDTH:
            raise ValueError(
                f"eval_vlm set {name!r}: {n} configurations from {seed} overflow the set's seed "
                f"sub-block (at most {splits.VLM_SET_WIDTH} per set)"
            )
        jobs.append((name, cfg, n, seed))
    for name, cfg, n, seed in jobs:
        cfg.setdefault("mismatch_prob", default_mismatch_prob(task))
        folder = out / "configs" if name == "reset" else out / name / "configs"
        configs = sample_configurations(
            task,
            n,
            seed,
            out=folder,
            progress=progress,
            env_factory=env_factory,
            close_env=False,
            policy=policy if cfg.get("mode") == "policy" else None,
            **cfg,
        )
        dirs = [configs, *data] if name == "reset" else [configs]
        res = evaluate_vlm(vlm, dirs, batch_size=batch_size, label=label)
        res["split"] = splits.describe("eval_vlm", split, seed, n)
        res["set"] = name
        results[name] = res
        write_outputs(res, out if name == "reset" else out / name)


def set_plan(
    task: str, reset: Mapping[str, Any] | None, sets: Mapping[str, Any] | None, *, has_policy: bool = True
) -> dict[str, dict[str, Any]]:
    """The sets `run_sets` samples, with their defaults filled in; unknown sets / keys are errors here,
    before any sampling (and in the preset tests, before any run)."""
    from topovla_ms.config import check_fields

    plan: dict[str, dict[str, Any]] = {"reset": dict(reset or {})}
    for name, over in (sets or {}).items():
        if name not in SET_DEFAULTS:
            raise ValueError(f"sets: unknown Table II set {name!r}; known: {['reset', *SET_DEFAULTS]}")
        plan[name] = {**SET_DEFAULTS[name], **dict(over or {})}
    for name, cfg in plan.items():  # keys and types: SetConfig's fields
        plan[name] = cfg = check_fields(SetConfig, cfg, "reset set" if name == "reset" else f"sets.{name}")
        if name == "near_post" and not task_has_mismatched_starts(task):
            raise ValueError(f"the near_post set needs mismatched starts (Box Pickup); {task!r} has none")
        if cfg.get("mode") == "policy" and not has_policy:
            raise ValueError(f"eval_vlm set {name!r} runs pi_base: give its checkpoint (policy=...)")
    return plan


SET_LABELS = {
    "reset": "reset states",
    "oracle": "oracle rollouts (every subgoal)",
    "rollout": "pi_base closed-loop frames",
    "dr": "domain-randomized",
    "near_post": "near the post (just inside / outside the gate)",
}


def sets_markdown(table: Mapping) -> str:
    """Table II per set and per true class, the split and the VLM's recipe stated."""
    lines = [
        f"**Table II. VLM h^v accuracy (%) per held-out set and true class, 95% Wilson CI** "
        f"(split: {table['split']}; {table['label']})",
        "",
        "| Set | all | " + " | ".join(f"h^v = {c}" for c in _classes(table)) + " |",
        "|---|---|" + "---|" * len(_classes(table)),
    ]
    for name, r in table["sets"].items():
        per = r["hv"]["per_class"]
        lines.append(
            f"| {SET_LABELS.get(name, name)} | {_pct(r['hv'])} | "
            + " | ".join(_pct(per.get(c)) for c in _classes(table))
            + " |"
        )
    return "\n".join(lines) + "\n"


def _classes(table: Mapping) -> list[str]:
    return sorted({c for r in table["sets"].values() for c in r["hv"]["per_class"]}, key=int)


def run_eval_vlm_section(
    section: Mapping[str, Any], vlm_dir: str | Path, out: str | Path, policy: str | Path | None = None
) -> dict:
    """The pipeline's `eval_vlm` stage: `split`, the reset set's sampler settings at the top level (as
    before), `sets` (the held-out sets), `data`, `batch_size`."""
    s = check_eval_vlm_section(section, has_policy=policy is not None)
    task, split = s.pop("task"), str(s.pop("split", "val"))
    data, batch_size = [Path(d) for d in s.pop("data", [])], int(s.pop("batch_size", 32))
    sets = s.pop("sets", None) or {}
    table = run_sets(
        vlm_dir,
        task,
        out,
        split=split,
        reset=s,
        sets=sets,
        data=data,
        batch_size=batch_size,
        policy=policy,
        label=recipe_label(vlm_dir),
        progress=True,
    )
    reset = table["sets"]["reset"]
    return {
        "split": split,
        "hv_accuracy": reset["hv"]["accuracy"],
        "hv_ci95": reset["hv"]["ci95"],
        "frames": reset["frames"],
        "sets": {k: v["hv"]["accuracy"] for k, v in table["sets"].items()},
        "report": str(Path(out) / "table2.md"),
    }


# ------------------------------------------------------------------------------------------ CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    # flags left unset keep the --config file's value, else EvalVLMConfig's default (shown)
    p.add_argument("--config", help="YAML with EvalVLMConfig fields (the pipeline's eval_vlm section)")
    add_set_argument(p, "sets.oracle.configurations=50", what="EvalVLMConfig field")
    p.add_argument("--vlm", required=True, help="VLM checkpoint (or run folder)")
    p.add_argument(
        "--data", nargs="+", default=None, help="dataset folders to evaluate on (e.g. held-out augmentation)"
    )
    p.add_argument("--task", help="also sample --configurations unseen configurations of this task")
    p.add_argument("--configurations", type=int, default=None, help="how many (default: 100, as the paper)")
    p.add_argument(
        "--split",
        choices=("val", "test"),
        default=None,
        help="seed block (topovla_ms.splits): val while tuning, test for reported runs (default: val)",
    )
    p.add_argument(
        "--sets",
        nargs="*",
        default=[],
        choices=sorted(SET_DEFAULTS),
        help="also these held-out Table II sets (--configurations each), beside the reset states",
    )
    p.add_argument("--policy", help="pi_base checkpoint (for the rollout set)")
    p.add_argument("--seed", type=int, default=None, help="first seed of the reset set (default: the split's)")
    p.add_argument("--image-size", type=int, nargs=2, default=None, metavar=("H", "W"), help="default: 224 224")
    p.add_argument(
        "--mismatch-prob",
        type=float,
        default=None,
        help="share of mismatched starts (default: 0.5 where the task has them, else none)",
    )
    p.add_argument("--oracle-steps", type=int, default=None, help="up to this many noised oracle steps (default: 0)")
    p.add_argument("--action-noise", type=float, default=None, help="std of the noise on oracle arm commands (0.1)")
    p.add_argument("--random-steps", type=int, default=None, help="up to this many random steps (default: 0)")
    p.add_argument("--random-scale", type=float, default=None, help="random arm commands are U(-scale, scale) (0.5)")
    p.add_argument(
        "--domain-randomization", action="store_true", default=None, help="randomize the visuals of the configurations"
    )
    p.add_argument("--batch-size", type=int, default=None, help="default: 32")
    p.add_argument("--out", required=True, help="output folder (configurations are cached in OUT/configs/TASK)")


def config_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """`--config` (YAML), then `--set KEY=VALUE`, then the flags that were given, checked against
    `EvalVLMConfig` (keys and types; only the keys given are kept, see `ResetSetConfig`)."""
    from topovla_ms.config import ConfigError, apply_overrides, check_fields, read_yaml

    cfg = read_yaml(args.config) if args.config else {}
    cfg = apply_overrides(cfg, list(args.overrides))
    flags = {
        "task": args.task,
        "configurations": args.configurations,
        "split": args.split,
        "seed": args.seed,
        "image_size": list(args.image_size) if args.image_size else None,
        "mismatch_prob": args.mismatch_prob,
        "oracle_steps": args.oracle_steps,
        "action_noise": args.action_noise,
        "random_steps": args.random_steps,
        "random_scale": args.random_scale,
        "domain_randomization": args.domain_randomization,
        "batch_size": args.batch_size,
        "data": list(args.data) if args.data else None,
    }
    cfg.update({k: v for k, v in flags.items() if v is not None})
    try:
        cfg = check_fields(EvalVLMConfig, cfg)
        if args.sets:  # named on the command line: as many configurations each, at the reset set's image size
            sets = dict(cfg.get("sets") or {})
            for name in args.sets:
                sets.setdefault(
                    name,
                    {"configurations": cfg.get("configurations", 100), "image_size": cfg.get("image_size", (224, 224))},
                )
            cfg["sets"] = sets
        if cfg.get("sets"):
            if cfg.get("task") is None:
                raise ConfigError("sets: the Table II sets need a task (--task)")
            check_eval_vlm_section(cfg, has_policy=args.policy is not None)
    except ValueError as e:
        raise ConfigError(f"{args.config}: {e}" if args.config else str(e)) from None
    return cfg


def task_has_mismatched_starts(task: str) -> bool:
    """Whether the task has mismatched starts (`mismatch_prob`, reset option `mismatch`): its TaskSpec says."""
    from topovla_ms.tasks import task_spec

    return task_spec(task).mismatched_starts


def default_mismatch_prob(task: str) -> float | None:
    """0.5 for tasks with mismatched starts, None for the others."""
    return 0.5 if task_has_mismatched_starts(task) else None


def run(args: argparse.Namespace) -> int:
    from topovla_ms.config import check_exists
    from topovla_ms.learners.checkpoint import resolve_checkpoint

    cfg = config_from_args(args)
    check_exists(cfg.get("data", []), "data", kind="dataset folder")
    resolve_checkpoint(args.vlm)  # a bad checkpoint is an error before minutes of sampling, not after
    from topovla_ms import splits

    dirs = list(cfg.get("data", []))
    task, split = cfg.get("task"), cfg.get("split", "val")
    batch_size = cfg.get("batch_size", 32)
    reset = {k: v for k, v in cfg.items() if k in _RESET_KEYS}
    if task and cfg.get("sets"):
        table = run_sets(
            args.vlm,
            task,
            args.out,
            split=split,
            reset=reset,
            sets=cfg["sets"],
            data=dirs,
            batch_size=batch_size,
            policy=args.policy,
            progress=True,
        )
        print(sets_markdown(table), end="")
        print(f"written to {args.out}/table2.json, table2.md (and one folder per set)")
        return 0
    if task:
        n = reset.pop("configurations", 100)
        if reset.get("mismatch_prob", "absent") == "absent":
            reset["mismatch_prob"] = default_mismatch_prob(task)
        seed = reset.pop("seed", None)
        seed = seed if seed is not None else splits.first_seed("eval_vlm", split)
        splits.check_seeds("eval_vlm", split, seed, n)
        dirs.append(sample_configurations(task, n, seed, out=Path(args.out) / "configs" / task, progress=True, **reset))
    if not dirs:
        raise ValueError("nothing to evaluate: give --data folders and/or --task")
    res = evaluate_vlm(args.vlm, dirs, batch_size=batch_size)
    if task:
        res["split"] = splits.describe("eval_vlm", split, seed, n)
    write_outputs(res, args.out)
    print(markdown_table(res), end="")
    print(f"written to {args.out}/vlm_eval.json, vlm_eval.md, confusion.png")
    return 0
