"""Typed training batches: what an algorithm's ``update`` receives.

A ``DataLoader`` over ``SequenceSampler`` / ``TransitionSampler`` yields collated dicts under
flat string keys (``"obs/state"``, ``"next_obs/bev"``, ``"actions"``, ...; docs/architecture.md).
``SequenceBatch.from_sampler`` / ``TransitionBatch.from_sampler`` turn one into a dataclass:
observations nested per modality, every dtype conversion done here, once (floats for the
numbers and the terminal flags, ``int64`` timesteps, a ``bool`` mask; observations as stored,
BEV ``uint8`` until the model normalizes it). ``.to(device)`` moves the whole batch; the trainer
calls it once per batch, so algorithms never move or convert batch tensors themselves.
Each sampler names its batch type (``sampler.batch_type``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Self

import torch
from torch.utils.data import default_collate

Tensor = torch.Tensor


def _observations(batch: Mapping[str, Tensor], prefix: str) -> dict[str, Tensor]:
    """``{m: batch["<prefix>/<m>"]}`` in the sampler's modality order."""
    head = f"{prefix}/"
    return {key[len(head) :]: value for key, value in batch.items() if key.startswith(head)}


def _move(value: Any, device: torch.device | str) -> Any:
    if isinstance(value, Tensor):
        return value.to(device, non_blocking=True)
    if isinstance(value, dict):
        return {k: v.to(device, non_blocking=True) for k, v in value.items()}
    return value  # None: an optional field the batch does not have


@dataclass
class _Batch:
    """``to(device)`` over every field (tensors and per-modality dicts of tensors)."""

    def to(self, device: torch.device | str) -> Self:
        """The same batch on ``device`` (non-blocking copies; a no-op for tensors already there)."""
        moved = {f.name: _move(getattr(self, f.name), device) for f in dataclasses.fields(self)}
        return dataclasses.replace(self, **moved)


@dataclass
class TransitionBatch(_Batch):
    """Single transitions ``(s, a, r, c, s', done)`` (``TransitionSampler``), leading dim ``B``."""

    obs: dict[str, Tensor]  # modality -> [B, ...], as stored (BEV uint8)
    next_obs: dict[str, Tensor]  # modality -> [B, ...]: the next step's (or the stored final) observation
    actions: Tensor  # float [B, A]
    rewards: Tensor  # float [B]
    costs: Tensor  # float [B]
    dones: Tensor  # float [B]: 1 at a real terminal, 0 otherwise (a timeout is not one)
    timeouts: Tensor  # float [B]

    @classmethod
    def from_sampler(cls, batch: Mapping[str, Tensor]) -> TransitionBatch:
        """From a collated ``TransitionSampler`` dict (flat keys)."""
        return cls(
            obs=_observations(batch, "obs"),
            next_obs=_observations(batch, "next_obs"),
            actions=batch["actions"].float(),
            rewards=batch["rewards"].float().reshape(-1),
            costs=batch["costs"].float().reshape(-1),
            dones=batch["dones"].float().reshape(-1),
            timeouts=batch["timeouts"].float().reshape(-1),
        )

    @classmethod
    def collate(cls, items: Sequence[Mapping[str, Tensor]]) -> TransitionBatch:
        """Sampler items -> one batch (``default_collate``, then ``from_sampler``)."""
        return cls.from_sampler(default_collate(list(items)))


# The per-episode fields an algorithm may ask the sequence sampler to hand each window
# (``Algorithm.episode_fields`` -> ``SequenceSampler(episode_fields=)`` -> a float [B] field of
# ``SequenceBatch`` of the same name).
EPISODE_FIELDS = ("episode_imitated", "episode_pace_kph")


@dataclass
class SequenceBatch(_Batch):
    """Left-padded windows of ``H`` steps (``SequenceSampler``), leading dims ``[B, H]``; the
    last position is always a real step, ``mask`` marks the real ones (padding is zeros)."""

    obs: dict[str, Tensor]  # modality -> [B, H, ...], as stored (BEV uint8)
    next_obs: dict[str, Tensor]  # modality -> [B, H, ...]: the next step (at the end, the final obs)
    actions: Tensor  # float [B, H, A]
    rewards: Tensor  # float [B, H]
    costs: Tensor  # float [B, H]
    rtg: Tensor  # float [B, H]: reward-to-go from that step to the episode end, times reward_scale
    ctg: Tensor  # float [B, H]: cost-to-go, times cost_scale
    next_rtg: Tensor  # float [B, H]: the value at t + 1 (0 after the last step)
    next_ctg: Tensor  # float [B, H]
    timesteps: Tensor  # int64 [B, H]: step within the episode
    mask: Tensor  # bool [B, H]: True = real step
    dones: Tensor  # float [B, H]: 1 at a real terminal
    timeouts: Tensor  # float [B, H]
    # The window's whole-episode outcome in raw units (CDT relabels on the episodes' frontier);
    # None in a hand-made batch that has no episode behind it.
    episode_return: Tensor | None = None  # float [B]
    episode_cost: Tensor | None = None  # float [B]
    # Per-episode values an algorithm asks the sampler for (``Algorithm.episode_fields``; the
    # names are ``EPISODE_FIELDS``); None where the algorithm asked for none.
    # 1 where the policy imitates the window's episode, 0 where it does not (FUSION's imitate_levels).
    episode_imitated: Tensor | None = None  # float [B]
    # The pace (km/h) the window's driver aimed for (FUSION's pace_input).
    episode_pace_kph: Tensor | None = None  # float [B]
    # Steps from each step to the episode's next collision or departure (0: at this step; inf: none
    # follows): FUSION's hazard head learns "a crash within k steps" from it.
    steps_to_crash: Tensor | None = None  # float [B, H]

    @classmethod
    def from_sampler(cls, batch: Mapping[str, Tensor]) -> SequenceBatch:
        """From a collated ``SequenceSampler`` dict (flat keys)."""

        def optional(key: str) -> Tensor | None:
            return batch[key].float() if key in batch else None

        return cls(
            obs=_observations(batch, "obs"),
            next_obs=_observations(batch, "next_obs"),
            actions=batch["actions"].float(),
            rewards=batch["rewards"].float(),
            costs=batch["costs"].float(),
            rtg=batch["rtg"].float(),
            ctg=batch["ctg"].float(),
            next_rtg=batch["next_rtg"].float(),
            next_ctg=batch["next_ctg"].float(),
            timesteps=batch["timesteps"].long(),
            mask=batch["mask"].bool(),
            dones=batch["dones"].float(),
            timeouts=batch["timeouts"].float(),
            episode_return=optional("episode_return"),
            episode_cost=optional("episode_cost"),
            **{name: optional(name) for name in EPISODE_FIELDS},
            steps_to_crash=optional("steps_to_crash"),
        )

    @classmethod
    def collate(cls, items: Sequence[Mapping[str, Tensor]]) -> SequenceBatch:
        """Sampler items -> one batch (``default_collate``, then ``from_sampler``)."""
        return cls.from_sampler(default_collate(list(items)))


Batch = SequenceBatch | TransitionBatch
