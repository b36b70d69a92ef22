"""Benchmark: teacher build time and label time against the problem's size (states, controls, horizon).

Run from the repository root::

    python -m benchmarks.scaling_dimension --quick            # a smoke run: two small systems, N = 10
    python -m benchmarks.scaling_dimension                    # every system, N in 10, 20, 40
    python -m benchmarks.scaling_dimension --systems quadrotor chain-6 --horizons 20 --samples 100

Systems: the built-in ``bicycle`` (4 states, 2 controls), ``quadrotor`` (examples/quadrotor.py:
12, 4) and ``chain-3`` .. ``chain-6`` (examples/chain_mass.py: 9 to 27 states, 3 controls).  Per
system, horizon N and solver -- ``fast`` (ampc's default fatrop path: presolve, refine, IPOPT's
polish and fallback) and ``ipopt`` (IPOPT alone) --

* **ready** and **build**: the wall time of ``MPCTeacher(OCP(plant, horizon=N), config)`` from an
  empty cache (``AMPC_CACHE_DIR`` a fresh temporary folder per build), when it can label (on
  CasADi's virtual machine, while its C compiles in the background) and when its compiled
  libraries are loaded (``wait_compiled``; with ``--no-jit`` the interpreted build);
* **label**: the median and 95th percentile of each label's solve time (``Labels.solve_time_s``)
  on ``--samples`` states drawn uniformly in the training box (seeded), one core, and the share
  of successful solves.

With ``--stages``, per system at N = 20, the other stages: labels per second on 2 local workers
and the workers' peak memory, training seconds per epoch per 100k rows (the default network), and
the evaluator's wall time per 100 episodes (measured on ``--episodes``, scaled linearly).

Then, per solver, the exponent ``a`` of ``median label time ~ c * (N (nx + nu)^3)^a`` fitted by
least squares on the logs over every (system, N) measured: a dense solve of the whole horizon
costs ``(N (nx + nu))^3``, a Riccati-structured one ``N (nx + nu)^3`` (a = 1); what the
iterations add shows in ``a``.

Memory: compiling the fast path of ``chain-6`` (N = 20) ran three C compilers at 6-8 GB each for
over 30 minutes, and one was killed for memory on a 23 GB machine (ampc then falls back to CasADi's
virtual machine).  Leave out ``chain-5``/``chain-6`` with ``--systems`` or use ``--no-jit`` on
smaller machines.

Output: a Rich table and ``benchmarks/results/scaling_dimension.json``.
"""

from __future__ import annotations

import os
import tempfile
import time

from benchmarks._common import Run, console, parser, single_thread, summarise, table

single_thread()  # before NumPy / CasADi are imported

SYSTEMS = ("bicycle", "quadrotor", "chain-3", "chain-4", "chain-5", "chain-6")
HORIZONS = (10, 20, 40)
SOLVERS = ("fast", "ipopt")


def make_plant(system: str):
    """The plant of a system's name (see the module docstring)."""
    if system == "bicycle":
        from ampc.plants import load_plant

        return load_plant("bicycle")
    if system == "quadrotor":
        from examples.quadrotor import make_plant as quadrotor

        return quadrotor()
    if system.startswith("chain-"):
        from examples.chain_mass import make_plant as chain

        return chain(int(system.split("-", 1)[1]))
    raise SystemExit(f"unknown system {system!r}: use some of {', '.join(SYSTEMS)}")


def solver_config(solver: str, jit: bool):
    from ampc.teacher import MPCConfig

    if solver == "fast":
        return MPCConfig(jit=jit)
    return MPCConfig(solver="ipopt", fallback=None, jit=jit)


def measure(system: str, horizon: int, solver: str, samples: int, jit: bool, seed: int = 0) -> dict:
    """One row: build time from an empty cache and label times on ``samples`` box states."""
    import numpy as np

    from ampc.ocp import OCP
    from ampc.teacher import MPCTeacher

    plant = make_plant(system)
    with tempfile.TemporaryDirectory(prefix="ampc-scaling-cache-") as cache:
        before = os.environ.get("AMPC_CACHE_DIR")
        os.environ["AMPC_CACHE_DIR"] = cache
        try:
            begin = time.perf_counter()
            teacher = MPCTeacher(OCP(plant, horizon=horizon), solver_config(solver, jit))
            ready = time.perf_counter() - begin  # labels on CasADi's VM from here while the C compiles
            teacher.wait_compiled()
            build = time.perf_counter() - begin
            rng = np.random.default_rng(seed)
            states = rng.uniform(plant.state_low, plant.state_high, (samples, plant.nx))
            begin = time.perf_counter()
            labels = teacher.label(states)
            wall = time.perf_counter() - begin
        finally:
            if before is None:
                os.environ.pop("AMPC_CACHE_DIR", None)
            else:
                os.environ["AMPC_CACHE_DIR"] = before
    times = np.asarray(labels.solve_time_s, dtype=float)
    return {"system": system, "nx": plant.nx, "nu": plant.nu, "horizon": horizon, "solver": solver,
            "compiled": bool(teacher.compiled), "ready_s": ready, "build_s": build, "label_s": summarise(times),
            "label_wall_s": wall, "success": float(np.mean(labels.success)),
            "size": horizon * (plant.nx + plant.nu) ** 3,
            "solvers_used": {str(k): int(v) for k, v in zip(*np.unique(labels.solver.astype(str), return_counts=True))}}


