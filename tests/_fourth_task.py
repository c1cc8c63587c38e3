"""A minimal fourth task for tests/test_task_specs.py: what adding a task takes, in one (test-only) file.

Its env file part: Box Pickup's scene driven with the *left* arm as Algorithm 1's active arm (a one-arm
variant), registered under its own env id and task name. Its oracle file part: the oracle (Box Pickup's
script, registered for the new name) and the ``SPEC``. The third piece is one registry line, which the
test adds to ``topovla_ms.tasks._REGISTRY``; no stage module is touched.
"""

from __future__ import annotations

from mani_skill.utils.registration import register_env

from topovla_ms.planning import box_pickup_oracle as box
from topovla_ms.planning.oracle import register_oracle
from topovla_ms.tasks.box_pickup import TopoBoxPickupEnv
from topovla_ms.tasks.spec import TaskSpec

NAME, ENV_ID = "box_pickup_left", "TopoBoxPickupLeft-v1"


# ------------------------------------------------------------------ tasks/box_pickup_left.py
@register_env(ENV_ID, max_episode_steps=300)
class TopoBoxPickupLeftEnv(TopoBoxPickupEnv):
    """Box Pickup, with the left arm the one Algorithm 1 perturbs, corrects and prompts."""

    task_name = NAME


# ------------------------------------------------------------------ planning/box_pickup_left_oracle.py
@register_oracle(NAME)
class BoxPickupLeftOracle(box.BoxPickupOracle):
    pass


SPEC = TaskSpec(
    name=NAME,
    env_id=ENV_ID,
    oracle=BoxPickupLeftOracle,
    planning_world=box.planning_world,
    correction_candidates=box.correction_candidates,
    active_arm=0,
    perturb_std=0.02,
    touch_ok=(),
    mismatched_starts=True,
)
