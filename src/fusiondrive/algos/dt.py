"""A plain decision transformer (Chen et al. 2021) of the same size as FUSION.

Same encoders and transformer as FUSION, reward-to-go/state/action tokens only, deterministic
tanh action head with MSE, no world-model heads, no bisimulation, and the plain return-to-go
decrement online. It is both a registered baseline and the reference of the throughput benchmark.
"""

from __future__ import annotations

from dataclasses import dataclass

from fusiondrive.algos.fusion import PAPER_SWITCHES, PRESET_SWITCHES, FusionAlgorithm, FusionConfig
from fusiondrive.algos.registry import register


@dataclass
class DTConfig(FusionConfig):
    use_cost_token: bool = False
    use_cewm: bool = False
    use_cbl: bool = False
    action_loss: str = "mse"
    token_update: str = "dt"
    # The plain DT of Chen et al.: none of FUSION's recipe departures (fusion.PAPER_SWITCHES).
    token_transform: str = "linear"
    direct_conditioning: bool = False
    context_dropout: float = 0.0
    episode_weighting: str = "uniform"
    target_return_quantile: float | None = None


# A preset may turn on FUSION's departures (cpu-safe does); the plain DT keeps none of them.
@register("dt", overrides={k: PAPER_SWITCHES[k] for k in PRESET_SWITCHES})
class DecisionTransformer(FusionAlgorithm):
    description = "Decision transformer (return-conditioned, MSE actions) of FUSION's size"
    config_cls = DTConfig
