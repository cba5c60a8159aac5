"""The interface shared by FUSION and every baseline.

One trainer (``trainer.py``) drives any ``Algorithm``: it builds the algorithm's sampler,
feeds batches to ``update`` and saves ``state_dict``; one evaluator drives its ``policy()``.
Two helpers for writing one: ``FeedForwardPolicy`` (any ``obs -> action`` function as a
``Policy``) and ``module_state`` / ``load_module_state`` (named modules and optimizers as a
checkpoint).
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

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
    def sample_weights(cls, dataset: Any, config: AlgoConfig, episodes: np.ndarray) -> np.ndarray | None:
        """Relative sampling weight of each training episode (``episodes``), or None for uniform
        draws over every step of them; the trainer gives each step its episode's weight."""
        return None

    @abc.abstractmethod
    def update(self, batch: dict[str, torch.Tensor], step: int) -> dict[str, float]:
        """One gradient update; returns every loss term and diagnostic as floats."""

    def validation_losses(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        """Held-out loss terms on a validation batch; the default reports none (the trainer then
        skips validation)."""
        return {}

    def attention_maps(self, batch: dict[str, torch.Tensor]) -> list[np.ndarray]:
        """Per layer, the attention weights on a sequence batch; the default (no attention) has none."""
        return []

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
