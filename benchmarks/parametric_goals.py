"""Benchmark: issue 11's goals for a parametric policy, read from finished runs and validations.

Run from the repository root after the runs (the commands are in
``configs/examples/bicycle-vr-mixed-short.toml``)::

    python -m benchmarks.parametric_goals --runs runs/vr-ms-0,runs/vr-ms-1,runs/vr-ms-2 \\
        --mpc-validation runs/mpc-vr-inside,runs/mpc-vr-outside

For every run (one seed) it reads the last iteration's ``metrics.json`` (the run's evaluation:
``rmse_policy_states`` inside and outside, with and without the worst 1% of states, success
against the MPC's on the same starts and parameters) and the run's validations
``RUN/validate-inside`` and ``RUN/validate-outside`` (``ampc validate --samples 1000``), set against
the MPC's validations on the same seed (the same starts and the same ``p`` per start): success
overall and per third of each parameter's range, on all starts and on the holdable ones (inside:
the starts from which some control keeps the state in 1.05 B, as :mod:`ampc.evaluate.holdable`
checks them).  The goals (issue 11): holdable success within 1 point of the MPC's overall and
within 3 points in each third, ``rmse_policy_states`` <= 0.15 inside and <= 0.40 outside, on every
seed.  Nothing is computed here that the runs did not measure: this script only gathers them.

Output: a Rich table per part and ``benchmarks/results/parametric_goals.json``.
"""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks._common import Run, console, parser, table

#: issue 11's thresholds
RMSE_GOAL = {"inside": 0.15, "outside": 0.40}
OVERALL_POINTS, THIRD_POINTS = 1.0, 3.0


def _last_metrics(run: Path) -> tuple[str, dict]:
    iterations = sorted(p for p in (run / "iterations").glob("it*") if (p / "metrics.json").is_file())
    if not iterations:
        raise SystemExit(f"{run}: no iteration with metrics.json (is the run finished?)")
    return iterations[-1].name, json.loads((iterations[-1] / "metrics.json").read_text())


def _validation(folder: Path) -> dict | None:
    path = folder / "validation.json"
    return json.loads(path.read_text()) if path.is_file() else None


def _rate(v: dict, holdable: bool) -> float | None:
    return v.get("success_rate_holdable") if holdable else v.get("success_rate")


def _thirds(v: dict, holdable: bool) -> list[float | None]:
    out = []
    for entry in (v.get("by_parameter") or {}).values():
        for b in entry["bins"]:
            out.append(b.get("success_rate_holdable") if holdable else b.get("success_rate"))
    return out


def _points(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else 100.0 * (a - b)


def main() -> None:
    p = parser(__doc__, "nothing smaller: it reads finished runs")
    p.add_argument("--runs", required=True, help="run folders, comma-separated (one per seed)")
    p.add_argument("--mpc-validation", required=True,
                   help="the MPC's validation folders, comma-separated: inside, then outside")
    args = p.parse_args()
    runs = [Path(r) for r in args.runs.split(",")]
    mpc_in, mpc_out = (Path(f) for f in args.mpc_validation.split(","))
    mpc_val = {"inside": _validation(mpc_in), "outside": _validation(mpc_out)}
    rows, val_rows = [], []
    for run in runs:
        it, m = _last_metrics(run)
        row = {"run": str(run), "iteration": it}
        for region in ("inside", "outside", "outside_parameters"):
            pol, mpc = m["policy"].get(region), m["mpc"].get(region)
            if pol is None:
                continue
            row[region] = {"rmse": pol["rmse_policy_states"],
                           "rmse_without_worst_1pct": pol["rmse_policy_states_without_worst_1pct"],
                           "success": pol["success_rate"], "mpc_success": mpc["success_rate"],
                           "episodes": pol["episodes"],
                           "by_parameter": {name: [{"low": b["low"], "high": b["high"],
                                                    "rmse": b.get("rmse_policy_states"),
                                                    "success": b.get("success_rate"),
                                                    "mpc_success": b.get("mpc_success_rate")}
                                                   for b in entry["bins"]]
                                            for name, entry in (pol.get("by_parameter") or {}).items()}}
        row["rmse_goal_met"] = all(row[r]["rmse"] <= RMSE_GOAL[r] for r in RMSE_GOAL if r in row)
        rows.append(row)
        for region in ("inside", "outside"):
            v, ref = _validation(run / f"validate-{region}"), mpc_val[region]
            if v is None or ref is None:
                continue
            holdable = region == "inside" and v.get("success_rate_holdable") is not None
            diff = _points(_rate(v, holdable), _rate(ref, holdable))
            thirds = [_points(a, b) for a, b in zip(_thirds(v, holdable), _thirds(ref, holdable))]
            val_rows.append({
                "run": str(run), "region": region, "samples": v["samples"], "holdable": holdable,
                "policy": _rate(v, holdable), "mpc": _rate(ref, holdable),
                "policy_all_starts": v["success_rate"], "mpc_all_starts": ref["success_rate"],
                "points": diff, "policy_thirds": _thirds(v, holdable), "mpc_thirds": _thirds(ref, holdable),
                "points_thirds": thirds, "same_seed": v["seed"] == ref["seed"],
                "goal_met": diff is not None and diff >= -OVERALL_POINTS
                and all(t is not None and t >= -THIRD_POINTS for t in thirds)})

    def fmt(x, spec=".3f"):
        return "-" if x is None else format(x, spec)

    def show(results: dict) -> None:
        regions = ("inside", "outside", "outside_parameters")
        console().print(table(
            "Runs' evaluation (200 episodes per region, 250 steps): RMSE (policy states) and success",
            ["run", "it", *[f"RMSE {r[:7]}" for r in regions], *[f"-1% {r[:7]}" for r in regions],
             *[f"success {r[:7]} (MPC)" for r in regions], "RMSE goal"],
            [[r["run"], r["iteration"], *[fmt(r.get(g, {}).get("rmse")) for g in regions],
              *[fmt(r.get(g, {}).get("rmse_without_worst_1pct")) for g in regions],
              *[f"{fmt(r[g]['success'])} ({fmt(r[g]['mpc_success'])})" if g in r else "-" for g in regions],
              "met" if r["rmse_goal_met"] else "missed"] for r in results["runs"]]))
        console().print(table(
            "Validation (ampc validate, same seed for policy and MPC): success, holdable starts inside",
            ["run", "region", "n", "policy", "MPC", "points", "policy thirds", "MPC thirds", "points thirds", "goal"],
            [[v["run"], v["region"], v["samples"], fmt(v["policy"]), fmt(v["mpc"]), fmt(v["points"], "+.1f"),
              " / ".join(fmt(t) for t in v["policy_thirds"]), " / ".join(fmt(t) for t in v["mpc_thirds"]),
              " / ".join(fmt(t, "+.1f") for t in v["points_thirds"]), "met" if v["goal_met"] else "missed"]
             for v in results["validation"]]))

    run = Run("parametric_goals", args.results_dir)
    run.finish({"runs": rows, "validation": val_rows,
                "mpc_validation": {k: (None if v is None else {key: v.get(key) for key in (
                    "samples", "success_rate", "success_rate_holdable", "seed", "by_parameter")})
                    for k, v in mpc_val.items()}}, show)


if __name__ == "__main__":
    main()
