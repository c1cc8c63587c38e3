"""`python -m topovla_ms.data.replay --traj-path ep_000000.h5 [mani_skill replay options]`.

ManiSkill's `mani_skill.trajectory.replay_trajectory` with our tasks registered first (it only knows the
envs `mani_skill.envs` registers; a trajectory file names its env as `TopoBoxPickup-v1`, so the stock
module cannot find it). Works on our two-arm envs (checked with ManiSkill 3.0.1):

- replaying the recorded actions from the seed (the default), bit for bit (`tests/test_collect.py`,
  `tests/test_conformance.py`), with `--save-traj`, `--save-video`, `--allow-failure`;
- `--use-env-states -o rgb --save-traj` (or any other `-o`) to re-render a recorded episode in another
  observation mode.

Does not work: **control-mode conversion** (`-c/--target-control-mode`). ManiSkill's converters handle one
agent only; for our envs, whose control mode is a per-agent dict (`{"panda-0": "pd_ee_delta_pose",
"panda-1": "pd_ee_delta_pose"}`), every `-c` value raises `NotImplementedError: Script currently does not
support converting {...} to ...`, the recorded `pd_ee_delta_pose` included (leave `-c` out to replay in the
recorded mode). With `--use-env-states` it fails earlier on ManiSkill's own `AssertionError` (env states
cannot be combined with a conversion, for any env). To train a joint-space policy, record in that mode
instead (`env_kwargs.control_mode` of `topovla collect`; the oracles act in `pd_ee_delta_pose`, so this
means a new oracle or a per-agent converter, which does not exist yet).
"""

from __future__ import annotations

import multiprocessing as mp

from mani_skill.trajectory.replay_trajectory import main, parse_args

import topovla_ms.tasks  # noqa: F401  (registers TopoBoxPickup-v1, ... in gymnasium)

if __name__ == "__main__":
    mp.set_start_method("spawn")  # as the original: worker processes re-import this module, so envs register
    main(parse_args())
