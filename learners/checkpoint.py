"""On-disk checkpoint layout shared by the native learners and the training loop.

A checkpoint is a folder that rebuilds its model without the code that trained it:

    config.json          {"type": <factory name>, ...model config}
    model.safetensors    the weights (safetensors: no pickle, loadable anywhere)
    processor.json       image size, instructions, tokenizer and normalisation statistics
    train_config.json    the training config that produced it (written by learners/train.py)
    train_state.pt       optimizer, schedule, step and RNG states, for resuming (training only)

A training run writes ``<output_dir>/checkpoints/step_XXXXXXX/`` folders and a ``latest`` text file
naming the newest; every loader accepts either a checkpoint folder or such a run/checkpoints folder.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from torch import nn

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
LATEST_FILE = "latest"


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint folder, or a run / ``checkpoints`` folder whose ``latest`` names one -> the folder."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"checkpoint path does not exist: {p}")
    if (p / CONFIG_FILE).is_file():
        return p
    for base in (p, p / "checkpoints"):
        latest = base / LATEST_FILE
        if latest.is_file():
            target = base / latest.read_text().strip()
            if (target / CONFIG_FILE).is_file():
                return target
            raise FileNotFoundError(f"{latest} names {target}, which holds no {CONFIG_FILE}")
    raise FileNotFoundError(
        f"{p} is not a checkpoint (no {CONFIG_FILE}) nor a run folder with checkpoints/{LATEST_FILE}"
    )


def read_config(path: str | Path) -> dict[str, Any]:
    f = resolve_checkpoint(path) / CONFIG_FILE
    try:
        d = json.loads(f.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"corrupt {f}: {e}") from e
    if not isinstance(d, dict) or "type" not in d:
        raise ValueError(f"{f} has no 'type' entry naming the model")
    return d


def write_config(path: str | Path, config: Mapping[str, Any]) -> None:
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    (path / CONFIG_FILE).write_text(json.dumps(dict(config), indent=1))


def save_weights(model: nn.Module, path: str | Path) -> None:
    from safetensors.torch import save_file

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    tmp = path / (WEIGHTS_FILE + ".tmp")
    save_file(state, str(tmp))
    tmp.replace(path / WEIGHTS_FILE)


def load_weights(model: nn.Module, path: str | Path) -> None:
    """Load ``model.safetensors`` strictly; a missing file, corrupt file or any key/shape mismatch is a
    ValueError/FileNotFoundError that says what differs."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    f = Path(path) / WEIGHTS_FILE
    if not f.is_file():
        raise FileNotFoundError(f"no {WEIGHTS_FILE} in checkpoint {path}")
    try:
        state = load_file(str(f))
    except (SafetensorError, OSError, ValueError) as e:
        raise ValueError(f"corrupt weights file {f}: {e}") from e
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shape = [
        f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
        for k in own
        if k in state and state[k].shape != own[k].shape
    ]
    if missing or unexpected or shape:
        parts = []
        if missing:
            parts.append(f"missing {missing[:5]}{'...' if len(missing) > 5 else ''}")
        if unexpected:
            parts.append(f"unexpected {unexpected[:5]}{'...' if len(unexpected) > 5 else ''}")
        if shape:
            parts.append("shape mismatch " + "; ".join(shape[:5]))
        raise ValueError(f"checkpoint {path} does not match the model config: " + ", ".join(parts))
    model.load_state_dict(state, strict=True)
