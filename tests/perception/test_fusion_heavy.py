"""V2VNet and V2X-ViT fusion: interface, masking, symmetry, gradients, parameter counts and agreement with
direct (pairwise, per-window) implementations of OpenCOOD's formulas."""

import math

import pytest
import torch
import torch.nn.functional as F

from perception.models.fusion import build_fusion
from perception.models.fusion._agent_attention import HeterogeneousAgentAttention
from perception.models.fusion._window_attention import WindowAttention

C = 8
TINY = {
    "v2vnet": {},
    "v2xvit": {"depth": 2, "agent_heads": 2, "window_heads": (2, 1), "windows": (2, 4)},
}


def tiny(name, max_cav=6, **options):
    torch.manual_seed(0)
    return build_fusion(name, C, max_cav, **{**TINY[name], **options}).double().eval()


def inputs(seed, b=2, n=3, h=7, w=9, coverage=0.6):
    """Random maps: the ego covers every cell, partners a random part; partner 2 is infrastructure."""
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(b, n, h, w, generator=g) < coverage
    mask[:, 0] = True
    features = torch.randn(b, n, C, h, w, generator=g, dtype=torch.float64) * mask[:, :, None]
    priors = torch.zeros(b, n, 3, dtype=torch.float64)
    priors[:, :, 0] = torch.rand(b, n, generator=g, dtype=torch.float64) * 20
    priors[:, 1:, 1] = torch.randint(0, 4, (b, n - 1), generator=g).double() * 0.1
    if n > 2:
        priors[:, 2, 2] = 1.0
    return features, mask, priors


def pad_slots(features, mask, priors, extra):
    """Append ``extra`` padded slots: zero features, all-False masks, arbitrary priors."""
    b, n, c, h, w = features.shape
    features = torch.cat([features, features.new_zeros(b, extra, c, h, w)], dim=1)
    mask = torch.cat([mask, mask.new_zeros(b, extra, h, w)], dim=1)
    junk = torch.tensor([13.0, 0.3, 1.0], dtype=priors.dtype).expand(b, extra, 3)
    return features, mask, torch.cat([priors, junk], dim=1)


MODELS = ["v2vnet", "v2xvit"]


@pytest.mark.parametrize("name", MODELS)
def test_output_shape_on_sizes_that_are_not_window_multiples(name):
    features, mask, priors = inputs(0, b=2, n=3, h=7, w=9)
    out = tiny(name)(features, mask, priors)
    assert out.shape == (2, C, 7, 9) and torch.isfinite(out).all()


@pytest.mark.parametrize("name", MODELS)
def test_runs_with_a_single_vehicle_and_without_priors(name):
    features, mask, _ = inputs(1, b=1, n=1, h=5, w=6)
    out = tiny(name)(features, mask, None)
    assert out.shape == (1, C, 5, 6) and torch.isfinite(out).all()


@pytest.mark.parametrize("name", MODELS)
def test_padded_slots_never_change_the_output(name):
    model = tiny(name)
    features, mask, priors = inputs(2)
    expected = model(features, mask, priors)
    torch.testing.assert_close(model(*pad_slots(features, mask, priors, 3)), expected, rtol=0, atol=1e-10)
    # a partner that covers nothing is the same as an absent one
    silent = mask.clone()
    silent[:, 2] = False
    torch.testing.assert_close(model(features, silent, priors), model(features[:, :2], mask[:, :2], priors[:, :2]),
                               rtol=0, atol=1e-10)


@pytest.mark.parametrize("name", MODELS)
def test_masked_cells_never_change_the_output(name):
    model = tiny(name)
    features, mask, priors = inputs(3)
    mask[:, 0, 2:4, 3:6] = False  # the ego's own map may have holes too
    expected = model(features, mask, priors)
    noisy = features + 100.0 * torch.randn_like(features) * ~mask[:, :, None]
    assert not torch.equal(noisy, features)
    torch.testing.assert_close(model(noisy, mask, priors), expected, rtol=0, atol=1e-10)


