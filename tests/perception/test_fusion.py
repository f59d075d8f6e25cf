import pytest
import torch
from torch import nn

from perception.models.fusion import FusionModel, build_fusion, fusion_names
from perception.models.fusion.pooling import masked_max, masked_mean
from perception.models.fusion.registry import FUSION_MODELS, register

PAPER = ["max", "avg", "sada", "c3d", "cada", "att"]
SYMMETRIC = ["max", "avg", "sada"]  # no slot is special
EGO_CENTRED = ["att"]  # the receiver's slot is special, the partners' order is not
C = 8
# Small builds of the models whose defaults are sized for 256 channels; any other registered model is built
# with its defaults at C channels, so that registering a model is enough to put it under the contract tests.
SMALL = {"v2xvit": {"depth": 1, "agent_heads": 2, "window_heads": (2, 1), "windows": (2, 4)}}


def inputs(b=2, n=3, c=C, h=5, w=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    features = torch.rand(b, n, c, h, w, generator=g)
    mask = torch.rand(b, n, h, w, generator=g) > 0.3
    mask[:, 0] = True  # the receiver always covers its own grid
    return features * mask[:, :, None], mask


def model(name, c=C, max_cav=5):
    torch.manual_seed(0)
    return build_fusion(name, c, max_cav, **SMALL.get(name, {})).eval()


def test_registry_lists_the_paper_models():
    assert set(PAPER) <= set(fusion_names())
    with pytest.raises(ValueError, match="unknown fusion model 'nope'"):
        build_fusion("nope", 4, 5)


def test_the_single_vehicle_modes_are_no_registered_model():
    """Every fusion name is a single-vehicle mode or an intermediate model, never both; the ego-only modes are
    single-vehicle ones."""
    from perception.models.modes import EGO_ONLY_MODES, SINGLE_VEHICLE_MODES, is_intermediate

    assert not set(SINGLE_VEHICLE_MODES) & set(fusion_names()) and set(EGO_ONLY_MODES) <= set(SINGLE_VEHICLE_MODES)
    assert all(is_intermediate(name) for name in fusion_names())
    assert not any(is_intermediate(name) for name in SINGLE_VEHICLE_MODES)


def test_every_registered_model_is_a_fusion_model_and_register_refuses_others():
    assert all(issubclass(FUSION_MODELS[name], FusionModel) for name in fusion_names())
    with pytest.raises(TypeError, match="must subclass"):
        register("plain")(nn.Module)
    with pytest.raises(ValueError, match="registered twice"):
        register("max")(FusionModel)
    assert "plain" not in fusion_names()


def test_a_registered_model_enters_the_registry_and_the_contract_tests():
    @register("_probe")
    class Probe(FusionModel):
        def __init__(self, channels, max_cav):
            super().__init__()

        def forward(self, features, mask, priors=None):
            return masked_max(features, mask)

    try:
        assert "_probe" in fusion_names()
        assert (Probe.fuses_stages, Probe.uses_shrink_header, Probe.shrink_kernel, Probe.shrink_stride,
                Probe.pooled_inputs) == (False, True, 1, 1, False)
        features, mask = inputs()
        torch.testing.assert_close(model("_probe")(features, mask), masked_max(features, mask))
    finally:
        del FUSION_MODELS["_probe"]


@pytest.mark.parametrize("name", fusion_names())
def test_shapes_and_single_vehicle(name):
    features, mask = inputs()
    fusion = model(name)
    assert fusion(features, mask).shape == (2, C, 5, 6)
    assert fusion(features[:, :1], mask[:, :1]).shape == (2, C, 5, 6)


@pytest.mark.parametrize("name", fusion_names())
def test_padded_slots_change_nothing(name):
    features, mask = inputs()
    fusion = model(name)
    padded = torch.cat([features, torch.zeros(2, 2, C, 5, 6)], dim=1)
    padded_mask = torch.cat([mask, torch.zeros(2, 2, 5, 6, dtype=torch.bool)], dim=1)
    torch.testing.assert_close(fusion(padded, padded_mask), fusion(features, mask))


@pytest.mark.parametrize("name", fusion_names())
def test_masked_cells_change_nothing(name):
    features, mask = inputs()
    fusion = model(name)
    garbage = features + 10.0 * (~mask[:, :, None]).float()  # values where nothing was sent
    torch.testing.assert_close(fusion(garbage, mask), fusion(features, mask))


@pytest.mark.parametrize("name", SYMMETRIC + EGO_CENTRED)
def test_partner_order_does_not_matter(name):
    features, mask = inputs(n=4)
    fusion = model(name)
    order = torch.tensor([0, 3, 1, 2])
    torch.testing.assert_close(fusion(features[:, order], mask[:, order]), fusion(features, mask))


@pytest.mark.parametrize("name", SYMMETRIC)
def test_symmetric_models_ignore_which_slot_is_the_receiver(name):
    features, mask = inputs(n=3)
    mask[:] = True
    fusion = model(name)
    order = torch.tensor([2, 0, 1])
    torch.testing.assert_close(fusion(features[:, order], mask[:, order]), fusion(features, mask))


def test_pooling_values():
    features, mask = inputs()
    expected_max = torch.where(mask[:, :, None], features, torch.tensor(-1.0)).amax(1)
    torch.testing.assert_close(masked_max(features, mask), expected_max)
    counts = mask.sum(1, keepdim=True)[:, :, None]
    torch.testing.assert_close(masked_mean(features, mask), (features * mask[:, :, None]).sum(1) / counts[:, 0])


def test_attention_weights_by_similarity_to_the_receiver():
    ego = torch.tensor([1.0, 0.0])
    similar, different = torch.tensor([2.0, 0.0]), torch.tensor([0.0, 2.0])
    features = torch.stack([ego, similar, different])[None, :, :, None, None]
    out = model("att", c=2)(features, torch.ones(1, 3, 1, 1, dtype=torch.bool))[0, :, 0, 0]
    scores = torch.tensor([1.0, 2.0, 0.0]) / 2 ** 0.5
    expected = (torch.softmax(scores, 0)[:, None] * features[0, :, :, 0, 0]).sum(0)
    torch.testing.assert_close(out, expected)


@pytest.mark.parametrize("name, kwargs, count", [
    ("sada", {}, 2 * 27 + 1), ("sada", {"kernel_size": 1}, 2 + 1),
    ("c3d", {}, 5 * 27 + 1), ("c3d", {"kernel_size": 1}, 5 + 1),
    ("cada", {}, 2 * 5 * 5 + 5 * 5 + 5 + 1), ("max", {}, 0), ("avg", {}, 0), ("att", {}, 0),
])
def test_parameter_counts(name, kwargs, count):
    assert sum(p.numel() for p in build_fusion(name, 256, 5, **kwargs).parameters()) == count


def test_slot_models_refuse_more_vehicles_than_max_cav():
    features, mask = inputs(n=3)
    with pytest.raises(ValueError, match="max_cav"):
        build_fusion("c3d", C, 2)(features, mask)


def test_gradients_flow():
    features, mask = inputs()
    features.requires_grad_(True)
    fusion = build_fusion("sada", C, 5)
    fusion(features, mask).sum().backward()
    assert features.grad.abs().sum() > 0 and fusion.conv.weight.grad.abs().sum() > 0


@pytest.mark.parametrize("in_channels, kernel_size", [(2, 3), (5, 3), (2, 1), (3, 5)])
def test_depth_tap_conv3d_equals_conv3d(in_channels, kernel_size):
    import torch.nn.functional as F

    from perception.models.fusion._conv3d import SingleOutputConv3d

    torch.manual_seed(0)
    conv = SingleOutputConv3d(in_channels, kernel_size)
    x = torch.randn(2, in_channels, 6, 5, 7, requires_grad=True)
    expected = F.conv3d(x, conv.weight, conv.bias, padding=kernel_size // 2)
    torch.testing.assert_close(conv(x), expected, atol=1e-5, rtol=1e-5)
    conv(x).sum().backward()
    assert conv.weight.grad.abs().sum() > 0 and x.grad.abs().sum() > 0


def test_untrained_cada_starts_at_the_identity_for_the_receiver():
    """A fresh C-AdaFusion returns the receiver's (non-negative) map, alone, with padded slots and
    with partners, whose weights start at 0 but get gradients."""
    features, mask = inputs(n=3)
    fusion = model("cada")
    ego = features[:, 0]
    torch.testing.assert_close(fusion(features[:, :1], mask[:, :1]), ego)
    padded = torch.cat([features[:, :1], torch.zeros(2, 3, C, 5, 6)], dim=1)
    padded_mask = torch.cat([mask[:, :1], torch.zeros(2, 3, 5, 6, dtype=torch.bool)], dim=1)
    torch.testing.assert_close(fusion(padded, padded_mask), ego)
    torch.testing.assert_close(fusion(features, mask), ego)
    fusion.train()
    (fusion(features, mask) * torch.rand(2, C, 5, 6)).sum().backward()
    assert fusion.conv.weight.grad[0, 1:].abs().sum() > 0 and fusion.excite[0].weight.grad.abs().sum() > 0


def test_cada_identity_init_draws_the_same_random_numbers():
    """The random init is drawn, then replaced: whatever is built after a C-AdaFusion is unchanged."""
    torch.manual_seed(0)
    build_fusion("cada", C, 5)
    after = torch.rand(3)
    torch.manual_seed(0)
    nn.Linear(10, 5, bias=False), nn.Linear(5, 5, bias=False), nn.Conv3d(5, 1, 1)
    torch.testing.assert_close(after, torch.rand(3), rtol=0, atol=0)


def test_untrained_c3d_starts_as_the_sum_of_the_slots():
    """A fresh C-3DFusion passes the receiver's map alone unchanged and adds every partner's sent
    cells to it, so an object only a partner sees reaches the head; every present slot gets a gradient."""
    features, mask = inputs(n=3)
    fusion = model("c3d")
    torch.testing.assert_close(fusion(features[:, :1], mask[:, :1]), features[:, 0])
    torch.testing.assert_close(fusion(features, mask), (features * mask[:, :, None]).sum(1))
    fusion.train()
    (fusion(features, mask) * torch.rand(2, C, 5, 6)).sum().backward()
    assert (fusion.conv.weight.grad[0, :3].abs().flatten(1).sum(1) > 0).all()  # slots 3, 4: padding
