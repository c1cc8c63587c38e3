"""pi0 and pi0.5 through LeRobot's policies, LoRA-fine-tuned with peft, behind our VLA interface.

LeRobot 0.6 needs Python >= 3.12 and torch < 2.12, so this module runs in the optional environment
``.venv-lerobot/`` (``make setup-lerobot``); importing it elsewhere works, constructing a policy raises an
ImportError that says how to get that environment.

What the adapter adds on top of ``lerobot.policies.pi0`` / ``pi05``:

* **LoRA as in the paper** (Sec. VI): rank 16 on the 2B PaliGemma backbone, rank 32 on the 300M action
  expert (alpha = rank, as openpi's ``gemma_2b_lora`` / ``gemma_300m_lora``), the small state/action/time
  projections trained in full; the SigLIP tower is frozen by default (openpi's LoRA recipe trains it;
  ``freeze_vision_encoder=False`` does too, at the memory cost of a full vision tower in the optimizer).
* **Local weights and tokenizer**: LeRobot's processor hard-codes the hub tokenizer
  ``google/paligemma-3b-pt-224``; we assemble the same pipeline (LeRobot's own steps, same order) around
  a tokenizer loaded from ``tokenizer_path``, so nothing is downloaded.
* **Our batches and observations**: ``forward`` takes the training TensorDict of docs/CONTRACTS.md (or a
  LeRobot-format batch from :func:`lerobot_batches`, i.e. our LeRobot export) and masks padded chunk
  steps (``action_is_pad``) in the flow-matching loss, which LeRobot's own ``forward`` does not;
  ``act(PolicyObservation)`` returns an unnormalised ``[B, chunk_size, A]`` chunk (all of it is executed).
* **Checkpoints** in the shared layout (``config.json`` with ``type``): the LoRA adapter + normalisation
  statistics + tokenizer, or the merged LeRobot policy (``adapter_only=False``).
* **Tiny offline variant** (``tiny=True``): PI0/PI05 have no small configuration, so the Gemma and SigLIP
  configs are shrunk in code (width 64, depth 2, 8 heads; vocabulary 1024) for tests.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import json
import shutil
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from topovla_ms.config import build, to_dict
from topovla_ms.policies import PolicyObservation

TYPE = "lerobot_pi"
CONFIG_FILE = "config.json"
STATS_FILE = "stats.json"
ADAPTER_DIR = "adapter"
POLICY_DIR = "policy"
TOKENIZER_DIR = "tokenizer"
STATE_KEY, ACTION_KEY = "observation.state", "action"
TOKENS_KEY, TOKEN_MASK_KEY = "observation.language.tokens", "observation.language.attention_mask"
SETUP_HINT = "LeRobot is not importable here: run `make setup-lerobot` and use .venv-lerobot/bin/python"

# (modeling module, policy class, config module, config class, projections trained in full)
_VARIANTS = {
    "pi0": (
        "lerobot.policies.pi0.modeling_pi0",
        "PI0Policy",
        "lerobot.policies.pi0.configuration_pi0",
        "PI0Config",
        ("state_proj", "action_in_proj", "action_out_proj", "action_time_mlp_in", "action_time_mlp_out"),
    ),
    "pi05": (
        "lerobot.policies.pi05.modeling_pi05",
        "PI05Policy",
        "lerobot.policies.pi05.configuration_pi05",
        "PI05Config",
        ("action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out"),
    ),
}
_LM_PROJECTIONS = "q_proj|k_proj|v_proj|o_proj|gate_proj|up_proj|down_proj"


def lerobot_available() -> bool:
    return importlib.util.find_spec("lerobot") is not None and importlib.util.find_spec("peft") is not None


def require_lerobot() -> None:
    if not lerobot_available():
        raise ImportError(SETUP_HINT)


@dataclass
class LeRobotPiConfig:
    """pi0 / pi0.5 fine-tuning settings; defaults are the paper's (10-step chunks, 224 px, LoRA 16/32)."""

    type: str = TYPE
    variant: str = "pi0"  # "pi0" or "pi05"
    pretrained_path: str = ""  # local LeRobot policy folder (config.json + model.safetensors); "" = random init
    tokenizer_path: str = ""  # local PaliGemma tokenizer folder (tokenizer.json / tokenizer.model)
    chunk_size: int = 10  # H_a: actions per chunk, all executed before the next call
    image_size: int = 224  # square SigLIP input; frames are resized with padding by LeRobot
    state_dim: int = 32  # our robot_state(): both arms' qpos + TCP poses (padded to 32 by LeRobot)
    action_dim: int = 14  # [left(7), right(7)]
    image_key: str = "observation.images.scene"
    lora: bool = True  # False: full fine-tuning of every parameter
    lora_rank_backbone: int = 16
    lora_rank_expert: int = 32
    lora_dropout: float = 0.0
    freeze_vision_encoder: bool = True
    dtype: str = "float32"  # LeRobot's options: float32 | bfloat16 (the paper trains in bf16 on GPUs)
    num_inference_steps: int = 10  # Euler steps of the flow at inference
    tokenizer_max_length: int = 0  # 0: LeRobot's default for the variant (48 for pi0, 200 for pi0.5)
    instructions: tuple[str, ...] = ()  # by task index, for batches without instruction strings
    tiny: bool = False  # shrink Gemma/SigLIP in code (offline tests); weights are random

    def __post_init__(self) -> None:
        self.instructions = tuple(self.instructions)
        if self.type != TYPE:
            raise ValueError(f"LeRobotPiConfig.type must be {TYPE!r}, got {self.type!r}")
        if self.variant not in _VARIANTS:
            raise ValueError(f"variant must be one of {sorted(_VARIANTS)}, got {self.variant!r}")
        if self.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"dtype must be float32 or bfloat16, got {self.dtype!r}")
        for name in (
            "chunk_size",
            "image_size",
            "state_dim",
            "action_dim",
            "lora_rank_backbone",
            "lora_rank_expert",
            "num_inference_steps",
        ):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.state_dim > 32 or self.action_dim > 32:
            raise ValueError("pi0/pi0.5 pad state and action to 32 dims: state_dim and action_dim must be <= 32")


