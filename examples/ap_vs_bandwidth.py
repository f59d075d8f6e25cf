"""Detection AP against communication cost: every baseline at the three V2X link rates, on the same
fixed-seed episodes; a Markdown table, a CSV and a Pareto plot.

    python examples/ap_vs_bandwidth.py [--episodes 3] [--frames 60] [--detector oracle] [--out runs/ap_vs_bandwidth]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from coopenv.baselines import make_policy, policy_names
from policies.compare import markdown_table, pareto_plot, sweep, write_csv


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--detector", default="oracle")
    parser.add_argument("--out", default="runs/ap_vs_bandwidth")
    args = parser.parse_args(argv)

    policies = {name: make_policy(name) for name in policy_names()}
    results = sweep(policies, budgets=("dsrc-3.6", "cv2x-7.2", "dsrc-27"), episodes=args.episodes,
                    detector=args.detector, max_cycles=args.frames,
                    progress=lambda done, total: print(f"  {done}/{total} runs", end="\r"))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(results, out / "results.csv")
    pareto_plot(results, out / "pareto.png")
    print(markdown_table(results))
    print(f"\nwrote {out / 'results.csv'} and {out / 'pareto.png'}")


if __name__ == "__main__":
    main()
