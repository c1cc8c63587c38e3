"""Synthetic episodes with every field filled, for format tests and data benchmarks without a simulator.

Values are deterministic in `seed` and chosen so that a round trip can be checked exactly: images carry
the step index in a corner pixel, actions encode `(t, dim)`, and prompted steps have waypoint sequences of
varying length.
"""

from __future__ import annotations

import numpy as np

from topovla_ms.data.format import PROMPT_CONTINUATION, PROMPT_CORRECTION, Episode


def synthetic_episode(
    T: int = 20,
    *,
    seed: int = 0,
    image_size: tuple[int, int] = (48, 64),
    state_dim: int = 32,
    action_dim: int = 14,
    max_waypoints: int = 8,
    source: str = "nominal",
    task: str = "box_pickup",
    instruction: str = "pick up the box by its handles",
    h_star: int = 1,
    success: bool = True,
    with_env_states: bool = True,
    object_points: int = 0,
) -> Episode:
    """An `Episode` of `T` steps; non-nominal sources get waypoint prompts on their first half.

    ``object_points = K > 0`` adds a PEEK-labellable scene in front of the synthetic camera: the left TCP
    reaches a cluster of ``K`` object points, closes its gripper at step ``T // 2`` (action dim 6 < 0) and
    carries the points away; the right TCP drifts slowly with its gripper open. Default episodes (K = 0)
    have no object points and random TCP poses.
    """
    rng = np.random.default_rng(seed)
    H, W = image_size
    n = T + 1
    # smooth images (a gradient and a moving square) so lossy video exports can be compared to them
    yy, xx = np.mgrid[0:H, 0:W]
    base = np.stack([xx * 255 // max(W - 1, 1), yy * 255 // max(H - 1, 1), np.full_like(xx, 96)], -1)
    rgb = np.repeat(base[None].astype(np.uint8), n, 0)
    side = max(2, min(H, W) // 4)
    for t in range(n):
        y0 = (t * 3 + seed * 5) % max(1, H - side)
        x0 = (t * 5 + seed * 7) % max(1, W - side)
        rgb[t, y0 : y0 + side, x0 : x0 + side] = (230, 40 + (t * 11) % 200, 30)
    rgb[:, 0, 0, 0] = np.arange(n) % 256  # the step index, for exact round-trip checks
    actions = (np.arange(T)[:, None] * 100 + np.arange(action_dim)[None, :]).astype(np.float32) / 1000.0
    actions = np.clip(actions, -1, 1)
    succ = np.zeros(T, bool)
    if success:
        succ[-1] = True
    wp = np.zeros((n, max_waypoints, 2), np.float32)
    wl = np.zeros(n, np.int64)
    pk = np.zeros(n, np.int64)
    if source != "nominal" and max_waypoints > 0:
        kind = PROMPT_CORRECTION if source == "correction" else PROMPT_CONTINUATION
        for t in range(n // 2):
            L = 2 + (t % max(1, max_waypoints - 1))
            L = min(L, max_waypoints)
            wp[t, :L] = rng.uniform(0.05, 0.95, size=(L, 2))
            wl[t] = L
            pk[t] = kind
    env_states = None
    if with_env_states:
        env_states = {
            "actors": {"box": rng.normal(size=(n, 13)).astype(np.float32)},
            "articulations": {
                "panda-0": rng.normal(size=(n, 31)).astype(np.float32),
                "panda-1": rng.normal(size=(n, 31)).astype(np.float32),
            },
        }
    ee_pose = rng.normal(size=(n, 2, 7)).astype(np.float32)
    points = None
    if object_points > 0:
        ee_pose, points, grip = _peek_scene(T, object_points, seed)
        actions[:, 6], actions[:, 13] = grip[:T, 0], grip[:T, 1]
    K = np.array([[200.0, 0, W / 2], [0, 200.0, H / 2], [0, 0, 1]])
    E = np.concatenate([np.eye(3), np.array([[0.1], [0.0], [1.0]])], 1)
    return Episode(
        actions=actions,
        terminated=succ.copy(),
        truncated=np.zeros(T, bool),
        success=succ,
        rewards=rng.normal(size=T).astype(np.float32),
        rgb=rgb,
        state=rng.normal(size=(n, state_dim)).astype(np.float32),
        hv=rng.integers(-1, 2, size=n),
        hv_value=rng.normal(size=n),
        hv_valid=rng.random(n) > 0.1,
        ee_pose=ee_pose,
        object_points=points,
        subgoal=np.minimum(np.arange(n) // max(1, T // 4), 3),
        waypoints=wp,
        waypoints_len=wl,
        prompt_kind=pk,
        env_states=env_states,
        camera_intrinsic=K,
        camera_extrinsic=E,
        task=task,
        instruction=instruction,
        h_star=h_star,
        source=source,
        env_id="TopoBoxPickup-v1",
        env_kwargs={"obs_mode": "state", "control_mode": "pd_ee_delta_pose", "num_envs": 1},
        max_episode_steps=max(T, 1),
        seed=seed,
        subgoal_names=["pre_grasp", "grasp", "through", "lift"],
        info={"synthetic": True},
    )


def _peek_scene(T: int, k: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TCP poses ``[T+1, 2, 7]``, object points ``[T+1, k, 3]`` and gripper commands ``[T+1, 2]`` (+1 open,
    -1 closed) for `synthetic_episode`; every point projects inside the synthetic camera's image."""
    n = T + 1
    grasp = max(1, T // 2)
    s = np.clip(np.arange(n) / grasp, 0, 1)[:, None]  # approach progress
    u = np.clip((np.arange(n) - grasp) / max(1, T - grasp), 0, 1)[:, None]  # carry progress
    obj0 = np.array([-0.08, 0.02 * (seed % 3 - 1), 0.0])
    left = np.array([-0.22, -0.09, 0.0]) * (1 - s) + obj0 * s + u * np.array([0.08, 0.07, 0.0])
    right = np.array([0.0, 0.08, 0.0]) + np.arange(n)[:, None] / max(1, T) * np.array([-0.04, 0.0, 0.0])
    ee = np.zeros((n, 2, 7), np.float32)
    ee[:, 0, :3], ee[:, 1, :3] = left, right
    ee[:, :, 3] = 1.0  # identity quaternions
    ang = np.linspace(0, 2 * np.pi, k, endpoint=False)
    cloud = np.stack([0.02 * np.cos(ang), 0.02 * np.sin(ang), np.zeros(k)], -1)
    points = (obj0 + cloud)[None] + (left - obj0)[:, None] * (np.arange(n) >= grasp)[:, None, None]
    grip = np.ones((n, 2), np.float32)
    grip[grasp:, 0] = -1.0
    return ee, points.astype(np.float32), grip


class FakeTaskEnv:
    """A simulator-free stand-in for a topovla task env (num_envs = 1) with the docs/CONTRACTS.md API.

    Dynamics are a deterministic function of the reset seed and the actions: the "state" integrates the
    actions, h^v flips from -1 to h_star halfway, and the episode succeeds after `length` steps unless
    `seed % fail_every == fail_every - 1`, in which case it runs until truncation. Used to test the
    recorder, collection and resume logic quickly.
    """

    class _Spec:
        id = "FakeTopoTask-v0"
        max_episode_steps = 40
        kwargs: dict = {}

    def __init__(
        self, image_size: tuple[int, int] = (24, 32), length: int = 12, fail_every: int = 3, max_episode_steps: int = 40
    ):
        self.unwrapped = self
        self.num_envs = 1
        self.spec = self._Spec()
        self.spec.max_episode_steps = max_episode_steps
        self.spec.kwargs = {"image_size": list(image_size), "length": length, "fail_every": fail_every}
        self.image_size = tuple(image_size)
        self.length, self.fail_every, self.max_episode_steps = length, fail_every, max_episode_steps
        self.control_mode = "pd_ee_delta_pose"
        self.h_star, self.instruction = 1, "fake task: move both arms"
        self.closed = False

    def reset(self, seed: int | None = None, options: dict | None = None):
        import torch

        self._rng = np.random.default_rng(seed)
        self._seed = int(seed or 0)
        self._t = 0
        self._q = torch.from_numpy(self._rng.normal(size=(1, 32)).astype(np.float32))
        self._bg = self._rng.integers(0, 256, size=(1, *self.image_size, 3), dtype=np.uint8)
        return {}, self._info()

    def _info(self) -> dict:
        import torch

        fails = self._seed % self.fail_every == self.fail_every - 1
        success = (not fails) and self._t >= self.length
        hv = 1 if self._t >= self.length // 2 else -1
        return {
            "success": torch.tensor([success]),
            "hv": torch.tensor([hv]),
            "hv_value": torch.tensor([hv * 0.97]),
            "hv_valid": torch.tensor([True]),
            "hv_correct": torch.tensor([hv == self.h_star]),
        }

    def step(self, action):
        import torch

        a = torch.as_tensor(action, dtype=torch.float32).reshape(1, -1)
        if a.shape[1] != 14 or not torch.isfinite(a).all():
            raise ValueError(f"bad action {tuple(a.shape)}")
        self._q[:, :14] += 0.01 * a
        self._t += 1
        info = self._info()
        terminated = info["success"].clone()
        truncated = torch.tensor([self._t >= self.max_episode_steps]) & ~terminated
        return {}, info["success"].float(), terminated, truncated, info

    def render_scene_rgb(self):
        import torch

        img = self._bg.copy()
        img[:, 0, 0, 0] = self._t % 256
        return torch.from_numpy(img)

    def robot_state(self):
        return self._q.clone()

    def ee_poses(self):
        return self._q[:, 18:32].reshape(1, 2, 7).clone()

    def get_state_dict(self) -> dict:
        import torch

        return {"articulations": {"robot": self._q.clone()}, "actors": {"obj": torch.full((1, 13), float(self._t))}}

    def scene_camera_params(self) -> dict:
        import torch

        H, W = self.image_size
        K = torch.tensor([[[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]]])
        E = torch.cat([torch.eye(3), torch.tensor([[0.0], [0.0], [1.0]])], 1)[None]
        return {"intrinsic_cv": K, "extrinsic_cv": E}

    def close(self) -> None:
        self.closed = True


class FakeOracle:
    """Deterministic scripted 'expert' for `FakeTaskEnv`: actions depend on the step and the state."""

    subgoal_names = ["approach", "pull", "finish"]

    def reset(self, env) -> None:
        import torch

        self._t = 0
        self.subgoal_index = torch.zeros(1, dtype=torch.long)
        self.done = torch.zeros(1, dtype=torch.bool)

    def act(self, env):
        import torch

        q = env.unwrapped.robot_state()
        a = torch.tanh(q[:, :14] + 0.1 * self._t)
        self._t += 1
        self.subgoal_index = torch.tensor([min(self._t // 5, 2)])
        return a
