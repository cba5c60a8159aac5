import itertools

import pytest
import torch

from fusiondrive.models.encoders import EncoderConfig, StateEncoder
from fusiondrive.models.normalize import ObsNormalizer
from fusiondrive.models.transformer import CausalTransformer

ALL_COMBINATIONS = [
    combo for r in (1, 2, 3) for combo in itertools.combinations(("state", "lidar", "bev"), r)
]


# Every combination with the conv lidar encoder, plus the MLP lidar encoder where lidar is on.
CASES = [(c, "conv") for c in ALL_COMBINATIONS] + [(c, "mlp") for c in ALL_COMBINATIONS if "lidar" in c]


@pytest.mark.parametrize(
    ("modalities", "lidar_encoder"), CASES, ids=lambda v: "+".join(v) if isinstance(v, tuple) else v
)
def test_state_encoder_shapes_for_every_modality_combination(spec_for, modalities, lidar_encoder):
    spec = spec_for(modalities)
    encoder = StateEncoder(EncoderConfig(modalities, 8, 12, 16, lidar_encoder), spec.obs_shapes)
    raw = {
        m: (torch.randint(0, 256, (5, *s), dtype=torch.uint8) if m == "bev" else torch.rand(5, *s))
        for m, s in spec.obs_shapes.items()
    }
    obs = ObsNormalizer(spec)(raw)
    features = encoder.components(obs)
    assert set(features) == set(modalities)
    assert all(f.shape == (5, 8) for f in features.values())
    z = encoder(obs)
    assert z.shape == (5, 12)
    assert torch.isfinite(z).all()


def test_causal_mask_later_tokens_never_change_earlier_outputs():
    torch.manual_seed(0)
    model = CausalTransformer(width=16, layers=2, heads=4, dropout=0.0).eval()
    tokens = torch.randn(2, 10, 16)
    changed = tokens.clone()
    changed[:, 6:] += torch.randn(2, 4, 16)
    out, _, _ = model(tokens)
    out_changed, _, _ = model(changed)
    torch.testing.assert_close(out[:, :6], out_changed[:, :6])
    assert not torch.allclose(out[:, 6:], out_changed[:, 6:])


def test_explicit_attention_path_matches_sdpa_and_is_causal():
    torch.manual_seed(0)
    model = CausalTransformer(width=16, layers=3, heads=2, dropout=0.0).eval()
    tokens = torch.randn(2, 7, 16)
    key_mask = torch.ones(2, 7, dtype=torch.bool)
    key_mask[1, :3] = False
    fast, _, _ = model(tokens, key_mask)
    slow, attention, _ = model(tokens, key_mask, return_attention=True)
    torch.testing.assert_close(fast, slow, rtol=1e-5, atol=1e-5)
    assert len(attention) == 3 and attention[0].shape == (2, 2, 7, 7)
    for weights in attention:
        torch.testing.assert_close(weights.sum(-1), torch.ones(2, 2, 7))
        assert torch.all(weights.triu(diagonal=1) == 0)  # no query sees a later key
        # Real tokens of the padded item never look at its padding.
        assert torch.all(weights[1, :, 3:, :3] == 0)


def test_padding_is_invisible_to_real_tokens():
    torch.manual_seed(0)
    model = CausalTransformer(width=16, layers=2, heads=2, dropout=0.0).eval()
    real = torch.randn(1, 4, 16)
    padded = torch.cat([torch.randn(1, 3, 16), real], dim=1)
    mask = torch.tensor([[False] * 3 + [True] * 4])
    out_real, _, _ = model(real)
    out_padded, _, _ = model(padded, mask)
    torch.testing.assert_close(out_padded[:, 3:], out_real, rtol=1e-5, atol=1e-5)


def test_kv_cache_chunks_equal_one_full_pass():
    torch.manual_seed(0)
    model = CausalTransformer(width=16, layers=2, heads=2, dropout=0.0).eval()
    tokens = torch.randn(3, 9, 16)
    full, _, _ = model(tokens)
    head, _, cache = model(tokens[:, :6])
    tail, _, _ = model(tokens[:, 6:], past=cache)
    torch.testing.assert_close(torch.cat([head, tail], 1), full, rtol=1e-5, atol=1e-5)


def test_last_rows_returns_those_outputs_and_the_full_cache():
    torch.manual_seed(0)
    model = CausalTransformer(width=16, layers=3, heads=2, dropout=0.0).eval()
    tokens = torch.randn(2, 8, 16)
    key_mask = torch.ones(2, 8, dtype=torch.bool)
    key_mask[0, :3] = False
    rows = torch.tensor([2, 3, 6, 7])
    for mask in (None, key_mask):
        full, _, full_cache = model(tokens, mask)
        some, _, cache = model(tokens, mask, last_rows=rows)
        torch.testing.assert_close(some, full[:, rows], rtol=1e-5, atol=1e-5)
        for (k1, v1), (k2, v2) in zip(full_cache, cache, strict=True):
            torch.testing.assert_close(k1, k2)
            torch.testing.assert_close(v1, v2)


def test_functional_inference_path_equals_forward():
    torch.manual_seed(0)
    model = CausalTransformer(width=16, layers=3, heads=2, dropout=0.1).eval()
    tokens = torch.randn(2, 9, 16)
    reference, _, _ = model(tokens)
    head, cache = model.infer(tokens[:, :6], keep_last=1)
    torch.testing.assert_close(head, reference[:, 5:6], rtol=1e-5, atol=1e-5)
    tail, _ = model.infer(tokens[:, 6:], past=cache)
    torch.testing.assert_close(tail, reference[:, 6:], rtol=1e-5, atol=1e-5)
    full, _ = model.infer(tokens)
    torch.testing.assert_close(full, reference, rtol=1e-5, atol=1e-5)
