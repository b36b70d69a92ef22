"""Benchmark: the keep-out bicycle (``examples/bicycle_obstacle.py``): how often the MPC and saved
policies enter the keep-out disc, beside their success.

Run from the repository root::

    python -m benchmarks.keep_out --quick --policy dagger=runs/bicycle-obstacle       # a smoke run
    python -m benchmarks.keep_out --policy dagger=runs/bicycle-obstacle \\
        --policy finetuned=runs/bicycle-obstacle-finetune --episodes 200 --steps 150 --workers 2

Every controller runs from the same ``--episodes`` inside and outside starts of the validation
stream (:func:`ampc.evaluate.validation.validation_states` with ``--seed``: starts no learner or
evaluation draws), ``--steps`` steps, through the one evaluator (:func:`ampc.evaluate.evaluate`,
the MPC's reference rollouts solved once and cached).  Per controller and region: success (the
success criterion), episodes entering the disc (its depth ``r^2 - |(y, theta) - c|^2`` above
``1e-3`` at some step after the start, as ``python -m examples.bicycle_obstacle`` counts), the
deepest entry, and how many starts lie in the disc already (their episodes count as entering it
unless the first step leaves it: no controller avoids those).

Output: a Rich table and ``benchmarks/results/keep_out[-quick].json``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from benchmarks._common import Run, console, parser, single_thread, table

#: A depth above this counts as entering the disc (the example's threshold).
ENTRY_DEPTH = 1e-3


def disc_depth(states: np.ndarray) -> np.ndarray:
    """``r^2 - (y - c_y)^2 - (theta - c_theta)^2`` of each state (positive inside the disc)."""
    from examples.bicycle_obstacle import CENTRE, RADIUS

    return RADIUS ** 2 - (states[..., 0] - CENTRE[0]) ** 2 - (states[..., 2] - CENTRE[1]) ** 2


def entries(states: np.ndarray) -> dict:
    """Of ``(n, T + 1, nx)`` trajectories: episodes entering the disc after their start, the
    deepest entry, and the episodes that start inside it."""
    depth = disc_depth(states)
    after = depth[:, 1:]
    return {"entered_disc": int(np.sum(np.nanmax(after, axis=1) > ENTRY_DEPTH)),
            "deepest_entry": float(np.nanmax(after)),
            "started_in_disc": int(np.sum(depth[:, 0] > 0))}


def main(argv: list[str] | None = None) -> None:
    p = parser(__doc__, "10 + 10 starts of 50 steps")
    p.add_argument("--config", type=Path, default=Path("configs/examples/bicycle-obstacle.toml"),
                   help="the experiment of the keep-out teacher")
    p.add_argument("--policy", action="append", default=[], metavar="NAME=PATH",
                   help="a run folder or policy folder to judge (repeatable)")
    p.add_argument("--episodes", type=int, default=200, help="starts per region (inside, outside)")
    p.add_argument("--steps", type=int, default=150, help="steps per episode")
    p.add_argument("--seed", type=int, default=0, help="the validation stream's seed (the starts)")
    p.add_argument("--workers", type=int, default=1, help="processes for the MPC's solves")
    args = p.parse_args(argv)
    if args.quick:
        args.episodes, args.steps = 10, 50
    single_thread()

    import dataclasses

    from ampc.evaluate import evaluate
    from ampc.evaluate.validation import validation_states
    from ampc.run.build import build_teacher
    from ampc.run.config import load_config
    from ampc.run.saved import load_run_policy

    config = load_config(args.config)
    teacher = build_teacher(config)
    plant = teacher.plant
    states = {r: validation_states(plant, args.episodes, r, args.seed) for r in ("inside", "outside")}
    ev = dataclasses.replace(config.evaluation_config(workers=args.workers), episodes_inside=args.episodes,
                             episodes_outside=args.episodes, steps=args.steps, timing_samples=10, holdable_horizon=0,
                             rmse_states=1)  # no RMSE is reported: label one visited state, not the run's label count
    run = Run("keep_out-quick" if args.quick else "keep_out", args.results_dir)
    rows: dict = {}
    for spec in args.policy:
        name, _, path = spec.partition("=")
        policy, _, _, _ = load_run_policy(path, args.config)
        evaluation = evaluate(policy.act, teacher, ev, states=states)
        for region, runs in evaluation.rollouts.items():
            if "mpc" not in rows.get(region, {}):
                rows.setdefault(region, {})["mpc"] = {
                    "success": evaluation["policy"][region]["mpc_success_rate"], **entries(runs["mpc"].states)}
            rows[region][name] = {"success": evaluation["policy"][region]["success_rate"],
                                  **entries(runs["policy"].states), "path": path}
        print(name, {r: rows[r][name] for r in rows}, flush=True)

    def show(results: dict) -> None:
        body = [[name, region, f"{r['success']:.3f}", r["entered_disc"], f"{r['deepest_entry']:.4f}",
                 r["started_in_disc"]]
                for region, by in results["rows"].items() for name, r in by.items()]
        console().print(table(f"The keep-out bicycle on {args.episodes} + {args.episodes} starts x {args.steps} steps",
                              ["controller", "region", "success", "entered the disc", "deepest (r^2 = 0.04)",
                               "started in it"], body))

    settings = {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items() if k != "results_dir"}
    run.finish({"settings": settings, "rows": rows}, show)


if __name__ == "__main__":
    main()
