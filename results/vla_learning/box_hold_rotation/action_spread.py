"""How far Algorithm 1's correction frames sit from the nominal data: the right arm's rotation actions
in units of D_nominal's per-dimension std, for each augment folder given.

    python action_spread.py D_NOMINAL AUG [AUG ...]
"""

import sys
from pathlib import Path

import numpy as np

from topovla_ms.data.format import read_episode

ROT = [10, 11, 12]  # right arm's rotation deltas in the flattened [left(7), right(7)] action


def actions(folder: str, source: str | None = None) -> np.ndarray:
    rows = []
    for f in sorted(Path(folder).glob("ep_*.h5")):
        ep = read_episode(f, load_rgb=False, load_env_states=False)
        if source is None or ep.source == source:
            rows.append(np.asarray(ep.actions, dtype=np.float64))
    return np.concatenate(rows) if rows else np.zeros((0, 14))


def main() -> None:
    nom = actions(sys.argv[1])
    mu, sd = nom[:, ROT].mean(0), np.maximum(nom[:, ROT].std(0), 1e-3)
    print(f"nominal: {len(nom)} frames, right-arm rotation std {np.round(sd, 4).tolist()}")
    for folder in sys.argv[2:]:
        a = actions(folder, "correction")
        z = np.abs((a[:, ROT] - mu) / sd)
        print(
            f"{folder}: {len(a)} correction frames; |z| of the right arm's rotation: median "
            f"{np.median(z):.1f}, 90th pct {np.percentile(z, 90):.1f}, max {z.max():.1f}; "
            f"frames with any |z| > 3: {np.mean((z > 3).any(1)):.0%}"
        )


if __name__ == "__main__":
    main()
