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