@pytest.mark.parametrize("name", MODELS)
def test_partners_change_the_output_where_they_cover(name):
    model = tiny(name)
    features, mask, priors = inputs(4)
    changed = features.clone()
    changed[:, 1] += torch.randn_like(changed[:, 1]) * mask[:, 1, None]
    assert (model(changed, mask, priors) - model(features, mask, priors)).abs().max() > 1e-3


@pytest.mark.parametrize("name", MODELS)
def test_permuting_partners_leaves_the_output_unchanged(name):
    model = tiny(name)
    features, mask, priors = inputs(5, n=4)
    order = torch.tensor([0, 3, 1, 2])
    torch.testing.assert_close(model(features[:, order], mask[:, order], priors[:, order]),
                               model(features, mask, priors), rtol=0, atol=1e-10)


@pytest.mark.parametrize("name", MODELS)
def test_eval_mode_is_deterministic(name):
    model = tiny(name)
    features, mask, priors = inputs(6)
    assert torch.equal(model(features, mask, priors), model(features, mask, priors))


def test_v2xvit_dropout_acts_in_training_only():
    model = tiny("v2xvit").train()
    features, mask, priors = inputs(7)
    assert not torch.equal(model(features, mask, priors), model(features, mask, priors))
    model.eval()
    assert torch.equal(model(features, mask, priors), model(features, mask, priors))


