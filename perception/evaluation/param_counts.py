"""Parameter counts of the paper's Table 1 models in a preset, beside the paper's figures.

    python -m perception.evaluation.param_counts [--preset paper-opv2v]
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from perception.models.detector import CooperativeDetector

# (model as the paper names it, fusion name here, millions of parameters in the paper's Table 1)
PAPER_TABLE_1 = (
    ("No Fusion", "none", 6.58),
    ("F-Cooper (MaxFusion)", "max", 7.27),
    ("AttFuse", "att", 6.58),
    ("V2VNet", "v2vnet", 14.61),
    ("V2X-ViT", "v2xvit", 13.45),
    ("AvgFusion", "avg", 7.27),
    ("C-3DFusion", "c3d", 7.27),
    ("C-AdaFusion", "cada", 7.27),
    ("S-AdaFusion", "sada", 7.27),
)


def parameter_table(preset: str = "paper-opv2v") -> list[tuple[str, str, int, float]]:
    """(model, fusion name, our parameter count, paper's millions) per row of Table 1."""
    return [(label, name, CooperativeDetector(preset, name).num_parameters(), paper)
            for label, name, paper in PAPER_TABLE_1]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="paper-opv2v")
    args = parser.parse_args(argv)
    print(f"Parameters of the Table 1 models, preset {args.preset}:\n")
    print("| model | fusion | parameters | ours (M) | paper (M) | agrees to 0.01 M |")
    print("| --- | --- | ---: | ---: | ---: | --- |")
    for label, name, count, paper in parameter_table(args.preset):
        agrees = "yes" if abs(round(count / 1e6, 2) - paper) < 1e-9 else "NO"
        print(f"| {label} | {name} | {count:,} | {count / 1e6:.2f} | {paper:.2f} | {agrees} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
