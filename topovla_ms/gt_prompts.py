"""Ground-truth prompts for the `ours-gt` upper bound: the simulator's h^v and planner/oracle waypoints.

`ours-gt` replaces the VLM of `ours` by privileged information, so its gap to `ours` measures what VLM
errors cost. The prompts follow the rules the training data was made with (Algorithm 1, `augment.py`):

- h^v != h*: a **correction** path, the active arm's TCP path of a plan found by Algorithm 1's own
  `correct_signature` (candidate targets, JT-RRT, each plan executed from the current state and kept only
  if it ends in h* without contact; the env is restored afterwards). The path is planned once and cached
  until h^v changes or the TCP reaches its end; the prompt is its remaining part, starting at the current
  TCP, as `record_segment` draws it. If no plan is found, a **continuation** arrow toward the oracle's next
  subgoal from this state stands in (retried after `retry_after` policy updates).
- h^v == h* after a correction in this episode: a **continuation** arrow from the active TCP to the next
  subgoal of a scripted oracle reset at the state where h* was regained (as `continue_task` picks it),
  until the oracle counts that subgoal as reached or `continuation_steps` env steps have passed since h*
  was regained, whichever comes first. The budget is ContinueTask's (`AugmentConfig.continue_steps`):
  no D_cont frame lies further from its x+ than that, so an arrow shown for longer is a prompt the VLA
  never saw. (Without it a policy that stops a few mm short of the oracle's tolerance saw the arrow up
  to the end of the episode, through the grasp and the lift that nominal, unprompted data teach.)
- otherwise no prompt (nominal).

Where `hv_valid` is False (the loop passes through the obstacle's tolerance band) the last well-defined
h^v is used, so a momentary ill-defined label neither drops a plan nor triggers a new one.

Planning runs in the CPU simulator for one env, so the prompter needs `num_envs == 1` on `physx_cpu`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

from topovla_ms.prompts import (
    Camera,
    PromptKind,
    WaypointConfig,
    continuation_waypoints,
    correction_waypoints,
    empty_waypoints,
)

__all__ = ["GTPromptConfig", "GroundTruthPrompter"]


@dataclass
class GTPromptConfig:
    """How `GroundTruthPrompter` plans corrections (defaults: Algorithm 1's, `AugmentConfig`)."""

    num_candidates: int = 6  # CorrectSignature candidate targets per plan
    rrt: dict[str, Any] = field(default_factory=dict)  # JTRRTConfig overrides, e.g. {"time_limit_s": 1.0}
    retry_after: int = 3  # policy updates before a failed plan is tried again (planning costs seconds)
    active_arm: int | None = None  # None: the task's (TaskSpec.active_arm)
    correction_rotation: str = "planned"  # AugmentConfig.correction_rotation: match the data's
    # env steps a continuation arrow is shown at most after h* is regained; None: ContinueTask's budget
    # (AugmentConfig.continue_steps), the longest continuation in the training data
    continuation_steps: int | None = None

    def __post_init__(self) -> None:
        if self.num_candidates < 1:
            raise ValueError(f"num_candidates must be >= 1, got {self.num_candidates}")
        if self.continuation_steps is not None and self.continuation_steps < 0:
            raise ValueError(f"continuation_steps must be >= 0 or None, got {self.continuation_steps}")
        if self.retry_after < 0:
            raise ValueError(f"retry_after must be >= 0, got {self.retry_after}")
        if self.active_arm not in (None, 0, 1):
            raise ValueError(f"active_arm must be 0, 1 or None, got {self.active_arm}")


class GroundTruthPrompter:
    """Privileged prompts for one env: `prompter(env, info) -> (waypoints [P, 2] list, kinds long [1])`.

    Call `reset(env, seed)` after every `env.reset` (the seed makes the planner's candidates reproducible).
    Counters `plans`, `plan_failures` and `kinds_shown` say what happened in the current episode.
    """

    def __init__(self, env: Any, config: GTPromptConfig | None = None, waypoint_config: WaypointConfig | None = None):
        from topovla_ms.augment import AugmentConfig
        from topovla_ms.tasks import task_name_of, task_spec

        u = env.unwrapped
        if u.num_envs != 1:
            raise ValueError(
                f"GroundTruthPrompter plans for one env at a time; got num_envs={u.num_envs} "
                "(evaluate ours-gt with num_envs=1 and workers for parallelism)"
            )
        if str(u.device) != "cpu":
            raise ValueError(f"GroundTruthPrompter needs the CPU simulator (contact checks), got device {u.device}")
        self.task = task_name_of(env)
        self.config = config or GTPromptConfig()
        self.arm = self.config.active_arm if self.config.active_arm is not None else task_spec(self.task).active_arm
        self.augment_config = AugmentConfig(
            task=self.task,
            num_candidates=self.config.num_candidates,
            rrt=dict(self.config.rrt),
            active_arm=self.arm,
            correction_rotation=self.config.correction_rotation,
            progress=False,
        )
        self.continuation_steps = (
            self.config.continuation_steps
            if self.config.continuation_steps is not None
            else self.augment_config.continue_steps
        )
        self.waypoint_config = waypoint_config or WaypointConfig()
        self.h_star = int(u.h_star)
        self.image_size = (int(u.camera_height), int(u.camera_width))
        self._gen = torch.Generator()
        self.reset(env, 0)

    # ------------------------------------------------------------------------------------------ episode
    def reset(self, env: Any, seed: int) -> None:
        self._gen.manual_seed(int(seed))
        self._path: torch.Tensor | None = None  # [T, 3] world TCP path of the cached correction plan
        self._path_hv: int | None = None
        self._progress = 0  # index of the path point nearest to the TCP so far
        self._failed_hv: int | None = None
        self._since_failure = 0
        self._last_hv: int | None = None  # last well-defined (hv_valid) h^v
        self._corrected = False  # h^v was != h* at some policy update of this episode
        # (oracle reset where h* was regained, its subgoal, env step then)
        self._cont: tuple[Any, torch.Tensor, int] | None = None
        self.plans = 0
        self.plan_failures = 0
        self.kinds_shown: list[int] = []

    # ------------------------------------------------------------------------------------------ prompts
    def __call__(self, env: Any, info: dict) -> tuple[list[torch.Tensor], torch.Tensor]:
        u = env.unwrapped
        hv = int(torch.as_tensor(info["hv"]).reshape(-1)[0])
        valid = bool(torch.as_tensor(info.get("hv_valid", True)).reshape(-1)[0])
        if valid or self._last_hv is None:
            self._last_hv = hv
        else:  # ill-defined (the loop touches the obstacle): keep the last well-defined h^v, no replanning
            hv = self._last_hv
        cam = Camera.from_params({k: v[0].cpu() for k, v in u.scene_camera_params().items()}, self.image_size)
        tcp = u.ee_poses()[0, self.arm, :3].cpu().double()
        if hv != self.h_star:
            self._corrected, self._cont = True, None
            wp, kind = self._correction(env, hv, tcp, cam)
        else:
            self._path = None
            wp, kind = self._continuation(env, tcp, cam) if self._corrected else (empty_waypoints(), PromptKind.NONE)
        if wp.shape[0] == 0:
            kind = PromptKind.NONE
        self.kinds_shown.append(int(kind))
        return [wp], torch.tensor([int(kind)], dtype=torch.long)

    def _correction(self, env: Any, hv: int, tcp: torch.Tensor, cam: Camera) -> tuple[torch.Tensor, PromptKind]:
        if self._path is not None and self._path_hv == hv:
            path = self._path
            d = (path[self._progress :] - tcp).norm(dim=-1)
            self._progress += int(d.argmin())  # progress along the path never goes back
            if self._progress < path.shape[0] - 1:
                remaining = torch.cat([tcp[None], path[self._progress + 1 :]])
                return correction_waypoints(remaining, cam, self.waypoint_config), PromptKind.CORRECTION
        # no plan, h^v changed, or the path is used up with h^v still wrong: plan (unless it just failed)
        self._path = None
        if self._failed_hv == hv and self._since_failure < self.config.retry_after:
            self._since_failure += 1
            return self._oracle_arrow(env, tcp, cam), PromptKind.CONTINUATION
        path = self._plan(env)
        if path is None:
            self._failed_hv, self._since_failure = hv, 0
            return self._oracle_arrow(env, tcp, cam), PromptKind.CONTINUATION
        self._failed_hv = None
        self._path, self._path_hv, self._progress = path, hv, 0
        remaining = torch.cat([tcp[None], path[1:]])
        return correction_waypoints(remaining, cam, self.waypoint_config), PromptKind.CORRECTION

    def _plan(self, env: Any) -> torch.Tensor | None:
        """Algorithm 1's CorrectSignature from the current state; the env is back in this state afterwards."""
        from topovla_ms.augment import correct_signature, snapshot

        self.plans += 1
        seg = correct_signature(env, self.augment_config, snapshot(env), self.h_star, self._gen)
        if seg is None or seg.tcp_path.shape[0] < 2:
            self.plan_failures += 1
            return None
        return seg.tcp_path.detach().cpu().double()

    def _continuation(self, env: Any, tcp: torch.Tensor, cam: Camera) -> tuple[torch.Tensor, PromptKind]:
        from topovla_ms.planning.oracle import make_oracle

        step = int(torch.as_tensor(env.unwrapped.elapsed_steps).reshape(-1)[0])
        if self._cont is None:  # h* just regained: the next subgoal is the one an oracle starts from here
            tracker = make_oracle(env)
            tracker.reset(env)
            self._cont = (tracker, tracker.subgoal_index.clamp(max=len(tracker.subgoal_names) - 1), step)
        tracker, idx, since = self._cont
        targets = tracker.next_subgoal_targets(env)
        if step - since >= self.continuation_steps or bool(tracker.reached(env, idx, targets).all()):
            self._corrected, self._cont = False, None  # subgoal reached or budget spent: nominal from here on
            return empty_waypoints(), PromptKind.NONE
        goal = targets[0, self.arm, :3].cpu().double()
        return continuation_waypoints(tcp, goal, cam, self.waypoint_config), PromptKind.CONTINUATION

    def _oracle_arrow(self, env: Any, tcp: torch.Tensor, cam: Camera) -> torch.Tensor:
        """Planning failed: point toward the subgoal a scripted oracle would pursue from this state."""
        from topovla_ms.planning.oracle import make_oracle

        tracker = make_oracle(env)
        tracker.reset(env)
        goal = tracker.next_subgoal_targets(env)[0, self.arm, :3].cpu().double()
        return continuation_waypoints(tcp, goal, cam, self.waypoint_config)
