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

import torch
from torch import nn

from perception.config import DetectorConfig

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
    vehicle's box (x_min, y_min, x_max, y_max; its points are dropped) and both limits."""
    device = clouds[0].device if clouds else torch.device("cpu")
    points = torch.cat([c.reshape(-1, 4) for c in clouds]) if clouds else torch.zeros(0, 4, device=device)
    cloud = torch.repeat_interleave(torch.arange(len(clouds), device=device),
                                    torch.tensor([len(c) for c in clouds], device=device))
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

    # Group points by cell, input order kept within a cell (stable sort).
    sorted_cell, order = torch.sort(cell, stable=True)
    unique_cell, counts = torch.unique_consecutive(sorted_cell, return_counts=True)
    starts = counts.cumsum(0) - counts
    rank_in_pillar = torch.arange(len(order), device=device) - torch.repeat_interleave(starts, counts)

    # Rank pillars within their cloud by the input position of their first point.
    first_point = order[starts]
    by_appearance = torch.argsort(first_point)
    pillar_cloud = unique_cell[by_appearance] // grid.cells
    cloud_start = torch.searchsorted(pillar_cloud, torch.arange(len(clouds), device=device))
    pillar_rank = torch.empty_like(by_appearance)
    pillar_rank[by_appearance] = torch.arange(len(by_appearance), device=device) - cloud_start[pillar_cloud]

    kept = (rank_in_pillar < max_points_per_pillar) & torch.repeat_interleave(pillar_rank < max_pillars, counts)
    chosen = order[kept]
    kept_cell = cell[chosen]
    cell_count = torch.bincount(kept_cell, minlength=len(clouds) * grid.cells)
    return Pillarized(points[chosen], kept_cell, cell_count, len(clouds))


class PillarEncoder(nn.Module):
    """Clouds -> (B, C, rows, cols) pseudo-image: the 10 point features, Linear (no bias), BatchNorm1d,
    ReLU and a max over each pillar's points, scattered to the grid (empty cells are 0)."""

    def __init__(self, config: DetectorConfig):
        super().__init__()
        self.grid = PillarGrid.from_config(config)
        self.max_points_per_pillar = config.max_points_per_pillar
        self.max_pillars = (config.max_pillars_train, config.max_pillars_test)
        self.own_vehicle = config.own_vehicle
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
        return canvas.view(p.batch_size, g.rows, g.cols, self.channels).permute(0, 3, 1, 2).contiguous()
