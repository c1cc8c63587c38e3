"""Videos (and ManiSkill trajectories) of our tasks with ManiSkill's ``RecordEpisode``, info overlay included.

ManiSkill 3.0.1's ``RecordEpisode`` fails on our two-arm envs in two places, both upstream (its own
``TwoRobotPickCube-v1`` fails the same way):

- ``save_trajectory=True`` samples the env's ``Dict`` action space at reset and calls ``.repeat`` on the
  sample (a dict);
- ``info_on_video=True`` turns the ``[1]``-shaped reward into a Python float with ``float(array)``, an
  error from numpy 2.4 on (and its info extraction silently drops every ``[1]``-shaped entry for the
  same reason, so the overlay would show nothing else either).

:class:`TopoRecordEpisode` is ``RecordEpisode`` over a flat action space (``[left(7), right(7)]``, the
same layout the envs accept and our datasets store) that draws the overlay itself::

    env = gym.make("TopoBoxPickup-v1", render_mode="rgb_array")
    env = TopoRecordEpisode(env, "videos", max_steps_per_video=200)   # info_on_video=True by default
    env.reset(seed=0)
    for _ in range(50):
        env.step(env.action_space.sample())
    env.close()                                                       # writes videos/0.mp4

Dict actions are passed through unchanged.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from mani_skill.utils import common
from mani_skill.utils.wrappers import FlattenActionSpaceWrapper, RecordEpisode

__all__ = ["TopoRecordEpisode"]


class _FlatActionsTap(FlattenActionSpaceWrapper):
    """Flat action space for ``RecordEpisode``, and the last step's reward and info for the overlay."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.last_step: tuple | None = None

    def action(self, action):
        if isinstance(action, dict):
            return action
        return super().action(action)

    def step(self, action):
        out = super().step(action)
        self.last_step = (out[1], out[4])
        return out

    def reset(self, **kwargs):
        self.last_step = None
        return super().reset(**kwargs)


class TopoRecordEpisode(RecordEpisode):
    """ManiSkill's ``RecordEpisode`` that works on the topovla tasks; same arguments (see module doc)."""

    def __init__(self, env: gym.Env, output_dir: str, *args, info_on_video: bool = True, **kwargs) -> None:
        self._overlay = bool(info_on_video)
        self._tap = _FlatActionsTap(env)
        super().__init__(self._tap, output_dir, *args, info_on_video=False, **kwargs)

    def capture_image(self, infos=None):
        if infos is None and self._overlay and self._tap.last_step is not None:
            rew, info = self._tap.last_step
            infos = _scalars(dict(common.to_numpy(info), reward=common.to_numpy(rew)), self.num_envs)
        return super().capture_image(infos)


def _scalars(info: dict, n: int, prefix: str = "") -> dict:
    """Per-env scalar entries of an info dict (what ManiSkill's ``extract_scalars_from_info`` does, without
    the ``float(array)`` that numpy 2.4 rejects): a float for one env, a list of ``n`` floats otherwise."""
    out = {}
    for k, v in info.items():
        if isinstance(v, dict):
            out.update(_scalars(v, n, f"{prefix}{k}."))
            continue
        if v is None or isinstance(v, str):
            continue
        a = np.asarray(v)
        if a.size != n or a.dtype.kind not in "biuf":
            continue
        vals = a.astype(np.float64).reshape(-1)
        out[prefix + k] = float(vals[0]) if n == 1 else vals.tolist()
    return out
