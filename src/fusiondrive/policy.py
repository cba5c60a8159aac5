"""The one policy interface every evaluator drives.

FUSION, every baseline and the IDM experts act through ``Policy``, so the evaluator has one
code path for all of them. Observations and actions are batched over ``B`` environments that
start their episodes together (``reset``); a policy keeps whatever context it needs.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from typing import Any

import numpy as np

from fusiondrive.errors import UserError
from fusiondrive.spec import ACTION_COMPONENTS

# How an ensemble's executed action combines its members' proposals: ``mean`` averages them;
# ``cautious`` averages the steering and takes the lowest throttle (the most careful member's).
ENSEMBLE_ACTIONS = ("mean", "cautious")
DEFAULT_ENSEMBLE_ACTION = "cautious"  # an ensemble of runs, and FusionConfig.ensemble_action
_THROTTLE = ACTION_COMPONENTS.index("throttle")


def combine_actions(proposals: np.ndarray, rule: str) -> np.ndarray:
    """``proposals [members, B, A]`` -> the executed actions ``[B, A]`` under ``rule``."""
    if rule not in ENSEMBLE_ACTIONS:
        raise ValueError(f"an ensemble action must be one of {ENSEMBLE_ACTIONS}, got {rule!r}")
    executed = proposals.mean(axis=0)
    if rule == "cautious":
        executed[:, _THROTTLE] = proposals[:, :, _THROTTLE].min(axis=0)
    return executed.astype(np.float32)


class Policy(abc.ABC):
    """Acts in ``B`` environments at once.

    Call order per episode: ``reset``, then per step ``act`` -> env.step -> ``observe``.
    """

    @abc.abstractmethod
    def reset(
        self,
        batch_size: int = 1,
        *,
        target_return: float | None = None,
        cost_budget: float | None = None,
        envs: Sequence[Any] | None = None,
    ) -> None:
        """Start new episodes. ``target_return``/``cost_budget`` condition return-conditioned
        policies (``None`` = the policy's documented default); ``envs`` is only read by
        privileged policies such as the IDM expert."""

    @abc.abstractmethod
    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Map batched observations ``{modality: [B, ...]}`` to actions ``[B, 2]`` in [-1, 1]."""

    def observe(self, rewards: np.ndarray, costs: np.ndarray) -> None:  # noqa: B027 - optional hook
        """Receive the reward and cost ``[B]`` of the step just taken (default: ignore)."""

    # Observation modalities the policy reads beyond those of its data (e.g. a guard's input that
    # its model was not trained on); the evaluator asks the environment for them too.
    extra_modalities: tuple[str, ...] = ()

    # Whether the policy's memory holds its own past actions (a sequence model's context). Such a
    # policy implements ``executed``; a memoryless one may leave both as they are.
    remembers_actions: bool = False

    def executed(self, actions: np.ndarray) -> None:
        """Between ``act`` and ``observe``: the actions ``[B, A]`` the environments really took
        when they differ from what ``act`` returned (an ensemble executes a combination of its
        members' proposals), so the policy's memory shows what was done."""
        if self.remembers_actions:
            raise NotImplementedError(f"{type(self).__name__} remembers its actions but has no executed()")

    def set_default_cost_budget(self, cost_budget: float) -> None:
        """The ``C0`` that ``reset`` uses when given none (a budget calibrated on validation
        seeds). Only budget-conditioned policies take one."""
        raise TypeError(f"{type(self).__name__} is not conditioned on a cost budget")

    # An ensemble's size, the members that act and how their actions combine (None: a single
    # model); ensembles override all three.
    ensemble_size: int = 1
    member_indices: tuple[int, ...] | None = None
    ensemble_action: str | None = None

    def select_members(self, indices: Sequence[int]) -> None:
        """Act with only these members of an ensemble (chosen on validation seeds)."""
        raise UserError(
            f"{type(self).__name__} is a single model, not an ensemble; members {list(indices)} need "
            "a run trained with ensemble_size > 1 (e.g. fusion --preset cpu-ensemble)"
        )


class BudgetConditionedPolicy(Policy):
    """A policy conditioned on a cost budget ``C0``: ``reset(cost_budget=None)`` uses
    ``default_cost_budget``, which a calibration may replace."""

    default_cost_budget: float

    def set_default_cost_budget(self, cost_budget: float) -> None:
        self.default_cost_budget = float(cost_budget)


class EnsemblePolicy(Policy):
    """Several policies acting as one: each member proposes an action, the executed action
    combines the proposals (``combine_actions`` with ``rule``), and every member that remembers
    its actions is told what was executed, so no member conditions on an action that never
    happened. The members may be the models of one ensemble run or independently trained runs of
    any method (``fusiondrive evaluate RUN1,RUN2,...``); ``select_members`` restricts acting to a
    subset."""

    def __init__(self, members: Sequence[Policy], rule: str):
        if not members:
            raise ValueError("an ensemble needs at least one member")
        if rule not in ENSEMBLE_ACTIONS:
            raise ValueError(f"ensemble_action must be one of {ENSEMBLE_ACTIONS}, got {rule!r}")
        self.ensemble_action = rule
        self.all_members = list(members)
        self.ensemble_size = len(members)
        self.member_indices = tuple(range(len(members)))
        self.remembers_actions = any(m.remembers_actions for m in members)
        self.extra_modalities = tuple(dict.fromkeys(m for member in members for m in member.extra_modalities))

    @property
    def members(self) -> list[Policy]:
        """The members that act."""
        return [self.all_members[i] for i in self.member_indices]

    def select_members(self, indices: Sequence[int]) -> None:
        chosen = tuple(int(i) for i in indices)
        size = self.ensemble_size
        if not chosen or len(set(chosen)) != len(chosen) or not all(0 <= i < size for i in chosen):
            raise UserError(
                f"members {list(chosen)} are not a non-empty set of distinct member indices of this "
                f"ensemble of {size}; choose from 0..{size - 1}, e.g. --members 0,2"
            )
        self.member_indices = chosen

    def reset(
        self,
        batch_size: int = 1,
        *,
        target_return: float | None = None,
        cost_budget: float | None = None,
        envs: Sequence[Any] | None = None,
    ) -> None:
        for member in self.members:
            member.reset(batch_size, target_return=target_return, cost_budget=cost_budget, envs=envs)

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        proposals = np.stack([member.act(obs) for member in self.members])  # [members, B, A]
        executed = combine_actions(proposals, self.ensemble_action)
        self.executed(executed)
        return executed

    def executed(self, actions: np.ndarray) -> None:
        for member in self.members:
            member.executed(actions)

    def observe(self, rewards: np.ndarray, costs: np.ndarray) -> None:
        for member in self.members:
            member.observe(rewards, costs)

    def set_default_cost_budget(self, cost_budget: float) -> None:
        """Every budget-conditioned member takes it; an ensemble with none of them refuses it."""
        conditioned = [m for m in self.all_members if isinstance(m, BudgetConditionedPolicy)]
        if not conditioned:
            raise TypeError(f"no member of this ensemble is conditioned on a cost budget: {self.all_members}")
        for member in conditioned:
            member.set_default_cost_budget(cost_budget)
