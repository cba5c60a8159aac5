"""CDT: the Constrained Decision Transformer (Liu et al., 2023), built to OSRL's recipe.

Per timestep the tokens are ``R_t, C_t, s_t, a_t`` (scaled reward-to-go, cost token, encoded
state, action), embedded with a timestep embedding and run through the shared causal
transformer (``models.transformer``) and state encoder (``models.encoders``). On a batch of
left-padded windows (padding masked everywhere):

- Policy (state-token output, tanh-squashed Gaussian): ``L_act = -log pi(a_t | ...)`` with the
  tanh-corrected log-probability, minus ``alpha H(pi)``, the entropy (estimated with
  ``-log pi`` of a reparameterized sample); the temperature ``alpha`` is learned so that the
  entropy tracks ``target_entropy`` (``L_alpha = alpha (H - target)``, H detached).
- Cost prediction (action-token output): ``L_cost = (c_hat_t - c_t * cost_scale)^2``.
- ``L = L_act - alpha H + w_cost L_cost``.

The data recipe (OSRL's):

- Cost-weighted trajectory sampling (``sample_weights``): an episode's steps are drawn with
  weight ``max(0, c_max - C_episode)`` (no floor: episodes costing ``c_max`` or more are never
  drawn as themselves), plus the mass of its relabelled copies (below).
- Pareto relabelling (``RelabelTable``): per road, the reward/cost frontier of the episode table
  (``DataSpec.episode_outcomes``) is ``F(c) = max {R_e : C_e <= c}``. Targets ``(C*, R*)`` are
  drawn with ``C*`` uniform over the road's cost range and ``R* = F(C*) + U(0, 1) *
  relabel_return_gap * (return range)``, on or above the frontier; each is attached to the
  nearest (range-normalized) episode of that road with ``C_e <= C*``. Each target is a copy of
  its episode sampled with weight ``max(0, c_max - C*)``; the copies hold ``augment_prob`` of
  the sampling mass (``sample_weights`` rescales the episodes with copies so that this holds
  per drawn window, given the episode lengths). A drawn window of an attached episode is
  relabelled with its copies' share of that episode's mass, with one of its targets, by
  shifting every real return token by ``R* - R_e`` and every cost-to-go by ``C* - C_e`` (both
  scaled): the window then asks for a target on/above the frontier that its real behaviour
  (cost ``C_e <= C*``) meets.
- Cost-token transform (``cost_token``): ``"remaining"`` (default) feeds the scaled cost-to-go;
  ``"reversed"`` (OSRL) feeds ``(cost_offset - C_t) * cost_scale``, so a tight budget is a large
  input (at kappa = 1 the offset swamps the budget in the embedding's LayerNorm; see
  docs/baselines.md).

Acting: ``reset`` sets ``C_0`` (default: kappa) and ``R_0`` (default: the frontier's return at
``C_0`` on the env's road, all roads when unknown); ``observe`` subtracts each step's reward and
cost; ``act`` reruns the last ``H`` steps (the current one included) and takes ``tanh(mean)``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from fusiondrive.algos.base import (
    LR_DECAYS,
    TOKEN_TRANSFORMS,
    Algorithm,
    TransformerConfig,
    context_history,
    token_input,
)
from fusiondrive.algos.registry import register
from fusiondrive.data.batch import SequenceBatch
from fusiondrive.errors import UserError
from fusiondrive.models.encoders import LIDAR_ENCODERS, EncoderConfig, StateEncoder
from fusiondrive.models.heads import PolicyHead
from fusiondrive.models.normalize import ObsNormalizer
from fusiondrive.models.optim import adamw, clip_and_step, minimize, scheduled_lr, set_lr
from fusiondrive.models.transformer import CausalTransformer
from fusiondrive.policy import BudgetConditionedPolicy
from fusiondrive.spec import DataSpec

# atanh is infinite at |a| = 1 and expert data brakes fully; take the likelihood just inside.
ACTION_LIKELIHOOD_LIMIT = 0.999
TOKEN_KINDS = ("rtg", "ctg", "state", "action")
COST_TOKENS = ("remaining", "reversed")
# The relabel targets are a fixed function of the episode table (sample_weights and the
# algorithm build the same table independently).
RELABEL_SEED = 0


@dataclass
class CDTConfig(TransformerConfig):
    """CDT's own fields and defaults; the transformer, state encoder, token scales, AdamW settings
    and initial tokens are ``TransformerConfig``'s (``target_return`` None: the frontier's return
    at C_0; ``cost_budget`` None: kappa)."""

    lr: float = 1e-4
    context_length: int = 10  # H, steps per window
    cost_weight: float = 0.1  # w_cost
    target_entropy: float | None = None  # None: -action_dim
    init_temperature: float = 0.1
    temperature_lr: float = 1e-4
    # Episode sampling weight max(0, c_max - C_episode) (OSRL: 70 for budgets 10-40); None: uniform.
    c_max: float | None = 10.0
    augment_prob: float = 0.2  # relabelled copies' share of trajectories (0: off), as OSRL counts
    relabel_targets: int = 256  # targets (C*, R*) drawn over all roads, split by episode count
    relabel_return_gap: float = 0.1  # R* - F(C*) up to this share of the road's return range
    cost_token: str = "remaining"  # "remaining": C_t; "reversed": cost_offset - C_t (OSRL: 50 - C)
    cost_offset: float = 10.0
    # What the R and C embeddings read of their tokens (algos.base.token_input). OSRL's is linear.
    token_transform: str = "linear"
    # OSRL's cat_cost_feat (an option there, on here): the cost token's embedding (detached) is
    # concatenated to the state token's output before the policy head, a path from the budget to
    # the action that attention cannot ignore. Without it the budget did not bind on validation
    # seeds (docs/baselines.md, "cdt").
    cat_cost_feat: bool = True

    def __post_init__(self) -> None:
        checks = [
            (self.embed_dim % self.n_heads == 0, f"embed_dim {self.embed_dim} must be divisible by n_heads"),
            (self.lidar_encoder in LIDAR_ENCODERS, f"lidar_encoder must be one of {LIDAR_ENCODERS}"),
            (0.0 <= self.augment_prob < 1.0, f"augment_prob must be in [0, 1), got {self.augment_prob}"),
            (self.cost_token in COST_TOKENS, f"cost_token must be one of {COST_TOKENS}"),
            (self.token_transform in TOKEN_TRANSFORMS, f"token_transform must be one of {TOKEN_TRANSFORMS}"),
            (self.c_max is None or self.c_max > 0, f"c_max must be positive or null, got {self.c_max}"),
            (self.relabel_targets >= 1, "relabel_targets must be >= 1"),
            (self.relabel_return_gap >= 0, "relabel_return_gap must be >= 0"),
            (self.lr_decay in LR_DECAYS, f"lr_decay must be one of {LR_DECAYS}"),
        ]
        for ok, message in checks:
            if not ok:
                raise UserError(f"bad CDTConfig: {message}")


# -- the episode table's frontier and the relabel targets ---------------------------------------
def pareto_frontier(costs: np.ndarray, returns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The frontier points ``(cost, return)``, cost ascending, return strictly rising: each is
    an episode that no episode of at most its cost beats in return."""
    costs, returns = np.asarray(costs, np.float64), np.asarray(returns, np.float64)
    order = np.lexsort((-returns, costs))
    best = np.maximum.accumulate(returns[order])
    keep = np.r_[True, best[1:] > best[:-1]]
    return costs[order][keep], best[keep]


