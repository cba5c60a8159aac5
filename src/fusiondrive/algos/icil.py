"""ICIL: invariant causal imitation learning (Bica et al., 2021).

The observation features ``x`` are split by two encoders into causal (invariant) features
``z_c = f_c(x)``, on which the policy acts, and noise features ``z_n = f_n(x)`` that absorb
what varies between environments. Per update on transitions ``(s, a, s')``:

- ``L_bc    = |pi(z_c) - a|^2`` — imitation from the invariant features only.
- ``L_recon = |dec(z_c, z_n) - sg(x)|^2`` — together the two parts keep the observation.
- ``L_dyn   = |g(z_c, a) - sg(f_c(x'))|^2`` — z_c carries the controllable dynamics.
- ``L_mi    = max(0, CLUB estimate of I(z_c; z_n))`` (Cheng et al., 2020): ``E[log q(z_n|z_c)]
  - E[log q(z_n'|z_c)]`` with ``z_n'`` from shuffled samples; the variational ``q`` is trained
  by its own likelihood loss. Minimizing it makes the causal part independent of the noise
  part. Both feature sets are tanh-bounded.
- ``L_energy = E(sg[g](sg(z_c), pi(sg(z_c))))`` — the next state the policy leads to should
  have low energy under an energy model of the data's next causal states. Only the actor
  follows this term: the dynamics model ``g`` and the energy model are used with frozen
  (detached) parameters. The energy model is trained contrastively:
  ``E(z_c') - E(z_c' + noise) + w_reg (E(z_c')^2 + E(z_c' + noise)^2)``.

Boundedness (what went wrong before): ``g`` predicts a tanh-bounded next state (its target
``f_c(x')`` is tanh-bounded) and the energy is ``B tanh(e(z) / B)`` with ``B =
energy_bound``. Earlier the energy term also trained ``g``, whose output was unbounded, and
the energy was a plain ReLU MLP: minimizing ``E(g(z_c, pi(z_c)))`` moved ``g``'s predictions
(and the actor's actions) far outside the region the energy model was fitted on, where a
piecewise-linear energy falls without bound (``energy_policy`` ~ -1,100, the total loss
negative, the actor's outputs saturated and ``bc_loss`` stuck at ~1.6: the car steered off
the road within 8-28 steps). Now ``w_energy L_energy >= -w_energy B``: the loss is bounded
below and the energy term cannot outweigh imitation.

``L = L_bc + w_recon L_recon + w_dyn L_dyn + w_mi L_mi + w_energy L_energy``.
Acting (deterministic): ``pi(tanh(f_c(x)))``. Trains on the safe episodes (cost < kappa)
unless ``safe_episodes_only: false`` (``safe_imitation.SafeEpisodeSelection``, shared with bc-safe).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch.func import functional_call

from fusiondrive.algos.base import Algorithm, FeedForwardPolicy, load_module_state, module_state
from fusiondrive.algos.registry import register
from fusiondrive.algos.safe_imitation import SafeEpisodeSelection, SafeImitationConfig
from fusiondrive.data.batch import TransitionBatch
from fusiondrive.models.distributions import clamp_log_std, gaussian_log_prob
from fusiondrive.models.mlp import mlp
from fusiondrive.models.nets import DeterministicActor, ObsEncoder
from fusiondrive.models.optim import adamw, minimize
from fusiondrive.policy import Policy
from fusiondrive.spec import DataSpec


@dataclass
class ICILConfig(SafeImitationConfig):
    batch_size: int = 256
    hidden: tuple[int, ...] = (256, 256)
    bev_features: int = 128
    causal_dim: int = 32
    noise_dim: int = 16
    recon_weight: float = 1.0
    dynamics_weight: float = 1.0
    mi_weight: float = 0.1
    energy_weight: float = 0.1
    energy_noise_std: float = 0.5  # negatives for the energy model: data next states + this noise
    energy_reg_weight: float = 0.1  # keeps energies near 0 (the contrastive loss alone is unbounded)
    energy_bound: float = 1.0  # B: energies are B tanh(e / B), in (-B, B)
    aux_lr: float = 3e-4  # learning rate of the CLUB estimator and the energy model


@register("icil")
class ICIL(SafeEpisodeSelection, Algorithm):
    description = (
        "Invariant Causal Imitation Learning: causal/noise encoders, latent dynamics, MI and energy terms"
    )
    config_cls = ICILConfig

    def __init__(self, config: ICILConfig, spec: DataSpec, device="cpu"):
        super().__init__(config, spec, device)
        c = config
        self.encoder = ObsEncoder(spec, c.modalities, c.bev_features).to(self.device)
        dim, act = self.encoder.out_dim, spec.action_dim
        self.causal_encoder = mlp(dim, c.hidden, c.causal_dim).to(self.device)
        self.noise_encoder = mlp(dim, c.hidden, c.noise_dim).to(self.device)
        self.decoder = mlp(c.causal_dim + c.noise_dim, c.hidden, dim).to(self.device)
        self.dynamics = mlp(c.causal_dim + act, c.hidden, c.causal_dim).to(self.device)
        self.actor = DeterministicActor(c.causal_dim, act, c.hidden).to(self.device)
        self.mi_estimator = mlp(c.causal_dim, c.hidden, 2 * c.noise_dim).to(self.device)  # q(z_n | z_c)
        self.energy = mlp(c.causal_dim, c.hidden, 1).to(self.device)
        main = [
            self.encoder,
            self.causal_encoder,
            self.noise_encoder,
            self.decoder,
            self.dynamics,
            self.actor,
        ]
        self.optimizers = {
            "main": adamw([p for m in main for p in m.parameters()], c.lr),
            "mi": adamw(self.mi_estimator.parameters(), c.aux_lr),
            "energy": adamw(self.energy.parameters(), c.aux_lr),
        }

    def _modules(self) -> dict[str, torch.nn.Module]:
        return {
            "encoder": self.encoder,
            "causal_encoder": self.causal_encoder,
            "noise_encoder": self.noise_encoder,
            "decoder": self.decoder,
            "dynamics": self.dynamics,
            "actor": self.actor,
            "mi_estimator": self.mi_estimator,
            "energy": self.energy,
        }

    # Both feature sets are tanh-bounded: otherwise the encoders can shrink the CLUB estimate by
    # rescaling z_n faster than q follows, instead of by removing shared information.
    def _causal(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.causal_encoder(x))

    def _noise(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.noise_encoder(x))

    def _next_causal(self, z_c: torch.Tensor, actions: torch.Tensor, frozen: bool = False) -> torch.Tensor:
        """Latent dynamics ``g(z_c, a)``, tanh-bounded like its target ``f_c(x')``; ``frozen``
        evaluates it with detached parameters (gradients reach only the inputs)."""
        inputs = torch.cat([z_c, actions], -1)
        if frozen:
            return torch.tanh(functional_call(self.dynamics, _detached(self.dynamics), (inputs,)))
        return torch.tanh(self.dynamics(inputs))

    def _energy(self, z: torch.Tensor, frozen: bool = False) -> torch.Tensor:
        """``B tanh(e(z) / B)``: bounded, so no input can drive the energy to -inf."""
        bound = self.config.energy_bound
        raw = functional_call(self.energy, _detached(self.energy), (z,)) if frozen else self.energy(z)
        return bound * torch.tanh(raw / bound)

    def _noise_log_likelihood(self, z_c: torch.Tensor, z_n: torch.Tensor) -> torch.Tensor:
        mean, log_std = self.mi_estimator(z_c).chunk(2, -1)
        return gaussian_log_prob(mean, clamp_log_std(log_std), z_n)

    def update(self, batch: TransitionBatch, step: int) -> dict[str, float]:
        c = self.config
        x = self.encoder(batch.obs)
        z_c, z_n = self._causal(x), self._noise(x)
        with torch.no_grad():
            next_z_c = self._causal(self.encoder(batch.next_obs))

        bc_loss = (self.actor(z_c) - batch.actions).pow(2).sum(-1).mean()
        recon_loss = (self.decoder(torch.cat([z_c, z_n], -1)) - x.detach()).pow(2).mean()
        predicted_next = self._next_causal(z_c, batch.actions)
        dynamics_loss = (predicted_next - next_z_c).pow(2).mean()
        shuffled = torch.randperm(z_n.shape[0], device=self.device)
        mi_estimate = (
            self._noise_log_likelihood(z_c, z_n) - self._noise_log_likelihood(z_c, z_n[shuffled])
        ).mean()
        # A negative estimate only says q is not fitted yet (the true MI is >= 0): nothing to follow.
        mi_upper = mi_estimate.clamp_min(0.0)
        # Only the actor learns from the energy term: the dynamics and energy models are frozen here.
        state = z_c.detach()
        policy_next = self._next_causal(state, self.actor(state), frozen=True)
        energy_policy = self._energy(policy_next, frozen=True).mean()
        loss = (
            bc_loss
            + c.recon_weight * recon_loss
            + c.dynamics_weight * dynamics_loss
            + c.mi_weight * mi_upper
            + c.energy_weight * energy_policy
        )
        minimize(self.optimizers["main"], loss)
        # The estimator received gradients above (through L_mi) that are not its to follow.
        self.optimizers["mi"].zero_grad(set_to_none=True)

        # CLUB's variational q(z_n | z_c): maximum likelihood on the current (detached) features.
        mi_fit_loss = -self._noise_log_likelihood(z_c.detach(), z_n.detach()).mean()
        minimize(self.optimizers["mi"], mi_fit_loss)

        # Energy model of the data's next causal states: low on data, high on perturbed states.
        negatives = next_z_c + c.energy_noise_std * torch.randn_like(next_z_c)
        e_pos, e_neg = self._energy(next_z_c), self._energy(negatives)
        energy_loss = (e_pos - e_neg).mean() + c.energy_reg_weight * (e_pos.pow(2) + e_neg.pow(2)).mean()
        minimize(self.optimizers["energy"], energy_loss)

        return {
            "loss": loss.item(),
            "bc_loss": bc_loss.item(),
            "recon_loss": recon_loss.item(),
            "dynamics_loss": dynamics_loss.item(),
            "mi_estimate": mi_estimate.item(),
            "mi_fit_loss": mi_fit_loss.item(),
            "energy_policy": energy_policy.item(),
            "energy_loss": energy_loss.item(),
            "energy_gap": (e_neg - e_pos).mean().item(),
        }

    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.actor(self._causal(self.encoder(obs)))

    def policy(self) -> Policy:
        return FeedForwardPolicy(self.act, self.config.modalities, self.device)

    def state_dict(self) -> dict[str, Any]:
        return module_state(self._modules(), self.optimizers)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        load_module_state(state, self._modules(), self.optimizers)


def _detached(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {name: p.detach() for name, p in module.named_parameters()}
