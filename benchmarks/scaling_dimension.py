"""Benchmark: teacher build time and label time against the problem's size (states, controls, horizon).

Run from the repository root::

    python -m benchmarks.scaling_dimension --quick            # a smoke run: two small systems, N = 10
    python -m benchmarks.scaling_dimension                    # every system, N in 10, 20, 40
    python -m benchmarks.scaling_dimension --systems quadrotor chain-6 --horizons 20 --samples 100

Systems: the built-in ``bicycle`` (4 states, 2 controls), ``quadrotor`` (examples/quadrotor.py:
12, 4) and ``chain-3`` .. ``chain-6`` (examples/chain_mass.py: 9 to 27 states, 3 controls).  Per
system, horizon N and solver -- ``fast`` (ampc's default fatrop path: presolve, refine, IPOPT's
polish and fallback) and ``ipopt`` (IPOPT alone) --

* **build**: the wall time of ``MPCTeacher(OCP(plant, horizon=N), config)`` from an empty cache
  (``AMPC_CACHE_DIR`` a fresh temporary folder per build, so the C compile is counted; with
  ``--no-jit`` the interpreted build);
* **label**: the median and 95th percentile of each label's solve time (``Labels.solve_time_s``)
  on ``--samples`` states drawn uniformly in the training box (seeded), one core, and the share
  of successful solves.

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
            "compiled": bool(teacher.compiled), "build_s": build, "label_s": summarise(times),
            "label_wall_s": wall, "success": float(np.mean(labels.success)),
            "size": horizon * (plant.nx + plant.nu) ** 3,
            "solvers_used": {str(k): int(v) for k, v in zip(*np.unique(labels.solver.astype(str), return_counts=True))}}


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
    results = {"rows": rows, "fit": fit_exponent(rows),
               "settings": {"systems": args.systems, "horizons": args.horizons, "solvers": args.solvers,
                            "samples": args.samples, "jit": not args.no_jit, "quick": args.quick}}

    def show(res: dict) -> None:
        c = console()
        c.print(table("Teacher build (empty cache) and label time per system, horizon and solver (1 core)",
                      ["system", "nx", "nu", "N", "solver", "compiled", "build s", "label ms median", "p95",
                       "success", "N (nx+nu)^3"],
                      [[r["system"], r["nx"], r["nu"], r["horizon"], r["solver"], r["compiled"], f"{r['build_s']:.1f}",
                        f"{1e3 * r['label_s']['median']:.2f}", f"{1e3 * r['label_s']['p95']:.2f}",
                        f"{r['success']:.2f}", r["size"]] for r in res["rows"]]))
        if res["fit"]:
            c.print(table("median label time ~ c (N (nx+nu)^3)^a",
                          ["solver", "a", "c (s)", "points"],
                          [[k, f"{v['exponent']:.2f}", f"{v['c_s']:.3g}", v["points"]] for k, v in res["fit"].items()]))

    run.finish(results, show)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