def frontier_return(front_costs: np.ndarray, front_returns: np.ndarray, cost: Any) -> np.ndarray:
    """``F(c) = max {R_e : C_e <= c}`` (-inf below the cheapest episode)."""
    index = np.searchsorted(front_costs, np.asarray(cost, np.float64), side="right") - 1
    return np.where(index >= 0, front_returns[np.maximum(index, 0)], -np.inf)


def outcome_table(outcomes: dict[str, list[list[float]]]) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Roads (sorted) and the flat ``[N, 2]`` (cost, return) rows with each row's road index;
    rows are road by road in sorted road order, each road's episodes in dataset order."""
    roads = sorted(outcomes)
    rows = [np.asarray(outcomes[r], np.float64).reshape(-1, 2) for r in roads]
    road_of = np.concatenate([np.full(len(r), i) for i, r in enumerate(rows)]) if rows else np.zeros(0, int)
    table = np.concatenate(rows) if rows else np.zeros((0, 2))
    return roads, table, road_of.astype(np.int64)


@dataclass
class RelabelTable:
    """OSRL's Pareto augmentation, precomputed from the episode table.

    ``rows`` ``[N, 2]`` (cost, return) per episode; ``target_cost/target_return/target_row``
    ``[M]``: each target and the row of the episode it is attached to; ``targets_per_row`` ``[N]``.
    """

    roads: list[str]
    rows: np.ndarray
    road_of: np.ndarray
    target_cost: np.ndarray
    target_return: np.ndarray
    target_row: np.ndarray

    @property
    def targets_per_row(self) -> np.ndarray:
        return np.bincount(self.target_row, minlength=len(self.rows))

    @classmethod
    def build(
        cls, outcomes: dict[str, list[list[float]]], num_targets: int, return_gap: float
    ) -> RelabelTable:
        roads, rows, road_of = outcome_table(outcomes)
        rng = np.random.default_rng(RELABEL_SEED)
        t_cost, t_return, t_row = [], [], []
        for i in range(len(roads)):
            members = np.flatnonzero(road_of == i)
            c, r = rows[members, 0], rows[members, 1]
            count = max(1, int(math.ceil(num_targets * len(members) / max(1, len(rows)))))
            front_c, front_r = pareto_frontier(c, r)
            span_c = max(float(c.max() - c.min()), 1e-6)
            span_r = max(float(r.max() - r.min()), 1e-6)
            cost = rng.uniform(c.min(), c.max(), count) if span_c > 1e-6 else np.full(count, c.min())
            ret = frontier_return(front_c, front_r, cost) + rng.uniform(0.0, 1.0, count) * return_gap * span_r
            # Nearest episode (range-normalized distance) among those that meet the target cost.
            dist = ((cost[:, None] - c[None]) / span_c) ** 2 + ((ret[:, None] - r[None]) / span_r) ** 2
            dist = np.where(c[None] <= cost[:, None], dist, np.inf)
            t_cost.append(cost)
            t_return.append(ret)
            t_row.append(members[dist.argmin(1)])

        def cat(parts: list[np.ndarray], dtype: Any) -> np.ndarray:
            return np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype)

        return cls(
            roads, rows, road_of, cat(t_cost, np.float64), cat(t_return, np.float64), cat(t_row, np.int64)
        )

    def base_weights(self, c_max: float | None) -> np.ndarray:
        """Per-step sampling weight of each row's own (unrelabelled) windows."""
        if c_max is None:
            return np.ones(len(self.rows))
        return np.maximum(0.0, c_max - self.rows[:, 0])

    def target_weights(self, c_max: float | None) -> np.ndarray:
        """Each target's copy weight, ``max(0, c_max - C*)`` (a copy is sampled by its new cost)."""
        if c_max is None:
            return np.ones(len(self.target_row))
        return np.maximum(0.0, c_max - self.target_cost)

    def copy_weights(self, c_max: float | None, augment_prob: float) -> np.ndarray:
        """Per-step sampling weight of each row's relabelled copies: ``lam`` times the sum of its
        targets' weights, ``lam`` set so the copies hold ``augment_prob`` of the mass (episodes
        counted equal; ``CDT.sample_weights`` corrects for the lengths)."""
        base, target = self.base_weights(c_max), self.target_weights(c_max)
        if augment_prob <= 0 or target.sum() <= 0 or base.sum() <= 0:
            return np.zeros(len(self.rows))
        lam = augment_prob / (1.0 - augment_prob) * base.sum() / target.sum()
        return np.bincount(self.target_row, weights=target, minlength=len(self.rows)) * lam

    def relabel_probability(self, c_max: float | None, augment_prob: float) -> np.ndarray:
        """Per row: the chance that one of its drawn windows is a relabelled copy."""
        base, copies = self.base_weights(c_max), self.copy_weights(c_max, augment_prob)
        total = base + copies
        return np.divide(copies, total, out=np.zeros_like(total), where=total > 0)


