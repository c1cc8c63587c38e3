"""Every environment-seed range the project uses, in one place: the validation / test splits and the
training-side blocks, and how a pipeline seed shifts the training-side blocks.

Env seeds (what `env.reset(seed=...)` receives) are grouped into disjoint half-open blocks `[lo, hi)`:

| block | range | who |
|---|---|---|
| `collect` | 0 - 9,999 | D_nominal, episode i = seed + i (pipeline seed k: + 1,000 k) |
| `augment` | 10,000 - 19,999 | Algorithm 1 instances (pipeline seed k: + 1,000 k) |
| `evaluate/val` | 100,000 - 199,999 | closed-loop evaluation while tuning (`topovla evaluate`'s default) |
| `hv_configurations` | 300,000 - 399,999 | simulator-labelled VLM training rows (pipeline seed k: + 10,000 k) |
| `eval_vlm/val` | 500,000 - 599,999 | Table II sets while tuning (`topovla eval-vlm`'s default) |
| `evaluate/pad` | 1,100,000 - 1,299,999, 3,000,000 - 3,199,999 | filler envs of a last batch (results dropped) |
| `evaluate/test` | 2,000,000 - 2,099,999 | closed-loop evaluation of the final reported runs only |
| `eval_vlm/test` | 2,500,000 - 2,599,999 | Table II sets of the final reported runs only |

A VLM block holds one sub-block of `VLM_SET_WIDTH` seeds per Table II set (`VLM_SETS`, in that order), so
the sets never share a start. `check_seeds` is the one guard: a seed range that touches a test block
must be labelled `test`, and `test` must stay inside its block.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

SPLITS = ("val", "test")
MAX_PIPELINE_SEEDS = 10  # pipeline seeds 0..9 keep their training blocks disjoint
COLLECT_BLOCK = (0, 10_000)
AUGMENT_BLOCK = (10_000, 20_000)
HV_CONFIGURATIONS_BLOCK = (300_000, 400_000)
PIPELINE_STRIDE = {"collect": 1_000, "augment": 1_000, "hv_configurations": 10_000}  # per pipeline seed
EVALUATE = {"val": (100_000, 200_000), "test": (2_000_000, 2_100_000)}
EVAL_VLM = {"val": (500_000, 600_000), "test": (2_500_000, 2_600_000)}
PAD_OFFSET = 1_000_000  # evaluate pads a last short batch with seeds last + PAD_OFFSET + j (dropped)
MAX_NUM_ENVS = 100_000
# Table II sets, each in its own sub-block of the split's VLM block (set j starts at lo + j * width)
VLM_SETS = ("reset", "oracle", "rollout", "dr", "near_post")
VLM_SET_WIDTH = 10_000

KINDS = {"evaluate": EVALUATE, "eval_vlm": EVAL_VLM}


def _block(kind: str, split: str) -> tuple[int, int]:
    if kind not in KINDS:
        raise ValueError(f"unknown seed kind {kind!r}; known: {sorted(KINDS)}")
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose from {list(SPLITS)}")
    return KINDS[kind][split]


def first_seed(kind: str, split: str, vlm_set: str = "reset") -> int:
    """Where `kind` (`evaluate` or `eval_vlm`) seeds start for `split`; for eval_vlm, of Table II set `vlm_set`."""
    lo, _ = _block(kind, split)
    if kind == "eval_vlm":
        if vlm_set not in VLM_SETS:
            raise ValueError(f"unknown VLM evaluation set {vlm_set!r}; choose from {list(VLM_SETS)}")
        return lo + VLM_SETS.index(vlm_set) * VLM_SET_WIDTH
    return lo


def check_seeds(kind: str, split: str, seed: int, n: int) -> None:
    """Refuse `n` seeds from `seed` that would mislabel a split: test seeds must lie in the test block, and
    no other split may touch it (the test block is watched only by the final runs)."""
    lo, hi = _block(kind, split)
    t_lo, t_hi = KINDS[kind]["test"]
    last = seed + max(int(n), 1)
    if split == "test" and not (lo <= seed and last <= hi):
        raise ValueError(f"{kind} split 'test' needs seeds in [{lo}, {hi}), got {seed}..{last - 1}")
    if split != "test" and seed < t_hi and last > t_lo:
        raise ValueError(
            f"{kind} seeds {seed}..{last - 1} overlap the test block [{t_lo}, {t_hi}); "
            "label the run split 'test' or use other seeds"
        )


def split_of(kind: str, seed: int, n: int) -> str:
    """The split whose block holds seeds `seed .. seed + n - 1`, or 'custom' (e.g. a unit test's seeds)."""
    for split in SPLITS:
        lo, hi = KINDS[kind][split]
        if lo <= seed and seed + max(int(n), 1) <= hi:
            return split
    return "custom"


# ------------------------------------------------------------------------------------------ pipeline seeds


def check_pipeline_seed(k: Any) -> int:
    if isinstance(k, bool) or not isinstance(k, int) or not 0 <= k < MAX_PIPELINE_SEEDS:
        raise ValueError(f"pipeline seed must be an int in [0, {MAX_PIPELINE_SEEDS}), got {k!r}")
    return k


def shifted(stage: str, base: int, k: int, n: int) -> int:
    """`base` (the stage's own seed, e.g. collect's 0) shifted for pipeline seed `k`; `n` seeds must fit into
    the stage's stride so that pipeline seeds never share an episode."""
    stride = PIPELINE_STRIDE[stage]
    if n > stride:
        raise ValueError(
            f"{stage}: {n} seeds per pipeline seed exceed the block stride {stride} (pipeline seeds would share starts)"
        )
    return int(base) + stride * check_pipeline_seed(k)


def apply_pipeline_seed(stage: str, section: dict, k: int) -> dict:
    """Shift the training-side seeds of a resolved pipeline section for pipeline seed `k` (0: unchanged):
    collect and augment env seeds (+1,000 k), the VLM's simulator-labelled configurations (+10,000 k) and
    every training run's `train.seed` (+k). Evaluation seeds stay: every pipeline seed is evaluated on the
    same seeds. Returns a new section."""
    from topovla_ms.augment import AugmentConfig
    from topovla_ms.collect import CollectConfig

    k = check_pipeline_seed(k)
    s = dict(section)

    def count(v: Any, default: int = 1) -> int:
        # a mistyped count is reported by the stage's own validation, with the key's name, not here
        return v if isinstance(v, int) and not isinstance(v, bool) else default

    if stage in ("collect", "augment") and not isinstance(s.get("seed", 0), int):
        return s  # validation names the bad seed
    if stage == "collect":
        s["seed"] = shifted("collect", s.get("seed", CollectConfig.seed), k, count(s.get("episodes")))
    elif stage == "augment":
        s["seed"] = shifted("augment", s.get("seed", AugmentConfig.seed), k, count(s.get("episodes")))
    elif stage.startswith("train_"):
        if k:
            train = dict(s.get("train") or {})
            train["seed"] = int(train.get("seed", 0)) + k
            s["train"] = train
        hv = s.get("hv_configurations")
        if hv and (k or "seed" in hv):  # pipeline seed 0 leaves an existing section (and its cache key) as it is
            hv = dict(hv)
            hv["seed"] = shifted(
                "hv_configurations", hv.get("seed", HV_CONFIGURATIONS_BLOCK[0]), k, count(hv.get("configurations"), 200)
            )
            s["hv_configurations"] = hv
    return s


def all_ranges() -> list[tuple[str, int, int]]:
    """Every env-seed range in use, as (name, lo, hi): the disjointness test checks these pairwise."""
    out = [(f"evaluate/{s}", *EVALUATE[s]) for s in SPLITS]
    out += [(f"eval_vlm/{s}", *EVAL_VLM[s]) for s in SPLITS]
    out += [
        (f"evaluate/{s}/pad", EVALUATE[s][0] + PAD_OFFSET, EVALUATE[s][1] + PAD_OFFSET + MAX_NUM_ENVS) for s in SPLITS
    ]
    out += [("collect", *COLLECT_BLOCK), ("augment", *AUGMENT_BLOCK), ("hv_configurations", *HV_CONFIGURATIONS_BLOCK)]
    return out


def describe(kind: str, split: str, seed: int, n: int) -> dict:
    """The split record every report carries; seeds outside the split's block (a unit test's) say 'custom'."""
    return {
        "split": split if split_of(kind, seed, n) == split else "custom",
        "seed_kind": kind,
        "first_seed": int(seed),
        "last_seed": int(seed) + int(n) - 1,
        "n": int(n),
    }


def block_of(stage: str) -> tuple[int, int]:
    return {"collect": COLLECT_BLOCK, "augment": AUGMENT_BLOCK, "hv_configurations": HV_CONFIGURATIONS_BLOCK}[stage]


def pipeline_block(stage: str, section: Mapping[str, Any]) -> tuple[int, int]:
    """The seeds a resolved (already shifted) training-side section uses, `[lo, hi)`."""
    if stage == "hv_configurations":
        lo = int(section.get("seed", HV_CONFIGURATIONS_BLOCK[0]))
        return lo, lo + int(section.get("configurations", 200))
    lo = int(section.get("seed", 0))
    return lo, lo + int(section.get("episodes", 1))
