"""A bird's-eye picture of a frame: LiDAR points coloured by vehicle, ground-truth boxes, each agent's
detections, links coloured by the level sent (solid where it arrived, dashed where it was lost or late), each
agent's budget used and the step's mean reward. Drawn with matplotlib's Agg
canvas (no display needed); ``human`` mode shows the picture in a pygame window."""

from __future__ import annotations

import numpy as np

from coopenv.observation import FrameView
from perception.utils.boxes import bev_corners

__all__ = ["render_view", "show", "close"]

LINK_COLOURS = {"boxes": "#1f77b4", "sparse": "#ff7f0e", "full": "#d62728"}
_VEHICLE_COLOURS = ["#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f", "#1f77b4"]
_POINTS_SHOWN = 4000


def render_view(view: FrameView, last: dict, budget: int, extent: tuple[float, float, float, float],
                pixels: int = 640) -> np.ndarray:
    """An (pixels, pixels, 3) uint8 picture of the frame, with the last step's requests and detections."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(pixels / 100, pixels / 100), dpi=100)
    canvas = FigureCanvasAgg(figure)
    axes = figure.add_axes((0, 0, 1, 1))
    axes.set_facecolor("white")
    frame = view.frame
    cavs = list(frame.cavs.values())
    positions = np.array([c.pose[:2, 3] for c in cavs]).reshape(-1, 2)
    centre = positions.mean(axis=0) if len(positions) else np.zeros(2)
    half = max(extent[2] - extent[0], extent[3] - extent[1]) * 0.75
    rng = np.random.default_rng(0)
    for k, cav in enumerate(cavs):
        points = cav.points
        if len(points) > _POINTS_SHOWN:
            points = points[rng.choice(len(points), _POINTS_SHOWN, replace=False)]
        world = points[:, :3].astype(np.float64) @ cav.pose[:3, :3].T + cav.pose[:3, 3]
        axes.scatter(world[:, 0], world[:, 1], s=0.3, color=_VEHICLE_COLOURS[k % len(_VEHICLE_COLOURS)], alpha=0.5)
    visible = frame.objects.boxes[frame.objects.visible]
    for corners in bev_corners(visible) if len(visible) else []:
        axes.fill(corners[:, 0], corners[:, 1], fill=False, edgecolor="black", linewidth=0.8)
    for i, detections in last.get("detections", {}).items():
        pose = cavs[i].pose
        colour = _VEHICLE_COLOURS[i % len(_VEHICLE_COLOURS)]
        boxes = detections.boxes
        if len(boxes):
            corners = bev_corners(boxes) @ pose[:2, :2].T + pose[:2, 3]
            for c in corners:
                axes.fill(c[:, 0], c[:, 1], fill=False, edgecolor=colour, linewidth=1.0, linestyle="--")
    for i, served in last.get("kinds", {}).items():
        arrived = last.get("arrived", {}).get(i, served)
        for k, kind in served.items():
            (x0, y0), (x1, y1) = positions[k], positions[i]
            axes.annotate("", xy=(x1, y1), xytext=(x0, y0),
                          arrowprops={"arrowstyle": "->", "color": LINK_COLOURS[kind], "linewidth": 1.5,
                                      "linestyle": "-" if k in arrived else "--"})
    taken = last.get("bytes")
    for k, cav in enumerate(cavs):
        x, y = positions[k]
        axes.plot(x, y, marker="o", color=_VEHICLE_COLOURS[k % len(_VEHICLE_COLOURS)], markersize=6)
        label = cav.id if taken is None else f"{cav.id} {taken[k] / 1000:.1f}/{budget / 1000:.0f} kB"
        axes.text(x + 1.0, y + 1.0, label, fontsize=7)
    reward = f"   reward {last['reward']:+.3f}" if "reward" in last else ""
    axes.text(0.01, 0.99, f"t = {frame.timestamp:.1f} s{reward}   links: boxes (blue) sparse (orange) full (red), "
              "dashed: lost or late", transform=axes.transAxes, fontsize=7, va="top")
    axes.set_xlim(centre[0] - half, centre[0] + half)
    axes.set_ylim(centre[1] - half, centre[1] + half)
    axes.set_aspect("equal")
    axes.set_xticks([])
    axes.set_yticks([])
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def show(image: np.ndarray, window=None):
    """Show ``image`` in a pygame window (created on first use); returns the window."""
    import pygame

    if window is None:
        pygame.init()
        window = pygame.display.set_mode((image.shape[1], image.shape[0]))
        pygame.display.set_caption("coop_perception_v0")
    pygame.event.pump()
    window.blit(pygame.surfarray.make_surface(np.transpose(image, (1, 0, 2))), (0, 0))
    pygame.display.flip()
    return window


def close(window) -> None:
    import pygame

    pygame.display.quit()