def dataset_outcomes(dataset: Any) -> tuple[dict[str, list[list[float]]], np.ndarray]:
    """``DataSpec.episode_outcomes`` of an open dataset and each episode's row in
    ``outcome_table`` order (the same rounding, so both sides build the same table)."""
    roads = [r.decode() if isinstance(r, bytes) else str(r) for r in dataset.episode_roads]
    outcomes: dict[str, list[list[float]]] = {}
    position = np.zeros(len(roads), np.int64)
    pairs = zip(roads, dataset.episode_costs, dataset.episode_returns, strict=True)
    for e, (road, cost, ret) in enumerate(pairs):
        position[e] = len(outcomes.setdefault(road, []))
        outcomes[road].append([round(float(cost), 4), round(float(ret), 4)])
    offsets, total = {}, 0
    for road in sorted(outcomes):
        offsets[road] = total
        total += len(outcomes[road])
    row_of = np.array([offsets[r] for r in roads], np.int64) + position
    return outcomes, row_of


def relabel_windows(
    rtg: torch.Tensor,
    ctg: torch.Tensor,
    mask: torch.Tensor,
    episode_return: torch.Tensor,
    episode_cost: torch.Tensor,
    table: dict[str, torch.Tensor],
    reward_scale: float,
    cost_scale: float,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pareto relabelling of windows ``[B, H]`` (scaled tokens) from their episodes' outcomes ``[B]``
    (raw units). ``table``: tensors ``rows [N, 2]``, ``probability [N]``, ``first [N]``,
    ``count [N]`` (each row's targets are ``target_cost/target_return[first : first + count]``).

    Returns ``(rtg, ctg, relabelled [B] bool, target [B, 2] raw (cost, return), NaN when kept)``.
    """
    rows = table["rows"]
    # The window's episode = its row (its outcome is in the table; nearest guards the rounding).
    distance = (episode_cost[:, None] - rows[None, :, 0]).abs()
    distance = distance + (episode_return[:, None] - rows[None, :, 1]).abs()
    row = distance.argmin(1)
    draw = torch.rand(row.shape, generator=generator, device=rtg.device)
    relabelled = (draw < table["probability"][row]) & (table["count"][row] > 0)
    pick = torch.rand(row.shape, generator=generator, device=rtg.device)
    count = table["count"][row]
    index = table["first"][row] + (pick * count).long().clamp_max(count - 1).clamp_min(0)
    index = index.clamp(0, max(len(table["target_cost"]) - 1, 0))
    target_cost = torch.where(relabelled, table["target_cost"][index], episode_cost)
    target_return = torch.where(relabelled, table["target_return"][index], episode_return)
    real = mask.to(rtg.dtype)
    rtg = rtg + ((target_return - episode_return) * reward_scale)[:, None] * real
    ctg = ctg + ((target_cost - episode_cost) * cost_scale)[:, None] * real
    nan = torch.full_like(target_cost, float("nan"))
    target = torch.stack(
        [torch.where(relabelled, target_cost, nan), torch.where(relabelled, target_return, nan)], 1
    )
    return rtg, ctg, relabelled, target


def cost_tokens(ctg: torch.Tensor, config: CDTConfig) -> torch.Tensor:
    """The model's cost input from the scaled cost-to-go (``cost_token``)."""
    if config.cost_token == "reversed":
        return config.cost_offset * config.cost_scale - ctg
    return ctg


# -- model --------------------------------------------------------------------------------------
class CDTModel(nn.Module):
    def __init__(self, config: CDTConfig, spec: DataSpec):
        super().__init__()
        self.modalities = tuple(config.modalities)
        width = config.embed_dim
        self.normalizer = ObsNormalizer(
            DataSpec(
                modalities=self.modalities,
                obs_shapes={m: spec.obs_shapes[m] for m in self.modalities},
                obs_mean={m: v for m, v in spec.obs_mean.items() if m in self.modalities},
                obs_std={m: v for m, v in spec.obs_std.items() if m in self.modalities},
            )
        )
        self.encoder = StateEncoder(
            EncoderConfig(
                modalities=self.modalities,
                feature_dim=config.feature_dim,
                latent_dim=config.latent_dim,
                hidden=config.encoder_hidden,
                lidar_encoder=config.lidar_encoder,
            ),
            spec.obs_shapes,
        )
        sizes = {"rtg": 1, "ctg": 1, "state": config.latent_dim, "action": spec.action_dim}
        self.embed = nn.ModuleDict({k: nn.Linear(sizes[k], width) for k in TOKEN_KINDS})
        self.max_timestep = int(spec.horizon)
        self.embed_time = nn.Embedding(self.max_timestep + 1, width)
        self.embed_ln = nn.LayerNorm(width)
        self.transformer = CausalTransformer(width, config.n_layers, config.n_heads, config.dropout)
        self.cat_cost_feat = config.cat_cost_feat
        self.token_transform = config.token_transform
        self.policy_head = PolicyHead(2 * width if config.cat_cost_feat else width, spec.action_dim)
        self.cost_head = nn.Linear(width, 1)

    def encode(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """``{m: [B, H, ...]}`` -> ``[B, H, latent]``."""
        size, horizon = next(iter(obs.values())).shape[:2]
        flat = {m: obs[m].flatten(0, 1) for m in self.modalities}
        return self.encoder(self.normalizer(flat)).view(size, horizon, -1)

    def forward(self, rtg, ctg, latent, actions, timesteps, mask, return_attention=False):
        """Windows ``[B, H]`` -> (policy-head inputs, action-token outputs, attention).

        ``ctg`` is the cost token (after ``cost_tokens``). The policy-head input is the state
        token's output, with the cost token's embedding (detached, as in OSRL) appended when
        ``cat_cost_feat``. Without attention maps the last layer computes only the state and
        action rows, the only outputs read."""
        size, horizon = mask.shape
        kinds = len(TOKEN_KINDS)
        time = self.embed_time(timesteps.long().clamp(0, self.max_timestep))
        embeds = [
            self.embed["rtg"](token_input(rtg, self.token_transform).unsqueeze(-1)),
            self.embed["ctg"](token_input(ctg, self.token_transform).unsqueeze(-1)),
            self.embed["state"](latent),
            self.embed["action"](actions),
        ]
        # One LayerNorm over every token (the shared embed_ln), the time embedding broadcast.
        tokens = self.embed_ln(torch.stack(embeds, dim=2) + time.unsqueeze(2))
        key_mask = mask.unsqueeze(-1).expand(size, horizon, kinds).reshape(size, horizon * kinds)
        if return_attention:
            hidden, attention, _ = self.transformer(
                tokens.reshape(size, horizon * kinds, -1), key_mask, return_attention=True
            )
            hidden = hidden.view(size, horizon, kinds, -1)
            return self._policy_input(hidden[:, :, 2], embeds[1]), hidden[:, :, 3], attention
        base = torch.arange(horizon, device=mask.device) * kinds
        rows = torch.stack([base + 2, base + 3], dim=1).flatten()  # state, action of each step
        hidden, _, _ = self.transformer(tokens.reshape(size, horizon * kinds, -1), key_mask, last_rows=rows)
        hidden = hidden.view(size, horizon, 2, -1)
        return self._policy_input(hidden[:, :, 0], embeds[1]), hidden[:, :, 1], None

    def _policy_input(self, state_out: torch.Tensor, cost_embed: torch.Tensor) -> torch.Tensor:
        if not self.cat_cost_feat:
            return state_out
        return torch.cat([state_out, cost_embed.detach()], dim=-1)


@register("cdt")
class CDT(Algorithm):
    description = (
        "Constrained Decision Transformer (OSRL recipe): cost-weighted sampling, Pareto relabelling, "
        "entropy-regularized actor"
    )
    config_cls = CDTConfig

    def __init__(self, config: CDTConfig, spec: DataSpec, device="cpu"):
        super().__init__(config, spec, device)
        self.model = CDTModel(config, spec).to(self.device)
        self.target_entropy = (
            -float(spec.action_dim) if config.target_entropy is None else config.target_entropy
        )
        self.log_temperature = torch.tensor(
            math.log(config.init_temperature), device=self.device, requires_grad=True
        )
        self.optimizer = adamw(self.model.parameters(), config.lr, config.weight_decay)
        self.temperature_optimizer = torch.optim.Adam([self.log_temperature], lr=config.temperature_lr)
        self.relabel = RelabelTable.build(
            spec.episode_outcomes, config.relabel_targets, config.relabel_return_gap
        )
        # Targets a copy could be drawn for (positive copy weight), sorted by row; a relabelled
        # window takes one of its row's uniformly.
        usable = np.flatnonzero(self.relabel.target_weights(config.c_max) > 0)
        by_row = usable[np.argsort(self.relabel.target_row[usable], kind="stable")]
        counts = np.bincount(self.relabel.target_row[usable], minlength=len(self.relabel.rows))

        def as_tensor(x: Any, dtype: torch.dtype = torch.float32) -> torch.Tensor:
            return torch.as_tensor(x, dtype=dtype, device=self.device)

        self.relabel_tensors = {
            "rows": as_tensor(self.relabel.rows),
            "probability": as_tensor(self.relabel.relabel_probability(config.c_max, config.augment_prob)),
            # Targets sorted by row: row i's are [first[i], first[i] + count[i]).
            "first": as_tensor(np.r_[0, np.cumsum(counts)[:-1]] if len(counts) else counts, torch.long),
            "count": as_tensor(counts, torch.long),
            "target_cost": as_tensor(self.relabel.target_cost[by_row]),
            "target_return": as_tensor(self.relabel.target_return[by_row]),
        }

    @classmethod
    def budget_conditioned(cls, config: CDTConfig) -> bool:
        return True

    @classmethod
    def sample_weights(cls, dataset: Any, config: CDTConfig, episodes: np.ndarray) -> np.ndarray | None:
        """Per-step weight of each training episode: ``max(0, c_max - C_e)`` plus its relabelled
        copies' weight (``RelabelTable.copy_weights``). Episodes with copies are then scaled by
        one common factor (their per-window relabel probability is unchanged) so the relabelled
        windows are ``augment_prob`` of all drawn windows given the episode lengths."""
        outcomes, row_of = dataset_outcomes(dataset)
        table = RelabelTable.build(outcomes, config.relabel_targets, config.relabel_return_gap)
        rows = row_of[np.asarray(episodes, np.int64)]
        base = table.base_weights(config.c_max)[rows]
        copies = table.copy_weights(config.c_max, config.augment_prob)[rows]
        weights = base + copies
        if len(weights) and weights.sum() <= 0:
            raise UserError(
                f"cdt: every training episode costs at least c_max={config.c_max}; "
                "raise it with --set c_max=..."
            )
        lengths = np.asarray(dataset.episode_lengths, np.float64)[np.asarray(episodes, np.int64)]
        attached = copies > 0
        relabel_mass = float((copies * lengths)[attached].sum())
        attached_mass = float((weights * lengths)[attached].sum())
        other_mass = float((weights * lengths)[~attached].sum())
        share = config.augment_prob
        if share > 0 and other_mass > 0 and relabel_mass > share * attached_mass:
            # s X / (s Y + Z) = share for X relabelled and Y total mass of attached, Z the rest.
            weights[attached] *= share * other_mass / (relabel_mass - share * attached_mass)
        return weights

    def relabel_batch(self, batch: SequenceBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(rtg, ctg, relabelled)`` of a batch (scaled, before the cost transform); batches
        without the episode outcomes (hand-made ones) are kept as they are."""
        rtg, ctg = batch.rtg, batch.ctg
        keep = torch.zeros(rtg.shape[0], dtype=torch.bool, device=rtg.device)
        if self.config.augment_prob <= 0 or batch.episode_return is None or not len(self.relabel.rows):
            return rtg, ctg, keep
        c = self.config
        rtg, ctg, relabelled, _ = relabel_windows(
            rtg,
            ctg,
            batch.mask,
            batch.episode_return,
            batch.episode_cost,
            self.relabel_tensors,
            c.reward_scale,
            c.cost_scale,
        )
        return rtg, ctg, relabelled

    def losses(self, batch: SequenceBatch, augment: bool) -> dict[str, torch.Tensor]:
        c = self.config
        if augment:
            rtg, ctg, relabelled = self.relabel_batch(batch)
        else:
            rtg, ctg = batch.rtg, batch.ctg
            relabelled = torch.zeros(rtg.shape[0], dtype=torch.bool, device=rtg.device)
        latent = self.model.encode(batch.obs)
        state_out, action_out, _ = self.model(
            rtg, cost_tokens(ctg, c), latent, batch.actions, batch.timesteps, batch.mask
        )
        weights = batch.mask.float()
        count = weights.sum().clamp_min(1.0)
        dist = self.model.policy_head(state_out)
        clipped = batch.actions.clamp(-ACTION_LIKELIHOOD_LIMIT, ACTION_LIKELIHOOD_LIMIT)
        nll = (-dist.log_prob(clipped) * weights).sum() / count
        _, sample_log_prob = dist.sample_with_log_prob()
        entropy = (-sample_log_prob * weights).sum() / count
        cost_pred = self.model.cost_head(action_out).squeeze(-1)
        cost_loss = ((cost_pred - batch.costs * c.cost_scale).pow(2) * weights).sum() / count
        temperature = self.log_temperature.exp().detach()
        total = nll - temperature * entropy + c.cost_weight * cost_loss
        return {
            "total": total,
            "nll": nll,
            "entropy": entropy,
            "cost_loss": cost_loss,
            "relabelled_fraction": relabelled.float().mean(),
        }

    def update(self, batch: SequenceBatch, step: int) -> dict[str, float]:
        c = self.config
        self.model.train()
        lr = scheduled_lr(c.lr, step, c.warmup_steps, c.steps, c.lr_decay)
        set_lr(self.optimizer, lr)
        losses = self.losses(batch, augment=True)
        losses["total"].backward()
        grad_norm = clip_and_step(self.optimizer, c.grad_clip)
        temperature_loss = self.log_temperature.exp() * (losses["entropy"].detach() - self.target_entropy)
        minimize(self.temperature_optimizer, temperature_loss)
        values = torch.stack([v.detach() for v in losses.values()]).tolist()  # one conversion
        metrics = {f"loss/{k}": v for k, v in zip(losses, values, strict=True)}
        metrics.update(
            {"temperature": math.exp(self.log_temperature.item()), "lr": lr, "grad_norm": grad_norm}
        )
        return metrics

    @torch.no_grad()
    def validation_losses(self, batch: SequenceBatch) -> dict[str, float]:
        self.model.eval()
        return {f"loss/{k}": float(v) for k, v in self.losses(batch, augment=False).items()}

    @torch.no_grad()
    def attention_maps(self, batch: SequenceBatch) -> list[np.ndarray]:
        """Per layer ``[B, heads, L, L]`` (rows = query token), ``L = 4 H``."""
        self.model.eval()
        latent = self.model.encode(batch.obs)
        _, _, attention = self.model(
            batch.rtg,
            cost_tokens(batch.ctg, self.config),
            latent,
            batch.actions,
            batch.timesteps,
            batch.mask,
            return_attention=True,
        )
        return [a.cpu().numpy() for a in attention]

    def policy(self) -> CDTPolicy:
        return CDTPolicy(self.model, self.config, self.spec, self.device)

    def state_dict(self) -> dict[str, Any]:
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "log_temperature": self.log_temperature.detach().clone(),
            "temperature_optimizer": self.temperature_optimizer.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        with torch.no_grad():
            self.log_temperature.copy_(state["log_temperature"])
        self.temperature_optimizer.load_state_dict(state["temperature_optimizer"])


def data_target_return(spec: DataSpec, cost_budget: float, road: str | None) -> float:
    """R_0 on the data's frontier at the budget: the best return of an episode on ``road`` (all
    roads if unknown) costing at most ``cost_budget``; if none does, the cheapest episode's."""
    outcomes = spec.episode_outcomes
    if not outcomes:
        return float(spec.max_episode_return)
    rows = outcomes.get(road) if road is not None else None
    table = np.asarray(rows if rows else [r for rs in outcomes.values() for r in rs], np.float64)
    front_c, front_r = pareto_frontier(table[:, 0], table[:, 1])
    value = float(frontier_return(front_c, front_r, cost_budget))
    return value if math.isfinite(value) else float(front_r[0])


class CDTPolicy(BudgetConditionedPolicy):
    """Keeps the last ``H - 1`` complete steps of ``(R, C, z, a, t)`` per environment and reruns
    them with the current step: a window of ``min(t + 1, H)`` steps (``base.context_history``)."""

    def __init__(self, model: CDTModel, config: CDTConfig, spec: DataSpec, device):
        self.model = model
        self.config = config
        self.spec = spec
        self.device = torch.device(device)
        self.default_cost_budget = (
            float(config.cost_budget) if config.cost_budget is not None else spec.cost_limit
        )
        self.reset()

    def reset(self, batch_size=1, *, target_return=None, cost_budget=None, envs=None) -> None:
        c0 = self.default_cost_budget if cost_budget is None else float(cost_budget)
        if target_return is not None:
            r0 = [float(target_return)] * batch_size
        elif self.config.target_return is not None:
            r0 = [float(self.config.target_return)] * batch_size
        else:
            roads = [getattr(env, "road", None) for env in envs] if envs is not None else [None] * batch_size
            r0 = [data_target_return(self.spec, c0, road) for road in roads]
        self.batch_size = batch_size
        self.target_returns = r0
        self.rtg = torch.tensor(r0, dtype=torch.float32, device=self.device) * self.config.reward_scale
        self.ctg = torch.full((batch_size,), c0 * self.config.cost_scale, device=self.device)
        self.t = 0
        self.history: deque[dict[str, torch.Tensor]] = context_history(self.config.context_length)

    remembers_actions = True

    def executed(self, actions: np.ndarray) -> None:
        """The actions ``[B, A]`` taken at the step just acted (an ensemble's combination): the
        context's last action is set to them."""
        if self.history.maxlen == 0:
            return  # a context of one step holds no past action
        if not self.history or self.history[-1]["timestep"][0] != self.t - 1:
            raise RuntimeError("executed() belongs between act() and observe()")
        self.history[-1]["action"] = torch.as_tensor(np.asarray(actions, np.float32), device=self.device)

    def observe(self, rewards: np.ndarray, costs: np.ndarray) -> None:
        self.rtg = (
            self.rtg
            - torch.as_tensor(np.asarray(rewards, np.float32), device=self.device) * self.config.reward_scale
        )
        self.ctg = (
            self.ctg
            - torch.as_tensor(np.asarray(costs, np.float32), device=self.device) * self.config.cost_scale
        )

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        self.model.eval()
        tensors = {
            m: torch.as_tensor(np.asarray(obs[m]), device=self.device)[:, None] for m in self.model.modalities
        }
        latent = self.model.encode(tensors)[:, 0]
        size = latent.shape[0]
        if size != self.batch_size:
            raise ValueError(f"observations have batch {size} but reset() was called with {self.batch_size}")
        step = {
            "rtg": self.rtg.clone(),
            "ctg": cost_tokens(self.ctg.clone(), self.config),
            "latent": latent,
            # The current action token is not known yet; causality keeps it out of the state token's view.
            "action": torch.zeros(size, self.model.policy_head.gaussian.dim, device=self.device),
            "timestep": torch.full((size,), self.t, dtype=torch.long, device=self.device),
        }
        steps = [*self.history, step]
        window = {k: torch.stack([s[k] for s in steps], dim=1) for k in step}
        mask = torch.ones(window["rtg"].shape, dtype=torch.bool, device=self.device)
        state_out, _, _ = self.model(
            window["rtg"], window["ctg"], window["latent"], window["action"], window["timestep"], mask
        )
        action = self.model.policy_head(state_out[:, -1]).mode()
        step["action"] = action
        self.history.append(step)
        self.t += 1
        return action.cpu().numpy().astype(np.float32)