# ---------------------------------------------------------------------------------------------- statistics
def compute_stats(states: torch.Tensor, actions: torch.Tensor) -> dict[str, dict[str, list[float]]]:
    """LeRobot-style statistics (mean/std/min/max/q01/q99) of ``states [N, S]`` and ``actions [N, A]``:
    pi0 normalises with mean/std, pi0.5 with the 1st/99th percentiles."""
    out = {}
    for key, x in ((STATE_KEY, states), (ACTION_KEY, actions)):
        x = torch.as_tensor(x, dtype=torch.float64).reshape(-1, torch.as_tensor(x).shape[-1])
        if x.shape[0] < 2:
            raise ValueError(f"need at least 2 {key} samples for statistics, got {x.shape[0]}")
        if not torch.isfinite(x).all():
            raise ValueError(f"{key} contains NaN or inf")
        q = torch.quantile(x, torch.tensor([0.01, 0.99], dtype=torch.float64), dim=0)
        out[key] = {
            "mean": x.mean(0),
            "std": x.std(0).clamp(min=1e-6),
            "min": x.min(0).values,
            "max": x.max(0).values,
            "q01": q[0],
            "q99": torch.maximum(q[1], q[0] + 1e-6),
        }
        out[key] = {k: v.tolist() for k, v in out[key].items()}
    return out


def _stats_tensors(stats: Mapping[str, Mapping[str, Sequence[float]]]) -> dict[str, dict[str, torch.Tensor]]:
    return {k: {s: torch.tensor(v, dtype=torch.float32) for s, v in d.items()} for k, d in stats.items()}


def _check_stats(stats: Mapping[str, Any], cfg: LeRobotPiConfig) -> None:
    need = ("mean", "std") if cfg.variant == "pi0" else ("q01", "q99")
    for key, dim in ((STATE_KEY, cfg.state_dim), (ACTION_KEY, cfg.action_dim)):
        if key not in stats:
            raise KeyError(f"stats lack {key!r}")
        for s in need:
            v = stats[key].get(s)
            if v is None or len(v) != dim:
                raise ValueError(f"stats[{key!r}][{s!r}] must have {dim} values, got {None if v is None else len(v)}")


