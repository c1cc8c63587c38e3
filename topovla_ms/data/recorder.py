"""Record env rollouts into `Episode`s: the oracle's nominal demonstrations and Algorithm 1's new ones.

`EpisodeRecorder` is driven step by step by whoever owns the loop (a scripted oracle here, the
augmentation driver later), so it makes no assumption about how actions are chosen: the caller annotates
the latest observation (active subgoal, waypoints, prompt kind) and passes each action with the step's
outputs. It queries the env for everything else (scene-camera image, robot state, end-effector poses,
env state, and points on the moved objects where the env has `peek_object_points()`, for PEEK's labels)
and renders the camera only for recorded observations.

An episode may start anywhere, not only right after `env.reset` (Algorithm 1 records corrections and
continuations from perturbed states): pass the state's `info` (`env.unwrapped.get_info()`) to `start`
and a `source` tag. Such an episode replays with ManiSkill's `--use-first-env-state` (or
`--use-env-states`), since its seed alone does not reproduce its first state; its `Episode.info` should
name where it came from (e.g. `{"parent": "ep_000012", "start_step": 40}`).

Batched envs are supported: every env's episode ends at its first `terminated | truncated` step and later
steps of that env are ignored, which is how ManiSkill's own `RecordEpisode` cuts GPU-sim rollouts.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch

from topovla_ms.data.format import PROMPT_KINDS, SOURCES, Episode


def _np(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def _batched(x: Any, B: int, name: str, dtype=None) -> np.ndarray:
    """Scalar / [B] / per-env value -> numpy [B, ...]."""
    a = _np(x)
    if dtype is not None:
        a = a.astype(dtype, copy=False)
    if a.ndim == 0:
        a = np.broadcast_to(a, (B,)).copy()
    if a.shape[0] != B:
        raise ValueError(f"{name}: expected a leading batch dimension of {B}, got shape {a.shape}")
    return a


def _tree_np(tree: Mapping) -> dict:
    return {k: (_tree_np(v) if isinstance(v, Mapping) else _np(v)) for k, v in tree.items()}


def _tree_stack(trees: Sequence[Mapping], b: int, n: int) -> dict:
    """list over time of {key: [B, D]} -> {key: [n, D]} for env b."""
    first = trees[0]
    out = {}
    for k, v in first.items():
        if isinstance(v, Mapping):
            out[k] = _tree_stack([t[k] for t in trees[:n]], b, n)
        else:
            out[k] = np.stack([t[k][b] for t in trees[:n]])
    return out


def flatten_action(action: Any) -> torch.Tensor:
    """A flat `[B, A]` action; Dict actions (one entry per agent, insertion order) are concatenated.

    `RecordEpisode` in mani_skill 3.0.1 cannot store Dict actions and `replay_trajectory` wraps Dict
    action spaces in `FlattenActionSpaceWrapper`, which concatenates in the same order.
    """
    if isinstance(action, Mapping):
        parts = [torch.as_tensor(v) for v in action.values()]
        parts = [p[None] if p.ndim == 1 else p for p in parts]
        return torch.cat(parts, dim=-1)
    a = torch.as_tensor(action)
    return a[None] if a.ndim == 1 else a


def _control_mode(mode: Any) -> Any:
    if isinstance(mode, Mapping):
        return {str(k): str(v) for k, v in mode.items()}
    return str(mode)


def env_metadata(env: Any) -> dict:
    """What `replay_trajectory` needs to rebuild `env`: id, kwargs, step limit, control mode."""
    base = env.unwrapped
    spec = getattr(base, "spec", None)
    env_id = spec.id if spec is not None else type(base).__name__
    env_kwargs = dict(getattr(spec, "kwargs", {}) or {}) if spec is not None else {}
    max_steps = None
    try:
        from mani_skill.utils import gym_utils

        max_steps = gym_utils.find_max_episode_steps_value(env)
    except Exception:  # not a gym-wrapped env (fakes in tests)
        max_steps = getattr(spec, "max_episode_steps", None) if spec is not None else None
    return dict(
        env_id=env_id,
        env_kwargs=env_kwargs,
        max_episode_steps=None if max_steps is None else int(max_steps),
        # multi-agent envs report one mode per agent (a dict); stored as JSON like RecordEpisode does
        control_mode=_control_mode(getattr(base, "control_mode", "")),
    )


class EpisodeRecorder:
    """Buffers one batched rollout and splits it into per-env `Episode`s.

    Usage: `start(info, seeds)` after `env.reset`; per step `annotate(...)` (optional) then
    `step(action, info, terminated, truncated)`; finally `annotate(...)` for the last observation and
    `finish()`.
    """

    def __init__(
        self,
        env: Any,
        *,
        task: str,
        source: str = "nominal",
        subgoal_names: Sequence[str] = (),
        record_env_states: bool = True,
        max_waypoints: int = 0,
        render: Callable[[], Any] | None = None,
    ):
        if source not in SOURCES:
            raise ValueError(f"source must be one of {SOURCES}, got {source!r}")
        if max_waypoints < 0:
            raise ValueError("max_waypoints must be >= 0")
        self.env = env
        self.base = env.unwrapped
        self.task = task
        self.source = source
        self.subgoal_names = list(subgoal_names)
        self.record_env_states = record_env_states
        self.max_waypoints = int(max_waypoints)
        self._render = render or self.base.render_scene_rgb
        self._started = False

    @property
    def num_envs(self) -> int:
        return int(getattr(self.base, "num_envs", 1))

    # -- observations -------------------------------------------------------------------------------
    def _observe(self, info: Mapping[str, Any]) -> None:
        B = self.num_envs
        self._rgb.append(_batched(self._render(), B, "render_scene_rgb()", np.uint8))
        self._state.append(_batched(self.base.robot_state(), B, "robot_state()", np.float32))
        self._ee.append(_batched(self.base.ee_poses(), B, "ee_poses()", np.float32))
        if self._has_points:
            self._points.append(_batched(self.base.peek_object_points(), B, "peek_object_points()", np.float32))
        for key in ("hv", "hv_value"):
            if key not in info:
                raise KeyError(f"env info lacks {key!r} (see docs/CONTRACTS.md, Tasks)")
        self._hv.append(_batched(info["hv"], B, "info['hv']", np.int64))
        self._hv_value.append(_batched(info["hv_value"], B, "info['hv_value']", np.float64))
        valid = info.get("hv_valid", True)
        self._hv_valid.append(_batched(valid, B, "info['hv_valid']", np.bool_))
        if self.record_env_states:
            self._states.append(_tree_np(self.base.get_state_dict()))
        # annotations carry over from the previous observation except prompts, which are per step
        prev_sub = self._subgoal[-1] if self._subgoal else np.zeros(B, np.int64)
        self._subgoal.append(prev_sub.copy())
        self._wp.append(np.zeros((B, self.max_waypoints, 2), np.float32))
        self._wp_len.append(np.zeros(B, np.int64))
        self._pk.append(np.zeros(B, np.int64))

    def start(
        self,
        info: Mapping[str, Any],
        *,
        seeds: Sequence[int] | int | None = None,
        reset_kwargs: Mapping[str, Any] | None = None,
        episode_info: Sequence[Mapping] | None = None,
    ) -> None:
        """Begin recording from the observation `env.reset` just produced."""
        B = self.num_envs
        self._rgb, self._state, self._ee, self._points = [], [], [], []
        # PEEK's labels need points on the moved objects; envs without the method record none
        self._has_points = callable(getattr(self.base, "peek_object_points", None))
        self._hv, self._hv_value, self._hv_valid, self._states = [], [], [], []
        self._subgoal, self._wp, self._wp_len, self._pk = [], [], [], []
        self._actions, self._term, self._trunc, self._succ, self._rew = [], [], [], [], []
        self._end = np.full(B, -1, np.int64)  # number of transitions once an env is done
        if seeds is None:
            self._seeds = [None] * B
        else:
            s = np.atleast_1d(np.asarray(seeds, dtype=np.int64))
            if s.shape != (B,):
                raise ValueError(f"need {B} seeds, got {s.shape}")
            self._seeds = [int(v) for v in s]
        self._reset_kwargs = dict(reset_kwargs or {})
        self._episode_info = list(episode_info) if episode_info is not None else [{} for _ in range(B)]
        cam = self.base.scene_camera_params()
        self._K = _batched(cam["intrinsic_cv"], B, "intrinsic_cv", np.float64)
        self._E = _batched(cam["extrinsic_cv"], B, "extrinsic_cv", np.float64)
        self._h_star = int(self.base.h_star)
        self._instruction = str(self.base.instruction)
        self._meta = env_metadata(self.env)
        self._t0 = time.perf_counter()
        self._started = True
        self._observe(info)

    def annotate(
        self,
        *,
        subgoal: Any = None,
        waypoints: Any = None,
        waypoints_len: Any = None,
        prompt_kind: Any = None,
    ) -> None:
        """Label the latest observation: active subgoal, image waypoints `[B, P, 2]` (or a list of
        `[P_i, 2]`), their lengths and the prompt kind (int or "correction"/"continuation")."""
        self._check_started()
        B = self.num_envs
        if subgoal is not None:
            self._subgoal[-1] = _batched(subgoal, B, "subgoal", np.int64)
        if waypoints is not None:
            if isinstance(waypoints, (list, tuple)):
                if len(waypoints) != B:
                    raise ValueError(f"need {B} waypoint sequences, got {len(waypoints)}")
                seqs = [_np(w).reshape(-1, 2).astype(np.float32) for w in waypoints]
                lens = np.array([len(s) for s in seqs], np.int64)
                arr = np.zeros((B, self.max_waypoints, 2), np.float32)
                for b, s in enumerate(seqs):
                    if len(s) > self.max_waypoints:
                        raise ValueError(f"env {b}: {len(s)} waypoints > max_waypoints={self.max_waypoints}")
                    arr[b, : len(s)] = s
            else:
                arr = _batched(waypoints, B, "waypoints", np.float32)
                if arr.ndim != 3 or arr.shape[2] != 2 or arr.shape[1] > self.max_waypoints:
                    raise ValueError(f"waypoints must be [B, P<={self.max_waypoints}, 2], got {arr.shape}")
                lens = np.full(B, arr.shape[1], np.int64)
                arr = np.concatenate([arr, np.zeros((B, self.max_waypoints - arr.shape[1], 2), np.float32)], 1)
            if waypoints_len is not None:
                lens = _batched(waypoints_len, B, "waypoints_len", np.int64)
            if not np.isfinite(arr).all():
                raise ValueError("waypoints contain NaN or inf")
            self._wp[-1], self._wp_len[-1] = arr, lens
        if prompt_kind is not None:
            if isinstance(prompt_kind, str):
                if prompt_kind not in PROMPT_KINDS:
                    raise ValueError(f"prompt_kind must be one of {list(PROMPT_KINDS)}, got {prompt_kind!r}")
                prompt_kind = PROMPT_KINDS[prompt_kind]
            self._pk[-1] = _batched(prompt_kind, B, "prompt_kind", np.int64)

    def step(
        self, action: Any, info: Mapping[str, Any], terminated: Any, truncated: Any, reward: Any = None
    ) -> np.ndarray:
        """Record the action taken from the latest observation and the observation it led to.

        Returns the per-env `done` mask (bool [B]) after this step; envs already done are not extended.
        """
        self._check_started()
        B = self.num_envs
        self._actions.append(_batched(flatten_action(action).float(), B, "action", np.float32))
        term = _batched(terminated, B, "terminated", np.bool_)
        trunc = _batched(truncated, B, "truncated", np.bool_)
        self._term.append(term)
        self._trunc.append(trunc)
        self._succ.append(_batched(info.get("success", False), B, "info['success']", np.bool_))
        self._rew.append(None if reward is None else _batched(reward, B, "reward", np.float32))
        self._observe(info)
        t = len(self._actions)
        newly = (self._end < 0) & (term | trunc)
        self._end[newly] = t
        return self._end >= 0

    @property
    def steps(self) -> int:
        return len(self._actions) if self._started else 0

    def _check_started(self) -> None:
        if not self._started:
            raise RuntimeError("call EpisodeRecorder.start(info) after env.reset first")

    def finish(self) -> list[Episode]:
        """One `Episode` per env, cut at its first done step.

        An env that never reported `terminated | truncated` ends at the last recorded step with
        `truncated[-1] = True`, so every stored trajectory is a complete episode in ManiSkill's sense.
        """
        self._check_started()
        T_all = len(self._actions)
        if T_all == 0:
            raise ValueError("no steps recorded")
        seconds = time.perf_counter() - self._t0
        episodes = []
        for b in range(self.num_envs):
            T = int(self._end[b]) if self._end[b] > 0 else T_all
            sl = lambda xs, n: np.stack([x[b] for x in xs[:n]])
            rewards = None if any(r is None for r in self._rew[:T]) else sl(self._rew, T)
            reset_kwargs = dict(self._reset_kwargs)
            if self._seeds[b] is not None:
                reset_kwargs["seed"] = self._seeds[b]
            truncated = sl(self._trunc, T)
            if self._end[b] <= 0:  # cut by the caller (step limit, oracle gave up): ended, but not by the env
                truncated[-1] = True
            info = dict(self._episode_info[b]) if b < len(self._episode_info) else {}
            info.setdefault("record_seconds", round(seconds, 3))
            episodes.append(
                Episode(
                    actions=sl(self._actions, T),
                    terminated=sl(self._term, T),
                    truncated=truncated,
                    success=sl(self._succ, T),
                    rewards=rewards,
                    rgb=sl(self._rgb, T + 1),
                    state=sl(self._state, T + 1),
                    hv=sl(self._hv, T + 1),
                    hv_value=sl(self._hv_value, T + 1),
                    hv_valid=sl(self._hv_valid, T + 1),
                    ee_pose=sl(self._ee, T + 1),
                    subgoal=sl(self._subgoal, T + 1),
                    waypoints=sl(self._wp, T + 1),
                    waypoints_len=sl(self._wp_len, T + 1),
                    prompt_kind=sl(self._pk, T + 1),
                    env_states=_tree_stack(self._states, b, T + 1) if self.record_env_states else None,
                    object_points=sl(self._points, T + 1) if self._has_points else None,
                    camera_intrinsic=self._K[b],
                    camera_extrinsic=self._E[b],
                    task=self.task,
                    instruction=self._instruction,
                    h_star=self._h_star,
                    source=self.source,
                    seed=self._seeds[b],
                    reset_kwargs=reset_kwargs,
                    subgoal_names=self.subgoal_names,
                    info=info,
                    **self._meta,
                )
            )
        self._started = False
        return episodes


def record_oracle_episode(
    env: Any,
    oracle: Any,
    *,
    seed: int,
    task: str,
    max_steps: int | None = None,
    record_env_states: bool = True,
    reset_options: Mapping[str, Any] | None = None,
) -> Episode:
    """Reset `env` (num_envs = 1) with `seed`, run the scripted `oracle` to the end, return the Episode.

    The episode ends when the env reports termination or truncation, when the oracle says it is done,
    or after `max_steps` (default: the env's step limit). Success is the env's `info["success"]` at the
    last step, as `evaluate()` computes it.
    """
    if int(getattr(env.unwrapped, "num_envs", 1)) != 1:
        raise ValueError("record_oracle_episode drives a single env; use EpisodeRecorder for batches")
    reset_kwargs: dict[str, Any] = {"seed": int(seed)}
    if reset_options:
        reset_kwargs["options"] = dict(reset_options)
    _, info = env.reset(**reset_kwargs)
    oracle.reset(env)
    rec = EpisodeRecorder(
        env,
        task=task,
        source="nominal",
        subgoal_names=list(getattr(oracle, "subgoal_names", [])),
        record_env_states=record_env_states,
    )
    rec.start(info, seeds=[seed], reset_kwargs={k: v for k, v in reset_kwargs.items() if k != "seed"})
    limit = max_steps if max_steps is not None else (env_metadata(env)["max_episode_steps"] or 10_000)
    for _ in range(int(limit)):
        action = oracle.act(env)
        rec.annotate(subgoal=oracle.subgoal_index)
        _, reward, terminated, truncated, info = env.step(action)
        done = rec.step(action, info, terminated, truncated, reward=reward)
        if done.all() or bool(torch.as_tensor(oracle.done).all()):
            break
    rec.annotate(subgoal=oracle.subgoal_index)
    return rec.finish()[0]