def stage_costs(system: str, horizon: int, samples: int, train_rows: int, episodes: int, steps: int,
                seed: int = 0) -> dict:
    """The other stages' costs on ``system`` (compiled teacher of the default solver, horizon N):
    labels per second on 2 local workers and their peak memory, training seconds per epoch per
    100k rows (the default network and trainer on ``train_rows`` rows of random states and
    controls: the time does not depend on the values), and the evaluator's wall time per 100
    episodes (``episodes`` inside starts of ``steps`` steps: the MPC reference and the judged
    controller's closed loops, the RMSE on the default subsample, no holdable check), scaled
    linearly from ``episodes`` to 100.  The judged controller is the clipped LQR law ``-K x``: an
    untrained network would leave the box, where labels cost what they do on no trained policy's
    states."""
    import dataclasses
    import resource

    import numpy as np

    from ampc.evaluate import EvaluationConfig, evaluate
    from ampc.learn import TrainConfig, train
    from ampc.ocp import OCP
    from ampc.parallel import make_executor
    from ampc.policy import Policy
    from ampc.teacher import MPCTeacher
    from ampc.teacher.batch import label_states

    plant = make_plant(system)
    ocp = OCP(plant, horizon=horizon)
    teacher = MPCTeacher.shared(ocp, solver_config("fast", True))
    teacher.wait_compiled()
    rng = np.random.default_rng(seed)
    states = rng.uniform(plant.state_low, plant.state_high, (samples, plant.nx))
    with make_executor(2) as executor:
        label_states(teacher, states[:4], executor=executor, chunk_size=2)  # start-up (each worker builds), untimed
        begin = time.perf_counter()
        label_states(teacher, states, executor=executor, chunk_size=max(1, samples // 8))
        labelling = time.perf_counter() - begin
    worker_peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # KiB -> MiB (Linux)

    policy = Policy.from_plant(plant)
    x = rng.uniform(plant.state_low, plant.state_high, (train_rows, plant.nx))
    u = rng.uniform(plant.u_low, plant.u_high, (train_rows, plant.nu))
    begin = time.perf_counter()
    train(policy, x, u, dataclasses.replace(TrainConfig(), epochs=1, validation_fraction=0.0), progress=False)
    epoch = time.perf_counter() - begin

    config = EvaluationConfig(episodes_inside=episodes, episodes_outside=0, steps=steps, seed=seed,
                              holdable_horizon=0, timing_samples=10)
    gain = teacher.K  # the judged controller: the clipped LQR law, which stays near the MPC as a trained policy does
    lqr = lambda x: np.clip(np.atleast_2d(x) @ -gain.T, plant.u_low, plant.u_high)  # noqa: E731
    begin = time.perf_counter()
    with make_executor(2) as executor:
        evaluate(lqr, teacher, config, executor=executor, reference_cache=False)
    evaluation = time.perf_counter() - begin
    return {"system": system, "nx": plant.nx, "nu": plant.nu, "horizon": horizon,
            "labels_per_s_2_workers": samples / labelling, "worker_peak_rss_mib": worker_peak,
            "train_s_per_epoch_per_100k_rows": epoch * 100_000 / train_rows, "train_rows": train_rows,
            "evaluation_s_per_100_episodes": evaluation * 100 / episodes, "evaluation_episodes": episodes,
            "evaluation_steps": steps}


def fit_exponent(rows: list[dict]) -> dict:
    """Per solver: ``a`` and ``c`` of ``median = c * size^a`` (least squares on the logs)."""
    import numpy as np

    out = {}
    for solver in SOLVERS:
        pts = [(r["size"], r["label_s"]["median"]) for r in rows if r["solver"] == solver and r["label_s"]["n"]]
        if len({s for s, _ in pts}) < 2:
            continue
        x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
        a, logc = np.polyfit(x, y, 1)
        out[solver] = {"exponent": float(a), "c_s": float(np.exp(logc)), "points": len(pts)}
    return out


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__, "bicycle and chain-3, N = 10, 5 samples")
    p.add_argument("--systems", nargs="+", default=list(SYSTEMS), choices=SYSTEMS)
    p.add_argument("--horizons", nargs="+", type=int, default=list(HORIZONS))
    p.add_argument("--solvers", nargs="+", default=list(SOLVERS), choices=SOLVERS)
    p.add_argument("--samples", type=int, default=None, help="random box states labelled per row (default 50)")
    p.add_argument("--no-jit", action="store_true", help="interpreted CasADi functions (no C compile)")
    p.add_argument("--stages", action="store_true",
                   help="also each system's other stages at N = 20: labels/s on 2 workers and their peak memory, "
                        "training s per epoch per 100k rows, evaluation s per 100 episodes")
    p.add_argument("--train-rows", type=int, default=20_000, help="rows of the timed training epoch (--stages)")
    p.add_argument("--episodes", type=int, default=10, help="evaluation episodes of the timed evaluation (--stages)")
    p.add_argument("--steps", type=int, default=100, help="steps per evaluation episode (--stages)")
    args = p.parse_args(argv)
    if args.quick:
        args.systems, args.horizons = ["bicycle", "chain-3"], [10]
    args.samples = args.samples or (5 if args.quick else 50)
    run = Run("scaling_dimension", args.results_dir)
    rows = []
    for system in args.systems:
        for horizon in args.horizons:
            for solver in args.solvers:
                row = measure(system, horizon, solver, args.samples, jit=not args.no_jit)
                rows.append(row)
                print(f"{system} N={horizon} {solver}: build {row['build_s']:.1f} s, label median "
                      f"{1e3 * row['label_s']['median']:.2f} ms, p95 {1e3 * row['label_s']['p95']:.2f} ms, "
                      f"success {row['success']:.2f}", flush=True)
    stages = []
    for system in args.systems if args.stages else ():
        row = stage_costs(system, 20, args.samples, 2_000 if args.quick else args.train_rows,
                          2 if args.quick else args.episodes, 20 if args.quick else args.steps)
        stages.append(row)
        print(f"{system} stages: {row['labels_per_s_2_workers']:.1f} labels/s on 2 workers "
              f"({row['worker_peak_rss_mib']:.0f} MiB peak), training {row['train_s_per_epoch_per_100k_rows']:.1f} s "
              f"per epoch per 100k rows, evaluation {row['evaluation_s_per_100_episodes']:.1f} s per 100 episodes",
              flush=True)
    results = {"rows": rows, "fit": fit_exponent(rows), "stages": stages,
               "settings": {"systems": args.systems, "horizons": args.horizons, "solvers": args.solvers,
                            "samples": args.samples, "jit": not args.no_jit, "quick": args.quick,
                            "stages": args.stages, "train_rows": args.train_rows, "episodes": args.episodes,
                            "steps": args.steps}}

    def show(res: dict) -> None:
        c = console()
        c.print(table("Teacher build (empty cache) and label time per system, horizon and solver (1 core)",
                      ["system", "nx", "nu", "N", "solver", "compiled", "ready s", "build s", "label ms median",
                       "p95", "success", "N (nx+nu)^3"],
                      [[r["system"], r["nx"], r["nu"], r["horizon"], r["solver"], r["compiled"],
                        f"{r.get('ready_s', r['build_s']):.1f}", f"{r['build_s']:.1f}",
                        f"{1e3 * r['label_s']['median']:.2f}", f"{1e3 * r['label_s']['p95']:.2f}",
                        f"{r['success']:.2f}", r["size"]] for r in res["rows"]]))
        if res["fit"]:
            c.print(table("median label time ~ c (N (nx+nu)^3)^a",
                          ["solver", "a", "c (s)", "points"],
                          [[k, f"{v['exponent']:.2f}", f"{v['c_s']:.3g}", v["points"]] for k, v in res["fit"].items()]))
        if res.get("stages"):
            c.print(table("The other stages at N = 20 (default solver, compiled)",
                          ["system", "nx", "labels/s, 2 workers", "worker peak MiB", "train s / epoch / 100k rows",
                           "evaluation s / 100 episodes (steps)"],
                          [[r["system"], r["nx"], f"{r['labels_per_s_2_workers']:.1f}", f"{r['worker_peak_rss_mib']:.0f}",
                            f"{r['train_s_per_epoch_per_100k_rows']:.1f}",
                            f"{r['evaluation_s_per_100_episodes']:.1f} ({r['evaluation_steps']})"] for r in res["stages"]]))

    run.finish(results, show)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
