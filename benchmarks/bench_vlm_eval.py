"""Table II at quickstart scale: train the native VLM's h^v call on sampled Box Pickup configurations and
measure its accuracy on 100 *unseen* ones (held-out seeds), plus the sampler's and evaluator's rates.

    .venv/bin/python benchmarks/bench_vlm_eval.py [--train-configs 200] [--test-configs 100] [--steps 300]

Training configurations use seeds from 2,000,000, the held-out ones from `vlm_eval.HELDOUT_SEED`
(1,000,000): disjoint. The VLM trains on frames without waypoint labels here (each an empty-prompt
example), so only its h^v call is meaningful; the figures go into BENCHMARKS.md, section "VLM evaluation".
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import yaml

from topovla_ms.vlm_eval import (
    HELDOUT_SEED,
    default_mismatch_prob,
    evaluate_vlm,
    markdown_table,
    sample_configurations,
)

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="box_pickup")
    p.add_argument("--train-configs", type=int, default=200)
    p.add_argument("--test-configs", type=int, default=100)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--oracle-steps", type=int, default=10)
    p.add_argument("--test-oracle-steps", type=int, default=None, help="held-out drive steps (default: --oracle-steps)")
    p.add_argument("--test-domain-randomization", action="store_true", help="held-out configurations with DR visuals")
    p.add_argument("--out", default="runs/bench_vlm_eval")
    a = p.parse_args()
    out = Path(a.out)
    common = {
        "image_size": a.image_size,
        "oracle_steps": a.oracle_steps,
        "mismatch_prob": default_mismatch_prob(a.task),
    }
    timings = {}
    t = time.perf_counter()
    train_dir = sample_configurations(
        a.task, a.train_configs, 2 * HELDOUT_SEED, out=out / "train_configs", progress=True, **common
    )
    timings["sample_train_s"] = time.perf_counter() - t
    t = time.perf_counter()
    test_steps = a.oracle_steps if a.test_oracle_steps is None else a.test_oracle_steps
    tag = f"test_configs_o{test_steps}" + ("_dr" if a.test_domain_randomization else "")
    test_dir = sample_configurations(
        a.task,
        a.test_configs,
        HELDOUT_SEED,
        out=out / tag,
        progress=True,
        **{**common, "oracle_steps": test_steps},
        domain_randomization=a.test_domain_randomization,
    )
    timings["sample_test_s"] = time.perf_counter() - t

    from topovla_ms.train_vlm import train_vlm

    run = yaml.safe_load((ROOT / "configs" / "vlm" / "quickstart.yaml").read_text())
    run["train"].update(output_dir=str(out / "vlm"), steps=a.steps, progress=False, eval_every=0, plot=False)
    run["data"].update(dirs=[str(train_dir)], success_only=False)
    t = time.perf_counter()
    train_vlm(run, resume=True)
    timings["train_s"] = time.perf_counter() - t
    t = time.perf_counter()
    res = evaluate_vlm(out / "vlm", [test_dir], out=out / ("eval_" + tag), label=f"native VLM ({a.steps} steps)")
    timings["eval_s"] = time.perf_counter() - t
    timings["eval_frames_per_s"] = res["frames"] / timings["eval_s"]
    print(markdown_table(res))
    print(json.dumps({k: round(v, 2) for k, v in timings.items()}, indent=2))
    (out / f"timings_{tag}.json").write_text(json.dumps(timings, indent=2))


if __name__ == "__main__":
    main()
