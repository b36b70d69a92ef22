"""Benchmark: RMSE and success against the number of MPC solves, DAgger with and without Sobolev.

Run from the repository root::

    python -m benchmarks.label_budget --budgets 2000,5000,10000 --seeds 0      # ~10 minutes on 2 cores
    python -m benchmarks.label_budget --quick                                  # a smoke run, ~2 minutes
    python -m benchmarks.label_budget --budgets 25000,50000,100000,150000 --seeds 0,1,2 \\
        --eval-inside 1000 --eval-outside 1000 --eval-steps 250               # issue 12's sizes (hours)

For each budget ``B`` (MPC solves = labels) and seed, one DAgger run per variant on the bicycle:

* D0: ``B / 2`` labels from MPC episodes of ``--steps`` steps started inside the box;
* ``--iterations`` rounds, each labelling ``B / (2 * iterations)`` states visited by the current
  policy's rollouts (half the starts inside, half outside: the ``mixed`` region of
  ``dagger-mixed-short``), aggregated, then ``--epochs`` epochs of fine-tuning;
* ``plain``: the trainer's MSE; ``sobolev``: the same labels with their sensitivities
  (``MPCTeacher(..., sensitivities=True)``) and the Jacobian term ``--sobolev-weight``
  (:mod:`ampc.learn.sobolev`; ``--augment-points`` first-order augmented samples per label, 0 by
  default).  Both variants share D0 (the same states and labels), so they differ only by what
  the trainer makes of them and by the states their own policies visit.

The last policy of each run is evaluated by :func:`ampc.evaluate.evaluate` on the same
evaluation starts (``--eval-inside``, ``--eval-outside``, ``--eval-steps``): ``rmse_policy_states``
inside and outside (with and without the worst 1% of states) and the success rate.  The solves
counted are the labels of training data only (the evaluation's own labels are not).

Output: a Rich table and ``benchmarks/results/label_budget.json``.
"""

from __future__ import annotations

from benchmarks._common import Run, console, parser, single_thread, table

single_thread()


