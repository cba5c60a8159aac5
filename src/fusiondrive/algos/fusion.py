"""FUSION: a safety-aware causal transformer trained with CEWM and CBL, and its online policy.

docs/fusion.md explains the model, the losses and their defaults. In short, per timestep the
tokens are ``C_t, R_t, s_t, a_t`` (cost-to-go, reward-to-go, encoded state, action):

- the state-token output gives the policy ``p(a_t | ...)`` (tanh-squashed Gaussian);
- the action-token output at ``t`` gives the reward and cost critics (``R_{t+1}``, ``C_{t+1}``)
  and one diagonal-Gaussian dynamics head per state component (``s_{t+1}^i``);
- ``L_traj = w_rtg L_rtg + w_ctg L_ctg + w_act L_act + w_dyn L_dyn`` (Gaussian NLLs), padding masked;
- CBL (Algorithm 1): each valid step is paired with a random permutation of the minibatch's steps,
  ``L_bisim = (||phi(s1) - sg(phi(s2))||_1 - d(s1, s2))^2``.

Parameters split into two groups with one AdamW each: the state encoder phi and everything else
(theta). One forward pass gives both losses; theta is stepped with grad L_traj, then phi with
grad (L_traj + w_bisim L_bisim) -- Algorithm 2's alternation, each parameter stepped once.

``ensemble_size = K > 1`` (a departure from the paper; docs/fusion.md, "Ensemble") trains K
independently initialised members round-robin, one member per update, so each member sees its own
batches and ``steps`` counts the updates of all members together. Online, the members act together
(``FusionEnsemblePolicy``): the executed action is their mean steering with their lowest throttle
(``ensemble_action: cautious``; ``mean`` averages both), and every member's history receives that
executed action. ``fusiondrive calibrate`` may drop members on validation
seeds; ``load_policy`` then acts with the members it kept.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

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
from fusiondrive.models.distributions import ACTION_LIKELIHOODS, action_distribution, gaussian_nll
from fusiondrive.models.encoders import LIDAR_ENCODERS, EncoderConfig, StateEncoder
from fusiondrive.models.heads import (
    GaussianHead,
    PolicyHead,
    bisimulation_distance,
    bisimulation_loss,
    joint_forward,
)
from fusiondrive.models.mlp import mlp
from fusiondrive.models.normalize import ObsNormalizer
from fusiondrive.models.optim import adamw, clip_and_step, scheduled_lr, set_lr
from fusiondrive.models.transformer import CausalTransformer, KVCache
from fusiondrive.policy import (
    DEFAULT_ENSEMBLE_ACTION,
    ENSEMBLE_ACTIONS,
    BudgetConditionedPolicy,
    EnsemblePolicy,
)
from fusiondrive.spec import (
    ACTION_COMPONENTS,
    IMAGE_MODALITIES,
    STATE_SPEED_INDEX,
    STEP_SECONDS,
    DataSpec,
    leader_closing_mps,
    leader_gap_m,
    leader_present,
    route_bends,
    speed_kph_from_state,
    traffic_neighbors,
)

# The tanh-Gaussian density explodes at |a| = 1 (atanh -> inf); expert data hits the limits often
# (full brake), so the likelihood is taken at actions pulled this far inside.
ACTION_LIKELIHOOD_LIMIT = 0.999
TOKEN_UPDATES = ("auto", "fusion", "dt")
PRECISIONS = ("fp32", "bf16")
# A budget's data target return counts as the frontier's best when within this share of it.
FRONTIER_RETURN_TOLERANCE = 0.01
THROTTLE = ACTION_COMPONENTS.index("throttle")
# The throttles the speed guard tries below the policy's own, highest first (-1: full brake).
GUARD_THROTTLES = (0.5, 0.25, 0.0, -0.25, -0.5, -1.0)
# The hazard head's fit (FusionConfig.hazard_horizon): hidden width, Adam step size, how many of
# the last updates its reported training loss averages, and the held-out evaluation's batch.
HAZARD_HIDDEN = 128
HAZARD_LR = 1e-3
HAZARD_REPORT_STEPS = 100
HAZARD_EVAL_BATCH = 256
ACTION_LOSSES = ("nll", "mse")
BISIM_SCALES = ("per_dim", "sum")
DYNAMICS_TARGETS = ("next", "delta")
COST_TOKENS = ("ctg", "budget")
EPISODE_WEIGHTINGS = ("uniform", "cost")
YIELD_GUARD_FALLBACKS = ("slowest", "clearest")
# What the network reads of a pace p (km/h): (p - centre) / spread, about -1..1 over the drivers'
# target speeds (20-52 km/h, the reckless to 75): a fixed scale, so a pace means the same on
# every dataset.
PACE_CENTER_KPH = 35.0
PACE_SPREAD_KPH = 15.0
# The paper's text, switch by switch: `fusion-paper` registers these on top of any preset.
PAPER_SWITCHES: dict[str, Any] = {
    "cost_token": "ctg",
    "token_transform": "linear",
    "direct_conditioning": False,
    "context_dropout": 0.0,
    "episode_weighting": "uniform",
    "target_return_quantile": None,
    "ensemble_size": 1,
    "token_update": "auto",
    "imitate_below_cost": None,
    "dynamics_target": "next",
    "budget_frontier": False,
    "speed_guard_margin_kph": None,
    "leader_guard_decel_mps2": None,
    "yield_guard_horizon_s": None,
    "pace_input": False,
    "pace_kph": None,
}
# The departures only a preset turns on (cpu-safe); the plain DT undoes them as fusion-paper does.
PRESET_SWITCHES = (
    "imitate_below_cost",
    "dynamics_target",
    "budget_frontier",
    "speed_guard_margin_kph",
    "leader_guard_decel_mps2",
    "yield_guard_horizon_s",
    "pace_input",
    "pace_kph",
)


@dataclass
class FusionConfig(TransformerConfig):
    """FUSION's own fields; the transformer, state encoder phi, token scales, AdamW settings and
    initial tokens (R0, C0) are ``TransformerConfig``'s, the window length H ``SequenceConfig``'s."""

    # switches (ablations and the plain DT)
    use_cost_token: bool = True
    use_cewm: bool = True  # False: behaviour-cloning term only (fusion-no-cewm)
    use_cbl: bool = True  # False: no bisimulation term (fusion-no-cbl)
    action_loss: str = "nll"  # "nll": Gaussian NLL (see action_likelihood); "mse": deterministic DT head
    # What the NLL measures (models.distributions.ACTION_LIKELIHOODS). "pre-tanh": a tanh-squashed
    # Gaussian fitted through atanh(a) (the paper's stochastic head), data actions pulled to +-0.999.
    # "action": a Gaussian over the action itself with mean tanh(.), whose mode is the conditional
    # mean. Acting takes tanh(mean) either way. Why it matters: docs/research/speeding-mode.md.
    action_likelihood: str = "pre-tanh"
    # L_traj weights
    w_act: float = 1.0
    w_rtg: float = 1.0
    w_ctg: float = 1.0
    w_dyn: float = 1.0
    # What the dynamics heads predict of a vector component: "next", the normalized next vector
    # s_{t+1} (paper); "delta", its change s_{t+1} - s_t (the next vector is s_t plus the
    # prediction, so CBL's W2 reads the same distribution). The change is small and action-driven
    # while s_{t+1} is mostly s_t: the "next" head of a cpu-preset run missed the next speed by
    # 5.8 km/h on held-out steps, where "the speed stays" misses by 0.4 (docs/research/speeding-cause.md).
    # Images always predict the next frame's feature.
    dynamics_target: str = "next"
    # CBL
    bisim_weight: float = 0.1
    bisim_cost_weight: float = 1.0  # lambda
    bisim_dynamics_weight: float = 0.99  # gamma
    bisim_every: int = 1
    # "per_dim": the latent distance is the mean |phi(s1) - phi(s2)| over latent dims and W2 the
    # root-mean-square over the predicted state dims, so neither side's size sets the target's
    # scale (the paper fixes no dimensions). "sum": the plain L1 norm and W2 of the formula; with
    # 259 raw state dims its W2 term (~13) swamps reward and cost and, in our runs, wiped the
    # steering information out of phi (docs/fusion.md, "CBL scale").
    bisim_scale: str = "per_dim"
    # optimization
    encoder_lr: float | None = None  # None: same as lr
    # "bf16": in training, the encoders and transformer run under bfloat16 autocast (matrix products
    # in bf16 on AMX or tensor cores; weights, optimizer state, heads and losses stay fp32); acting
    # and validation stay fp32. The
    # measured speed-up and what it does to quality: docs/research/performance.md.
    train_precision: str = "fp32"
    # -- departures from the paper's text (docs/fusion.md, "Recipe"); PAPER_SWITCHES undoes them --
    # "ctg": the C token is the cost still to come (paper). "budget": the budget still unspent,
    # B - (cost so far), for a budget B drawn per window in [C_episode, C_episode + budget_slack]:
    # every episode is a valid answer to every budget at or above its cost, so a budget of kappa
    # asks for the behaviours that stayed under kappa instead of those that crashed exactly once.
    cost_token: str = "budget"
    budget_slack: float = 1.0  # cost units
    # "log1p": the embeddings read sign(x) log1p(|x|) of the scaled token: costs-to-go span 0..100+,
    # and a linear embedding followed by LayerNorm cannot tell 0 from 0.5 once 10 and 100 set its scale.
    token_transform: str = "log1p"
    # The policy head also reads phi(s_t) and the (C_t, R_t) embedding directly, so neither the
    # current state nor the tokens can be drowned by the copied history (RADT, CDT's cat_cost_feat).
    direct_conditioning: bool = True
    # Share of windows whose context is cut to a random suffix (1..H steps): fights copycat
    # behaviour (the history reveals the demonstrator's style) and trains the episode-start regime.
    context_dropout: float = 0.5
    # "cost": windows of an episode drawn with weight max(episode_weight_floor, 1 - C_ep / c_max)
    # (CDT's cost-weighted sampling, with a floor so high-cost episodes still teach the dial).
    episode_weighting: str = "cost"
    episode_weight_cost_max: float = 10.0
    episode_weight_floor: float = 0.1
    # The action loss counts only windows of episodes whose cost is below this (cost units; None:
    # every window). The world model (CEWM) and CBL still learn from every window: the policy
    # imitates the drivers that kept the budget, the critics and dynamics learn how all of them
    # fared. Why: docs/research/speeding-mode.md (a model copied the fast drivers' throttle from
    # their states whatever its cost token said).
    imitate_below_cost: float | None = None
    # The action loss counts only windows of episodes whose driver level (the dataset's `levels`:
    # cautious, normal, aggressive, reckless; human) is one of these (None: every level); like
    # imitate_below_cost, the world model and CBL still learn from every window. Why: a model
    # takes the pace of whichever drivers it copies, and the fast drivers' clean episodes teach
    # full throttle in their states (docs/research/speeding-cause.md, sections 3 and 28).
    imitate_levels: tuple[str, ...] | None = None
    # The pace input: the R token and the policy head's direct conditioning also read the target
    # speed (km/h) the window's driver aimed for (the dataset's per-episode target_speed_kph), and
    # online the policy is told pace_kph for the whole episode. Why: from a standstill the clean
    # episodes start at throttle 0.64-0.86 (cautious drivers) or 1.0 (the others), so the first
    # action is under-determined, each training seed picks its own, and copying it sets the run's
    # pace for the episode (docs/research/speeding-cause.md, section 28). Told the pace, the first
    # action is determined by an input instead of by the seed.
    pace_input: bool = False
    pace_kph: float | None = None
    # Entries of the "state" vector phi does not read (indices, docs/env.md; they read as the
    # data's mean, 0 after normalization). The dynamics heads still predict them and the guards
    # still read the true state. Why: entries 4-6 are the steering the car holds and the last
    # action applied, which tell the policy its own previous action at every step: imitating
    # smooth drivers, "repeat the last action" explains most of each action, and a model that
    # leans on it reacts late (causal confusion, de Haan et al. 2019).
    state_input_drop: tuple[int, ...] = ()
    # Extra factor on the weight of episodes that did not reach the goal (1: none). A crash or a
    # departure costs exactly 1, so the cost weight barely separates a careful success from a
    # careless failure at a roundabout; this says which of the two to reproduce.
    episode_weight_failure: float = 1.0
    # Extra factor on the weight of episodes that kept a short gap ahead (None: none). An episode's
    # front gap g is the 5th percentile over its steps of the nearest lidar return within 15
    # degrees of the heading; its road's reference r is this quantile of the front gaps of that
    # road's episodes that reached the goal; an episode with g < r is drawn with max(floor, (g / r)^2)
    # times its weight (floor: episode_weight_floor, so the world model still sees every episode).
    # Per road, because an intersection's queue is shorter than a straight's headway. Why: among
    # the clean episodes a policy imitates, the faster drivers kept shorter gaps (on the ramp 25 m
    # against the cautious drivers' 37 m), margins that held in the data's traffic but not in
    # denser traffic (docs/research/speeding-cause.md, section 13). Needs lidar.
    episode_weight_front_gap_quantile: float | None = None
    # R0 when target_return is None: this quantile of the returns of the data's episodes on the same
    # road whose cost is <= C0 (a feasible target on the reward/cost frontier). None: the dataset's
    # best episode return (paper).
    target_return_quantile: float | None = 0.5
    # Online: ask the policy for the smallest budget at which the data's target return (see
    # target_return_quantile) stops rising, never for more (FusionPolicy.frontier_budget). False:
    # the C token starts at the requested C0 itself.
    budget_frontier: bool = False
    # Members trained round-robin and acting together online (see the module docstring); 1: one model.
    ensemble_size: int = 1
    # How an ensemble's members' proposals become the executed action. "mean": the mean of both
    # components. "cautious": the mean steering with the lowest throttle any member proposes (the
    # hardest brake). The premise of ensemble uncertainty: members agree where the data is dense
    # and disagree where it is thin (e.g. denser traffic than the data's); there, driving as slowly
    # as the most careful member is the pessimistic choice, as offline RL takes the minimum over a
    # critic ensemble. Chosen on validation seeds: docs/fusion.md, "Ensemble".
    ensemble_action: str = DEFAULT_ENSEMBLE_ACTION
    # How the online policy moves its tokens: "dt" subtracts the reward and cost just received;
    # "fusion" (Algorithm 2) takes max/min with the critics' predictions; "auto": fusion iff CEWM.
    # At C0 = 0 both hold C at 0; Algorithm 2 also never lets R fall below the reward critic's
    # estimate. The plain decrement drove at least as well at lower cost on validation seeds
    # (docs/fusion.md, "Recipe").
    token_update: str = "dt"
    # Online, a one-step lookahead with CEWM's dynamics head (None: off). A number m (km/h): the
    # policy's mode throttle and a ladder of lower throttles (GUARD_THROTTLES, same steering) each
    # go through the action token, the dynamics head predicts the next speed, and the highest
    # throttle whose predicted speed stays m below the cost's speed limit is executed (none does:
    # the one predicted slowest). Why: overspeed is the cost a trained model still pays
    # (docs/research/speeding-cause.md), and it is decided by the speed the action leads to.
    speed_guard_margin_kph: float | None = None
    # The hazard head (None: none): after the last update, a small network learns P(a collision or
    # departure within the next hazard_horizon steps | this step's observation, this action) from
    # every step of the training episodes (hazard_steps updates of the head alone). It reads the
    # current observation only (normalized vectors, phi's image features), not the history: a
    # head on the action-token output learned the crashing drivers' style from their history and
    # predicted no crash of the model's own driving. It never changes the model: the policy,
    # critics and dynamics heads are the weights training ended with. Why a hazard head at all: the
    # cost left once speeding is gone is collisions in dense traffic, and no head of CEWM predicts
    # one (docs/research/speeding-cause.md).
    hazard_horizon: int | None = None
    hazard_steps: int = 1000
    # Online (needs the hazard head): when the mode action's predicted hazard is above this
    # probability, the lower throttles of GUARD_THROTTLES (same steering) are scored too and the
    # highest one at or under it is executed (none is: the least hazardous). None: off.
    hazard_guard: float | None = None
    # Online, the leader guard (None: off): a candidate action passes when, after the step it
    # leads to, the ego could still brake its closing speed on the vehicle ahead in its lane to
    # zero at this deceleration (m/s^2) before the centre gap shrinks to leader_guard_standstill_m;
    # the next ego speed is CEWM's prediction for the action (as in the speed guard), the leader
    # is assumed to hold its speed for the step. Candidates, order and fallback are the speed
    # guard's (the mode first, then GUARD_THROTTLES; none passes: the one predicted slowest). It
    # reads the "leader" observation, which the evaluator asks the environment for when the model
    # was not trained on it. Why: the cost left in dense traffic is running into the vehicle ahead
    # at near-zero throttle (docs/research/speeding-cause.md, section 18), what the IDM drivers
    # avoid by braking for their lane's leader, and the lidar cannot say which lane a return is in.
    leader_guard_decel_mps2: float | None = None
    leader_guard_standstill_m: float = 7.0
    # Online, the yield guard (None: off): a candidate action passes when, the ego holding the next
    # speed CEWM predicts for it straight along its heading for this many seconds and every object
    # ahead of its centre or level with it (the "traffic" observation, x >= 0) holding its
    # velocity, none comes within yield_guard_radius_m of the ego's centre. Candidates, order and
    # fallback are the speed guard's. Objects behind are left out: braking cannot avoid them. It
    # reads the "traffic" observation, which the evaluator asks the environment for. Why: the
    # collisions left with the leader guard are gap acceptance at junctions and the roundabout,
    # entering while crossing or merging traffic arrives and hit from the side
    # (docs/research/speeding-cause.md, section 21), traffic the one-lane leader does not see.
    yield_guard_horizon_s: float | None = None
    yield_guard_radius_m: float = 3.0
    # What the guards execute when no candidate passes them all: "slowest" (every guard's
    # fallback: the candidate predicted slowest) or "clearest": among the candidates that pass
    # every guard but the yield guard, the one whose closest predicted approach to the traffic
    # ahead is largest (ties: the higher throttle); none passes the others either: the slowest.
    # Why: braking cannot clear a vehicle whose path comes to the ego, and stopping leaves the
    # car in that path (docs/research/speeding-cause.md, section 28).
    yield_guard_fallback: str = "slowest"
    # Online, the curve guard (None: off): a candidate action passes when the next speed CEWM
    # predicts for it, v', keeps the lateral acceleration of the bend the ego is in at or under
    # this (v'^2 / R <= a) and leaves room to slow to each bend ahead on its route at
    # curve_guard_decel_mps2 (v'^2 <= a R + 2 b d, d the distance left to the bend after the step).
    # Candidates, order and fallback are the speed guard's. It reads the "route" observation (the
    # radii of the ego's lane and the next lanes of its route), which the evaluator asks the
    # environment for. Why: the departures left at the roundabout are hard steering with the
    # throttle rising, at 24-38 km/h in the ring's exits (docs/research/speeding-cause.md, section
    # 23), and the imitated drivers do not slow for a bend (IDM keeps its target speed).
    curve_guard_lateral_mps2: float | None = None
    curve_guard_decel_mps2: float = 2.0
    # Training: keep an exponential moving average of each member's weights (this decay per
    # update; the first updates use min(decay, (1 + t) / (10 + t)) so the random start fades at
    # once) and act with it: training ends on the average, not on the last update's weights,
    # which may land anywhere in the noise of the last few hundred updates. Held-out losses
    # during training are the live weights'. None: off (the last weights act).
    ema_decay: float | None = None

    def __post_init__(self) -> None:
        checks = [
            (self.context_length >= 1, "context_length must be >= 1"),
            (self.embed_dim % self.n_heads == 0, "embed_dim must be divisible by n_heads"),
            (self.lidar_encoder in LIDAR_ENCODERS, f"lidar_encoder must be one of {LIDAR_ENCODERS}"),
            (self.token_update in TOKEN_UPDATES, f"token_update must be one of {TOKEN_UPDATES}"),
            (self.action_loss in ACTION_LOSSES, f"action_loss must be one of {ACTION_LOSSES}"),
            (
                self.action_likelihood in ACTION_LIKELIHOODS,
                f"action_likelihood must be one of {ACTION_LIKELIHOODS}",
            ),
            (self.bisim_every >= 1, "bisim_every must be >= 1"),
            (self.lr_decay in LR_DECAYS, f"lr_decay must be one of {LR_DECAYS}"),
            (self.bisim_scale in BISIM_SCALES, f"bisim_scale must be one of {BISIM_SCALES}"),
            (self.dynamics_target in DYNAMICS_TARGETS, f"dynamics_target must be one of {DYNAMICS_TARGETS}"),
            (len(self.modalities) > 0, "modalities must not be empty"),
            (not (self.token_update == "fusion" and not self.use_cewm), "token_update=fusion needs use_cewm"),
            (self.cost_token in COST_TOKENS, f"cost_token must be one of {COST_TOKENS}"),
            (self.budget_slack >= 0, "budget_slack must be >= 0"),
            (self.token_transform in TOKEN_TRANSFORMS, f"token_transform must be one of {TOKEN_TRANSFORMS}"),
            (0.0 <= self.context_dropout <= 1.0, "context_dropout must be in [0, 1]"),
            (
                self.episode_weighting in EPISODE_WEIGHTINGS,
                f"episode_weighting must be one of {EPISODE_WEIGHTINGS}",
            ),
            (self.episode_weight_cost_max > 0, "episode_weight_cost_max must be > 0"),
            (0.0 < self.episode_weight_floor <= 1.0, "episode_weight_floor must be in (0, 1]"),
            (0.0 < self.episode_weight_failure <= 1.0, "episode_weight_failure must be in (0, 1]"),
            (
                self.episode_weight_front_gap_quantile is None
                or 0.0 < self.episode_weight_front_gap_quantile <= 1.0,
                "episode_weight_front_gap_quantile must be in (0, 1] or null",
            ),
            (
                self.target_return_quantile is None or 0.0 <= self.target_return_quantile <= 1.0,
                "target_return_quantile must be in [0, 1] or null",
            ),
            (self.ensemble_size >= 1, "ensemble_size must be >= 1"),
            (
                self.imitate_below_cost is None or self.imitate_below_cost > 0,
                "imitate_below_cost must be > 0 or null",
            ),
            (
                self.imitate_levels is None
                or (
                    len(self.imitate_levels) > 0
                    and all(isinstance(level, str) for level in self.imitate_levels)
                    and len(set(self.imitate_levels)) == len(self.imitate_levels)
                ),
                "imitate_levels must be a non-empty list of distinct driver levels, "
                "e.g. [cautious, normal], or null",
            ),
            (
                not self.state_input_drop or "state" in self.modalities,
                "state_input_drop needs the state modality",
            ),
            (
                all(isinstance(i, int) and i >= 0 for i in self.state_input_drop)
                and len(set(self.state_input_drop)) == len(self.state_input_drop),
                "state_input_drop must be distinct state indices >= 0",
            ),
            (self.train_precision in PRECISIONS, f"train_precision must be one of {PRECISIONS}"),
            (
                not self.pace_input or (self.pace_kph is not None and self.pace_kph > 0),
                "pace_input needs pace_kph (the target speed in km/h asked for online, > 0)",
            ),
            (self.pace_input or self.pace_kph is None, "pace_kph is read only with pace_input: true"),
            (self.ensemble_action in ENSEMBLE_ACTIONS, f"ensemble_action must be one of {ENSEMBLE_ACTIONS}"),
            (
                self.speed_guard_margin_kph is None or self.speed_guard_margin_kph >= 0,
                "speed_guard_margin_kph must be >= 0 or null",
            ),
            (
                self.speed_guard_margin_kph is None or (self.use_cewm and "state" in self.modalities),
                "speed_guard_margin_kph needs use_cewm and the state modality (the dynamics head's speed)",
            ),
            (self.hazard_horizon is None or self.hazard_horizon >= 1, "hazard_horizon must be >= 1 or null"),
            (self.hazard_steps >= 1, "hazard_steps must be >= 1"),
            (
                self.hazard_guard is None or 0.0 < self.hazard_guard < 1.0,
                "hazard_guard must be a probability in (0, 1) or null",
            ),
            (
                self.hazard_guard is None or self.hazard_horizon is not None,
                "hazard_guard needs the hazard head (set hazard_horizon)",
            ),
            (self.ema_decay is None or 0.0 < self.ema_decay < 1.0, "ema_decay must be in (0, 1) or null"),
            (
                self.leader_guard_decel_mps2 is None or self.leader_guard_decel_mps2 > 0,
                "leader_guard_decel_mps2 must be > 0 or null",
            ),
            (self.leader_guard_standstill_m >= 0, "leader_guard_standstill_m must be >= 0"),
            (
                self.leader_guard_decel_mps2 is None or (self.use_cewm and "state" in self.modalities),
                "leader_guard_decel_mps2 needs use_cewm and the state modality (the dynamics head's speed)",
            ),
            (
                self.yield_guard_horizon_s is None or self.yield_guard_horizon_s > 0,
                "yield_guard_horizon_s must be > 0 or null",
            ),
            (self.yield_guard_radius_m > 0, "yield_guard_radius_m must be > 0"),
            (
                self.yield_guard_fallback in YIELD_GUARD_FALLBACKS,
                f"yield_guard_fallback must be one of {YIELD_GUARD_FALLBACKS}",
            ),
            (
                self.yield_guard_horizon_s is None or (self.use_cewm and "state" in self.modalities),
                "yield_guard_horizon_s needs use_cewm and the state modality (the dynamics head's speed)",
            ),
            (
                self.curve_guard_lateral_mps2 is None or self.curve_guard_lateral_mps2 > 0,
                "curve_guard_lateral_mps2 must be > 0 or null",
            ),
            (self.curve_guard_decel_mps2 > 0, "curve_guard_decel_mps2 must be > 0"),
            (
                self.curve_guard_lateral_mps2 is None or (self.use_cewm and "state" in self.modalities),
                "curve_guard_lateral_mps2 needs use_cewm and the state modality (the dynamics head's speed)",
            ),
        ]
        for ok, message in checks:
            if not ok:
                raise UserError(f"bad {type(self).__name__}: {message}")


@dataclass
class ModelOutput:
    state_out: torch.Tensor  # [B, H, W] transformer output at the state tokens
    action_out: torch.Tensor  # [B, H, W] ... at the action tokens
    latent: torch.Tensor  # [B, H, latent] phi(s_t)
    features: dict[str, torch.Tensor]  # [B, H, feature_dim] per-modality encoder outputs
    attention: list[torch.Tensor] | None


class FusionModel(nn.Module):
    """Encoder phi, token embeddings, causal transformer and heads."""

    def __init__(self, config: FusionConfig, spec: DataSpec):
        super().__init__()
        self.config = config
        self.modalities = tuple(config.modalities)
        width = config.embed_dim
        self.token_kinds = (("ctg",) if config.use_cost_token else ()) + ("rtg", "state", "action")
        self.return_kinds = self.token_kinds[:-2]  # the conditioning tokens: (ctg,) rtg
        self.state_index = self.token_kinds.index("state")
        self.normalizer = ObsNormalizer(spec)
        encoder_config = EncoderConfig(
            modalities=self.modalities,
            feature_dim=config.feature_dim,
            latent_dim=config.latent_dim,
            hidden=config.encoder_hidden,
            lidar_encoder=config.lidar_encoder,
        )
        self.encoder = StateEncoder(encoder_config, spec.obs_shapes)
        self.state_keep: torch.Tensor | None
        self.register_buffer("state_keep", None, persistent=False)
        if config.state_input_drop:
            state_dim = spec.obs_shapes["state"][0]
            if max(config.state_input_drop) >= state_dim:
                raise UserError(
                    f"state_input_drop {list(config.state_input_drop)}: the state has {state_dim} entries; "
                    f"use indices 0..{state_dim - 1} (docs/env.md)"
                )
            keep = torch.ones(state_dim)
            keep[list(config.state_input_drop)] = 0.0
            # Not persistent: the config says which entries are dropped, checkpoints stay as they were.
            self.register_buffer("state_keep", keep, persistent=False)
        # With the pace input the R token reads (R, pace): the pace conditions like the return.
        self.pace_input = config.pace_input
        sizes = {"ctg": 1, "rtg": 1 + self.pace_input, "state": config.latent_dim, "action": spec.action_dim}
        self.embed = nn.ModuleDict({k: nn.Linear(sizes[k], width) for k in self.token_kinds})
        # Timesteps past the env horizon (a longer evaluation) share the last embedding.
        self.max_timestep = int(spec.horizon)
        self.embed_time = nn.Embedding(self.max_timestep + 1, width)
        self.embed_ln = nn.LayerNorm(width)
        self.transformer = CausalTransformer(width, config.n_layers, config.n_heads, config.dropout)
        if config.direct_conditioning:
            # A residual path from (phi(s_t), C_t, R_t) into the policy head's input.
            self.direct = nn.Sequential(
                nn.Linear(config.latent_dim + len(self.return_kinds) + self.pace_input, width),
                nn.GELU(),
                nn.Linear(width, width),
            )
        self.policy_head = PolicyHead(width, spec.action_dim)
        if config.use_cewm:
            self.rtg_head = GaussianHead(width, 1)
            self.ctg_head = GaussianHead(width, 1)
            dims = {
                m: (config.feature_dim if m in IMAGE_MODALITIES else spec.obs_shapes[m][0])
                for m in self.modalities
            }
            self.dynamics_heads = nn.ModuleDict({m: GaussianHead(width, d) for m, d in dims.items()})
        self.hazard_head: nn.Module | None = None
        if config.hazard_horizon is not None:
            observed = sum(
                config.feature_dim if m in IMAGE_MODALITIES else spec.obs_shapes[m][0]
                for m in self.modalities
            )
            # Drawn on a side stream, so the rest of the model and its training draw exactly what
            # they draw without the head (the head is re-initialised and fitted after training).
            with torch.random.fork_rng(devices=[]):
                self.hazard_head = new_hazard_head(observed + spec.action_dim)

    def encoder_parameters(self) -> list[nn.Parameter]:
        return list(self.encoder.parameters())

    def transformer_parameters(self) -> list[nn.Parameter]:
        """What theta's optimizer trains: everything but phi and the hazard head (fitted after)."""
        apart = {id(p) for p in self.encoder.parameters()}
        if self.hazard_head is not None:
            apart |= {id(p) for p in self.hazard_head.parameters()}
        return [p for p in self.parameters() if id(p) not in apart]

    @torch.no_grad()
    def hazard_features(self, normalized: dict[str, torch.Tensor]) -> torch.Tensor:
        """What the hazard head reads of an observation: ``{m: [N, ...]}`` normalized -> ``[N, F]``
        (vectors as they are, images as phi's features of them, which the head does not train)."""
        parts = [
            self.encoder.encoders[m](normalized[m]) if m in IMAGE_MODALITIES else normalized[m]
            for m in self.modalities
        ]
        return torch.cat(parts, -1)

    def crash_logit(self, features: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The hazard head's logit of a collision or departure within ``hazard_horizon`` steps,
        from ``hazard_features [..., F]`` and actions ``[..., A]``: ``[...]``."""
        return self.hazard_head(torch.cat([features, actions], -1)).squeeze(-1)

    def token_input(self, value: torch.Tensor) -> torch.Tensor:
        """What the network reads of a scaled return/cost token (Algorithm 2 works on the raw value)."""
        return token_input(value, self.config.token_transform)

    def embed_token(self, kind: str, value: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        """One kind's tokens: ``value [B, T, size]`` -> ``[B, T, W]``."""
        return self.embed_step({kind: value}, timesteps, (kind,)).squeeze(2)

    def embed_step(
        self, values: dict[str, torch.Tensor], timesteps: torch.Tensor, kinds: Sequence[str] | None = None
    ) -> torch.Tensor:
        """The tokens of ``kinds`` (default: all) of each step: ``{kind: [B, T, size]}`` ->
        ``[B, T, kinds, W]``. The time embedding is looked up once and one LayerNorm call covers
        every kind (the numbers of one call per kind, with a fraction of the calls). With the pace
        input, ``values["pace"] [B, T, 1]`` (``pace_feature``) goes into the R token."""
        # Functional calls: the modules' own forwards, without their call overhead (online acting
        # embeds a few tokens per step at batch 1, where that overhead is most of the cost).
        time = F.embedding(timesteps.long().clamp(0, self.max_timestep), self.embed_time.weight)
        embedded = []
        for kind in self.token_kinds if kinds is None else kinds:
            value = self.token_input(values[kind]) if kind in self.return_kinds else values[kind]
            if kind == "rtg" and self.pace_input:
                value = torch.cat([value, values["pace"]], -1)
            embedded.append(F.linear(value, self.embed[kind].weight, self.embed[kind].bias))
        ln = self.embed_ln
        return F.layer_norm(
            torch.stack(embedded, dim=2) + time.unsqueeze(2), ln.normalized_shape, ln.weight, ln.bias, ln.eps
        )

    def policy(self, out: ModelOutput, batch: SequenceBatch):
        """``p(a_t | ...)`` at every position of a training-style window (a ``TanhGaussian``)."""
        tokens = {"ctg": batch.ctg.unsqueeze(-1), "rtg": batch.rtg.unsqueeze(-1)}
        if self.pace_input:
            tokens["pace"] = self.window_pace(batch)
        mean, log_std = self.policy_head.gaussian(self.policy_input(out.state_out, out.latent, tokens))
        return action_distribution(self.config.action_likelihood, mean, log_std)

    def policy_input(self, state_out: torch.Tensor, latent: torch.Tensor, tokens: dict[str, torch.Tensor]):
        """The policy head's input: the state-token output, plus (direct conditioning) phi(s_t) and
        the conditioning tokens ``{kind: [..., 1] scaled}`` straight from the current step (and,
        with the pace input, ``tokens["pace"]``, a ``pace_feature``)."""
        if not self.config.direct_conditioning:
            return state_out
        condition = [self.token_input(tokens[k]) for k in self.return_kinds]
        if self.pace_input:
            condition.append(tokens["pace"])
        return state_out + self.direct(torch.cat([latent, *condition], -1))

    def window_pace(self, batch: SequenceBatch) -> torch.Tensor:
        """The pace input of every position of a window: ``[B, H, 1]`` (``pace_feature`` of its
        episode's ``episode_pace_kph``)."""
        if batch.episode_pace_kph is None:
            raise ValueError("pace_input needs the windows' episode_pace_kph (sampler batches have it)")
        return pace_feature(batch.episode_pace_kph)[:, None, None].expand(*batch.mask.shape, 1)

    def encode(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Raw observations ``{m: [N, ...]}`` -> ``(phi(s) [N, latent], normalized obs)``."""
        normalized = self.normalizer(obs)
        return self.encoder(self.encoder_input(normalized)), normalized

    def encoder_input(self, normalized: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """What phi reads of normalized observations: ``state_input_drop``'s entries set to 0."""
        if self.state_keep is None:
            return normalized
        return {**normalized, "state": normalized["state"] * self.state_keep}

    def dynamics_targets(
        self, batch: SequenceBatch, out: ModelOutput
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """``(targets, bases)`` per component ``[B, H, dim]``: what each dynamics head predicts and
        what the prediction is added to for the next state's mean (zero: none). Vectors: the
        normalized next vector, or its change from the current one (``dynamics_target: delta``);
        an image: the stop-gradient feature of the next frame."""
        mask = batch.mask
        vectors = [m for m in self.modalities if m not in IMAGE_MODALITIES]
        targets, bases = {}, {}
        if vectors:
            normalized = self.normalizer.forward_some({m: batch.next_obs[m] for m in vectors})
            if self.config.dynamics_target == "delta":
                current = self.normalizer.forward_some({m: batch.obs[m] for m in vectors})
                normalized = {m: normalized[m] - current[m] for m in vectors}
                bases.update(current)
            targets.update(normalized)
        for m in self.modalities:
            if m in IMAGE_MODALITIES:
                targets[m] = self._next_image_features(m, batch, out.features[m].detach(), mask)
        return targets, bases

    def next_speed_kph(self, action_out: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """The ego speed (km/h) the "state" dynamics head predicts for the next step, from
        action-token outputs ``[..., W]`` and the normalized current states ``[..., dim]`` (what a
        ``delta`` head's change adds to): the one reading of CEWM's speed, online and in probes."""
        index = STATE_SPEED_INDEX
        predicted = self.dynamics_heads["state"].mean(action_out)[..., index]
        if self.config.dynamics_target == "delta":
            predicted = predicted + state[..., index]
        raw = predicted * self.normalizer.std_state[index] + self.normalizer.mean_state[index]
        return speed_kph_from_state(raw)

    @torch.no_grad()
    def _next_image_features(
        self, m: str, batch: SequenceBatch, features: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        # Inside a sampler window the next frame of step t is the frame of step t+1 (contract:
        # next_obs is the next step of the same episode), already encoded: reuse it and encode only
        # the last position's next frame (B images instead of B*H). The guard compares a 1/49
        # pixel grid of every real position: a full comparison would cost as much as it saves.
        obs, next_obs = batch.obs[m], batch.next_obs[m]
        grid = (slice(None), slice(None), slice(None, None, 7), slice(None, None, 7))
        same = (next_obs[:, :-1][grid] == obs[:, 1:][grid]).flatten(2).all(-1)
        if not bool((same | ~mask[:, :-1]).all()):  # a padded step t has no next-frame target
            # Not a contiguous window (hand-made batch): encode every next frame.
            flat = self.normalizer.forward_some({m: next_obs.flatten(0, 1)})[m]
            return self.encoder.encoders[m](flat).view(*mask.shape, -1)
        last = self.normalizer.forward_some({m: next_obs[:, -1]})[m]
        return torch.cat([features[:, 1:], self.encoder.encoders[m](last).unsqueeze(1)], dim=1)

    def forward(self, batch: SequenceBatch, return_attention: bool = False) -> ModelOutput:
        """Encoders and transformer; in training with ``train_precision: bf16`` they run under bf16
        autocast and their outputs return as fp32, so the heads and losses stay fp32."""
        half = self.training and self.config.train_precision == "bf16"
        with torch.autocast(batch.mask.device.type, dtype=torch.bfloat16, enabled=half):
            out = self._forward(batch, return_attention)
        if not half:
            return out
        return ModelOutput(
            out.state_out.float(),
            out.action_out.float(),
            out.latent.float(),
            {m: f.float() for m, f in out.features.items()},
            out.attention,
        )

    def _forward(self, batch: SequenceBatch, return_attention: bool) -> ModelOutput:
        mask = batch.mask
        size, horizon = mask.shape
        obs = {m: batch.obs[m].flatten(0, 1) for m in self.modalities}
        features = self.encoder.components(self.encoder_input(self.normalizer(obs)))
        latent = self.encoder.fuse_components(features).view(size, horizon, -1)
        features = {m: f.view(size, horizon, -1) for m, f in features.items()}
        values = {
            "ctg": batch.ctg.unsqueeze(-1),
            "rtg": batch.rtg.unsqueeze(-1),
            "state": latent,
            "action": batch.actions,
        }
        if self.pace_input:
            values["pace"] = self.window_pace(batch)
        tokens = self.embed_step(values, batch.timesteps)
        kinds = len(self.token_kinds)
        key_mask = mask.repeat_interleave(kinds, dim=1)
        if return_attention:
            hidden, attention, _ = self.transformer(
                tokens.reshape(size, horizon * kinds, -1), key_mask, return_attention=True
            )
            hidden = hidden.view(size, horizon, kinds, -1)[:, :, [self.state_index, kinds - 1]]
        else:
            # Only the state and action tokens' outputs are read: skip the others in the last layer.
            hidden, attention, _ = self.transformer(
                tokens.reshape(size, horizon * kinds, -1),
                key_mask,
                last_rows=self._read_rows(horizon, tokens.device),
            )
            hidden = hidden.view(size, horizon, 2, -1)
        return ModelOutput(hidden[:, :, 0], hidden[:, :, 1], latent, features, attention)

    def _read_rows(self, horizon: int, device: torch.device) -> torch.Tensor:
        kinds = len(self.token_kinds)
        starts = torch.arange(horizon, device=device)[:, None] * kinds
        return (starts + torch.tensor([self.state_index, kinds - 1], device=device)).flatten()


def pace_feature(pace_kph: torch.Tensor) -> torch.Tensor:
    """What the network reads of a pace in km/h (same shape)."""
    return (pace_kph - PACE_CENTER_KPH) / PACE_SPREAD_KPH


def new_hazard_head(inputs: int) -> nn.Module:
    """The hazard head: (observation features, action) -> the logit of a crash within k steps."""
    return mlp(inputs, (HAZARD_HIDDEN, HAZARD_HIDDEN), 1, activation=nn.GELU)


def crash_labels(batch: SequenceBatch, horizon: int) -> torch.Tensor:
    """``[B, H]``: 1 where a collision or departure happens within ``horizon`` steps from this one
    (this step's own transition included, since the action taken here can cause it)."""
    if batch.steps_to_crash is None:
        raise ValueError("the hazard head needs the windows' steps_to_crash (sampler batches have it)")
    return (batch.steps_to_crash < horizon).float()


def fit_hazard_head(
    model: FusionModel, train_set: Any, val_set: Any | None, seed: int, device: torch.device
) -> dict[str, float]:
    """Re-initialise and fit ``model.hazard_head`` (the rest of the model frozen, in eval mode):
    ``hazard_steps`` Adam updates on uniformly drawn training windows, every real step of a window
    a labelled example. Its own generators: the same ``seed`` gives the same head, and the global
    random streams are left alone. Returns the last updates' loss and the held-out fit."""
    config = model.config
    horizon = int(config.hazard_horizon)
    head = model.hazard_head
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for layer in head.modules():
            if isinstance(layer, nn.Linear):
                layer.reset_parameters()
    model.eval()
    optimizer = torch.optim.Adam(head.parameters(), lr=HAZARD_LR)
    rng = np.random.default_rng(seed)
    tail: list[float] = []
    for step in range(config.hazard_steps):
        items = rng.integers(len(train_set), size=config.batch_size)
        batch = train_set.batch_type.from_sampler(train_set.batch(items)).to(device)
        features, actions, labels = _hazard_examples(model, batch, horizon, last_only=False)
        loss = nn.functional.binary_cross_entropy_with_logits(model.crash_logit(features, actions), labels)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if step >= config.hazard_steps - HAZARD_REPORT_STEPS:
            tail.append(float(loss.detach()))
    metrics = {"hazard/train_bce": float(np.mean(tail))}
    if val_set is not None and len(val_set):
        metrics.update(_hazard_fit(model, val_set, horizon, device))
    return metrics


def _hazard_examples(
    model: FusionModel, batch: SequenceBatch, horizon: int, last_only: bool
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(features [N, F], actions [N, A], labels [N])`` of a batch's real steps (``last_only``:
    each window's last step, which is always real)."""
    keep = batch.mask.clone()
    if last_only:
        keep[:, :-1] = False
    obs = {m: batch.obs[m][keep] for m in model.modalities}
    features = model.hazard_features(model.normalizer(obs))
    return features, batch.actions[keep], crash_labels(batch, horizon)[keep]


@torch.no_grad()
def _hazard_fit(model: FusionModel, val_set: Any, horizon: int, device: torch.device) -> dict[str, float]:
    """The hazard head on every held-out window's last step (so each held-out step once)."""
    probabilities, labels = [], []
    for start in range(0, len(val_set), HAZARD_EVAL_BATCH):
        items = np.arange(start, min(start + HAZARD_EVAL_BATCH, len(val_set)))
        batch = val_set.batch_type.from_sampler(val_set.batch(items)).to(device)
        features, actions, label = _hazard_examples(model, batch, horizon, last_only=True)
        probabilities.append(torch.sigmoid(model.crash_logit(features, actions)).cpu().numpy())
        labels.append(label.cpu().numpy())
    p, y = np.concatenate(probabilities).astype(np.float64), np.concatenate(labels)
    eps = 1e-7
    bce = -np.mean(y * np.log(p + eps) + (1 - y) * np.log(1 - p + eps))
    metrics = {"hazard/val_bce": float(bce), "hazard/val_positive_rate": float(y.mean())}
    if 0 < y.sum() < len(y):
        metrics["hazard/val_auc"] = roc_auc(y, p)
    return metrics


def roc_auc(labels: np.ndarray, scores: np.ndarray) -> float:
    """The area under the ROC curve: P(a positive scores above a negative), ties counted half."""
    positives, negatives = scores[labels == 1], scores[labels == 0]
    order = np.sort(negatives)
    below = np.searchsorted(order, positives, side="left")
    ties = np.searchsorted(order, positives, side="right") - below
    return float((below + 0.5 * ties).sum() / (len(positives) * len(negatives)))


def front_gap_factors(dataset: Any, config: FusionConfig) -> np.ndarray:
    """Per dataset episode, the sampling factor of ``episode_weight_front_gap_quantile`` (config)."""
    gaps = dataset.episode_front_gaps_m()
    roads = np.asarray(dataset.episode_roads)
    # The reference comes from the episodes that reached the goal: a crash ends an episode early,
    # often before the traffic closed in, so crashed episodes would raise it.
    arrived = np.asarray(dataset.episodes["success"], dtype=bool)
    reference = np.empty_like(gaps)
    for road in np.unique(roads):
        on_road = roads == road
        peers = gaps[on_road & arrived] if (on_road & arrived).any() else gaps[on_road]
        reference[on_road] = np.quantile(peers, config.episode_weight_front_gap_quantile)
    ratio = np.minimum(1.0, gaps / np.maximum(reference, 1e-6))
    return np.maximum(config.episode_weight_floor, ratio**2)


def _imitated_episodes(dataset: Any, imitate_levels: tuple[str, ...]) -> np.ndarray:
    """Per dataset episode, 1 where its driver level is one the policy loss imitates."""
    levels = np.asarray(dataset.episode_levels, dtype=str)
    present = set(levels.tolist())
    missing = [level for level in imitate_levels if level not in present]
    if missing:
        raise UserError(
            f"imitate_levels names {', '.join(missing)}, which no episode of this dataset has "
            f"(its levels: {', '.join(sorted(present))}); name levels it has"
        )
    return np.isin(levels, list(imitate_levels))


def _episode_paces(dataset: Any) -> np.ndarray:
    """Per dataset episode, the target speed (km/h) its IDM driver aimed for (``pace_input``)."""
    paces = np.asarray(dataset.episodes["target_speed_kph"], dtype=np.float64)
    unknown = int(np.count_nonzero(~np.isfinite(paces)))
    if unknown:
        raise UserError(
            f"pace_input needs each episode's driver target speed, and {unknown} episodes of this "
            "dataset have none (not driven by an IDM driver); train without it: "
            "--set pace_input=false --set pace_kph=null"
        )
    return paces


def _masked_mean(values: torch.Tensor, weights: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
    return (values * weights).sum() / count


@register(
    "fusion-no-cbl",
    description="FUSION ablation: no bisimulation term (CBL off)",
    overrides={"use_cbl": False},
)
@register(
    "fusion-no-cewm",
    description="FUSION ablation: behaviour-cloning term only (no world model: critics, dynamics)",
    # The guards read CEWM's dynamics head: without the world model there is none to read.
    overrides={
        "use_cewm": False,
        "speed_guard_margin_kph": None,
        "leader_guard_decel_mps2": None,
        "yield_guard_horizon_s": None,
        "curve_guard_lateral_mps2": None,
    },
)
@register("fusion-short", description="FUSION ablation: short context H=5", overrides={"context_length": 5})
@register(
    "fusion-paper",
    description="FUSION as the paper's text describes it (no recipe departures; docs/fusion.md)",
    overrides=PAPER_SWITCHES,
)
@register("fusion")
class FusionAlgorithm(Algorithm):
    description = "FUSION: safety-aware causal transformer with CEWM world-model losses and CBL bisimulation"
    config_cls = FusionConfig

    def __init__(self, config: FusionConfig, spec: DataSpec, device: str | torch.device = "cpu"):
        super().__init__(config, spec, device)
        self.encoder_lr = config.lr if config.encoder_lr is None else config.encoder_lr
        # Built one after another from the seeded RNG, so every member starts from its own weights.
        self.members = [self._new_member() for _ in range(config.ensemble_size)]

    def _new_member(self) -> EnsembleMember:
        cfg = self.config
        model = FusionModel(cfg, self.spec).to(self.device)
        return EnsembleMember(
            model,
            adamw(model.transformer_parameters(), cfg.lr, cfg.weight_decay),
            adamw(model.encoder_parameters(), self.encoder_lr, cfg.weight_decay),
        )

    @property
    def model(self) -> FusionModel:
        """The first member (the only one unless ``ensemble_size > 1``): inspection and tests."""
        return self.members[0].model

    # Added after studies were recorded; off at their defaults (Algorithm.added_fields).
    added_fields = (
        "leader_guard_decel_mps2",
        "leader_guard_standstill_m",
        "yield_guard_horizon_s",
        "yield_guard_radius_m",
        "state_input_drop",
        "curve_guard_lateral_mps2",
        "curve_guard_decel_mps2",
        "imitate_levels",
        "yield_guard_fallback",
        "pace_input",
        "pace_kph",
    )

    acting_fields = (
        "cost_budget",
        "target_return",
        "target_return_quantile",
        "budget_frontier",
        "ensemble_action",
        "token_update",
        "speed_guard_margin_kph",
        "hazard_guard",
        "leader_guard_decel_mps2",
        "leader_guard_standstill_m",
        "yield_guard_horizon_s",
        "yield_guard_radius_m",
        "yield_guard_fallback",
        "curve_guard_lateral_mps2",
        "curve_guard_decel_mps2",
        "pace_kph",
    )

    @classmethod
    def budget_conditioned(cls, config: FusionConfig) -> bool:
        return config.use_cost_token

    @classmethod
    def episode_fields(cls, dataset: Any, config: FusionConfig) -> dict[str, np.ndarray]:
        fields = {}
        if config.imitate_levels is not None:
            fields["episode_imitated"] = _imitated_episodes(dataset, config.imitate_levels)
        if config.pace_input:
            fields["episode_pace_kph"] = _episode_paces(dataset)
        return fields

    @classmethod
    def sample_weights(cls, dataset: Any, config: FusionConfig, episodes: np.ndarray) -> np.ndarray | None:
        if config.episode_weighting == "uniform" and config.episode_weight_front_gap_quantile is None:
            return None
        weights = np.ones(len(episodes))
        if config.episode_weighting == "cost":
            costs = np.asarray(dataset.episode_costs, dtype=np.float64)[episodes]
            weights = np.maximum(config.episode_weight_floor, 1.0 - costs / config.episode_weight_cost_max)
            reached_goal = np.asarray(dataset.episodes["success"], dtype=bool)[episodes]
            weights = np.where(reached_goal, weights, weights * config.episode_weight_failure)
        if config.episode_weight_front_gap_quantile is not None:
            weights = weights * front_gap_factors(dataset, config)[episodes]
        return weights

    # -- training -------------------------------------------------------------------------------
    def augment(self, batch: SequenceBatch) -> SequenceBatch:
        """Training-time relabelling of a batch of windows ``[B, H]`` (a shallow copy; see the config).

        - ``cost_token == "budget"``: add ``u ~ U(0, budget_slack)`` (scaled) to the window's cost
          tokens and their targets, i.e. the budget ``B = C_episode + u`` minus the cost so far.
        - ``context_dropout``: that share of windows keeps only a random suffix of 1..H real steps.
        """
        cfg = self.config
        size, horizon = batch.mask.shape
        device = batch.mask.device
        if cfg.use_cost_token and cfg.cost_token == "budget" and cfg.budget_slack > 0:
            slack = torch.rand(size, 1, device=device) * (cfg.budget_slack * cfg.cost_scale)
            batch = dataclasses.replace(batch, ctg=batch.ctg + slack, next_ctg=batch.next_ctg + slack)
        if cfg.context_dropout > 0:
            cut = torch.rand(size, device=device) < cfg.context_dropout
            keep = torch.randint(1, horizon + 1, (size,), device=device)
            keep = torch.where(cut, keep, torch.full_like(keep, horizon))
            positions = torch.arange(horizon, device=device)
            kept = positions[None, :] >= horizon - keep[:, None]
            batch = dataclasses.replace(batch, mask=batch.mask & kept)
        return batch

    def compute_losses(
        self, batch: SequenceBatch, with_bisim: bool, augment: bool = False, member: int = 0
    ) -> dict[str, torch.Tensor]:
        """Every loss term (tensors) and ``total`` of one member; the hand-made-batch tests call
        this directly. ``augment`` applies the training-time relabelling (``self.augment``)."""
        cfg, model = self.config, self.members[member].model
        if augment:
            batch = self.augment(batch)
        out = model(batch)
        mask = batch.mask
        weights = mask.float()
        count = weights.sum().clamp_min(1.0)
        act_weights, act_count = self._imitation_weights(batch, weights, count)
        policy = model.policy(out, batch)
        actions = batch.actions
        if cfg.action_loss == "nll" and cfg.action_likelihood == "pre-tanh":
            clipped = actions.clamp(-ACTION_LIKELIHOOD_LIMIT, ACTION_LIKELIHOOD_LIMIT)
            act = _masked_mean(-policy.log_prob(clipped), act_weights, act_count)
        elif cfg.action_loss == "nll":
            act = _masked_mean(-policy.log_prob(actions), act_weights, act_count)
        else:
            act = _masked_mean((policy.mode() - actions).pow(2).sum(-1), act_weights, act_count)
        losses = {"act": act}
        total = cfg.w_act * act
        next_mean = next_std = None
        if cfg.use_cewm:
            heads = [model.rtg_head, model.ctg_head, *(model.dynamics_heads[m] for m in model.modalities)]
            (rtg_mean, rtg_log_std), (ctg_mean, ctg_log_std), *dynamics = joint_forward(heads, out.action_out)
            for key, mean, log_std, target in (
                ("rtg", rtg_mean, rtg_log_std, batch.next_rtg),
                ("ctg", ctg_mean, ctg_log_std, batch.next_ctg),
            ):
                losses[key] = _masked_mean(gaussian_nll(mean, log_std, target.unsqueeze(-1)), weights, count)
            targets, bases = model.dynamics_targets(batch, out)
            means, stds, dyn_terms = [], [], []
            for m, (mean, log_std) in zip(model.modalities, dynamics, strict=True):
                target = targets[m]
                # Per-dimension NLL, so the 240 lidar beams do not drown the other components.
                nll = gaussian_nll(mean, log_std, target) / target.shape[-1]
                losses[f"dyn_{m}"] = _masked_mean(nll, weights, count)
                dyn_terms.append(losses[f"dyn_{m}"])
                means.append(mean + bases[m] if m in bases else mean)
                stds.append(log_std.exp())
            losses["dyn"] = torch.stack(dyn_terms).mean()
            total = total + cfg.w_rtg * losses["rtg"] + cfg.w_ctg * losses["ctg"] + cfg.w_dyn * losses["dyn"]
            next_mean, next_std = torch.cat(means, -1), torch.cat(stds, -1)
        if with_bisim:
            valid = mask.flatten().nonzero().squeeze(1)
            latent = out.latent.flatten(0, 1)[valid]
            permutation = torch.randperm(len(valid), device=latent.device)
            gamma = cfg.bisim_dynamics_weight if cfg.use_cewm else 0.0
            per_dim = cfg.bisim_scale == "per_dim"
            if per_dim and next_mean is not None:
                # W2 scales linearly with a common factor on mean and std: 1/sqrt(D) gives the RMS.
                rms = next_mean.shape[-1] ** -0.5
                next_mean, next_std = next_mean * rms, next_std * rms
            target = bisimulation_distance(
                batch.rewards.flatten()[valid],
                batch.costs.flatten()[valid],
                None if next_mean is None else next_mean.flatten(0, 1)[valid],
                None if next_std is None else next_std.flatten(0, 1)[valid],
                permutation,
                cost_weight=cfg.bisim_cost_weight,
                dynamics_weight=gamma,
            )
            losses["bisim"] = bisimulation_loss(latent, permutation, target, mean_over_dims=per_dim)
            losses["bisim_target"] = target.mean().detach()
            total = total + cfg.bisim_weight * losses["bisim"]
        losses["total"] = total
        return losses

    def _imitation_weights(
        self, batch: SequenceBatch, weights: torch.Tensor, count: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The action loss's step weights and their count: ``weights`` without the windows of
        episodes whose cost (raw units, as the sampler gives it) is at or above ``imitate_below_cost``
        and of episodes whose driver level is not in ``imitate_levels`` (``episode_fields``)."""
        cfg = self.config
        if cfg.imitate_below_cost is None and cfg.imitate_levels is None:
            return weights, count
        kept = weights
        if cfg.imitate_below_cost is not None:
            if batch.episode_cost is None:
                raise ValueError("imitate_below_cost needs the windows' episode_cost (sampler batches do)")
            kept = kept * (batch.episode_cost < cfg.imitate_below_cost).float().unsqueeze(1)
        if cfg.imitate_levels is not None:
            if batch.episode_imitated is None:
                raise ValueError("imitate_levels needs the windows' episode_imitated (sampler batches do)")
            kept = kept * batch.episode_imitated.unsqueeze(1)
        return kept, kept.sum().clamp_min(1.0)

    def update(self, batch: SequenceBatch, step: int) -> dict[str, float]:
        cfg = self.config
        # Round-robin: update ``step`` trains member ``step % K`` at its own step ``step // K``, with
        # the schedule of a K-times shorter run, so each member trains exactly like a lone model.
        size = cfg.ensemble_size
        index, member_step = step % size, step // size
        member = self.members[index]
        member.train_on_live_weights()
        member.model.train()
        warmup, total = cfg.warmup_steps // size, -(-cfg.steps // size)  # ceil: the longest member's
        lr = scheduled_lr(cfg.lr, member_step, warmup, total, cfg.lr_decay)
        set_lr(member.opt_theta, lr)
        set_lr(member.opt_phi, scheduled_lr(self.encoder_lr, member_step, warmup, total, cfg.lr_decay))
        with_bisim = cfg.use_cbl and member_step % cfg.bisim_every == 0
        losses = self.compute_losses(batch, with_bisim=with_bisim, augment=True, member=index)
        losses["total"].backward()
        # theta's gradient holds only L_traj (the bisim target is detached); phi's holds both.
        theta_norm = clip_and_step(member.opt_theta, cfg.grad_clip)
        phi_norm = clip_and_step(member.opt_phi, cfg.grad_clip)
        if cfg.ema_decay is not None:
            member.update_average(min(cfg.ema_decay, (1 + member_step) / (10 + member_step)))
        metrics = {f"loss/{k}": float(v.detach()) for k, v in losses.items()}
        metrics.update({"lr": lr, "grad_norm/theta": theta_norm, "grad_norm/phi": phi_norm})
        return metrics

    @torch.no_grad()
    def validation_losses(self, batch: SequenceBatch) -> dict[str, float]:
        """The members' mean loss on the batch."""
        sums: dict[str, float] = {}
        for index, member in enumerate(self.members):
            member.model.eval()
            losses = self.compute_losses(batch, with_bisim=self.config.use_cbl, member=index)
            for key, value in losses.items():
                sums[f"loss/{key}"] = sums.get(f"loss/{key}", 0.0) + float(value) / len(self.members)
        return sums

    # -- after training: the hazard head ---------------------------------------------------------
    def after_training(self, train_set: Any, val_set: Any | None, seed: int) -> dict[str, float]:
        """With ``ema_decay``, each member's model takes its averaged weights (what it acts with);
        then each member's hazard head is fitted on its finished model (``hazard_horizon``); the
        held-out fit (``val_set``: the run's validation episodes) goes into the metrics."""
        if self.config.ema_decay is not None:
            for member in self.members:
                member.act_with_average()
        if self.config.hazard_horizon is None:
            return {}
        sums: dict[str, float] = {}
        for index, member in enumerate(self.members):
            metrics = fit_hazard_head(member.model, train_set, val_set, seed + index, self.device)
            for key, value in metrics.items():
                sums[key] = sums.get(key, 0.0) + value / len(self.members)
        return sums

    # -- inspection -----------------------------------------------------------------------------
    @torch.no_grad()
    def attention_maps(self, batch: SequenceBatch) -> list[np.ndarray]:
        """Per layer ``[B, heads, L, L]`` (rows = query token), ``L = H * tokens per step``."""
        self.model.eval()
        out = self.model(batch, return_attention=True)
        return [a.cpu().numpy() for a in out.attention]

    # -- acting / persistence -------------------------------------------------------------------
    def policy(self) -> FusionPolicy | FusionEnsemblePolicy:
        # Acts on the algorithm's device with the live weights (load_policy picks the device).
        policies = [FusionPolicy(m.model, self.config, self.spec, self.device) for m in self.members]
        if len(policies) == 1:
            return policies[0]
        return FusionEnsemblePolicy(policies, self.config.ensemble_action)

    def state_dict(self) -> dict[str, Any]:
        states = [member.state_dict() for member in self.members]
        # One model keeps the layout of checkpoints written before ensembles existed.
        return states[0] if len(states) == 1 else {"members": states}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        states = state.get("members", [state])
        if len(states) != len(self.members):
            raise UserError(
                f"the checkpoint holds {len(states)} ensemble member(s) but the config asks for "
                f"{len(self.members)}; load it with the config it was trained with"
            )
        for member, member_state in zip(self.members, states, strict=True):
            member.load_state_dict(member_state)


@dataclass
class EnsembleMember:
    """One model with its two optimizers (phi: the state encoder; theta: everything else)."""

    model: FusionModel
    opt_theta: torch.optim.Optimizer
    opt_phi: torch.optim.Optimizer
    # ``ema_decay``'s moving average of the trained parameters (by name); None: not averaging.
    averaged: dict[str, torch.Tensor] | None = None
    # The last update's parameters while the model holds the average (a finished run): a run
    # resumed with more steps trains on from these, as an uninterrupted longer run would.
    live: dict[str, torch.Tensor] | None = None

    @torch.no_grad()
    def update_average(self, decay: float) -> None:
        """``averaged = decay * averaged + (1 - decay) * weights``, starting from the weights."""
        weights = {name: p.detach() for name, p in self.model.named_parameters()}
        if self.averaged is None:
            self.averaged = {name: w.clone() for name, w in weights.items()}
            return
        for name, w in weights.items():
            self.averaged[name].lerp_(w, 1.0 - decay)

    @torch.no_grad()
    def act_with_average(self) -> None:
        """Put the averaged parameters into the model (the end of training), keeping the live ones."""
        if self.averaged is None:
            return
        self.live = {}
        for name, p in self.model.named_parameters():
            self.live[name] = p.detach().clone()
            p.copy_(self.averaged[name])

    @torch.no_grad()
    def train_on_live_weights(self) -> None:
        """Before an update: if the model holds the average, put the live parameters back."""
        if self.live is None:
            return
        for name, p in self.model.named_parameters():
            p.copy_(self.live[name])
        self.live = None

    def state_dict(self) -> dict[str, Any]:
        state = {
            "model": self.model.state_dict(),
            "opt_theta": self.opt_theta.state_dict(),
            "opt_phi": self.opt_phi.state_dict(),
        }
        for key in ("averaged", "live"):
            kept = getattr(self, key)
            if kept is not None:
                state[key] = {name: w.clone() for name, w in kept.items()}
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.opt_theta.load_state_dict(state["opt_theta"])
        self.opt_phi.load_state_dict(state["opt_phi"])
        for key in ("averaged", "live"):
            kept = state.get(key)
            setattr(self, key, None if kept is None else {name: w.clone() for name, w in kept.items()})


class FusionPolicy(BudgetConditionedPolicy):
    """Algorithm 2's online inference, batched over ``B`` environments that start together.

    The context holds the last ``H - 1`` complete steps as already-embedded tokens (each frame is
    encoded once); with the current step the window is ``min(t + 1, H)`` steps
    (``base.context_history``). To act at step ``t`` the transformer runs the cached steps and
    moves the tokens: the plain decrement ``R_t = R_{t-1} - r_{t-1}``, ``C_t = C_{t-1} - c_{t-1}``
    (``token_update: dt``, the recipe), or Algorithm 2, which reads the critics at the action token
    of step ``t - 1`` (``R_hat_t``, ``C_hat_t``) and sets ``R_t = max(R_hat_t, R_{t-1} - r_{t-1})``,
    ``C_t = max(0, min(C_hat_t, C_{t-1} - c_{t-1}))``; then it runs ``C_t, R_t, s_t`` against the
    cached keys/values and takes ``tanh(mean)`` of the policy at the state token. At ``t = 0``
    the window is just ``C_0, R_0, s_0``: no padding, no zero-filled steps.
    """

    def __init__(
        self, model: FusionModel, config: FusionConfig, spec: DataSpec, device: str | torch.device = "cpu"
    ):
        self.device = torch.device(device)
        self.model = model.eval()
        self.config = config
        self.spec = spec
        self.use_critics = config.token_update == "fusion" or (
            config.token_update == "auto" and config.use_cewm
        )
        self.fixed_target_return = None if config.target_return is None else float(config.target_return)
        self.default_cost_budget = (
            float(config.cost_budget) if config.cost_budget is not None else float(spec.cost_limit)
        )
        self.speed_guard_limit: float | None = None  # the highest next speed the guard lets through
        if config.speed_guard_margin_kph is not None:
            if spec.speed_limit_kph is None:
                raise UserError(
                    "speed_guard_margin_kph needs the cost's speed limit, which this run's data spec "
                    "does not record; retrain the run with this fusiondrive version"
                )
            self.speed_guard_limit = float(spec.speed_limit_kph) - float(config.speed_guard_margin_kph)
        self.leader_guard = config.leader_guard_decel_mps2 is not None
        self.yield_guard = config.yield_guard_horizon_s is not None
        self.curve_guard = config.curve_guard_lateral_mps2 is not None
        read = (
            ("leader",) * self.leader_guard + ("traffic",) * self.yield_guard + ("route",) * self.curve_guard
        )
        extra = tuple(m for m in read if m not in model.modalities)
        if extra:
            self.extra_modalities = extra
        self.reset()

    def reset(
        self,
        batch_size: int = 1,
        *,
        target_return: float | None = None,
        cost_budget: float | None = None,
        envs: Sequence[Any] | None = None,
    ) -> None:
        self.batch_size = batch_size
        c0 = self.default_cost_budget if cost_budget is None else float(cost_budget)
        roads = [getattr(env, "road", None) for env in envs] if envs is not None else [None] * batch_size
        budgets = np.full(batch_size, c0)
        if self.config.budget_frontier and target_return is None and self.fixed_target_return is None:
            budgets = np.array([self.frontier_budget(c0, road) for road in roads])
        if target_return is not None:
            r0 = np.full(batch_size, float(target_return))
        elif self.fixed_target_return is not None:
            r0 = np.full(batch_size, self.fixed_target_return)
        else:
            r0 = np.array([self.data_target_return(b, road) for b, road in zip(budgets, roads, strict=True)])
        self.target_returns = r0
        self.cost_budgets = budgets  # what the C token starts at (the frontier's, when that is on)
        # Tokens are kept in the scaled units the model was trained on.
        self.rtg = torch.as_tensor(
            r0 * self.config.reward_scale, dtype=torch.float32, device=self.device
        ).view(-1, 1)
        self.ctg = torch.as_tensor(
            budgets * self.config.cost_scale, dtype=torch.float32, device=self.device
        ).view(-1, 1)
        self.history: deque[torch.Tensor] = context_history(self.config.context_length)
        self.t = 0
        self.awaiting_observe = False
        self.last_reward = torch.zeros(batch_size, 1, device=self.device)
        self.last_cost = torch.zeros(batch_size, 1, device=self.device)
        # What the tokens of each step were (for tests and debugging): lists of [B] arrays.
        # The pace input, the same for every step of the episode: [B, 1] as the network reads it.
        self.pace = None
        if self.config.pace_input:
            pace = torch.full((batch_size, 1), float(self.config.pace_kph), device=self.device)
            self.pace = pace_feature(pace)
        self.rtg_trace: list[np.ndarray] = []
        self.ctg_trace: list[np.ndarray] = []
        self.guard_trace: list[np.ndarray] = []  # per step [B] bool: a guard lowered the throttle

    def _outcomes(self, road: str | None) -> tuple[np.ndarray, np.ndarray]:
        """(costs, returns) of the data's episodes on ``road`` (all roads if unknown or absent)."""
        outcomes = self.spec.episode_outcomes
        rows = outcomes.get(road) if road is not None else None
        table = np.asarray(rows if rows else [r for rs in outcomes.values() for r in rs], dtype=np.float64)
        return table[:, 0], table[:, 1]

    def frontier_budget(self, cost_budget: float, road: str | None) -> float:
        """The smallest budget ``b <= cost_budget`` whose data target return (``data_target_return``)
        is within ``FRONTIER_RETURN_TOLERANCE`` of the best one any budget up to ``cost_budget``
        reaches. Spending more than ``b`` buys no return in the data, so the policy is asked for
        ``b``: a budget above the data's reward/cost frontier asks for nothing worse."""
        if not self.spec.episode_outcomes:
            return cost_budget
        costs, _ = self._outcomes(road)
        candidates = np.unique(np.append(costs[costs <= cost_budget], cost_budget))
        targets = np.array([self.data_target_return(b, road) for b in candidates])
        reach = targets.max() - FRONTIER_RETURN_TOLERANCE * abs(targets.max())
        return float(candidates[np.argmax(targets >= reach)])

    def data_target_return(self, cost_budget: float, road: str | None) -> float:
        """R0 from the data: the configured quantile of the returns of episodes on ``road`` (all
        roads if unknown) whose cost is within ``cost_budget``; if none is, the cheapest tenth."""
        quantile = self.config.target_return_quantile
        if quantile is None or not self.spec.episode_outcomes:
            return float(self.spec.max_episode_return)
        costs, returns = self._outcomes(road)
        feasible = returns[costs <= cost_budget]
        if len(feasible) == 0:
            feasible = returns[costs <= np.quantile(costs, 0.1)]
        return float(np.quantile(feasible, quantile))

    def observe(self, rewards: np.ndarray, costs: np.ndarray) -> None:
        self.last_reward = torch.as_tensor(np.asarray(rewards, np.float32), device=self.device).view(-1, 1)
        self.last_cost = torch.as_tensor(np.asarray(costs, np.float32), device=self.device).view(-1, 1)
        self.awaiting_observe = False

    def _update_tokens(self, cache_out: torch.Tensor | None) -> None:
        """This step's C and R tokens from the last ones; ``cache_out``: the prefix output at the
        action token of step ``t - 1``, which only the critics read (None without them)."""
        cfg = self.config
        decremented_rtg = self.rtg - self.last_reward * cfg.reward_scale
        decremented_ctg = self.ctg - self.last_cost * cfg.cost_scale
        if self.use_critics:
            predicted_rtg = self.model.rtg_head.mean(cache_out)
            predicted_ctg = self.model.ctg_head.mean(cache_out)
            self.rtg = torch.maximum(predicted_rtg, decremented_rtg)
            self.ctg = torch.minimum(predicted_ctg, decremented_ctg).clamp_min(0.0)
        else:
            self.rtg, self.ctg = decremented_rtg, decremented_ctg

    remembers_actions = True

    @torch.inference_mode()
    def executed(self, actions: np.ndarray) -> None:
        """Make the action token of the step just acted ``actions`` ``[B, 2]``: an ensemble executes
        a combination of its members' proposals, and each member's context must show what was done."""
        if not self.awaiting_observe:
            raise RuntimeError("executed() belongs between act() and observe()")
        done = torch.as_tensor(np.asarray(actions, np.float32), device=self.device).unsqueeze(1)
        timestep = torch.full((done.shape[0], 1), self.t - 1, dtype=torch.long, device=self.device)
        token = self.model.embed_token("action", done, timestep)
        last = self.history[-1]  # [B, tokens of one step, W]; the action token is the last one
        self.history[-1] = torch.cat([last[:, :-1], token], dim=1)

    @torch.inference_mode()
    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self.awaiting_observe:
            raise RuntimeError("call observe(rewards, costs) after each act() before the next act()")
        model = self.model
        missing = [m for m in model.modalities if m not in obs]
        if missing:
            raise ValueError(
                f"observations lack {missing}; this policy was trained on {list(model.modalities)}"
            )
        tensors = {m: torch.as_tensor(np.asarray(obs[m]), device=self.device) for m in model.modalities}
        size = next(iter(tensors.values())).shape[0]
        if size != self.batch_size:
            raise ValueError(f"observations have batch {size} but reset() was called with {self.batch_size}")
        latent, normalized = model.encode(tensors)
        timestep = torch.full((size, 1), self.t, dtype=torch.long, device=self.device)
        prefix = torch.cat(list(self.history), dim=1) if self.history else None
        cache: KVCache | None = None
        if prefix is not None and self.use_critics:
            # Only the last prefix output (the action token of step t-1) is read: the critics,
            # which this step's C and R tokens need before they exist.
            hidden, cache = model.transformer.infer(prefix, keep_last=1)
            self._update_tokens(hidden[:, -1])
        elif prefix is not None:
            self._update_tokens(None)
        # [B, 1 step, features] like one step of a training window.
        values = {"ctg": self.ctg.unsqueeze(1), "rtg": self.rtg.unsqueeze(1), "state": latent.unsqueeze(1)}
        conditions = {"ctg": self.ctg, "rtg": self.rtg}
        if self.pace is not None:
            values["pace"] = self.pace.unsqueeze(1)
            conditions["pace"] = self.pace
        kinds = model.token_kinds[:-1]
        current = model.embed_step(values, timestep, kinds).flatten(1, 2)
        if prefix is not None and cache is None:
            # The tokens do not read the critics: the history and this step go through in one pass.
            hidden, cache = model.transformer.infer(torch.cat([prefix, current], dim=1), keep_last=1)
        else:
            hidden, cache = model.transformer.infer(current, past=cache, keep_last=1)
        head_input = model.policy_input(hidden[:, -1], latent, conditions)
        action = model.policy_head.mode(head_input)
        guarded = (
            self.leader_guard or self.yield_guard or self.curve_guard or self.config.hazard_guard is not None
        )
        if guarded or self.speed_guard_limit is not None:
            leader = self._leader_situation(obs) if self.leader_guard else None
            traffic = self._traffic_situation(obs) if self.yield_guard else None
            route = self._route_situation(obs) if self.curve_guard else None
            action = self._guard(action, cache, timestep, normalized, leader, traffic, route)
        action_token = model.embed_token("action", action.unsqueeze(1), timestep)
        self.history.append(torch.cat([current, action_token], dim=1))
        self.rtg_trace.append(self.rtg.squeeze(1).cpu().numpy() / self.config.reward_scale)
        self.ctg_trace.append(self.ctg.squeeze(1).cpu().numpy() / self.config.cost_scale)
        self.t += 1
        self.awaiting_observe = True
        return action.cpu().numpy().astype(np.float32)

    def _leader_situation(self, obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        """What the leader guard reads, as ``[B, 1]`` tensors: the centre gap to the lane's leader
        (m), the ego's and the leader's speed (m/s), and whether there is a leader in range."""
        if "leader" not in obs:
            raise ValueError(
                "the leader guard reads the 'leader' observation; evaluate with `fusiondrive evaluate`, "
                "which asks the environment for it, or pass it in obs"
            )
        leader = np.asarray(obs["leader"], np.float32)
        ego_mps = self._ego_mps(obs)
        values = {
            "gap": leader_gap_m(leader),
            "ego": ego_mps,
            "leader": ego_mps - leader_closing_mps(leader),
            "present": leader_present(leader).astype(np.float32),
        }
        return {k: self._column(v) for k, v in values.items()}

    def _traffic_situation(self, obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        """What the yield guard reads, as ``[B, N]`` tensors: the objects around the ego in its
        frame (``spec.traffic_neighbors``: x, y in m, vx, vy in m/s) and ``ahead``, the slots that
        hold an object ahead of the ego's centre or level with it."""
        if "traffic" not in obs:
            raise ValueError(
                "the yield guard reads the 'traffic' observation; evaluate with `fusiondrive evaluate`, "
                "which asks the environment for it, or pass it in obs"
            )
        neighbors = traffic_neighbors(np.asarray(obs["traffic"], np.float32))
        ahead = neighbors.pop("present") & (neighbors["x"] >= 0.0)
        situation = {k: self._rows(v) for k, v in neighbors.items()}
        situation["ahead"] = torch.as_tensor(ahead, device=self.device)
        return situation

    def clears_traffic(self, next_speed_kph: torch.Tensor, traffic: dict[str, torch.Tensor]) -> torch.Tensor:
        """The yield guard's test ``[B, K]`` of candidates whose next ego speeds CEWM predicts as
        ``next_speed_kph [B, K]``: the ego moving straight ahead at that speed and each object
        ``ahead`` in ``traffic`` (``_traffic_situation``) at its velocity, their closest approach
        within ``yield_guard_horizon_s`` (``traffic_clearance_sq``) must stay at least
        ``yield_guard_radius_m``."""
        return self.traffic_clearance_sq(next_speed_kph, traffic) >= self.config.yield_guard_radius_m**2

    def traffic_clearance_sq(
        self, next_speed_kph: torch.Tensor, traffic: dict[str, torch.Tensor]
    ) -> torch.Tensor:
        """``[B, K]``: the squared closest approach (m^2, centre to centre) within
        ``yield_guard_horizon_s`` of any object ``ahead`` in ``traffic`` to the ego moving
        straight ahead at each candidate's next speed ``next_speed_kph [B, K]`` (inf: no object
        ahead). In the ego's frame the object's offset moves by its velocity less the ego's, so
        the closest approach is the clamped minimum of a quadratic: no search over time."""
        cfg = self.config
        ego = (next_speed_kph / 3.6).unsqueeze(-1)  # [B, K, 1], along x
        x, y = traffic["x"].unsqueeze(1), traffic["y"].unsqueeze(1)  # [B, 1, N]
        closing_x = traffic["vx"].unsqueeze(1) - ego  # [B, K, N]
        closing_y = traffic["vy"].unsqueeze(1).expand_as(closing_x)
        speed_sq = (closing_x * closing_x + closing_y * closing_y).clamp_min(1e-9)
        when = (-(x * closing_x + y * closing_y) / speed_sq).clamp(0.0, cfg.yield_guard_horizon_s)
        gap_x, gap_y = x + closing_x * when, y + closing_y * when
        distance_sq = gap_x * gap_x + gap_y * gap_y
        ahead = traffic["ahead"].unsqueeze(1)
        return torch.where(ahead, distance_sq, torch.full_like(distance_sq, float("inf"))).amin(dim=-1)

    def _route_situation(self, obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        """What the curve guard reads, as ``[B, ROUTE_LANES]`` tensors: the radius (m, inf when
        straight) of the ego's lane and of the next lanes on its route, and the distance to each
        lane's start (m; 0 for the ego's own); and ``ego [B, 1]``, the ego's speed (m/s)."""
        if "route" not in obs:
            raise ValueError(
                "the curve guard reads the 'route' observation; evaluate with `fusiondrive evaluate`, "
                "which asks the environment for it, or pass it in obs"
            )
        situation = {k: self._rows(v) for k, v in route_bends(np.asarray(obs["route"], np.float32)).items()}
        situation["ego"] = self._column(self._ego_mps(obs))
        return situation

    def keeps_curve_speed(self, next_speed_kph: torch.Tensor, route: dict[str, torch.Tensor]) -> torch.Tensor:
        """The curve guard's test ``[B, K]`` of candidates whose next ego speeds CEWM predicts as
        ``next_speed_kph [B, K]``: ``v'^2 <= a R + 2 b d`` for
        every lane of ``route`` (``_route_situation``), with ``d`` the distance to the lane's start
        left after the step (0 for the lane the ego is on: there the bend's own bound,
        ``v'^2 / R <= a``). Straight lanes bound nothing."""
        cfg = self.config
        next_mps = next_speed_kph / 3.6
        travelled = STEP_SECONDS * (route["ego"] + next_mps) / 2  # [B, K]
        radius = route["radius"].unsqueeze(1)  # [B, 1, L]
        left = (route["distance"].unsqueeze(1) - travelled.unsqueeze(-1)).clamp_min(0.0)
        left = torch.where(route["distance"].unsqueeze(1) > 0, left, torch.zeros_like(left))
        allowed_sq = cfg.curve_guard_lateral_mps2 * radius + 2.0 * cfg.curve_guard_decel_mps2 * left
        return (next_mps.unsqueeze(-1).pow(2) <= allowed_sq).all(dim=-1)

    @staticmethod
    def _ego_mps(obs: dict[str, np.ndarray]) -> np.ndarray:
        """The ego's speed ``[B]`` in m/s, from the raw ``state`` observation."""
        return speed_kph_from_state(np.asarray(obs["state"], np.float32)[:, STATE_SPEED_INDEX]) / 3.6

    def _rows(self, values: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(values, dtype=torch.float32, device=self.device)

    def _column(self, values: np.ndarray) -> torch.Tensor:
        return self._rows(values).view(-1, 1)

    def keeps_stopping_gap(
        self, next_speed_kph: torch.Tensor, leader: dict[str, torch.Tensor]
    ) -> torch.Tensor:
        """The leader guard's test ``[B, K]`` of candidates whose next ego speeds CEWM predicts as
        ``next_speed_kph [B, K]``: after the step (the leader holding its speed) the gap left
        beyond ``leader_guard_standstill_m`` must cover the distance that closing the speed
        difference at ``leader_guard_decel_mps2`` takes, ``(v' - v_leader)^2 / (2 b)``. A candidate
        that leaves the ego no faster than its leader (the gap not shrinking) passes, and so does
        every candidate with no leader in range."""
        cfg = self.config
        next_mps = next_speed_kph / 3.6
        next_gap = leader["gap"] - STEP_SECONDS * ((leader["ego"] + next_mps) / 2 - leader["leader"])
        closing = next_mps - leader["leader"]
        braking_m = closing.clamp_min(0.0).pow(2) / (2.0 * cfg.leader_guard_decel_mps2)
        needed = braking_m + cfg.leader_guard_standstill_m
        return (closing <= 0) | (next_gap >= needed) | (leader["present"] == 0)

    def _guard(
        self,
        action: torch.Tensor,
        cache: KVCache,
        timestep: torch.Tensor,
        normalized: dict[str, torch.Tensor],
        leader: dict[str, torch.Tensor] | None = None,
        traffic: dict[str, torch.Tensor] | None = None,
        route: dict[str, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """``action [B, 2]`` after the guards: the speed guard (``speed_guard_margin_kph``: the
        next speed ``predict_next_speed`` gives must stay under ``speed_guard_limit``), the leader
        guard (``leader_guard_decel_mps2``: ``keeps_stopping_gap`` on that next speed and
        ``leader``, ``_leader_situation``), the yield guard (``yield_guard_horizon_s``:
        ``clears_traffic`` on that next speed and ``traffic``, ``_traffic_situation``), the curve
        guard (``curve_guard_lateral_mps2``: ``keeps_curve_speed`` on that next speed and
        ``route``, ``_route_situation``) and the hazard guard (``hazard_guard``: the crash
        probability ``predict_crash`` gives must stay at or under it). The mode is judged first;
        only if some env's mode fails is the ladder of lower throttles (``GUARD_THROTTLES``, same
        steering) judged, and the highest throttle that passes all is executed. None passes: among
        those within the speed limit the least hazardous, and if none is within it (or there is no
        hazard guard) the one predicted slowest; with ``yield_guard_fallback: clearest``, if some
        pass every guard but the yield guard, the one of those with the largest
        ``traffic_clearance_sq`` instead. ``normalized``: this step's normalized observation."""
        size = action.shape[0]
        features = self.model.hazard_features(normalized) if self.config.hazard_guard is not None else None

        def judge(candidates: torch.Tensor) -> tuple[torch.Tensor, ...]:
            """``(ok, speed, crash, others, clearance_sq)`` per candidate: ``ok`` passes every
            guard, ``others`` every guard but the yield guard; ``clearance_sq`` is the yield
            guard's ``traffic_clearance_sq`` (None without it), ``speed`` and ``crash`` the
            predictions the guards read (None when none reads them)."""
            ok = torch.ones(candidates.shape[:2], dtype=torch.bool, device=action.device)
            speed = crash = None
            if self.speed_guard_limit is not None or any(x is not None for x in (leader, traffic, route)):
                speed = self.predict_next_speed(candidates, cache, timestep, normalized["state"])
            if self.speed_guard_limit is not None:
                ok &= speed <= self.speed_guard_limit
            if leader is not None:
                ok &= self.keeps_stopping_gap(speed, leader)
            if route is not None:
                ok &= self.keeps_curve_speed(speed, route)
            if self.config.hazard_guard is not None:
                crash = self.predict_crash(candidates, features)
                ok &= crash <= self.config.hazard_guard
            if traffic is None:
                return ok, speed, crash, ok, None
            clearance_sq = self.traffic_clearance_sq(speed, traffic)
            return ok & (clearance_sq >= self.config.yield_guard_radius_m**2), speed, crash, ok, clearance_sq

        # Most steps pass: the mode alone is judged first (one row per env).
        if bool(judge(action.unsqueeze(1))[0].all()):
            self.guard_trace.append(np.zeros(size, dtype=bool))
            return action
        own = action[:, THROTTLE : THROTTLE + 1]
        ladder = torch.tensor(GUARD_THROTTLES, dtype=action.dtype, device=action.device)
        throttles = torch.cat([own, torch.minimum(own, ladder)], dim=1)  # [B, K], highest first
        candidates = action.unsqueeze(1).repeat(1, throttles.shape[1], 1)
        candidates[:, :, THROTTLE] = throttles
        ok, speed, crash, others, clearance_sq = judge(candidates)
        if crash is None:
            fallback = speed.argmin(dim=1)
        else:
            limit = self.speed_guard_limit
            within = speed <= limit if limit is not None else torch.ones_like(ok)
            safest = torch.where(within, crash, torch.full_like(crash, float("inf"))).argmin(dim=1)
            fallback = (
                safest if speed is None else torch.where(within.any(dim=1), safest, speed.argmin(dim=1))
            )
        if self.config.yield_guard_fallback == "clearest" and clearance_sq is not None:
            # Braking only helps against a conflict it can clear: keep the clearest of the
            # candidates the other guards accept (argmax takes the first, highest throttle, of ties).
            score = torch.where(others, clearance_sq, torch.full_like(clearance_sq, -1.0))
            fallback = torch.where(others.any(dim=1), score.argmax(dim=1), fallback)
        choice = torch.where(ok.any(dim=1), ok.float().argmax(dim=1), fallback)
        self.guard_trace.append((choice != 0).cpu().numpy())
        return candidates[torch.arange(size, device=action.device), choice]

    def _candidate_outputs(
        self, candidates: torch.Tensor, cache: KVCache, timestep: torch.Tensor
    ) -> torch.Tensor:
        """The action-token outputs ``[B * K, W]`` of ``candidates [B, K, 2]`` taken at this step:
        each goes through the action token against the step's cached context ``cache`` (the
        history and this step's C, R, s tokens), all in one batch of ``B * K`` rows."""
        model = self.model
        size, count = candidates.shape[:2]
        tokens = model.embed_token(
            "action", candidates.reshape(size * count, 1, -1), timestep.repeat_interleave(count, dim=0)
        )
        past = (
            cache
            if count == 1  # the mode alone, judged on most steps: no copies of the context
            else [(k.repeat_interleave(count, 0), v.repeat_interleave(count, 0)) for k, v in cache]
        )
        hidden, _ = model.transformer.infer(tokens, past=past, keep_last=1)
        return hidden[:, -1]

    def predict_crash(self, candidates: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """The hazard head's crash probability ``[B, K]`` for each of ``candidates [B, K, 2]`` taken
        at this step, whose observation the head reads as ``features [B, F]``
        (``FusionModel.hazard_features``)."""
        count = candidates.shape[1]
        expanded = features.unsqueeze(1).expand(-1, count, -1)
        return torch.sigmoid(self.model.crash_logit(expanded, candidates))

    def predict_next_speed(
        self, candidates: torch.Tensor, cache: KVCache, timestep: torch.Tensor, state: torch.Tensor
    ) -> torch.Tensor:
        """CEWM's next ego speed (km/h) ``[B, K]`` for each of ``candidates [B, K, 2]`` taken at this
        step (``_candidate_outputs``): the "state" dynamics head's mean at the speed component.
        ``state [B, dim]``: the normalized current state (what a ``delta`` head's change adds to)."""
        size, count = candidates.shape[:2]
        hidden = self._candidate_outputs(candidates, cache, timestep)
        return self.model.next_speed_kph(hidden, state.repeat_interleave(count, dim=0)).view(size, count)


class FusionEnsemblePolicy(EnsemblePolicy, BudgetConditionedPolicy):
    """The members of an ensemble run acting together (``EnsemblePolicy``), batched like
    ``FusionPolicy``.

    Each member keeps its own tokens and context. Per step every member proposes an action, the
    executed action combines them (``ensemble_action``: ``mean``, or ``cautious``: the mean steering
    with the members' lowest throttle), and every member's context receives the executed action
    (as if it had chosen it). ``select_members`` restricts acting to a subset (``fusiondrive
    calibrate`` screens members on validation seeds; ``evaluate --members`` picks them by hand).
    """

    def __init__(self, members: Sequence[FusionPolicy], ensemble_action: str):
        super().__init__(members, ensemble_action)
        self.default_cost_budget = members[0].default_cost_budget

    def set_default_cost_budget(self, cost_budget: float) -> None:
        self.default_cost_budget = float(cost_budget)

    def reset(
        self,
        batch_size: int = 1,
        *,
        target_return: float | None = None,
        cost_budget: float | None = None,
        envs: Sequence[Any] | None = None,
    ) -> None:
        budget = self.default_cost_budget if cost_budget is None else float(cost_budget)
        super().reset(batch_size, target_return=target_return, cost_budget=budget, envs=envs)

    @property
    def target_returns(self) -> np.ndarray:
        return self.members[0].target_returns  # every member derives R0 from the same data
