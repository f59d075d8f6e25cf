import dataclasses

import numpy as np
import pytest
import torch

from perception.models.config import load_preset
from perception.models.pillars import PillarEncoder, PillarGrid, pillarize

CONFIG = dataclasses.replace(load_preset("lite"), point_range=(-8.0, -6.4, -3.0, 8.0, 6.4, 1.0),
                             max_pillars_test=5, max_pillars_train=5, max_points_per_pillar=3,
                             align_to_world=False, map_lattice=0.0)  # sensor frames: the encoder drops the footprint
GRID = PillarGrid.from_config(CONFIG)  # 32 rows x 40 columns of 0.4 m


def cell_of(x, y):
    return int((y - GRID.y_min) / GRID.size_y) * GRID.cols + int((x - GRID.x_min) / GRID.size_x)


def points(*xyz):
    return torch.tensor([[x, y, z, 0.5] for x, y, z in xyz], dtype=torch.float32)


def test_range_crop_and_own_vehicle_removal():
    cloud = points((1.0, 0.0, -1.0),  # on the own vehicle: dropped
                   (5.0, 1.0, -1.0), (9.0, 0.0, -1.0),  # kept; outside x
                   (5.0, 7.0, -1.0), (5.0, 1.0, 2.0),  # outside y; outside z
                   (-8.0, -6.4, -3.0))  # on the lower bounds: kept
    p = pillarize([cloud], GRID, 32, 100, own_vehicle=CONFIG.own_vehicle)
    kept = sorted(p.points[:, :2].tolist())
    np.testing.assert_allclose(kept, [[-8.0, -6.4], [5.0, 1.0]], atol=1e-6)
    assert p.cell_count[cell_of(5.0, 1.0)] == 1 and p.num_pillars == 2


def test_limits_keep_the_first_points_and_pillars_in_input_order():
    same_pillar = [(5.05, 1.05, -1.0 + 0.1 * k) for k in range(5)]
    others = [(-6.0 + 1.0 * k, 2.0, -1.0) for k in range(7)]
    cloud = points(*others[:2], *same_pillar, *others[2:])
    p = pillarize([cloud], GRID, max_points_per_pillar=3, max_pillars=5)
    in_pillar = p.points[p.cell == cell_of(5.05, 1.05)]
    np.testing.assert_allclose(in_pillar[:, 2].numpy(), [-1.0, -0.9, -0.8], atol=1e-6)  # the first three
    kept_x = sorted({round(x, 2) for x in p.points[:, 0].tolist()})
    assert kept_x == [-6.0, -5.0, -4.0, -3.0, 5.05]  # first five pillars to appear


def test_limits_apply_per_cloud():
    cloud = points(*[(-6.0 + 1.0 * k, 2.0, -1.0) for k in range(8)])
    p = pillarize([cloud, cloud.clone()], GRID, 32, max_pillars=5)
    assert p.num_pillars == 10
    assert int((p.cell >= GRID.cells).sum()) == 5


def test_point_features_by_hand():
    encoder = PillarEncoder(CONFIG)
    cloud = points((5.05, 1.05, -1.0), (5.15, 1.15, -0.5))
    p = encoder.pillarize([cloud])
    features = encoder.point_features(p).numpy()
    # The pillar spans x 4.8-5.2 and y 0.8-1.2; its centre:
    centre_x, centre_y, centre_z = 5.0, 1.0, -1.0
    mean = cloud[:, :3].mean(0).numpy()
    np.testing.assert_allclose(features[:, :4], cloud.numpy(), atol=1e-6)
    np.testing.assert_allclose(features[:, 4:7], cloud[:, :3].numpy() - mean, atol=1e-6)
    np.testing.assert_allclose(features[:, 7:], cloud[:, :3].numpy() - [centre_x, centre_y, centre_z], atol=1e-6)


def test_encoder_equals_a_plain_pillar_loop():
    torch.manual_seed(0)
    encoder = PillarEncoder(dataclasses.replace(CONFIG, max_pillars_test=1000, max_points_per_pillar=32)).eval()
    with torch.no_grad():
        encoder.norm.running_mean.uniform_(-0.5, 0.5)
        encoder.norm.running_var.uniform_(0.5, 2.0)
    rng = np.random.default_rng(0)
    cloud = torch.from_numpy(np.column_stack([rng.uniform(-8, 8, 300), rng.uniform(-6.4, 6.4, 300),
                                              rng.uniform(-3, 1, 300), rng.uniform(0, 1, 300)]).astype(np.float32))
    with torch.no_grad():
        image = encoder([cloud])[0]
    assert image.shape == (CONFIG.pfn_channels, GRID.rows, GRID.cols)
    expected = torch.zeros_like(image)
    cells: dict[tuple[int, int], list[int]] = {}
    for k, (x, y, _, _) in enumerate(cloud.tolist()):
        if CONFIG.own_vehicle[0] <= x <= CONFIG.own_vehicle[2] and CONFIG.own_vehicle[1] <= y <= CONFIG.own_vehicle[3]:
            continue
        cells.setdefault((int((y + 6.4) / 0.4), int((x + 8) / 0.4)), []).append(k)
    with torch.no_grad():
        for (row, col), members in cells.items():
            pts = cloud[members]
            centre = torch.tensor([-8 + 0.4 * col + 0.2, -6.4 + 0.4 * row + 0.2, -1.0])
            f = torch.cat([pts, pts[:, :3] - pts[:, :3].mean(0), pts[:, :3] - centre], dim=1)
            expected[:, row, col] = torch.relu(encoder.norm(encoder.linear(f))).max(0).values
    torch.testing.assert_close(image, expected, atol=1e-5, rtol=1e-5)
    assert (image.abs().sum(0) > 0).sum() <= len(cells)


def test_empty_clouds_give_zero_maps():
    encoder = PillarEncoder(CONFIG).eval()
    image = encoder([torch.zeros(0, 4), points((20.0, 0.0, 0.0))])
    assert image.shape == (2, CONFIG.pfn_channels, GRID.rows, GRID.cols) and image.abs().max() == 0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu():
    encoder = PillarEncoder(CONFIG).eval()
    cloud = torch.rand(500, 4) * torch.tensor([16.0, 12.8, 4.0, 1.0]) - torch.tensor([8.0, 6.4, 3.0, 0.0])
    cpu = encoder([cloud])
    gpu = encoder.cuda()([cloud.cuda()])
    torch.testing.assert_close(gpu.cpu(), cpu, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("limits", [(32, 100000), (3, 100000), (32, 40), (2, 25)])
def test_compiled_and_torch_paths_agree(limits):
    from perception.models.pillars import _pillarize_cpu, _pillarize_torch

    rng = np.random.default_rng(4)
    clouds = [torch.from_numpy(np.column_stack([rng.normal(0, 3, n), rng.normal(0, 2, n), rng.uniform(-3.5, 1.5, n),
                                                rng.uniform(0, 1, n)]).astype(np.float32)) for n in (400, 0, 250)]
    points = torch.cat(clouds)
    sizes = [len(c) for c in clouds]
    a = _pillarize_cpu(points, sizes, GRID, *limits, CONFIG.own_vehicle)
    b = _pillarize_torch(points, sizes, GRID, *limits, CONFIG.own_vehicle)
    torch.testing.assert_close(a.cell_count, b.cell_count)
    order_a, order_b = torch.argsort(a.cell, stable=True), torch.argsort(b.cell, stable=True)
    torch.testing.assert_close(a.points[order_a], b.points[order_b])
    assert a.num_pillars <= 2 * limits[1]
