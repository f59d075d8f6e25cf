import dataclasses

import numpy as np
import pytest
import torch

from perception.models.backbone import BEVBackbone
from perception.models.config import BackboneConfig, load_preset
from perception.models.pillars import PillarEncoder
from perception.models.warp import bev_affine, warp, warp_cells
from perception.utils.geometry import pose_matrix

EXTENT = (-8.0, -8.0, 8.0, 8.0)  # a 20 x 20 map of 0.8 m cells


def random_map(channels=3, size=20, seed=0):
    return torch.from_numpy(np.random.default_rng(seed).normal(size=(1, channels, size, size)).astype(np.float32))


def test_identity_copies_the_map():
    features = random_map()
    warped, valid = warp(features, bev_affine(np.eye(4), EXTENT))
    torch.testing.assert_close(warped, features, atol=0, rtol=0)
    assert bool(valid.all())


def test_whole_cell_shift():
    features = random_map()
    # The sender sits 2 cells ahead of the receiver and 3 cells to its left.
    warped, valid = warp(features, bev_affine(pose_matrix(1.6, 2.4), EXTENT))
    torch.testing.assert_close(warped[:, :, 3:, 2:], features[:, :, :-3, :-2], atol=0, rtol=0)
    assert not valid[0, :3].any() and not valid[0, :, :2].any() and valid[0, 3:, 2:].all()
    assert warped[:, :, :3].abs().max() == 0


def test_quarter_turn():
    features = random_map()
    # The sender is turned 90 degrees left: its x axis is the receiver's y axis.
    warped, valid = warp(features, bev_affine(pose_matrix(yaw=np.pi / 2), EXTENT))
    n = 20
    rows, cols = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    expected = features[0][:, n - 1 - cols, rows]  # receiver (r, c) <- sender (row n-1-c, col r)
    torch.testing.assert_close(warped[0], expected, atol=0, rtol=0)
    assert bool(valid.all())


def test_rotation_is_about_the_sensor_even_for_asymmetric_ranges():
    extent = (-4.0, -8.0, 12.0, 8.0)  # the sensor sits a quarter from the map's left edge
    features = random_map()
    warped, valid = warp(features, bev_affine(pose_matrix(yaw=np.pi), extent))
    # Turned by 180 degrees about the sensor: receiver x = -sender x. Receiver column c (x = -4 + 0.8 c + 0.4)
    # samples sender x = 3.6 - 0.8 c, i.e. column 9 - c, defined for c <= 9.
    for c in range(10):
        torch.testing.assert_close(warped[0, :, :, c], features[0].flip(1)[:, :, 9 - c], atol=0, rtol=0)
    assert valid[0, :, :10].all() and not valid[0, :, 10:].any()


def test_sparse_mask_travels_with_the_map():
    features = random_map()
    sent = torch.zeros(1, 20, 20, dtype=torch.bool)
    sent[0, 5:8, 5:8] = True
    warped, valid = warp(features * sent[:, None], bev_affine(pose_matrix(1.6, 0.0), EXTENT), sent)
    assert valid.sum() == 9 and valid[0, 5:8, 7:10].all()
    torch.testing.assert_close(warped[0, :, 5:8, 7:10], features[0, :, 5:8, 5:8], atol=0, rtol=0)