# ---------------------------------------------------------------------------------------------- tiny variant
@contextlib.contextmanager
def tiny_backbone(width: int = 64, expert_width: int = 32, depth: int = 2, heads: int = 8, vocab: int = 1024):
    """Build PI0/PI05 with shrunk Gemma (backbone ``width``, expert ``expert_width``, ``depth`` layers,
    ``heads`` heads) and SigLIP (width 32, depth 2) configs: LeRobot has no small variant."""
    mods = [importlib.import_module(_VARIANTS[v][0]) for v in _VARIANTS]
    saved = [(m, m.get_gemma_config, m.PaliGemmaForConditionalGenerationWithPiGemma) for m in mods]

    def patch(m, orig_pg):
        def gemma(variant: str):
            w = width if variant == "gemma_2b" else expert_width
            return m.GemmaConfig(width=w, depth=depth, mlp_dim=2 * w, num_heads=heads, num_kv_heads=1, head_dim=16)

        def paligemma(config):
            v = config.vision_config
            v.hidden_size, v.intermediate_size, v.num_hidden_layers, v.num_attention_heads = 32, 64, 2, 2
            v.patch_size = 16
            v.projection_dim = config.text_config.hidden_size
            config._vocab_size = vocab
            config.text_config.vocab_size = vocab
            return orig_pg(config=config)

        m.get_gemma_config, m.PaliGemmaForConditionalGenerationWithPiGemma = gemma, paligemma

    try:
        for m, _, orig_pg in saved:
            patch(m, orig_pg)
        yield
    finally:
        for m, g, pg in saved:
            m.get_gemma_config, m.PaliGemmaForConditionalGenerationWithPiGemma = g, pg


