"""Benchmark: closed-loop fine-tuning (SPEC section 8) of a finished run's policy, judged against the MPC.

Run from the repository root::

    python -m benchmarks.finetune --quick --run runs/RUN                 # a smoke run (minutes)
    python -m benchmarks.finetune --run runs/bicycle-50k --episodes 200 \
        --learning-rate 1e-5 --imitation-weight 1,100                   # the evaluation's 200 + 200 starts

``--run`` is a run folder of any learner (``ampc dagger --config configs/variants/bicycle-50k.toml
--out runs/bicycle-50k``; a small one: add ``--set dagger.d0_episodes=400 --set dagger.iterations=3``
...).  Its policy (``policy/``, or ``iterations/itNN/`` with ``--iteration``), teacher (from its
``config.toml``) and aggregated data set (``data/``) are read; the policy is fine-tuned by
:func:`ampc.learners.finetune.finetune` on the closed-loop objective of the teacher's OCP (the data
set's states as part of the start mix, its labels as the imitation term), and both policies -- the
run's and the fine-tuned one -- are judged by the one evaluator (:func:`ampc.evaluate.evaluate`) on
the same ``--episodes`` inside and outside starts (the evaluation's seeded starts, ``--seed``) and
``--steps`` steps as the MPC, in one process (``--workers 1`` by default).  Per region:

* ``success`` of the policy and the MPC (SPEC section 5), and its failure reasons;
* the closed-loop cost ``sum_t l(x_t, u_t)`` over the MPC's per episode: ``cost_ratio`` median and
  p95 (the evaluator's) and ``sum_ratio`` = sum of the policy's costs / sum of the MPC's (finite
  episodes);
* constraint violations: episodes that leave 1.05 x B after entering B (``left_envelope``), and
  the largest and mean distance outside B per episode (box units, over the steps after entry);
* ``rmse_policy_states`` with and without the worst 1% of the visited states (the evaluator's).

Output: a Rich table and ``benchmarks/results/finetune[-quick].json`` (the fine-tuning log
included); ``--save DIR`` keeps each fine-tuned policy (``DIR/lambda-<w>``, ``ampc.policy.save_policy``) so that
``ampc validate --policy DIR`` can judge it on more starts.

``--from-scratch`` is differentiable predictive control alone: a freshly initialised network of the
run's policy's architecture and normalisation (weights seeded by ``--finetune-seed``) is trained on
the closed-loop objective with no labels -- no imitation term and no data-set starts, the start
mix is uniform samples (and the falsifier's) -- and saved as ``DIR/scratch``; the untrained
network is not evaluated.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from benchmarks._common import Run, console, parser, single_thread, table


def _violations(plant, states: np.ndarray) -> dict:
    """Per episode: leaves 1.05 x B after entering B; the largest and mean distance outside B
    (in box units) over the steps from the first one in B."""
    from ampc.evaluate.validation import failure_reasons

    centre = plant.state_box.mean(axis=1)
    half = (plant.state_box[:, 1] - plant.state_box[:, 0]) / 2
    with np.errstate(invalid="ignore", over="ignore"):
        z = np.max(np.abs((states - centre) / half), axis=-1)  # (n, T + 1): the box norm
        after = np.maximum.accumulate(z <= 1.0, axis=1)
        out = np.where(after, np.maximum(z - 1.0, 0.0), 0.0)
    reasons = failure_reasons(plant, states)
    finite = np.all(np.isfinite(out), axis=1)
    return {"left_envelope": int(np.sum(reasons == "left_box")),
            "never_entered": int(np.sum(reasons == "never_entered_box")),
            "missed_target": int(np.sum(reasons == "not_in_target")),
            "not_finite": int(np.sum(reasons == "non_finite")),
            "max_box_excess": float(np.max(out[finite])) if finite.any() else float("nan"),
            "mean_box_excess_per_episode": float(np.mean(out[finite].max(axis=1))) if finite.any() else float("nan"),
            "episodes_outside_box_after_entry": int(np.sum(out.max(axis=1) > 0))}


def _judge(evaluation, teacher, plant) -> dict:
    from ampc.teacher import stage_cost

    out = {}
    for region, runs in evaluation.rollouts.items():
        m = evaluation["policy"][region]
        pol, ref = runs["policy"], runs["mpc"]
        c_pol = stage_cost(teacher, pol.states, pol.controls)
        c_mpc = stage_cost(teacher, ref.states, ref.controls)
        ok = np.isfinite(c_pol) & np.isfinite(c_mpc)
        out[region] = {
            "success": m["success_rate"], "mpc_success": m["mpc_success_rate"],
            "cost_ratio_median": m["cost_ratio"]["median"], "cost_ratio_p95": m["cost_ratio"]["p95"],
            "cost_sum_ratio": float(c_pol[ok].sum() / c_mpc[ok].sum()) if ok.any() else float("nan"),
            "rmse_policy_states": m["rmse_policy_states"],
            "rmse_without_worst_1pct": m["rmse_policy_states_without_worst_1pct"],
            **_violations(plant, pol.states),
            "mpc_violations": _violations(plant, ref.states),
        }
    return out


def fresh_policy(policy, seed: int):
    """A freshly initialised :class:`ampc.policy.Policy` with ``policy``'s spec (architecture,
    normalisation boxes, plant), its weights drawn by PyTorch's default initialisation under ``seed``."""
    import torch

    from ampc.policy import Policy

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        fresh = Policy(policy.spec)
    return fresh.to(next(policy.parameters()).dtype)


