"""Print the README's result tables (Markdown) from an `ampc reproduce` output directory.

    python scripts/results_markdown.py runs/reproduce-full
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def fmt(v, digits=3):
    return "-" if v is None else f"{v:.{digits}g}" if isinstance(v, float) else str(v)


def main(out: Path) -> None:
    s = json.loads((out / "summary.json").read_text())
    print("| experiment | labels | MPC success in / out | policy success in / out | RMSE in / out | wall s |")
    print("|---|---|---|---|---|---|")
    for name, r in s["learners"].items():
        print(f"| {name} | {r['labels']:,} | {fmt(r['MPC success in'])} / {fmt(r['MPC success out'])} | "
              f"{fmt(r['policy success in'])} / {fmt(r['policy success out'])} | {fmt(r['RMSE in'])} / {fmt(r['RMSE out'])} | "
              f"{fmt(r['wall s'])} |")
    print()
    print("| DAgger iteration | report (Table 1) | RMSE inside, mean ± sd | RMSE outside, mean ± sd | success in / out |")
    print("|---|---|---|---|---|")
    for r in s["dagger"]:
        print(f"| {r['iteration']} | {fmt(r['report'], 4)} | {fmt(r['rmse_inside_mean'])} ± {fmt(r['rmse_inside_sd'], 2)} | "
              f"{fmt(r['rmse_outside_mean'])} ± {fmt(r['rmse_outside_sd'], 2)} | "
              f"{fmt(r['success_inside_mean'])} / {fmt(r['success_outside_mean'])} |")
    print()
    print(f"Total wall time: {s['total_seconds']:.0f} s; per experiment: "
          + ", ".join(f"{k} {v:.0f} s" for k, v in s["seconds"].items()))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
