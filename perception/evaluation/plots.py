"""AP against the number of cooperating CAVs, from the JSON of ``python -m perception.evaluation.evaluate``:

    python -m perception.evaluation.plots --results docs/results/coop-synth.json --out docs/ap_vs_cavs.png

One panel per recording and metric (vehicle AP@0.7, and pedestrian AP@0.1 where the recording has
pedestrians), one line per checkpoint. ``k = 1`` is the ego alone; single-vehicle models (no fusion) are flat.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from perception.models.modes import is_intermediate
from perception.utils.io import atomic_write

__all__ = ["plot_ap_vs_cavs", "main"]

METRICS = (("vehicle", "0.7", "vehicle AP@0.7"), ("pedestrian", "0.1", "pedestrian AP@0.1"))


def _curve(run: dict, name: str, threshold: str) -> list[float | None]:
    return [run["by_cavs"][k].get(name, {}).get(threshold) for k in sorted(run["by_cavs"], key=int)]


def plot_ap_vs_cavs(runs: Sequence[dict], out: str | os.PathLike, models: Sequence[str] | None = None) -> Path:
    """Draw the panels for ``runs`` (evaluate's JSON ``runs``; only those with a sweep over CAVs), restricted to
    ``models`` (checkpoint names) if given, and write a PNG to ``out`` atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [r for r in runs if r.get("by_cavs") and (models is None or r["checkpoint"] in models)]
    if not runs:
        raise ValueError("no run with a sweep over the number of CAVs to plot")
    splits = list(dict.fromkeys(r["data"] for r in runs))
    panels = [(split, metric) for split in splits for metric in METRICS
              if any(r["data"] == split and any(v is not None for v in _curve(r, *metric[:2])) for r in runs)]
    figure, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 4.0), squeeze=False)
    for axis, (split, (name, threshold, label)) in zip(axes[0], panels, strict=True):
        for run in (r for r in runs if r["data"] == split):
            values = _curve(run, name, threshold)
            ks = [int(k) for k in sorted(run["by_cavs"], key=int)]
            points = [(k, 100 * v) for k, v in zip(ks, values, strict=True) if v is not None]
            style = "-" if is_intermediate(run["fusion"]) else "--"
            axis.plot(*zip(*points, strict=True), style, marker="o", markersize=3, label=run["checkpoint"])
        axis.set_title(f"{Path(split).name}: {label}")
        axis.set_xlabel("number of CAVs (ego included)")
        axis.set_ylabel("AP (%)")
        axis.set_xticks(ks)
        axis.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7, loc="lower right")
    figure.tight_layout()
    try:
        return atomic_write(out, lambda handle: figure.savefig(handle, dpi=110, format="png"))
    finally:
        plt.close(figure)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m perception.evaluation.plots",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", nargs="+", required=True,
                        help="JSON files of python -m perception.evaluation.evaluate")
    parser.add_argument("--out", required=True, help="PNG to write")
    parser.add_argument("--models", nargs="*", help="checkpoint names to plot (default all)")
    args = parser.parse_args(argv)
    runs = []
    for path in args.results:
        try:
            runs += json.loads(Path(path).read_text())["runs"]
        except (OSError, ValueError, KeyError) as error:
            raise SystemExit(f"{path}: not a results file of python -m perception.evaluation.evaluate "
                             f"({error})") from error
    print(plot_ap_vs_cavs(runs, args.out, args.models))
    return 0


if __name__ == "__main__":
    sys.exit(main())
