"""Configuration of the native VLA: a compact pi0-style chunk policy trained from scratch."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

from topovla_ms.learners.layers import check_encoder_geometry


@dataclass
class NativeVLAConfig:
    """Every hyperparameter of `NativeVLA`, with its default and unit.

    Defaults are the quickstart size (trains in minutes on 2 CPU cores); the paper preset raises
    ``image_size`` to 224 and widens the model (configs/vla/paper.yaml).
    """

    type: str = "native_vla"
    # Training-time options a fine-tune (``train-vla --init-from``) takes from its own run's ``model``
    # section; every other field is the checkpoint's architecture.
    TRAINING_FIELDS: ClassVar[tuple[str, ...]] = (
        "image_shift",
        "dropout",
        "loss_balance",
        "loss_balance_power",
        "gripper_loss_weight",
        "time_beta_alpha",
        "time_beta_beta",
        "time_min",
    )
    # inputs / outputs
    image_size: int = 96  # square input side in pixels (images are resized by the processor)
    state_dim: int = 32  # robot state size S (docs/CONTRACTS.md: 2 x (9 qpos + 7 TCP pose))
    action_dim: int = 14  # action size A: [left(7), right(7)] pd_ee_delta_pose
    chunk_size: int = 10  # H_a, actions per predicted chunk
    objective: str = "flow"  # "flow" (pi0's flow matching) or "regression" (direct L2 on the chunk)
    # encoders
    encoder_channels: tuple[int, ...] = (32, 64, 128)  # conv stages: a patchify stem, then stride-2 stages
    stem_stride: int = 4  # patchify stem kernel = stride; total stride = stem_stride * 2^(stages - 1)
    dim: int = 128  # token width of the context encoder and the action expert
    heads: int = 4  # attention heads
    context_depth: int = 2  # transformer layers over [image, state, instruction] tokens
    expert_depth: int = 3  # action-expert decoder layers (self-attn over the chunk + cross-attn to context)
    mlp_ratio: float = 4.0  # feed-forward width / dim
    dropout: float = 0.0
    image_shift: int = 0  # training-time random shift of the model input, in pixels per axis (0: off)
    text_vocab_size: int = 4096  # hash buckets of the instruction tokenizer
    text_max_len: int = 24  # instruction tokens kept
    # flow matching (pi0: t ~ Beta(1.5, 1) scaled to [0.001, 1], t = 1 is pure noise)
    time_beta_alpha: float = 1.5
    time_beta_beta: float = 1.0
    time_min: float = 0.001
    num_inference_steps: int = 10  # Euler steps from noise to actions
    # binary gripper commands (e.g. (6, 13) for [left(7), right(7)] with +1 open / -1 closed): these action
    # dims leave the flow and get a classification head with its own BCE loss. A command D_nominal never
    # changes has a std at the normalisation floor, so a correction that flips it is a flow target of
    # ~2,000 whose error owns the (clipped) gradient; as a class it is a bounded loss (BENCHMARKS "VLA learning").
    gripper_dims: tuple[int, ...] = ()
    gripper_loss_weight: float = 1.0
    # "prompt_kind": each prompt kind's rows (nominal, correction, continuation) weigh the same in the loss,
    # whatever its magnitude: a kind's mean loss is divided by its own (detached) value, a gradient of
    # log L_k. Under pi_base's statistics Algorithm 1's corrections are targets of 10-2,000 standard
    # deviations, their loss ~10^4 against ~0.1 for nominal rows, so with the clipped gradient the nominal
    # half of a fine-tuning batch carries ~10^-5 of the update (BENCHMARKS "VLA learning"). "none": one mean.
    loss_balance: str = "none"
    # with loss_balance: each kind's term is L_k / sg(L_k)^power; 1 = equal pull, 0 = the kinds' plain means
    loss_balance_power: float = 1.0
    seed: int = 0  # noise seed of the inference wrapper (reset() restores it: reproducible rollouts)
    extra: dict[str, Any] = field(default_factory=dict)  # free-form notes carried into the checkpoint

    def __post_init__(self) -> None:
        self.encoder_channels = tuple(int(c) for c in self.encoder_channels)
        self.gripper_dims = tuple(int(d) for d in self.gripper_dims)
        if len(set(self.gripper_dims)) != len(self.gripper_dims) or any(
            not 0 <= d < self.action_dim for d in self.gripper_dims
        ):
            raise ValueError(
                f"gripper_dims must be distinct action dims in [0, {self.action_dim}), got {self.gripper_dims}"
            )
        if self.gripper_loss_weight < 0:
            raise ValueError(f"gripper_loss_weight must be >= 0, got {self.gripper_loss_weight}")
        if not 0.0 <= self.loss_balance_power <= 1.0:
            raise ValueError(f"loss_balance_power must be in [0, 1], got {self.loss_balance_power}")
        if self.loss_balance not in ("none", "prompt_kind"):
            raise ValueError(f"loss_balance must be 'none' or 'prompt_kind', got {self.loss_balance!r}")
        if self.objective not in ("flow", "regression"):
            raise ValueError(f"objective must be 'flow' or 'regression', got {self.objective!r}")
        if self.dim % self.heads:
            raise ValueError(f"dim {self.dim} must be divisible by heads {self.heads}")
        if self.dim % 2:
            raise ValueError(f"dim must be even (sinusoidal time features), got {self.dim}")
        if not 0 <= self.image_shift < self.image_size // 2:
            raise ValueError(f"image_shift must be in [0, image_size / 2), got {self.image_shift}")
        for name in ("image_size", "state_dim", "action_dim", "chunk_size", "num_inference_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        check_encoder_geometry(self.image_size, self.stem_stride, self.encoder_channels)