def test_warping_the_features_equals_encoding_moved_points():
    """warp(encode(points)) == encode(points moved by the same transform), away from the borders, for a
    translation-equivariant encoder (the PFN's weights on absolute x and y zeroed)."""
    config = dataclasses.replace(load_preset("lite"), point_range=(-25.6, -25.6, -3.0, 25.6, 25.6, 1.0),
                                 own_vehicle=None, max_pillars_test=100000,
                                 backbone=BackboneConfig((1, 1, 1), (2, 2, 2), (8, 8, 8), (1, 2, 4), (8, 8, 8)))
    torch.manual_seed(0)
    encoder, backbone = PillarEncoder(config).eval(), BEVBackbone(config.pfn_channels, config.backbone).eval()
    with torch.no_grad():
        encoder.linear.weight[:, :2] = 0
    rng = np.random.default_rng(0)
    n = 6000
    cells = rng.integers(8, 120, (n, 2))  # pillar indices, away from pillar boundaries below
    cloud = np.column_stack([-25.6 + 0.4 * cells[:, 0] + 0.2 + rng.uniform(-0.15, 0.15, n),
                             -25.6 + 0.4 * cells[:, 1] + 0.2 + rng.uniform(-0.15, 0.15, n),
                             rng.uniform(-2.5, 0.5, n), rng.uniform(0, 1, n)]).astype(np.float32)
    shift = np.array([3.2, -6.4])  # 8 and 16 pillars: whole cells at every stride of the pyramid
    moved = cloud.copy()
    moved[:, :2] += shift
    with torch.no_grad():
        sender = backbone(encoder([torch.from_numpy(cloud)]))
        receiver = backbone(encoder([torch.from_numpy(moved)]))
        warped, valid = warp(sender, bev_affine(pose_matrix(*shift), (-25.6, -25.6, 25.6, 25.6)))
    inner = (slice(None), slice(None), slice(20, 44), slice(20, 44))
    assert valid[0, 20:44, 20:44].all()
    scale = float(receiver[inner].abs().max())
    assert scale > 0.01
    torch.testing.assert_close(warped[inner], receiver[inner], atol=1e-4 * scale, rtol=1e-4)


@pytest.mark.parametrize("call, name", [
    (lambda: warp(torch.zeros(2, 3, 4), bev_affine(np.eye(4), EXTENT)), "features"),
    (lambda: warp(torch.zeros(2, 3, 4, 4), bev_affine(np.eye(4), EXTENT)), "theta"),
    (lambda: warp(torch.zeros(1, 3, 4, 4), bev_affine(np.eye(4), EXTENT), torch.zeros(1, 3, 3, dtype=torch.bool)),
     "mask"),
    (lambda: bev_affine(np.eye(3), EXTENT), "receiver_from_sender"),
    (lambda: bev_affine(np.eye(4), (1.0, 0.0, 0.0, 1.0)), "extent"),
])
def test_bad_input(call, name):
    with pytest.raises(ValueError, match=name):
        call()


def test_matches_grid_sample_for_arbitrary_poses():
    import torch.nn.functional as F

    features = random_map(seed=3)
    for pose in (pose_matrix(0.37, -1.21, yaw=0.4), pose_matrix(-2.5, 0.9, yaw=-2.2)):
        theta = bev_affine(pose, EXTENT)
        warped, _ = warp(features, theta)
        grid = F.affine_grid(torch.as_tensor(theta, dtype=torch.float32), [1, 1, 20, 20], align_corners=False)
        expected = F.grid_sample(features, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        torch.testing.assert_close(warped, expected, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("sparse", [False, True])
def test_warp_cells_gives_the_warp_at_its_valid_cells_bit_for_bit(sparse):
    """Fusion reads the warp at the valid cells only: there the cell-wise warp gives the same numbers (a sparse
    map's unsent cells zeroed first, as fusion sends it), and nothing elsewhere."""
    rng = np.random.default_rng(5)
    features = torch.cat([random_map(seed=s) for s in range(3)])
    poses = [pose_matrix(0.37, -1.21, yaw=0.004), pose_matrix(4.0, 0.0), pose_matrix(-2.5, 0.9, yaw=-2.2)]
    theta = bev_affine(np.stack(poses), EXTENT)
    mask = torch.from_numpy(rng.random((3, 20, 20)) < 0.1) if sparse else None
    sent = features if mask is None else features * mask[:, None].float()
    expected, valid = warp(sent, theta, mask)
    maps, cells, values, got_valid = warp_cells(features, theta, mask)
    assert torch.equal(got_valid, valid) and 0 < int(valid.sum()) < valid.numel()
    where = valid.reshape(3, -1).nonzero()
    assert torch.equal(maps, where[:, 0]) and torch.equal(cells, where[:, 1])
    assert torch.equal(values, expected.reshape(3, 3, 400)[maps, :, cells])
