"""Point clouds to a BEV pseudo-image: range crop, removal of the sensor vehicle's own points, pillars,
the 10-feature point augmentation, PillarVFE and the scatter to the grid. Batched over clouds, in torch.

Pillars are handled sparsely: every kept point is embedded on its own and max-pooled straight into its
grid cell, so no (pillars x 32 x 10) padded tensor is built. This equals PointPillars' PillarVFE over the
real points of each pillar; OpenCOOD also max-pools over the zero padding of pillars with fewer than 32
points and counts it in the batch-norm statistics, which we do not (the padding is not data).

Limits are deterministic: within a pillar the first ``max_points_per_pillar`` points in input order are
kept, and per cloud the first ``max_pillars`` pillars in the order their first point appears.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import torch
from torch import nn

from perception.models.config import DetectorConfig

__all__ = ["PillarGrid", "Pillarized", "pillarize", "PillarEncoder", "POINT_FEATURES"]

POINT_FEATURES = 10  # x, y, z, intensity, 3 offsets to the pillar's point mean, 3 to the pillar centre


@dataclass(frozen=True)
class PillarGrid:
    """The pillar grid of a config: origin, cell size and shape (rows along y, columns along x)."""

    x_min: float
    y_min: float
    z_min: float
    x_max: float
    y_max: float
    z_max: float
    size_x: float
    size_y: float
    rows: int
    cols: int

    @classmethod
    def from_config(cls, config: DetectorConfig) -> PillarGrid:
        h, w = config.grid_size
        return cls(*config.point_range, *config.pillar_size, rows=h, cols=w)

    @property
    def cells(self) -> int:
        return self.rows * self.cols


@dataclass
class Pillarized:
    """Kept points of a batch of clouds and where they go: ``points`` (K, 4), ``cell`` (K,) flat index
    ``cloud * rows * cols + row * cols + col``, ``cell_count`` (B * rows * cols,) kept points per cell."""

    points: torch.Tensor
    cell: torch.Tensor
    cell_count: torch.Tensor
    batch_size: int

    @property
    def num_pillars(self) -> int:
        return int((self.cell_count > 0).sum())


def pillarize(clouds: list[torch.Tensor], grid: PillarGrid, max_points_per_pillar: int, max_pillars: int,
              own_vehicle: tuple[float, float, float, float] | None = None) -> Pillarized:
    """Assign the points of each cloud (sensor frame, (N, 4)) to pillars, applying the range, the own
    vehicle's box (x_min, y_min, x_max, y_max; its points are dropped) and both limits.

    On the CPU one compiled pass over the points does it all (as spconv's voxeliser does); elsewhere the
    same result comes from batched torch operations."""
    device = clouds[0].device if clouds else torch.device("cpu")
    points = torch.cat([c.reshape(-1, 4) for c in clouds]) if len(clouds) != 1 else clouds[0].reshape(-1, 4)
    if device.type == "cpu":
        return _pillarize_cpu(points, [len(c) for c in clouds], grid, max_points_per_pillar, max_pillars,
                              own_vehicle)
    return _pillarize_torch(points, [len(c) for c in clouds], grid, max_points_per_pillar, max_pillars,
                            own_vehicle)


def _pillarize_cpu(points: torch.Tensor, sizes: list[int], grid: PillarGrid, max_points_per_pillar: int,
                   max_pillars: int, own_vehicle: tuple[float, float, float, float] | None) -> Pillarized:
    own = (1.0, 1.0, -1.0, -1.0) if own_vehicle is None else own_vehicle  # an empty box drops nothing
    array = points.detach().contiguous().numpy()
    # Bounds in float32, as the torch path compares them with float32 points.
    bounds = np.array([grid.x_min, grid.y_min, grid.z_min, grid.x_max, grid.y_max, grid.z_max, grid.size_x,
                       grid.size_y, *own], dtype=np.float32)
    kept, cell, counts, n = _assign_points(array.astype(np.float32, copy=False), np.asarray(sizes, np.int64),
                                           *bounds, grid.rows, grid.cols, max_points_per_pillar, max_pillars)
    return Pillarized(torch.from_numpy(kept[:n]), torch.from_numpy(cell[:n]), torch.from_numpy(counts), len(sizes))


@numba.njit(cache=True, nogil=True)
def _assign_points(points, sizes, x_min, y_min, z_min, x_max, y_max, z_max, size_x, size_y, own_x0, own_y0, own_x1,
                   own_y1, rows, cols, max_points, max_pillars):  # pragma: no cover - compiled
    """One pass in input order: a point is kept if it is in range and off the own vehicle, its pillar
    exists or its cloud has fewer than ``max_pillars`` pillars, and the pillar has room. Returns the kept
    points and their cells (the first ``n`` rows), the count per cell, and ``n``."""
    total = points.shape[0]
    cells = rows * cols
    kept = np.empty((total, 4), np.float32)
    cell_of = np.empty(total, np.int64)
    counts = np.zeros(len(sizes) * cells, np.int64)
    i = 0
    n = 0
    for cloud in range(len(sizes)):
        pillars = 0
        for _ in range(sizes[cloud]):
            x, y, z = points[i, 0], points[i, 1], points[i, 2]
            if (x_min <= x < x_max and y_min <= y < y_max and z_min <= z < z_max
                    and not (own_x0 <= x <= own_x1 and own_y0 <= y <= own_y1)):
                col = min(int((x - x_min) / size_x), cols - 1)
                row = min(int((y - y_min) / size_y), rows - 1)
                c = cloud * cells + row * cols + col
                take = False
                if counts[c] == 0:
                    if pillars < max_pillars:
                        pillars += 1
                        take = True
                elif counts[c] < max_points:
                    take = True
                if take:
                    counts[c] += 1
                    kept[n, 0], kept[n, 1], kept[n, 2], kept[n, 3] = x, y, z, points[i, 3]
                    cell_of[n] = c
                    n += 1
            i += 1
    return kept, cell_of, counts, n


def _pillarize_torch(points: torch.Tensor, sizes: list[int], grid: PillarGrid, max_points_per_pillar: int,
                     max_pillars: int, own_vehicle: tuple[float, float, float, float] | None) -> Pillarized:
    device = points.device
    cloud = torch.repeat_interleave(torch.arange(len(sizes), device=device), torch.tensor(sizes, device=device))
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    keep = ((x >= grid.x_min) & (x < grid.x_max) & (y >= grid.y_min) & (y < grid.y_max)
            & (z >= grid.z_min) & (z < grid.z_max))
    if own_vehicle is not None:
        x0, y0, x1, y1 = own_vehicle
        keep &= ~((x >= x0) & (x <= x1) & (y >= y0) & (y <= y1))
    points, cloud = points[keep], cloud[keep]
    col = ((points[:, 0] - grid.x_min) / grid.size_x).long().clamp_(0, grid.cols - 1)
    row = ((points[:, 1] - grid.y_min) / grid.size_y).long().clamp_(0, grid.rows - 1)
    cell = cloud * grid.cells + row * grid.cols + col
    n_cells = len(sizes) * grid.cells
    counts = torch.bincount(cell, minlength=n_cells)

    # The limits usually do not bind; only then is anything sorted, and only what they touch.
    nonempty = torch.nonzero(counts).flatten()
    pillars_per_cloud = torch.bincount(nonempty // grid.cells, minlength=len(sizes))
    if bool((pillars_per_cloud > max_pillars).any()):
        index = torch.arange(len(cell), device=device)
        first = torch.full((n_cells,), len(cell), dtype=torch.long, device=device)
        first.scatter_reduce_(0, cell, index, "amin")
        by_appearance = nonempty[torch.argsort(first[nonempty])]  # clouds stay in order: their points do
        cloud_start = torch.cumsum(pillars_per_cloud, 0) - pillars_per_cloud
        rank = torch.arange(len(by_appearance), device=device) - cloud_start[by_appearance // grid.cells]
        allowed = torch.zeros(n_cells, dtype=torch.bool, device=device)
        allowed[by_appearance[rank < max_pillars]] = True
        keep = allowed[cell]
        points, cell = points[keep], cell[keep]
        counts = torch.bincount(cell, minlength=n_cells)
    if len(cell) and int(counts.max()) > max_points_per_pillar:
        crowded = torch.nonzero(counts[cell] > max_points_per_pillar).flatten()
        sorted_cell, order = torch.sort(cell[crowded], stable=True)  # input order within a cell
        _, group = torch.unique_consecutive(sorted_cell, return_counts=True)
        rank = torch.arange(len(order), device=device) - torch.repeat_interleave(torch.cumsum(group, 0) - group,
                                                                                  group)
        keep = torch.ones(len(cell), dtype=torch.bool, device=device)
        keep[crowded[order[rank >= max_points_per_pillar]]] = False
        points, cell = points[keep], cell[keep]
        counts = counts.clamp(max=max_points_per_pillar)
    return Pillarized(points, cell, counts, len(sizes))


class PillarEncoder(nn.Module):
    """Clouds -> (B, C, rows, cols) pseudo-image: the 10 point features, Linear (no bias), BatchNorm1d,
    ReLU and a max over each pillar's points, scattered to the grid (empty cells are 0)."""

    def __init__(self, config: DetectorConfig):
        super().__init__()
        self.grid = PillarGrid.from_config(config)
        self.max_points_per_pillar = config.max_points_per_pillar
        self.max_pillars = (config.max_pillars_train, config.max_pillars_test)
        # Maps in world axes get clouds already turned: their own points go before the turn (into_map_frames).
        self.own_vehicle = None if config.align_to_world else config.own_vehicle
        self.channels = config.pfn_channels
        self.linear = nn.Linear(POINT_FEATURES, config.pfn_channels, bias=False)
        self.norm = nn.BatchNorm1d(config.pfn_channels, eps=1e-3, momentum=0.01)

    def pillarize(self, clouds: list[torch.Tensor]) -> Pillarized:
        limit = self.max_pillars[0] if self.training else self.max_pillars[1]
        return pillarize(clouds, self.grid, self.max_points_per_pillar, limit, self.own_vehicle)

    def point_features(self, p: Pillarized) -> torch.Tensor:
        """(K, 10): x, y, z, intensity, offsets to the pillar's point mean and to the pillar's centre."""
        g = self.grid
        xyz = p.points[:, :3]
        sums = torch.zeros(p.batch_size * g.cells, 3, dtype=xyz.dtype, device=xyz.device)
        sums.index_add_(0, p.cell, xyz)
        mean = sums[p.cell] / p.cell_count[p.cell, None].to(xyz.dtype)
        flat = p.cell % g.cells
        centre = torch.stack([(flat % g.cols).to(xyz.dtype) * g.size_x + (g.x_min + g.size_x / 2),
                              (flat // g.cols).to(xyz.dtype) * g.size_y + (g.y_min + g.size_y / 2),
                              torch.full_like(xyz[:, 2], (g.z_min + g.z_max) / 2)], dim=1)
        return torch.cat([p.points, xyz - mean, xyz - centre], dim=1)

    def forward(self, clouds: list[torch.Tensor]) -> torch.Tensor:
        p = self.pillarize(clouds)
        g = self.grid
        if len(p.points) == 0:
            return torch.zeros(p.batch_size, self.channels, g.rows, g.cols, device=self.linear.weight.device)
        embedded = torch.relu(self.norm(self.linear(self.point_features(p))))
        canvas = torch.zeros(p.batch_size * g.cells, self.channels, dtype=embedded.dtype, device=embedded.device)
        # ReLU outputs are >= 0, so max-pooling onto a zero canvas is the max over each pillar's points.
        canvas = canvas.scatter_reduce(0, p.cell[:, None].expand(-1, self.channels), embedded, "amax")
        # (B, C, H, W) in channels-last memory, which the CPU convolutions of the backbone run fastest on.
        return canvas.view(p.batch_size, g.rows, g.cols, self.channels).permute(0, 3, 1, 2)
