"""The interface shared by FUSION and every baseline.

One trainer (``trainer.py``) drives any ``Algorithm``: it builds the algorithm's sampler,
feeds typed batches (``data.batch``: ``SequenceBatch`` / ``TransitionBatch``, already on the
algorithm's device) to ``update`` and saves ``state_dict``; one evaluator drives its ``policy()``.
Helpers for writing one: ``FeedForwardPolicy`` (any ``obs -> action`` function as a ``Policy``),
``module_state`` / ``load_module_state`` (named modules and optimizers as a checkpoint),
``TransformerConfig`` (the fields FUSION, DT and CDT share) and ``context_history`` (how a
sequence policy counts its online context).
"""

from __future__ import annotations

import abc
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from fusiondrive.data.batch import Batch, SequenceBatch
from fusiondrive.policy import Policy
from fusiondrive.spec import DataSpec


@dataclass
class AlgoConfig:
    """Fields every algorithm has; each algorithm subclasses it with its own."""

    steps: int = 10_000
    batch_size: int = 64
    lr: float = 3e-4
    modalities: tuple[str, ...] = ("state", "lidar")


@dataclass
class SequenceConfig(AlgoConfig):
    """Config base of the sequence methods: the trainer feeds them ``SequenceSampler`` windows."""

    context_length: int = 20  # H, steps per window
    reward_scale: float = 1.0  # R tokens: undiscounted reward-to-go times this
    cost_scale: float = 1.0  # C tokens: undiscounted cost-to-go times this


@dataclass
class TransformerConfig(SequenceConfig):
    """Config base of the return- and cost-conditioned transformers (FUSION, its ablations, DT,
    CDT): the fields they share, with one default each. A method's own file adds the rest (and
    its checks, e.g. ``embed_dim`` divisible by ``n_heads``)."""

    reward_scale: float = 0.01
    # causal transformer
    embed_dim: int = 128
    n_layers: int = 3
    n_heads: int = 4
    dropout: float = 0.1
    # state encoder (models.encoders.StateEncoder)
    feature_dim: int = 64
    latent_dim: int = 64
    encoder_hidden: int = 128
    lidar_encoder: str = "conv"
    # optimization (AdamW, linear warmup, gradient-norm clipping)
    weight_decay: float = 1e-4
    warmup_steps: int = 1000
    grad_clip: float = 0.25
    lr_decay: str = "none"  # "cosine": down to lr/10 at the last step (models.optim.scheduled_lr)
    # online policy: the initial tokens
    target_return: float | None = None  # R_0 in reward units; None: the method's choice from the data
    cost_budget: float | None = None  # C_0 in cost units; None: the cost limit kappa


# The lr schedules after warmup (models.optim.scheduled_lr).
LR_DECAYS = ("none", "cosine")

# What a sequence model's embeddings read of a scaled return/cost token (``token_input``).
TOKEN_TRANSFORMS = ("linear", "log1p")


def token_input(value: torch.Tensor, transform: str) -> torch.Tensor:
    """``"log1p"``: ``sign(x) log1p(|x|)``. Costs-to-go span 0..100+, and a linear embedding
    followed by LayerNorm cannot tell 0 from 0.5 once 10 and 100 set its scale."""
    if transform == "log1p":
        return torch.sign(value) * torch.log1p(value.abs())
    return value


def context_history(context_length: int) -> deque:
    """The memory of a sequence policy acting online (FUSION's and CDT's count it this way).

    It holds the last ``H - 1`` complete steps (``H = context_length``); to act at step ``t`` the
    model reads them plus the current step, a window of ``min(t + 1, H)`` steps, the real part
    of the training window ending at step ``t`` (``SequenceSampler`` left-pads it to ``H``). Append
    each step once it is complete (its action known)."""
    return deque(maxlen=max(int(context_length) - 1, 0))


@dataclass
class TransitionConfig(AlgoConfig):
    """Config base of the transition methods: the trainer feeds them ``TransitionSampler`` batches."""


def sampler_kind(config_cls: type[AlgoConfig]) -> str:
    """``"sequence"`` or ``"transition"``: which sampler a config type trains on."""
    if issubclass(config_cls, SequenceConfig):
        return "sequence"
    if issubclass(config_cls, TransitionConfig):
        return "transition"
    raise TypeError(f"{config_cls.__name__} must subclass SequenceConfig or TransitionConfig")