def build_tiny_tokenizer(out_dir: str | Path | None = None) -> Any:
    """A byte-level tokenizer (259 tokens: bytes + <pad>/<eos>/<bos>) standing in for PaliGemma's."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    alphabet = sorted(pre_tokenizers.ByteLevel.alphabet(), key=ord)
    vocab = {"<pad>": 0, "<eos>": 1, "<bos>": 2, **{c: i + 3 for i, c in enumerate(alphabet)}}
    tk = Tokenizer(models.BPE(vocab=vocab, merges=[]))
    tk.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tk.decoder = decoders.ByteLevel()
    tok = PreTrainedTokenizerFast(tokenizer_object=tk, pad_token="<pad>", eos_token="<eos>", bos_token="<bos>")
    if out_dir is not None:
        tok.save_pretrained(str(out_dir))
    return tok


def build_tiny_pretrained(out_dir: str | Path, variant: str = "pi0", image_size: int = 64, seed: int = 0) -> Path:
    """A random-weight tiny PI0/PI05 saved as a LeRobot policy folder (``config.json`` +
    ``model.safetensors``) plus ``tokenizer/``: the offline stand-in for a downloaded checkpoint."""
    require_lerobot()
    mod_name, cls_name, cfg_mod, cfg_cls, _ = _VARIANTS[variant]
    from lerobot.configs.types import FeatureType, PolicyFeature

    out = Path(out_dir)
    cfg = getattr(importlib.import_module(cfg_mod), cfg_cls)(
        image_resolution=(image_size, image_size),
        device="cpu",
        input_features={
            "observation.images.scene": PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size)),
            STATE_KEY: PolicyFeature(FeatureType.STATE, (32,)),
        },
        output_features={ACTION_KEY: PolicyFeature(FeatureType.ACTION, (32,))},
    )
    with torch.random.fork_rng(devices=[]), tiny_backbone():
        torch.manual_seed(seed)
        policy = getattr(importlib.import_module(mod_name), cls_name)(cfg)
    policy.save_pretrained(str(out))
    build_tiny_tokenizer(out / TOKENIZER_DIR)
    return out


# ---------------------------------------------------------------------------------------------- the policy
class LeRobotPiPolicy(nn.Module):
    """A LeRobot PI0/PI05 policy with LoRA, implementing :class:`topovla_ms.policies.VLAPolicy` and the
    shared training loop's model protocol."""

    def __init__(
        self,
        config: LeRobotPiConfig,
        stats: Mapping[str, Any] | None = None,
        device: str | torch.device = "cpu",
        *,
        adapter_dir: str | Path | None = None,
        tokenizer: Any = None,
    ) -> None:
        super().__init__()
        require_lerobot()
        if stats is None:
            raise ValueError(
                "normalisation stats are required: compute_stats(states, actions) or a dataset's meta stats"
            )
        _check_stats(stats, config)
        self.config = config
        self.chunk_size = config.chunk_size
        self.stats = {
            k: {s: list(map(float, v)) for s, v in d.items()} for k, d in stats.items() if k in (STATE_KEY, ACTION_KEY)
        }
        self._device = torch.device(device)
        mod_name, cls_name, cfg_mod, cfg_cls, projections = _VARIANTS[config.variant]
        policy_cls = getattr(importlib.import_module(mod_name), cls_name)
        lr_cfg = self._lerobot_config(getattr(importlib.import_module(cfg_mod), cfg_cls))
        with tiny_backbone() if config.tiny else contextlib.nullcontext():
            if config.pretrained_path:
                path = Path(config.pretrained_path)
                if not (path / "config.json").is_file():
                    raise FileNotFoundError(f"pretrained_path {path} is not a LeRobot policy folder (no config.json)")
                policy = policy_cls.from_pretrained(str(path), config=lr_cfg, local_files_only=True)
            else:
                policy = policy_cls(lr_cfg)
        policy.to(self._device)
        if config.lora:
            policy.model = self._with_lora(policy.model, projections, adapter_dir)
        elif adapter_dir is not None:
            raise ValueError("adapter_dir given but lora=False")
        self.policy = policy
        self.tokenizer = tokenizer if tokenizer is not None else self._load_tokenizer()
        self._pre, self._post = self._pipelines()

    # ------------------------------------------------------------------------------ construction pieces
    def _lerobot_config(self, cfg_cls: Any) -> Any:
        from lerobot.configs.types import FeatureType, PolicyFeature

        c = self.config
        kw: dict[str, Any] = dict(
            chunk_size=c.chunk_size,
            n_action_steps=c.chunk_size,
            image_resolution=(c.image_size, c.image_size),
            device=str(self._device),
            dtype=c.dtype,
            num_inference_steps=c.num_inference_steps,
            freeze_vision_encoder=c.freeze_vision_encoder,
            input_features={
                c.image_key: PolicyFeature(FeatureType.VISUAL, (3, c.image_size, c.image_size)),
                STATE_KEY: PolicyFeature(FeatureType.STATE, (c.state_dim,)),
            },
            output_features={ACTION_KEY: PolicyFeature(FeatureType.ACTION, (c.action_dim,))},
        )
        if c.tokenizer_max_length:
            kw["tokenizer_max_length"] = c.tokenizer_max_length
        return cfg_cls(**kw)

    def _with_lora(self, model: nn.Module, projections: Sequence[str], adapter_dir: str | Path | None) -> nn.Module:
        from peft import LoraConfig, get_peft_model

        from topovla_ms.learners import hf_compat

        if adapter_dir is not None:
            peft_model = hf_compat.load_lora_adapter(model, adapter_dir)
        else:
            c = self.config
            # Gemma blocks of the backbone (language model) and of the action expert; not SigLIP.
            target = rf".*(paligemma\.model\.language_model|gemma_expert\.model)\.layers\.\d+\..*({_LM_PROJECTIONS})$"
            lora = LoraConfig(
                r=c.lora_rank_backbone,
                lora_alpha=c.lora_rank_backbone,
                lora_dropout=c.lora_dropout,
                target_modules=target,
                modules_to_save=list(projections),
                rank_pattern={r".*gemma_expert.*": c.lora_rank_expert},
                alpha_pattern={r".*gemma_expert.*": c.lora_rank_expert},
            )
            peft_model = get_peft_model(model, lora)
        if not self.config.freeze_vision_encoder:
            for n, p in peft_model.named_parameters():
                if "vision_tower" in n:
                    p.requires_grad = True
        return peft_model

    def _load_tokenizer(self) -> Any:
        from transformers import AutoTokenizer

        if not self.config.tokenizer_path:
            raise ValueError("tokenizer_path is empty: point it at a local PaliGemma tokenizer folder")
        path = Path(self.config.tokenizer_path)
        if not path.is_dir():
            raise FileNotFoundError(f"tokenizer folder {path} does not exist")
        return AutoTokenizer.from_pretrained(str(path), local_files_only=True)

    def _pipelines(self) -> tuple[Any, Any]:
        """LeRobot's pi0 / pi0.5 processor steps in LeRobot's order, around our local tokenizer."""
        from lerobot.processor import TokenizerProcessorStep
        from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines

        lr_cfg = self.policy.config
        steps = make_default_policy_processor_steps(lr_cfg, _stats_tensors(self.stats))
        tok = TokenizerProcessorStep(
            tokenizer=self.tokenizer, max_length=lr_cfg.tokenizer_max_length, padding_side="right", padding="max_length"
        )
        if self.config.variant == "pi0":
            from lerobot.policies.pi0.processor_pi0 import Pi0NewLineProcessor

            pre = [steps.add_batch_dim, Pi0NewLineProcessor(), tok, steps.to_device, steps.normalize]
        else:
            from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep

            pre = [
                steps.add_batch_dim,
                steps.normalize,
                Pi05PrepareStateTokenizerProcessorStep(max_state_dim=lr_cfg.max_state_dim),
                tok,
                steps.to_device,
            ]
        return make_policy_processor_pipelines(input_steps=pre, output_steps=[steps.unnormalize, steps.to_cpu])

    # ------------------------------------------------------------------------------ batches
    def _instructions(self, batch: Mapping[str, Any], n: int) -> list[str]:
        for key in ("instruction", "task"):
            if key in batch:
                v = batch[key]
                v = [v] * n if isinstance(v, str) else list(v.tolist() if hasattr(v, "tolist") else v)
                if len(v) != n or not all(isinstance(s, str) for s in v):
                    raise ValueError(f"{key} must be {n} strings")
                return v
        if "task_index" in batch and self.config.instructions:
            idx = torch.as_tensor(batch["task_index"]).long().reshape(-1)
            if (idx < 0).any() or (idx >= len(self.config.instructions)).any():
                raise ValueError(f"task_index {idx.tolist()} outside the {len(self.config.instructions)} instructions")
            return [self.config.instructions[int(i)] for i in idx]
        raise KeyError("batch needs 'instruction'/'task' strings, or 'task_index' with config.instructions")

    def to_lerobot_batch(self, batch: Mapping[str, Any], with_action: bool = True) -> dict[str, Any]:
        """Our training batch (``rgb`` uint8 [B,H,W,3], ``state``, ``action_chunk``, ``action_is_pad``) or a
        LeRobot-format batch -> LeRobot keys, float images in [0, 1] channel-first."""
        c = self.config
        if "rgb" in batch:
            rgb = torch.as_tensor(batch["rgb"])
            if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != torch.uint8:
                raise ValueError(f"rgb must be uint8 [B, H, W, 3], got {rgb.dtype} {tuple(rgb.shape)}")
            out: dict[str, Any] = {
                c.image_key: rgb.permute(0, 3, 1, 2).float() / 255.0,
                STATE_KEY: torch.as_tensor(batch["state"]).float(),
            }
            if with_action:
                out[ACTION_KEY] = torch.as_tensor(batch["action_chunk"]).float()
                if "action_is_pad" in batch:
                    out["action_is_pad"] = torch.as_tensor(batch["action_is_pad"]).bool()
        else:
            missing = [k for k in (c.image_key, STATE_KEY) + ((ACTION_KEY,) if with_action else ()) if k not in batch]
            if missing:
                raise KeyError(f"batch lacks {missing} (expected our 'rgb'/'state'/'action_chunk' or LeRobot keys)")
            out = {k: batch[k] for k in (c.image_key, STATE_KEY, ACTION_KEY, "action_is_pad") if k in batch}
        n = out[STATE_KEY].shape[0]
        if out[STATE_KEY].shape != (n, c.state_dim):
            raise ValueError(f"state must be [B, {c.state_dim}], got {tuple(out[STATE_KEY].shape)}")
        for k in (STATE_KEY, ACTION_KEY):
            if k in out and not torch.isfinite(out[k]).all():
                raise ValueError(f"{k} contains NaN or inf")
        if with_action and out[ACTION_KEY].shape[1:] != (c.chunk_size, c.action_dim):
            raise ValueError(
                f"action chunk must be [B, {c.chunk_size}, {c.action_dim}], got {tuple(out[ACTION_KEY].shape)}"
            )
        out["task"] = self._instructions(batch, n)
        return out

    # ------------------------------------------------------------------------------ training
    def forward(self, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """Flow-matching loss (pi0's) averaged over the real (non-padded) chunk steps and action dims."""
        lb = self._pre(self.to_lerobot_batch(batch))
        p = self.policy
        images, img_masks = p._preprocess_images(lb)
        tokens, masks = lb[TOKENS_KEY], lb[TOKEN_MASK_KEY]
        actions = p.prepare_action(lb)
        noise = p.model.sample_noise(actions.shape, actions.device)
        t = p.model.sample_time(actions.shape[0], actions.device)
        if self.config.variant == "pi0":
            losses = p.model.forward(images, img_masks, tokens, masks, p.prepare_state(lb), actions, noise, t)
        else:
            losses = p.model.forward(images, img_masks, tokens, masks, actions, noise, t)
        losses = losses[:, :, : self.config.action_dim].float()
        pad = lb.get("action_is_pad")
        valid = (
            (~pad.to(losses.device)).float() if pad is not None else torch.ones(losses.shape[:2], device=losses.device)
        )
        loss = (losses.mean(-1) * valid).sum() / valid.sum().clamp(min=1)
        return {"loss": loss, "pad_fraction": 1.0 - valid.mean().detach()}

    # ------------------------------------------------------------------------------ inference
    def reset(self) -> None:
        self.policy.reset()

    @torch.no_grad()
    def act(self, obs: PolicyObservation, generator: torch.Generator | None = None) -> torch.Tensor:
        """One chunk ``[B, chunk_size, A]`` of unnormalised actions; ``generator`` fixes the flow's noise."""
        if not isinstance(obs, PolicyObservation):
            raise TypeError(f"act takes a PolicyObservation, got {type(obs).__name__}")
        lb = self._pre(
            self.to_lerobot_batch(
                {"rgb": obs.rgb, "state": obs.state, "instruction": list(obs.instruction)}, with_action=False
            )
        )
        cfg = self.policy.config
        noise = torch.randn(obs.batch_size, cfg.chunk_size, cfg.max_action_dim, generator=generator)
        was_training = self.training
        try:
            actions = self.policy.predict_action_chunk(lb, noise=noise.to(self._device))
        finally:
            self.train(was_training)
        return self._post(actions).float()

    # ------------------------------------------------------------------------------ checkpoints
    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def save_pretrained(self, path: str | Path, adapter_only: bool | None = None) -> Path:
        """``config.json`` + ``stats.json`` + ``tokenizer/`` + the LoRA adapter (``adapter/``), or with
        ``adapter_only=False`` the merged LeRobot policy (``policy/``, loadable by LeRobot itself).

        ``None`` (the training loop's call) saves the adapter when the base weights come from
        ``pretrained_path`` and the merged policy otherwise (a random base cannot be rebuilt)."""
        if adapter_only is None:
            adapter_only = bool(self.config.pretrained_path) and self.config.lora
        if adapter_only and not self.config.pretrained_path:
            raise ValueError("the base weights are random (no pretrained_path): save with adapter_only=False")
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        for stale in (ADAPTER_DIR, POLICY_DIR, TOKENIZER_DIR):
            shutil.rmtree(path / stale, ignore_errors=True)
        cfg = to_dict(self.config)
        if adapter_only and self.config.lora:
            self.policy.model.save_pretrained(str(path / ADAPTER_DIR))
        else:
            import copy

            merged = copy.deepcopy(self.policy)
            if self.config.lora:
                merged.model = merged.model.merge_and_unload()
            merged.save_pretrained(str(path / POLICY_DIR))
            cfg.update(pretrained_path="", lora=self.config.lora)
        self.tokenizer.save_pretrained(str(path / TOKENIZER_DIR))
        (path / STATS_FILE).write_text(json.dumps(self.stats))
        tmp = path / (CONFIG_FILE + ".tmp")
        tmp.write_text(json.dumps(cfg, indent=1))
        tmp.replace(path / CONFIG_FILE)
        return path

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path,
        device: str | torch.device = "cpu",
        pretrained_path: str | Path | None = None,
        **overrides: Any,
    ) -> LeRobotPiPolicy:
        """Load one of our checkpoints (or a run folder); ``pretrained_path`` relocates an adapter's base."""
        from topovla_ms.learners.checkpoint import resolve_checkpoint

        ckpt = resolve_checkpoint(path)
        d = _read_json(ckpt / CONFIG_FILE)
        if d.get("type") != TYPE:
            raise ValueError(f"{ckpt} is a {d.get('type')!r} checkpoint, not {TYPE!r}")
        d.update(overrides)
        d["tokenizer_path"] = str(ckpt / TOKENIZER_DIR)
        stats = _read_json(ckpt / STATS_FILE)
        if (ckpt / ADAPTER_DIR).is_dir():
            if pretrained_path is not None:
                d["pretrained_path"] = str(pretrained_path)
            return cls(build(LeRobotPiConfig, d), stats, device, adapter_dir=ckpt / ADAPTER_DIR)
        if (ckpt / POLICY_DIR).is_dir():
            d["pretrained_path"] = str(ckpt / POLICY_DIR)
            return cls(build(LeRobotPiConfig, d), stats, device)
        raise FileNotFoundError(f"checkpoint {ckpt} holds neither {ADAPTER_DIR}/ nor {POLICY_DIR}/")

    def load_pretrained_weights(self, path: str | Path) -> None:
        """Load an adapter checkpoint's LoRA + projection weights (training-loop resume / ``init_from``)."""
        from peft import set_peft_model_state_dict
        from safetensors.torch import load_file

        from topovla_ms.learners.checkpoint import resolve_checkpoint

        ckpt = resolve_checkpoint(path)
        f = ckpt / ADAPTER_DIR / "adapter_model.safetensors"
        if not f.is_file():
            raise FileNotFoundError(f"{f} is missing (a merged checkpoint is loaded with from_pretrained)")
        result = set_peft_model_state_dict(self.policy.model, load_file(str(f)))
        if getattr(result, "unexpected_keys", None):
            raise ValueError(f"adapter {f} does not fit this model: unexpected {list(result.unexpected_keys)[:3]}")


