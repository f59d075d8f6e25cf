"""The ego gate (``ego_gate=True``): open at initialisation, the receiver's own map when closed, part of the
fusion for training and checkpoints."""

import dataclasses

import pytest
import torch

from perception.models.detector import CooperativeDetector
from perception.models.fusion import build_fusion
from perception.models.fusion._ego_gate import conv3x3_to_one
from perception.training.train import load_matching_weights, model_parts
from tests.perception.test_samples import TINY


def _inputs(seed=0, b=2, n=3, c=8, h=6, w=5):
    g = torch.Generator().manual_seed(seed)
    features = torch.randn(b, n, c, h, w, generator=g).relu()
    mask = torch.ones(b, n, h, w, dtype=torch.bool)
    return features, mask


@pytest.mark.parametrize("name", ["max", "sada"])
def test_the_gate_blends_the_receivers_map_and_the_fused_one(name):
    features, mask = _inputs()
    plain = build_fusion(name, 8, 3)
    gated = build_fusion(name, 8, 3, ego_gate=True)
    gate = {f"ego_gate.{k}": v for k, v in gated.ego_gate.state_dict().items()}
    gated.load_state_dict({**plain.state_dict(), **gate})
    fused = plain(features, mask)
    ego = features[:, 0]
    g = torch.sigmoid(torch.tensor(4.0))  # open at initialisation: 98 % of the fused map
    torch.testing.assert_close(gated.ego_gate(ego, gated(features, mask)), ego + g * (fused - ego))
    with torch.no_grad():
        gated.ego_gate.conv.bias.fill_(-60.0)  # closed: the receiver's own map, whatever the partners send
    torch.testing.assert_close(gated.ego_gate(ego, fused), ego)
    assert not torch.allclose(fused, ego)  # (the test would not tell the two apart otherwise)


def test_the_detector_applies_the_gate_and_trains_it_as_part_of_the_fusion(tmp_path):
    config = dataclasses.replace(TINY, compression_ratio=0)
    torch.manual_seed(0)
    plain = CooperativeDetector(config, "sada")
    path = tmp_path / "plain.pt"
    plain.save(path)
    gated = CooperativeDetector(config, "sada", ego_gate=True)
    _, fresh = load_matching_weights(gated, path)
    assert fresh == ["fusion.ego_gate.conv.weight", "fusion.ego_gate.conv.bias"]  # the rest loads unchanged
    assert any(p is gated.fusion.ego_gate.conv.weight for p in model_parts(gated)["fusion"].parameters())
    features, mask = _inputs(c=config.shrink_channels, h=gated.feature_size[0], w=gated.feature_size[1])
    with torch.no_grad():
        gated.fusion.ego_gate.conv.bias.fill_(-60.0)
        torch.testing.assert_close(gated._fused(features, mask, None), features[:, 0])
    gated.save(tmp_path / "gated.pt")
    again = CooperativeDetector.load(tmp_path / "gated.pt")
    assert again.fusion_options == {"ego_gate": True}
    torch.testing.assert_close(again.fusion.ego_gate.conv.bias, gated.fusion.ego_gate.conv.bias)


def test_the_gate_is_refused_where_it_has_no_single_map():
    with pytest.raises(ValueError, match="fuses every backbone stage"):
        build_fusion("att", 8, 3, ego_gate=True)
    with pytest.raises(ValueError, match="ego_gate must be true or false"):
        build_fusion("max", 8, 3, ego_gate="yes")


@pytest.mark.parametrize("channels_last", [False, True])
def test_the_gates_one_channel_convolution_is_conv2d(channels_last):
    g = torch.Generator().manual_seed(1)
    x = torch.randn(2, 5, 7, 6, generator=g)
    weight = torch.randn(1, 5, 3, 3, generator=g)
    expected = torch.nn.functional.conv2d(x, weight, padding=1)[:, 0]
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(conv3x3_to_one(x, weight), expected)
    with pytest.raises(ValueError, match=r"weight must have shape \(1, 5, 3, 3\)"):
        conv3x3_to_one(x, weight[:, :4])