class Algorithm(abc.ABC):
    """An offline learner: ``update`` on batches from its sampler, then act through ``policy()``.

    Its name lives in the registry alone (``@register``); its sampler follows from the type of
    its config (``SequenceConfig`` or ``TransitionConfig``).
    """

    description: ClassVar[str]
    config_cls: ClassVar[type[AlgoConfig]]
    # Config fields that only change how a trained model acts (evaluate --act KEY=VALUE sets them
    # for one evaluation); every other field shapes what training learned and stays as trained.
    acting_fields: ClassVar[tuple[str, ...]] = ()
    # Config fields added after studies were recorded whose default reproduces the code before
    # them: a study's config hash leaves such a field out while it is at its default, so a
    # finished training job stays finished when the code gains a switch. A field added later goes
    # here when its default changes nothing; one whose default changes training must not.
    added_fields: ClassVar[tuple[str, ...]] = ()

    def __init__(self, config: AlgoConfig, spec: DataSpec, device: str | torch.device = "cpu"):
        self.config = config
        self.spec = spec
        self.device = torch.device(device)

    @classmethod
    def select_episodes(cls, dataset: Any, config: AlgoConfig, episodes: np.ndarray) -> np.ndarray:
        """The training episodes among ``episodes`` (applied before the sampler is built); the
        default keeps them all."""
        return episodes

    @classmethod
    def budget_conditioned(cls, config: AlgoConfig) -> bool:
        """Whether the policy takes a cost budget C0 (``fusiondrive calibrate`` can choose its
        default on validation seeds); the default: it does not."""
        return False

    @classmethod
    def episode_fields(cls, dataset: Any, config: AlgoConfig) -> dict[str, np.ndarray]:
        """Per dataset episode, values the algorithm's loss reads, by batch field name (one of
        ``data.batch.EPISODE_FIELDS``): the sequence sampler hands each window its episode's value
        under that name (e.g. FUSION's ``episode_imitated``, whether the policy loss imitates the
        episode, and ``episode_pace_kph``, the pace its driver aimed for). The default: none."""
        return {}

    @classmethod
    def sample_weights(cls, dataset: Any, config: AlgoConfig, episodes: np.ndarray) -> np.ndarray | None:
        """Relative sampling weight of each training episode (``episodes``), or None for uniform
        draws over every step of them; the trainer gives each step its episode's weight."""
        return None

    @abc.abstractmethod
    def update(self, batch: Batch, step: int) -> dict[str, float]:
        """One gradient update on a batch of the algorithm's sampler type, already on
        ``self.device``; returns every loss term and diagnostic as floats."""

    def validation_losses(self, batch: Batch) -> dict[str, float]:
        """Held-out loss terms on a validation batch; the default reports none (the trainer then
        skips validation)."""
        return {}

    def attention_maps(self, batch: SequenceBatch) -> list[np.ndarray]:
        """Per layer, the attention weights on a sequence batch on ``self.device``; the default
        (no attention) has none."""
        return []

    def after_training(self, train_set: Any, val_set: Any | None, seed: int) -> dict[str, float]:
        """Work on the finished weights after the last update (FUSION fits its hazard head here);
        returns metrics for the run's log. ``val_set``: the held-out episodes' sampler, or None."""
        return {}

    @abc.abstractmethod
    def policy(self) -> Policy:
        """A policy acting with the current weights (CPU inference unless the algorithm says otherwise)."""

    @abc.abstractmethod
    def state_dict(self) -> dict[str, Any]:
        """Every model and optimizer state needed to resume training exactly."""

    @abc.abstractmethod
    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Inverse of ``state_dict``."""


class FeedForwardPolicy(Policy):
    """A memoryless policy: ``act`` runs ``act_fn`` (torch obs dict -> ``[B, A]`` actions) without
    gradients on the given device. The caller puts its modules in eval mode."""

    def __init__(self, act_fn: Callable[[dict[str, torch.Tensor]], torch.Tensor], modalities, device):
        self.act_fn = act_fn
        self.modalities = tuple(modalities)
        self.device = torch.device(device)

    def reset(self, batch_size=1, *, target_return=None, cost_budget=None, envs=None) -> None:
        """Nothing to reset: the policy has no memory and ignores return/cost targets."""

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        tensors = {m: torch.as_tensor(np.asarray(obs[m]), device=self.device) for m in self.modalities}
        with torch.no_grad():
            action = self.act_fn(tensors)
        return action.clamp(-1.0, 1.0).cpu().numpy().astype(np.float32)


def module_state(modules: dict[str, nn.Module], optimizers: dict[str, torch.optim.Optimizer]) -> dict:
    """Checkpoint helper: every module's and optimizer's state under its name."""
    return {
        "modules": {k: m.state_dict() for k, m in modules.items()},
        "optimizers": {k: o.state_dict() for k, o in optimizers.items()},
    }


def load_module_state(
    state: dict, modules: dict[str, nn.Module], optimizers: dict[str, torch.optim.Optimizer]
) -> None:
    for k, m in modules.items():
        m.load_state_dict(state["modules"][k])
    for k, o in optimizers.items():
        o.load_state_dict(state["optimizers"][k])
