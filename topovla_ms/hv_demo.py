"""`topovla hv-demo`: h^v for a few bundled example loop pairs, printed as a table.

The examples double as fixtures for tests and benchmarks: each is a pair of closed polylines with its
known linking number, built from closed-form curves so any resolution ``n`` can be requested.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

from topovla_ms.config import add_set_argument

if TYPE_CHECKING:  # torch is imported lazily so `topovla --help` stays fast
    from torch import Tensor


class ExamplePair(NamedTuple):
    a: Tensor  # [N, 3] float64
    b: Tensor  # [M, 3] float64
    expected: int  # Gauss linking number Lk(a, b)
    description: str


def _t(n: int, end: float = 2 * math.pi):
    import torch

    return torch.arange(n, dtype=torch.float64) * (end / n)


def circle(n: int, radius: float = 1.0, centre=(0.0, 0.0, 0.0), plane: str = "xy") -> Tensor:
    """Counter-clockwise circle in ``plane`` (``xy``, ``xz`` or ``yz``) seen from the positive third axis."""
    import torch

    t = _t(n)
    u, v, z = radius * torch.cos(t), radius * torch.sin(t), torch.zeros(n, dtype=torch.float64)
    cols = {"xy": (u, v, z), "xz": (u, z, v), "yz": (z, u, v)}[plane]
    return torch.stack(cols, -1) + torch.as_tensor(centre, dtype=torch.float64)


def torus_curve(n: int, k: int, phase: float = 0.0, big_r: float = 2.0, small_r: float = 0.7) -> Tensor:
    """A (1, k) curve on a torus: once around the z axis while winding ``k`` times around the tube."""
    import torch

    t = _t(n)
    rho = big_r + small_r * torch.cos(k * t + phase)
    return torch.stack([rho * torch.cos(t), rho * torch.sin(t), small_r * torch.sin(k * t + phase)], -1)


def torus_link(n: int, k: int) -> tuple[Tensor, Tensor]:
    """T(2, 2k): two parallel (1, k) torus curves, half a tube-turn apart; with these orientations ``Lk = -k``."""
    return torus_curve(n, k, 0.0), torus_curve(n, k, math.pi)


def whitehead_link(n: int) -> tuple[Tensor, Tensor]:
    """The Whitehead link (5^2_1): a figure-eight curve and a circle through both lobes; ``Lk = 0``.

    Planar diagram: the lemniscate ``(2 cos t, sin 2t)`` and the circle of radius 1.5 cross four times;
    heights ``-0.3 sin 3t`` and ``0.3 sin 2s`` make the 5-crossing diagram alternating, and a reduced
    alternating 2-component diagram with 5 crossings is the Whitehead link. It is linked (not isotopic
    to the unlink) although its linking number is 0.
    """
    import torch

    t = _t(n)
    fig8 = torch.stack([2 * torch.cos(t), torch.sin(2 * t), -0.3 * torch.sin(3 * t)], -1)
    ring = torch.stack([1.5 * torch.cos(t), 1.5 * torch.sin(t), 0.3 * torch.sin(2 * t)], -1)
    return fig8, ring


def example_pairs(n: int = 64) -> dict[str, ExamplePair]:
    """The bundled examples at ``n`` points per loop (``n >= 16`` keeps every curve well resolved)."""
    if n < 16:
        raise ValueError(f"n must be >= 16 to resolve the example curves, got {n}")
    ring = circle(n)
    fig8, wring = whitehead_link(n)
    return {
        "hopf": ExamplePair(ring, circle(n, centre=(1.0, 0.0, 0.0), plane="xz"), -1, "Hopf link"),
        "unlinked": ExamplePair(ring, circle(n, centre=(3.0, 0.0, 0.0), plane="xz"), 0, "two separate circles"),
        "torus_T(2,4)": ExamplePair(*torus_link(n, 2), -2, "torus link T(2,4)"),
        "whitehead": ExamplePair(fig8, wring, 0, "Whitehead link (linked, Lk = 0)"),
        "threaded_twice": ExamplePair(
            circle(n, radius=2.0),
            torus_curve(n, 2, 0.0, big_r=2.0, small_r=0.5),
            -2,
            "loop threaded twice through a ring",
        ),
    }


@dataclass
class HvDemoConfig:
    """`topovla hv-demo`'s settings (`--config` / `--set`; the flags are shorthands on top)."""

    points: int = 64  # points per example loop
    tol: float = 1e-3  # contact tolerance for the valid flag (loop units)

    def __post_init__(self) -> None:
        if self.points < 16:  # at load, naming the key, rather than inside `example_pairs`
            raise ValueError(f"points must be >= 16 to resolve the example curves, got {self.points}")
        if not (math.isfinite(self.tol) and self.tol >= 0):
            raise ValueError(f"tol must be a finite number >= 0, got {self.tol}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=None, help="YAML with HvDemoConfig fields; flags override it")
    add_set_argument(parser, "points=128", what="HvDemoConfig field")
    parser.add_argument("--points", type=int, default=None, help="points per example loop, >= 16 (default: 64)")
    parser.add_argument("--tol", type=float, default=None, help="contact tolerance for the valid flag (default: 1e-3)")


def config_from_args(args: argparse.Namespace) -> HvDemoConfig:
    """`--config` (YAML), then `--set KEY=VALUE`, then the flags that were given (`config.load_config`)."""
    from topovla_ms.config import load_config, to_dict

    cfg = load_config(HvDemoConfig, getattr(args, "config", None), list(getattr(args, "overrides", [])))
    given = {k: v for k, v in {"points": args.points, "tol": args.tol}.items() if v is not None}
    return load_config(HvDemoConfig, {**to_dict(cfg), **given}) if given else cfg


def run(args: argparse.Namespace) -> int:
    import torch

    from topovla_ms.topology import hv_signature

    cfg = config_from_args(args)
    pairs = example_pairs(cfg.points)
    names = list(pairs)
    loops = torch.stack([pairs[k].a for k in names])
    obstacles = torch.stack([pairs[k].b for k in names])
    res = hv_signature(loops, obstacles, tol=cfg.tol)
    rows = [("example", "h^v", "expected", "raw Lk", "|Lk - h^v|", "valid", "min dist")]
    for i, k in enumerate(names):
        value = float(res.value[i])
        rows.append(
            (
                pairs[k].description,
                str(int(res.hv[i])),
                str(pairs[k].expected),
                f"{value:+.9f}",
                f"{abs(value - int(res.hv[i])):.1e}",
                str(bool(res.valid[i])),
                f"{float(res.min_distance[i]):.4f}",
            )
        )
    widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]))]
    for j, r in enumerate(rows):
        print("  ".join(cell.ljust(w) for cell, w in zip(r, widths)))
        if j == 0:
            print("  ".join("-" * w for w in widths))
    wrong = [k for i, k in enumerate(names) if int(res.hv[i]) != pairs[k].expected or not bool(res.valid[i])]
    if wrong:
        print(f"MISMATCH for {wrong}")
        return 1
    print(f"all {len(names)} examples match their known linking numbers ({cfg.points} points per loop)")
    return 0