def _dagger(teacher, plant, budget, seed, variant, args, d0):
    """One DAgger run; returns (policy, info)."""
    import time

    import numpy as np
    import torch

    from ampc.learn.trainer import TrainConfig, train
    from ampc.learners.dagger import rollout_starts
    from ampc.policy.mlp import Policy
    from ampc.sim import rollout

    sobolev = variant == "sobolev"
    config = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, learning_rate=args.learning_rate,
                         validation_fraction=0.0, seed=seed, sobolev_weight=args.sobolev_weight if sobolev else 0.0,
                         augment_points=args.augment_points if sobolev else 0, augment_radius=args.augment_radius)
    torch.manual_seed(seed)
    policy = Policy.from_plant(plant, hidden=tuple(args.hidden), activation=args.activation, seed=seed)
    x, u, j = d0
    started, solves, train_s = time.perf_counter(), len(x), 0.0
    per_round = (budget - len(x)) // max(args.iterations, 1)
    episodes = max(1, per_round // args.steps)
    for i in range(args.iterations + 1):
        if i > 0:
            x0 = rollout_starts(plant, episodes, "mixed", np.random.default_rng([seed, i, 7]))
            visited = rollout(policy.act, plant, x0, args.steps).visited()
            keep = np.all(np.isfinite(visited), axis=1) & plant.in_box(visited, scale=args.max_box_scale)
            visited = visited[keep][:per_round]
            labels = teacher.label(visited)
            ok = labels.success
            solves += len(visited)
            x, u = np.concatenate([x, visited[ok]]), np.concatenate([u, labels.controls[ok]])
            if labels.jacobian_state is not None:
                j = np.concatenate([j, labels.jacobian_state[ok]])
        t0 = time.perf_counter()
        train(policy, x, u, config, progress=False, jacobians=j if sobolev else None)
        train_s += time.perf_counter() - t0
    return policy, {"solves": int(solves), "train_samples": int(len(x)), "seconds": time.perf_counter() - started,
                    "train_seconds": train_s}


def _d0(teacher, plant, n, steps, seed):
    """D0: ``n`` labels from MPC episodes inside the box (with sensitivities where the teacher has them)."""
    import numpy as np

    from ampc.data import sample_initial_states
    from ampc.sim import rollout

    episodes = max(1, n // steps)
    x0 = sample_initial_states(plant, episodes, "inside", np.random.default_rng([seed, 0, 7]))
    run = rollout(teacher.label, plant, x0, steps)
    ok = run.labels.success
    return run.visited()[ok], run.labels.controls[ok], run.labels.jacobian_state[ok]


def main() -> None:
    from ampc.learn.trainer import TrainConfig

    p = parser(__doc__, "budgets 1000,2000, one seed, 20 + 20 evaluation episodes of 60 steps")
    p.add_argument("--budgets", default="2000,5000,10000", help="MPC solves per run, comma-separated")
    p.add_argument("--seeds", default="0", help="seeds, comma-separated")
    p.add_argument("--variants", default="plain,sobolev", help="plain and/or sobolev")
    p.add_argument("--iterations", type=int, default=4, help="DAgger rounds after D0")
    p.add_argument("--steps", type=int, default=50, help="steps per training episode (D0 and rounds)")
    p.add_argument("--epochs", type=int, default=20, help="epochs of (fine-)tuning per round")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--learning-rate", type=float, default=1e-3)
    p.add_argument("--hidden", default="128,128", help="hidden layer widths")
    p.add_argument("--activation", default="tanh", help="smooth activations give the Jacobian term a gradient")
    p.add_argument("--sobolev-weight", type=float, default=0.1)
    p.add_argument("--augment-points", type=int, default=0)
    p.add_argument("--augment-radius", type=float, default=TrainConfig().augment_radius)
    p.add_argument("--max-box-scale", type=float, default=2.0)
    p.add_argument("--eval-inside", type=int, default=50)
    p.add_argument("--eval-outside", type=int, default=50)
    p.add_argument("--eval-steps", type=int, default=100)
    args = p.parse_args()
    if args.quick:
        args.budgets, args.eval_inside, args.eval_outside, args.eval_steps = "1000,2000", 20, 20, 60
    args.hidden = [int(h) for h in str(args.hidden).split(",")]
    budgets = [int(b) for b in args.budgets.split(",")]
    seeds = [int(s) for s in args.seeds.split(",")]
    variants = [v.strip() for v in args.variants.split(",")]

    from ampc.evaluate import evaluate
    from ampc.evaluate.config import EvaluationConfig
    from ampc.parallel import SerialExecutor
    from ampc.plants import load_plant
    from ampc.teacher import MPCTeacher

    run = Run("label_budget", args.results_dir)
    plant = load_plant("bicycle")
    plain_teacher = MPCTeacher(plant)
    sens_teacher = plain_teacher.with_sensitivities()
    eval_config = EvaluationConfig(episodes_inside=args.eval_inside, episodes_outside=args.eval_outside,
                                   steps=args.eval_steps, workers=1, timing_samples=5, holdable_horizon=0)
    rows = []
    for seed in seeds:
        for budget in budgets:
            d0 = _d0(sens_teacher, plant, budget // 2, args.steps, seed)
            for variant in variants:
                teacher = sens_teacher if variant == "sobolev" else plain_teacher
                policy, info = _dagger(teacher, plant, budget, seed, variant, args, d0)
                ev = evaluate(policy.act, plain_teacher, eval_config, executor=SerialExecutor())
                pol = ev["policy"]
                row = {"seed": seed, "budget": budget, "variant": variant, **info}
                for region in ("inside", "outside"):
                    row[f"rmse_{region}"] = pol[region]["rmse_policy_states"]
                    row[f"rmse_{region}_without_worst_1pct"] = pol[region]["rmse_policy_states_without_worst_1pct"]
                    row[f"success_{region}"] = pol[region]["success_rate"]
                    row[f"mpc_success_{region}"] = ev["mpc"][region]["success_rate"]
                rows.append(row)
                print(row, flush=True)

    def show(results: dict) -> None:
        console().print(table(
            "DAgger on the bicycle: RMSE (policy states) and success against MPC solves",
            ["seed", "budget", "variant", "solves", "RMSE in", "RMSE in -1%", "RMSE out", "RMSE out -1%",
             "success in", "success out", "s"],
            [[r["seed"], r["budget"], r["variant"], r["solves"], f"{r['rmse_inside']:.4f}",
              f"{r['rmse_inside_without_worst_1pct']:.4f}", f"{r['rmse_outside']:.4f}",
              f"{r['rmse_outside_without_worst_1pct']:.4f}", f"{r['success_inside']:.3f}",
              f"{r['success_outside']:.3f}", f"{r['seconds']:.0f}"] for r in results["rows"]]))

    settings = {k: v for k, v in vars(args).items() if k != "results_dir"}
    run.finish({"settings": settings, "rows": rows}, show)


if __name__ == "__main__":
    main()
