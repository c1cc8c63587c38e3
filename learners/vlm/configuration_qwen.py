"""Configuration of the Qwen3-VL adapter (the paper's VLM, Sec. V-C / VI): every hyperparameter with its
default, the paper's value where it gives one."""

from __future__ import annotations

from dataclasses import dataclass, field

CALLS = ("hv", "waypoints")  # the two supervised example types / deployment calls f_hv and f_way
LM_PROJECTIONS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")


@dataclass
class QwenVLMConfig:
    """How a Qwen3-VL checkpoint is wrapped, prompted, fine-tuned and decoded."""

    type: str = "qwen3_vl"  # factory name, written into checkpoints' config.json
    model_path: str = ""  # local folder of the base model (HF layout: config.json, weights, tokenizer, preprocessor)
    # LoRA on the language model only; the vision tower and its merger stay frozen (paper: r 8, alpha 16).
    lora_r: int = 8
    lora_alpha: int = 16
    lora_dropout: float = 0.05
    lora_target_modules: tuple[str, ...] = LM_PROJECTIONS  # linear layers of every language-model block
    freeze_vision: bool = True
    # Inputs (paper: at most 262,144 image pixels, 4,096-token context).
    max_pixels: int = 262_144
    min_pixels: int | None = None  # None: keep the checkpoint's floor (capped at max_pixels)
    cutoff_len: int = 4096  # tokens per example, image tokens included; longer examples are an error
    dtype: str = "auto"  # auto | fp32 | fp16 | bf16; auto = bf16/fp16 on CUDA, fp32 on CPU
    # Training: which example types every frame of a batch yields.
    calls: tuple[str, ...] = CALLS
    # Decoding (greedy): token budgets of the two calls and the parser's limits.
    max_new_tokens_hv: int = 16
    max_new_tokens_waypoints: int = 384  # ~10 tokens a point with Qwen's digit-level number tokens
    max_points: int = 64
    hv_max_abs: int = 99
    hv_fallback: int = 0  # what predict_hv returns for an output with no parsable <hv>k</hv> (counted, logged)
    # Instructions by task index, for batches that carry `task_index` but no instruction strings.
    instructions: tuple[str, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        self.lora_target_modules = tuple(self.lora_target_modules)
        self.calls = tuple(self.calls)
        self.instructions = tuple(self.instructions)
        if self.type != "qwen3_vl":
            raise ValueError(f"QwenVLMConfig.type must be 'qwen3_vl', got {self.type!r}")
        bad = [c for c in self.calls if c not in CALLS]
        if bad or not self.calls:
            raise ValueError(f"calls must be a non-empty subset of {CALLS}, got {self.calls}")
        for name in (
            "lora_r",
            "lora_alpha",
            "max_pixels",
            "cutoff_len",
            "max_new_tokens_hv",
            "max_new_tokens_waypoints",
            "max_points",
        ):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not 0.0 <= self.lora_dropout < 1.0:
            raise ValueError(f"lora_dropout must be in [0, 1), got {self.lora_dropout}")
        if self.dtype not in ("auto", "fp32", "fp16", "bf16"):
            raise ValueError(f"dtype must be auto, fp32, fp16 or bf16, got {self.dtype!r}")