@pytest.mark.parametrize("name", MODELS)
def test_gradients_reach_every_parameter(name):
    model = tiny(name).train()
    features, mask, priors = inputs(8, n=3)  # a vehicle ego and partner, an infrastructure partner
    model(features, mask, priors).square().sum().backward()
    dead = [key for key, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not dead, f"no gradient reaches {dead}"


def test_v2vnet_with_zero_hidden_state_leaves_gru_weights_without_gradient():
    # OpenCOOD's variant: the GRU starts from zeros, so its hidden-state weights never act
    model = tiny("v2vnet", gru_hidden="zeros").train()
    features, mask, priors = inputs(8)
    model(features, mask, priors).square().sum().backward()
    hidden_part = model.gru.candidate.weight.grad[:, 2 * C:]
    assert torch.count_nonzero(hidden_part) == 0


# ---------------------------------------------------------------- parameter counts at the paper's sizes

def conv(cin, cout, k, bias=True):
    return cin * cout * k * k + (cout if bias else 0)


def linear(cin, cout, bias=True):
    return cin * cout + (cout if bias else 0)


def layer_norm(c):
    return 2 * c


def test_parameter_counts_at_the_paper_configuration():
    c = 256
    v2vnet = conv(2 * c, c, 3) + conv(3 * c, 2 * c, 3) + conv(3 * c, c, 3) + linear(c, c)  # message, GRU, MLP
    agent = 2 * (3 * linear(c, 8 * 32) + linear(8 * 32, c)) + 2 * 4 * 8 * 32 * 32  # per type q, k, v, out; relations
    window = sum(linear(c, 3 * m * d, bias=False) + (2 * s - 1) ** 2 + linear(m * d, c)
                 for m, d, s in ((16, 16, 4), (8, 32, 8), (4, 64, 16)))
    split = linear(c, c, bias=False) + layer_norm(c) + linear(c, 3 * c, bias=False)
    feed_forward = layer_norm(c) + linear(c, 256) + linear(256, c)
    v2xvit = linear(c, c) + 3 * (layer_norm(c) + agent + layer_norm(c) + window + split + feed_forward)
    assert (v2vnet, v2xvit) == (6_554_880, 5_394_041)
    for name, expected in (("v2vnet", v2vnet), ("v2xvit", v2xvit)):
        model = build_fusion(name, c, 7)
        assert sum(p.numel() for p in model.parameters()) == expected

    # the full detectors of Table 1: PFN, backbone, shrink Conv3x3(384 -> 256, stride 2) + Conv3x3, heads on 256
    pfn, backbone = 768, 6_577_408
    shrink = conv(384, 256, 3) + conv(256, 256, 3)
    heads = conv(256, 2, 1) + conv(256, 14, 1)
    assert round((pfn + backbone + shrink + heads + v2vnet) / 1e6, 2) == 14.61
    assert round((pfn + backbone + shrink + heads + v2xvit) / 1e6, 2) == 13.45


# ---------------------------------------------------------------- agreement with direct implementations

def v2vnet_reference(model, features, mask):
    """OpenCOOD's loops: for every round, receiver i and sender j, Conv([h_j, h_i]) * mask_j; mean over the
    senders covering the cell; ConvGRU(input [h_i, message], hidden h_i); per-cell Linear on the ego."""
    b, n = features.shape[:2]
    cover = mask[:, :, None].double()
    states = features * cover
    for _ in range(model.num_iterations):
        updated = torch.empty_like(states)
        for i in range(n):
            pairs = [torch.cat([states[:, j] * cover[:, j], states[:, i]], 1) for j in range(n)]
            messages = torch.stack([model.message(pair) * cover[:, j] for j, pair in enumerate(pairs)], 1)
            if model.aggregation == "avg":
                message = messages.sum(1) / cover.sum(1).clamp_min(1)
            else:
                message = messages.masked_fill(cover == 0, -math.inf).amax(1)
            updated[:, i] = model.gru(torch.cat([states[:, i], message], 1), states[:, i])
        states = updated
    return model.output(states[:, 0].permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


@pytest.mark.parametrize("aggregation", ["avg", "max"])
def test_v2vnet_matches_the_pairwise_formulation(aggregation):
    model = tiny("v2vnet", aggregation=aggregation, num_iterations=3)
    features, mask, priors = inputs(9, n=3, h=6, w=5)
    torch.testing.assert_close(model(features, mask, priors), v2vnet_reference(model, features, mask))


def test_agent_attention_matches_the_pairwise_formulas():
    torch.manual_seed(1)
    heads, d = 2, 3
    attention = HeterogeneousAgentAttention(C, heads, d, dropout=0.0).double()
    g = torch.Generator().manual_seed(10)
    b, n, h, w = 2, 3, 2, 3
    x = torch.randn(b, n, h, w, C, generator=g, dtype=torch.float64)
    valid = torch.rand(b, n, h, w, generator=g) < 0.6
    valid[0, :, 0, 0] = False  # a cell nobody covers: output 0
    types = torch.tensor([[0, 1, 1], [1, 0, 0]])
    got = attention(x, valid, types)

    inner = heads * d
    expected = torch.zeros_like(got)
    for bi in range(b):
        qkv = [x[bi, a] @ attention.qkv_weight[types[bi, a]].T + attention.qkv_bias[types[bi, a]] for a in range(n)]
        q = [t[..., :inner].reshape(h, w, heads, d) for t in qkv]
        k = [t[..., inner:2 * inner].reshape(h, w, heads, d) for t in qkv]
        v = [t[..., 2 * inner:].reshape(h, w, heads, d) for t in qkv]
        for i in range(n):
            ti = types[bi, i]
            rel = [ti * 2 + types[bi, j] for j in range(n)]
            scores = torch.stack([torch.einsum("hwmp,mpq,hwmq->hwm", q[i], attention.relation_att[rel[j]], k[j])
                                  for j in range(n)], -1) / math.sqrt(d)
            scores = scores.masked_fill(~valid[bi].permute(1, 2, 0)[:, :, None, :], -math.inf)
            weights = torch.softmax(scores, -1).nan_to_num(0.0)
            mixed = sum(weights[..., j, None] * torch.einsum("mpc,hwmp->hwmc", attention.relation_msg[rel[j]], v[j])
                        for j in range(n))
            expected[bi, i] = mixed.reshape(h, w, inner) @ attention.out_weight[ti].T + attention.out_bias[ti]
    torch.testing.assert_close(got, expected)


def test_window_attention_matches_per_window_attention_with_masked_padding():
    torch.manual_seed(2)
    heads, d, s = 2, 3, 3
    attention = WindowAttention(C, heads, d, s, dropout=0.0).double()
    g = torch.Generator().manual_seed(11)
    b, n, h, w = 1, 2, 5, 7  # padded internally to 6 x 9
    x = torch.randn(b, n, h, w, C, generator=g, dtype=torch.float64)
    valid = torch.rand(b, n, h, w, generator=g) < 0.7
    got = attention(x, valid)

    qkv = attention.to_qkv(x)
    expected = torch.zeros(b, n, h, w, heads * d, dtype=torch.float64)
    for a in range(n):
        for r0 in range(0, h, s):
            for c0 in range(0, w, s):
                cells = [(r, c) for r in range(r0, min(r0 + s, h)) for c in range(c0, min(c0 + s, w))]
                keys = [cell for cell in cells if valid[0, a, cell[0], cell[1]]]
                for r, c in cells:
                    if not keys:
                        continue
                    for m in range(heads):
                        q = qkv[0, a, r, c, m * d:(m + 1) * d]
                        logits = torch.stack([
                            q @ qkv[0, a, kr, kc, heads * d + m * d:heads * d + (m + 1) * d] / math.sqrt(d)
                            + attention.position_bias[kr - r + s - 1, kc - c + s - 1] for kr, kc in keys])
                        weights = torch.softmax(logits, 0)
                        values = torch.stack([qkv[0, a, kr, kc, 2 * heads * d + m * d:2 * heads * d + (m + 1) * d]
                                              for kr, kc in keys])
                        expected[0, a, r, c, m * d:(m + 1) * d] = weights @ values
    expected = attention.to_out(expected)
    check = valid[..., None].expand_as(got)  # every valid query has a valid key: itself
    torch.testing.assert_close(got[check], expected[check])


def test_v2xvit_treats_cells_nobody_covers_like_its_internal_padding():
    model = tiny("v2xvit")  # windows 2 and 4: a 6 x 6 map is padded to 8 x 8 inside the 4-window branch
    features, mask, priors = inputs(12, n=3, h=6, w=6)
    wide_features = F.pad(features, (0, 2, 0, 2))
    wide_mask = F.pad(mask, (0, 2, 0, 2), value=False)
    wide = model(wide_features, wide_mask, priors)[..., :6, :6]
    torch.testing.assert_close(wide, model(features, mask, priors), rtol=0, atol=1e-10)


def test_v2xvit_delay_encoding_steps_and_infrastructure_type_matter():
    model = tiny("v2xvit")
    encoding = model.delay_encoding
    x = torch.zeros(1, 3, 1, 1, C, dtype=torch.float64)
    out = encoding(x, torch.tensor([[0.0, 0.1, 100.0]], dtype=torch.float64))
    table = encoding.linear(encoding.table.double())
    torch.testing.assert_close(out[0, :, 0, 0], table[[0, 2, encoding.max_len - 1]])  # 100 ms = two 50 ms steps

    features, mask, priors = inputs(13)
    base = model(features, mask, priors)
    delayed, typed = priors.clone(), priors.clone()
    delayed[:, 1, 1] += 0.2
    typed[:, 1, 2] = 1.0
    assert (model(features, mask, delayed) - base).abs().max() > 1e-4
    assert (model(features, mask, typed) - base).abs().max() > 1e-4
    assert torch.equal(model(features, mask, priors * torch.tensor([0.0, 1.0, 1.0], dtype=torch.float64)), base)


@pytest.mark.parametrize("name", MODELS)
def test_rejects_bad_inputs(name):
    model = tiny(name, max_cav=3)
    features, mask, priors = inputs(14, n=3)
    with pytest.raises(ValueError, match="channels"):
        model(features[:, :, :4], mask, priors)
    with pytest.raises(ValueError, match="max_cav"):
        model(*pad_slots(features, mask, priors, 1))
    with pytest.raises(ValueError, match="mask"):
        model(features, mask.double(), priors)
    with pytest.raises(ValueError, match="features"):
        model(features * math.nan, mask, priors)
    with pytest.raises(ValueError, match="infrastructure"):
        model(features, mask, priors + torch.tensor([0, 0, 0.5], dtype=torch.float64))
    with pytest.raises(ValueError, match="delay"):
        model(features, mask, priors - torch.tensor([0, 1.0, 0], dtype=torch.float64))