def main(argv: list[str] | None = None) -> None:
    p = parser(__doc__, "20 + 20 starts of 100 steps, one short stage of fine-tuning")
    p.add_argument("--run", type=Path, default=Path("runs/bicycle-50k"), help="the run folder (config.toml, policy/, data/)")
    p.add_argument("--iteration", type=int, default=None, help="fine-tune iterations/itNN/'s policy instead of policy/")
    p.add_argument("--episodes", type=int, default=200, help="evaluation starts per region (inside, outside)")
    p.add_argument("--steps", type=int, default=250, help="steps per evaluation episode")
    p.add_argument("--seed", type=int, default=0, help="the evaluation's seed (its starts)")
    p.add_argument("--workers", type=int, default=1, help="processes for the MPC's solves")
    p.add_argument("--horizons", default="5,10,20", help="the curriculum's horizons, comma-separated")
    p.add_argument("--epochs", default="3", help="epochs per stage: one number or one per horizon")
    p.add_argument("--starts", type=int, default=2048)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--learning-rate", type=float, default=1e-4)
    p.add_argument("--imitation-weight", default="1", help="lambda; comma-separated: one fine-tuned policy each")
    p.add_argument("--dataset-share", type=float, default=0.5)
    p.add_argument("--falsifier-share", type=float, default=0.0)
    p.add_argument("--uniform-scale", type=float, default=1.0)
    p.add_argument("--finetune-seed", type=int, default=0)
    p.add_argument("--save", type=Path, default=None, help="save the fine-tuned policy here")
    p.add_argument("--from-scratch", action="store_true",
                   help="train a freshly initialised network with no labels (DPC alone) instead of the run's policy")
    args = p.parse_args(argv)
    if args.quick:
        args.episodes, args.steps, args.horizons, args.epochs, args.starts = 20, 100, "5,10", "1", 256
    single_thread()

    import torch

    from ampc.data import Dataset
    from ampc.evaluate import evaluate
    from ampc.evaluate.config import evaluation_states
    from ampc.learners.finetune import FinetuneConfig, finetune
    from ampc.policy import load_policy, save_policy
    from ampc.run.build import build_teacher
    from ampc.run.config import load_config

    torch.set_num_threads(1)
    config = load_config(args.run / "config.toml")
    teacher = build_teacher(config)
    plant = teacher.plant
    where = args.run / "policy" if args.iteration is None else args.run / "iterations" / f"it{args.iteration:02d}"
    base = load_policy(where)
    dataset = None if args.from_scratch else Dataset.open(args.run / "data")
    epochs = tuple(int(e) for e in args.epochs.split(","))
    run = Run("finetune-quick" if args.quick else "finetune", args.results_dir)
    candidates, logs = [("run", base)], {}
    weights = [float(w) for w in args.imitation_weight.split(",")]
    if args.from_scratch:  # no labels: neither imitation nor data-set starts
        base, candidates, weights = fresh_policy(base, args.finetune_seed), [], [0.0]
    for weight in weights:
        settings = FinetuneConfig(horizons=tuple(int(h) for h in args.horizons.split(",")),
                                  epochs=epochs if len(epochs) > 1 else epochs[0], starts=args.starts,
                                  batch_size=args.batch_size, learning_rate=args.learning_rate,
                                  imitation_weight=weight, dataset_share=args.dataset_share,
                                  falsifier_share=args.falsifier_share, uniform_scale=args.uniform_scale,
                                  seed=args.finetune_seed)
        tuned, log = finetune(base, ocp=teacher, settings=settings, rng=np.random.default_rng(settings.seed),
                              dataset=dataset)
        name = "from scratch (no labels)" if args.from_scratch else f"finetuned (lambda={weight:g})"
        print(f"{name} in {log.seconds:.0f} s; last epoch {log.history[-1]}", flush=True)
        candidates.append((name, tuned))
        logs[name] = log.to_dict()
        if args.save is not None:
            save_policy(tuned, args.save / ("scratch" if args.from_scratch else f"lambda-{weight:g}"),
                        extra={"finetune": {"from": "a fresh network" if args.from_scratch else str(where),
                                            "settings": log.settings}})
    ev = dataclasses.replace(config.evaluation_config(workers=args.workers), episodes_inside=args.episodes,
                             episodes_outside=args.episodes, steps=args.steps, seed=args.seed, timing_samples=10,
                             holdable_horizon=0)
    states = evaluation_states(plant, ev)  # the same starts for the MPC and every policy
    parametric = bool(base.spec.np)
    rows = {}
    for name, policy in candidates:
        evaluation = evaluate(policy.act, teacher, ev, states=states, policy_parameters=parametric)
        rows[name] = _judge(evaluation, teacher, plant)
        print(name, rows[name], flush=True)

    def show(results: dict) -> None:
        cols = ["policy", "region", "success (MPC)", "cost ratio med / p95", "sum ratio", "left 1.05B",
                "max excess", "RMSE (-1%)"]
        body = []
        for name, regions in results["rows"].items():
            for region, r in regions.items():
                body.append([name, region, f"{r['success']:.3f} ({r['mpc_success']:.3f})",
                             f"{r['cost_ratio_median']:.4f} / {r['cost_ratio_p95']:.4f}", f"{r['cost_sum_ratio']:.4f}",
                             r["left_envelope"], f"{r['max_box_excess']:.3f}",
                             f"{r['rmse_policy_states']:.4f} ({r['rmse_without_worst_1pct']:.4f})"])
        console().print(table(f"Fine-tuning {where} on {args.episodes} + {args.episodes} starts x {args.steps} steps",
                              cols, body))

    settings_out = {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items() if k != "results_dir"}
    run.finish({"settings": settings_out, "finetune": logs, "rows": rows}, show)


if __name__ == "__main__":
    main()
