"""Name -> (config class, model class, inference wrapper), and `load_policy(checkpoint)`.

Adapters register lazily as ``"module:attribute"`` strings, so importing the factory never imports
transformers or LeRobot; the native models are plain torch.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from topovla_ms.learners.checkpoint import read_config, resolve_checkpoint


@dataclass(frozen=True)
class PolicySpec:
    kind: str  # "vla" or "vlm"
    config: str  # "module:Class" of the config dataclass
    model: str  # "module:Class" of the nn.Module
    policy: str  # "module:Class" of the inference wrapper with from_pretrained(path, device)


POLICIES: dict[str, PolicySpec] = {
    "native_vla": PolicySpec(
        "vla",
        "topovla_ms.learners.vla.configuration_native:NativeVLAConfig",
        "topovla_ms.learners.vla.modeling_native:NativeVLA",
        "topovla_ms.learners.vla.modeling_native:NativeVLAPolicy",
    ),
    "native_vlm": PolicySpec(
        "vlm",
        "topovla_ms.learners.vlm.configuration_native:NativeVLMConfig",
        "topovla_ms.learners.vlm.modeling_native:NativeVLM",
        "topovla_ms.learners.vlm.modeling_native:NativeVLMPolicy",
    ),
    "native_peek_vlm": PolicySpec(  # the PEEK baseline's VLM (predict_peek), not a VLMPolicy
        "vlm",
        "topovla_ms.learners.vlm.configuration_native:NativePeekVLMConfig",
        "topovla_ms.learners.vlm.modeling_native:NativePeekVLM",
        "topovla_ms.learners.vlm.modeling_native:NativePeekVLMPolicy",
    ),
    # adapters (optional extras): the nn.Module is its own inference wrapper
    "lerobot_pi": PolicySpec(
        "vla",
        "topovla_ms.learners.vla.lerobot_pi0:LeRobotPiConfig",
        "topovla_ms.learners.vla.lerobot_pi0:LeRobotPiPolicy",
        "topovla_ms.learners.vla.lerobot_pi0:LeRobotPiPolicy",
    ),
    "qwen3_vl": PolicySpec(
        "vlm",
        "topovla_ms.learners.vlm.configuration_qwen:QwenVLMConfig",
        "topovla_ms.learners.vlm.qwen:QwenVLM",
        "topovla_ms.learners.vlm.qwen:QwenVLM",
    ),
}


def register(name: str, spec: PolicySpec) -> None:
    """Adapters (pi0 / Qwen3-VL) call this from their module, or the lead adds them to POLICIES."""
    if spec.kind not in ("vla", "vlm"):
        raise ValueError(f"kind must be 'vla' or 'vlm', got {spec.kind!r}")
    POLICIES[name] = spec


def _resolve(ref: str) -> Any:
    module, _, attr = ref.partition(":")
    return getattr(importlib.import_module(module), attr)


def spec(name: str) -> PolicySpec:
    if name not in POLICIES:
        raise KeyError(f"unknown policy type {name!r}; known: {sorted(POLICIES)}")
    return POLICIES[name]


def make_config(name: str, overrides: Mapping[str, Any] | None = None) -> Any:
    """The config dataclass registered for ``name``, built from ``overrides`` (the run's ``model`` section or a
    checkpoint's ``config.json``): unknown keys, wrong types and failed checks are a ConfigError naming
    ``model.<key>``."""
    from topovla_ms.config import ConfigError, build

    cls = _resolve(spec(name).config)
    if overrides is not None and not isinstance(overrides, Mapping):
        raise ConfigError(f"model: expected a mapping, got {overrides!r}")
    d = dict(overrides or {})
    d.pop("type", None)  # the registry's name decides the class
    return build(cls, d, "model")


def make_model(name: str, config: Any | None = None) -> Any:
    model_cls = _resolve(spec(name).model)
    return model_cls(config if config is not None else make_config(name))


def load_policy(checkpoint: str | Path, device: str = "cpu", kind: str | None = None) -> Any:
    """A checkpoint folder (or a run folder) -> its inference wrapper (`VLAPolicy` / `VLMPolicy`).

    ``kind`` ("vla"/"vlm") makes loading the wrong sort of checkpoint an error instead of a surprise.
    """
    path = resolve_checkpoint(checkpoint)
    name = read_config(path)["type"]
    s = spec(name)
    if kind is not None and s.kind != kind:
        raise ValueError(f"checkpoint {path} is a {s.kind.upper()} ({name}), expected a {kind.upper()}")
    return _resolve(s.policy).from_pretrained(path, device=device)