def _read_json(f: Path) -> dict[str, Any]:
    if not f.is_file():
        raise FileNotFoundError(f"{f} is missing")
    try:
        d = json.loads(f.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"corrupt {f}: {e}") from e
    if not isinstance(d, dict):
        raise ValueError(f"corrupt {f}: not a JSON object")
    return d


# ---------------------------------------------------------------------------------------------- LeRobot data
def lerobot_dataset(root: str | Path, chunk_size: int = 10, episodes: Sequence[int] | None = None) -> Any:
    """Our LeRobot export (or any LeRobot v3 dataset folder) with ``action`` as ``chunk_size``-step chunks
    (LeRobot pads past an episode's end and marks it in ``action_is_pad``)."""
    require_lerobot()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    fps = _read_json(root / "meta" / "info.json")["fps"]
    return LeRobotDataset(
        repo_id=f"local/{root.name}",
        root=root,
        episodes=list(episodes) if episodes else None,
        delta_timestamps={ACTION_KEY: [i / fps for i in range(chunk_size)]},
        video_backend="pyav",
    )


def dataset_stats(dataset: Any) -> dict[str, dict[str, list[float]]]:
    """The normalisation statistics a LeRobot dataset carries in ``meta/stats.json``."""
    out = {}
    for key in (STATE_KEY, ACTION_KEY):
        if key not in dataset.meta.stats:
            raise KeyError(f"dataset stats lack {key!r}")
        out[key] = {
            s: torch.as_tensor(v).reshape(-1).tolist()
            for s, v in dataset.meta.stats[key].items()
            if s in ("mean", "std", "min", "max", "q01", "q99")
        }
    return out


def lerobot_batches(dataset: Any, batch_size: int, seed: int = 0, num_workers: int = 0) -> Iterator[dict[str, Any]]:
    """Shuffled LeRobot-format batches, endlessly (the shared loop draws as many as it needs)."""
    from torch.utils.data import DataLoader

    g = torch.Generator().manual_seed(seed)
    loader = DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=True,
        generator=g,
        num_workers=num_workers,
        drop_last=len(dataset) >= batch_size,
    )
    while True:
        yield from loader
