"""Shared baseline pieces: budget conversion and PID Lagrangian (algos.safe_q); VAE, MMD, critics,
encoder (models.nets)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fusiondrive.algos.bear_lag import BEARLagConfig, mmd_squared_laplacian
from fusiondrive.algos.safe_q import PIDLagrangian, per_step_cost_threshold
from fusiondrive.errors import UserError
from fusiondrive.models.nets import VAE, GaussianActor, ObsEncoder, QEnsemble, soft_update
from tests.algos.helpers_baselines import imitation_data

torch.set_num_threads(1)


def test_threshold_is_the_discounted_sum_of_an_even_per_step_share():
    kappa, horizon, gamma = 1.0, 1000, 0.99
    explicit = sum(kappa / horizon * gamma**t for t in range(horizon))
    assert per_step_cost_threshold(kappa, horizon, gamma) == pytest.approx(explicit, rel=1e-9)
    assert per_step_cost_threshold(2.0, 50, 1.0) == pytest.approx(2.0)
    assert per_step_cost_threshold(2.0, 50, 0.0) == pytest.approx(2.0 / 50)
    # Discounting can only shrink the budget a critic sees.
    assert per_step_cost_threshold(1.0, 100, 0.9) < per_step_cost_threshold(1.0, 100, 0.99) < 1.0
    with pytest.raises(ValueError):
        per_step_cost_threshold(1.0, 0, 0.99)


def test_pid_lagrangian_rises_above_threshold_and_falls_below():
    pid = PIDLagrangian(threshold=0.5, kp=0.05, ki=0.05, kd=0.01)
    values = [pid.update(1.5) for _ in range(30)]
    assert all(b >= a for a, b in zip(values, values[1:], strict=False))
    assert values[-1] > 1.0
    peak = values[-1]
    falling = [pid.update(0.0) for _ in range(60)]
    assert falling[0] < peak
    assert falling[-1] == pytest.approx(0.0)  # the integral decays to zero and lambda is clipped at 0
    assert all(v >= 0.0 for v in falling)


def test_pid_lagrangian_is_capped_and_round_trips():
    pid = PIDLagrangian(threshold=0.0, ki=10.0, max_value=3.0)
    for _ in range(5):
        pid.update(1.0)
    assert pid.value == pytest.approx(3.0)
    clone = PIDLagrangian(threshold=0.0, ki=10.0, max_value=3.0)
    clone.load_state_dict(pid.state_dict())
    assert clone.update(-0.5) == pytest.approx(pid.update(-0.5))


def test_vae_learns_the_data_and_flags_far_actions_by_kl():
    torch.manual_seed(0)
    features = torch.randn(256, 3)
    actions = torch.tanh(features[:, :2] * 0.5)  # actions a function of the state
    vae = VAE(3, 2, latent_dim=2, hidden=(32, 32))
    opt = torch.optim.Adam(vae.parameters(), lr=3e-3)
    first = None
    for _ in range(300):
        loss, _ = vae.loss(features, actions, kl_weight=0.5)
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.5 * first
    with torch.no_grad():
        far = -actions.sign() * 0.95  # the opposite corner of each data action
        assert vae.kl(features, far).mean() > 2.0 * vae.kl(features, actions).mean()
        samples = vae.decode(features)
    assert samples.abs().max() <= 1.0
    assert (samples - actions).pow(2).mean() < (far - actions).pow(2).mean()


def test_mmd_is_small_for_same_distribution_and_large_for_different():
    torch.manual_seed(0)
    x = torch.rand(4, 32, 2) * 0.2
    same = torch.rand(4, 32, 2) * 0.2
    different = torch.rand(4, 32, 2) * 0.2 + 0.7
    assert (mmd_squared_laplacian(x, same, 0.4) < 0.25 * mmd_squared_laplacian(x, different, 0.4)).all()


def test_bears_support_constraint_can_be_met_with_five_samples():
    # BEAR-Lag compares 5 actor with 5 VAE samples per state (sigma 0.4). Drawn from one
    # distribution, the unbiased MMD^2 averages under BEAR's eps = 0.05 squared; the biased
    # estimate's root stays far above it, so with it the dual alpha could only grow.
    torch.manual_seed(0)
    eps = 0.05
    assert BEARLagConfig().mmd_estimator == "unbiased"
    for std in (0.05, 0.2, 0.5):
        x, y = (torch.randn(2, 4096, 5, 2) * std).tanh()
        assert mmd_squared_laplacian(x, y, 0.4).mean() < eps**2
        assert mmd_squared_laplacian(x, y, 0.4, unbiased=False).sqrt().mean() > 4 * eps
        shifted = (y + 0.8).clamp(-1, 1)  # a policy off the data's support
        assert mmd_squared_laplacian(x, shifted, 0.4).mean() > (4 * eps) ** 2


def test_q_ensemble_shape_and_soft_update():
    q = QEnsemble(5, 2, (8,), n=3)
    assert q(torch.randn(7, 5), torch.randn(7, 2)).shape == (3, 7)
    target = QEnsemble(5, 2, (8,), n=3)
    before = [p.clone() for p in target.parameters()]
    soft_update(target, q, 0.25)
    for b, t, s in zip(before, target.parameters(), q.parameters(), strict=True):
        torch.testing.assert_close(t, 0.75 * b + 0.25 * s)


def test_gaussian_actor_log_prob_is_finite_at_the_action_limits():
    actor = GaussianActor(4, 2, (8,))
    dist = actor(torch.randn(3, 4))
    log_prob = dist.log_prob(torch.tensor([[1.0, -1.0], [0.0, 0.5], [-1.0, 1.0]]))
    assert torch.isfinite(log_prob).all()
    assert dist.mode().abs().max() < 1.0


def test_obs_encoder_normalizes_with_dataset_statistics():
    data = imitation_data(seed=1)
    spec = data.spec()
    encoder = ObsEncoder(spec, ("state", "lidar"))
    features = encoder({m: torch.as_tensor(v) for m, v in data.obs.items()})
    assert features.shape == (data.num_steps, spec.obs_shapes["state"][0] + spec.obs_shapes["lidar"][0])
    np.testing.assert_allclose(features.mean(0).numpy(), 0.0, atol=1e-4)
    np.testing.assert_allclose(features.std(0, unbiased=False).numpy(), 1.0, atol=1e-3)


def test_obs_encoder_rejects_modalities_the_data_lacks():
    spec = imitation_data().spec()
    with pytest.raises(UserError, match="bev"):
        ObsEncoder(spec, ("state", "bev"))
