"""Scaling of the MPC teacher: labels per second over workers and backends, solve time over horizons.

Run from the repository root::

    python -m benchmarks.scaling            # 3000 + 3000 states, N = 10 20 40 80 (a few minutes)
    python -m benchmarks.scaling --quick    # smoke run (well under a minute)

BLAS/OpenMP are pinned to one thread in this process and in every worker.

The states
----------
Two fixed, seeded sets of ``--states`` bicycle states each, labelled by every configuration:

* ``random``      -- uniform inside the training box
  (``sample_initial_states(plant, n, "inside", default_rng(seed))``);
* ``closed-loop`` -- the states the default teacher visits in closed loop, ``--steps`` steps per
  episode from uniform inside states drawn with ``default_rng(seed + 1)`` (episode by episode,
  the first ``--states`` of them).  They are generated through a 2-process pool that is closed
  before anything is timed, so that the main process holds no teacher a forked worker could
  inherit.  Closed-loop states are mostly near the origin, where most labels come from the
  teacher's cheap unbounded presolve; random states need the full OCP more often.

Part (a): labels per second
---------------------------
For each executor (``--workers`` local counts through ``ampc.parallel.make_executor(w)`` -- 1 is
the in-process ``SerialExecutor``, more a process pool -- then, unless ``--no-ray``, the Ray
backend ``make_executor(w, "ray")``, which starts a local Ray instance with ``w`` CPUs on
127.0.0.1 in a private temporary directory and stops it on ``close``):

* **start-up**: ``make_executor`` plus a warm-up of ``2 * w`` one-state tasks, each of which builds
  the worker's teacher (``MPCTeacher.shared``: loading its compiled C functions from the on-disk cache,
  warm by then) -- the fixed cost a job pays before its first label;
* **steady state**: ``ampc.teacher.batch.label_states(MPCTeacher.shared(plant, config), states, executor=ex,
  chunk_size=--chunk)`` on each set, timed from call to return (chunks are shipped to the workers
  and the labels shipped back and concatenated: the overhead a real job sees);
* **end to end**: start-up plus both sets.

Reported: labels/s, the speedup over one local worker (same set, same run), the mean
``Solution.solve_time_s`` per label measured inside the workers (if it grows with the worker
count, the cores are shared with something else), failures and fallbacks, and whether every
configuration produced the very same labels (they must: a label depends on the state alone).
The executors run in the order local pool, in-process, Ray: forking after Ray is loaded is not
safe, and the in-process run leaves a teacher in this process that a later fork would inherit.

Part (b): solve time over the horizon
-------------------------------------
For ``N`` in ``--horizons`` and each of ``--solvers`` (default: the default solver, fatrop with
its presolve and IPOPT fallback, and IPOPT), ``MPCTeacher(OCP(plant, horizon=N), MPCConfig(solver=...))`` solves the first
``--horizon-states // 2`` states of each set, one state at a time in this process (one core).  The
configurations take turns chunk by chunk (10 states, rotating the order) so that load changes on
the machine affect them alike.  Reported per configuration: the teacher's build time (compiling a
new problem's C functions the first time a horizon is seen, loading them later), median and p95
of the ``teacher.solve(x)`` wall time per set, failures, fallbacks and mean iterations.  One
untimed warm-up solve precedes each configuration's measurement.

Timings are only comparable within one run on one machine; the JSON
(``benchmarks/results/scaling.json``, ``scaling-quick.json`` with ``--quick``) records the
machine, its load average at the start and at the end, and the command line.
"""

from __future__ import annotations

from benchmarks._common import single_thread

single_thread()  # before NumPy / CasADi are imported

import argparse  # noqa: E402
import os  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402
from dataclasses import asdict  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from ampc.teacher.batch import label_states  # noqa: E402
from ampc.data.sampling import sample_initial_states  # noqa: E402
from ampc.ocp import OCP  # noqa: E402
from ampc.parallel import make_executor  # noqa: E402
from ampc.plants import Plant, load_plant  # noqa: E402
from ampc.sim import rollout  # noqa: E402
from ampc.teacher import Labels, MPCConfig, MPCTeacher  # noqa: E402
from benchmarks._common import Run, console, ms, parser, scratch_cwd, summarise, table  # noqa: E402

PLANT = "bicycle"
SETS = ("random", "closed-loop")
#: States per turn in part (b) before the next configuration solves.
TURN = 10


# ---------------------------------------------------------------------------- worker tasks
def _episodes(task: tuple[str, MPCConfig, np.ndarray, int]) -> tuple[np.ndarray, np.ndarray]:
    """Worker task: closed-loop rollouts; returns the visited states and the controls applied."""
    plant_name, config, x0, steps = task
    plant = load_plant(plant_name)
    run = rollout(MPCTeacher.shared(plant, config).label, plant, x0, steps)
    return run.visited(), run.controls.reshape(-1, plant.nu)


def _warm_up(task: tuple[str, MPCConfig, np.ndarray]) -> int:
    """Worker task: build this worker's teacher and label one state; returns the worker's pid."""
    plant_name, config, state = task
    teacher = MPCTeacher.shared(load_plant(plant_name), config)
    teacher.wait_compiled()  # a cold cache: the warm-up includes the compile
    teacher.label(state[None, :])
    return os.getpid()


# ---------------------------------------------------------------------------- the states
def benchmark_states(plant: Plant, config: MPCConfig, n: int, steps: int, seed: int) -> dict[str, Any]:
    """The two state sets of the module docstring, and the controls the teacher applied on the second."""
    rand = sample_initial_states(plant, n, "inside", np.random.default_rng(seed))
    episodes = -(-n // steps)
    x0 = sample_initial_states(plant, episodes, "inside", np.random.default_rng(seed + 1))
    tasks = [(plant.name, config, x0[i : i + 1], steps) for i in range(episodes)]
    parts: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    with make_executor(2) as ex:  # a pool even for one episode: this process builds no teacher
        for i, result in ex.run(_episodes, tasks):
            parts[i] = result
    loop = np.concatenate([parts[i][0] for i in range(episodes)])[:n]
    applied = np.concatenate([parts[i][1] for i in range(episodes)])[:n]
    return {"random": rand, "closed-loop": loop, "closed-loop-controls": applied, "episodes": episodes}


# ---------------------------------------------------------------------------- part (a)
def measure_executor(plant: Plant, config: MPCConfig, states: dict[str, np.ndarray], *, workers: int,
                     backend: str, chunk: int) -> tuple[dict, dict[str, Labels]]:
    """Start-up, then labels per second on each set, through one executor (part (a))."""
    t0 = time.perf_counter()
    ex = make_executor(workers, backend)
    created = time.perf_counter() - t0
    try:
        warm = [(plant.name, config, states["random"][i % len(states["random"])]) for i in range(2 * workers)]
        pids = {pid for _, pid in ex.run(_warm_up, warm)}
        startup = time.perf_counter() - t0
        row: dict[str, Any] = {"backend": backend, "workers": workers, "executor": type(ex).__name__,
                               "create_s": created, "startup_s": startup, "warmed_processes": len(pids),
                               "chunk": chunk, "sets": {}}
        labels: dict[str, Labels] = {}
        for name in SETS:
            t1 = time.perf_counter()
            lab = label_states(MPCTeacher.shared(plant, config), states[name], executor=ex, chunk_size=chunk)
            elapsed = time.perf_counter() - t1
            labels[name] = lab
            row["sets"][name] = {
                "states": len(lab), "elapsed_s": elapsed, "labels_per_s": len(lab) / elapsed,
                "failures": int((~lab.success).sum()),
                "fallbacks": int((lab.solver != config.solver).sum()),
                "mean_iterations": float(lab.iterations.clip(min=0).mean()),
                "mean_solve_time_s": float(lab.solve_time_s.mean()),
            }
    finally:
        t2 = time.perf_counter()
        ex.close()
        closed = time.perf_counter() - t2
    row["close_s"] = closed
    steady = sum(s["elapsed_s"] for s in row["sets"].values())
    n = sum(s["states"] for s in row["sets"].values())
    row["end_to_end"] = {"states": n, "elapsed_s": startup + steady, "labels_per_s": n / (startup + steady)}
    return row, labels


class _LocalRay:
    """Environment for a local Ray instance on 127.0.0.1 in a private temporary folder."""

    ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0"}

    def __enter__(self) -> "_LocalRay":
        self.tmp = tempfile.mkdtemp(prefix="ampc-ray-", dir="/tmp")  # short: Ray's socket paths are limited
        self.saved = {k: os.environ.get(k) for k in (*self.ENV, "RAY_TMPDIR", "RAY_ADDRESS")}
        os.environ.update({**self.ENV, "RAY_TMPDIR": self.tmp})
        os.environ.pop("RAY_ADDRESS", None)  # never attach to a cluster the user has running
        return self

    def __exit__(self, *exc: object) -> None:
        for k, v in self.saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        shutil.rmtree(self.tmp, ignore_errors=True)


def part_a(plant: Plant, config: MPCConfig, states: dict[str, np.ndarray], args: argparse.Namespace) -> dict:
    """Labels per second for every executor, and the checks that they agree."""
    runs: list[tuple[int, str]] = [(w, "local") for w in sorted(set(args.workers), reverse=True)]
    if args.ray_workers:
        runs.append((args.ray_workers, "ray"))
    rows, all_labels = [], {}
    for workers, backend in runs:
        print(f"[labels] {backend} x{workers}: start-up, then {len(states['random'])} + "
              f"{len(states['closed-loop'])} states ...", flush=True)
        if backend == "ray":
            with _LocalRay():
                row, labels = measure_executor(plant, config, states, workers=workers, backend=backend,
                                               chunk=args.chunk)
        else:
            row, labels = measure_executor(plant, config, states, workers=workers, backend=backend,
                                           chunk=args.chunk)
        rows.append(row)
        all_labels[f"{backend} x{workers}"] = labels
    base = next((r for r in rows if r["backend"] == "local" and r["workers"] == 1), None)
    for row in rows:
        for name, s in row["sets"].items():
            s["speedup_vs_local_1"] = s["labels_per_s"] / base["sets"][name]["labels_per_s"] if base else None
        row["end_to_end"]["speedup_vs_local_1"] = (
            row["end_to_end"]["labels_per_s"] / base["end_to_end"]["labels_per_s"] if base else None)
    # every executor must give the very same labels; relabelling the closed-loop states must give
    # the controls the teacher applied when it visited them
    first = next(iter(all_labels.values()))
    same = {key: {name: float(np.max(np.abs(lab[name].controls - first[name].controls), initial=0.0))
                  for name in SETS} for key, lab in all_labels.items()}
    relabel = float(np.max(np.abs(first["closed-loop"].controls - states["closed-loop-controls"]), initial=0.0))
    return {"runs": rows, "max_abs_du_vs_first_executor": same, "closed_loop_relabel_max_abs_du": relabel}


# ---------------------------------------------------------------------------- part (b)
def part_b(plant: Plant, states: dict[str, np.ndarray], args: argparse.Namespace) -> dict:
    """Per-solve time over the horizon for each solver, one core, configurations interleaved."""
    half = args.horizon_states // 2
    probe = {name: states[name][:half] for name in SETS}
    teachers: dict[str, MPCTeacher] = {}
    info: dict[str, dict] = {}
    for n in args.horizons:
        for solver in args.solvers:
            key = f"{solver} N={n}"
            print(f"[horizon] build {key}", flush=True)
            t0 = time.perf_counter()
            teachers[key] = MPCTeacher(OCP(plant, horizon=n), MPCConfig(solver=solver))
            teachers[key].wait_compiled()  # a cold cache: the build includes the compile
            info[key] = {"horizon": n, "solver": solver, "build_time_s": time.perf_counter() - t0}
            teachers[key].solve(probe["random"][0])  # warm-up, untimed
    records: dict[str, dict[str, list]] = {k: {name: [] for name in SETS} for k in teachers}
    keys = list(teachers)
    print(f"[horizon] {len(keys)} configurations x {half} + {half} states, interleaved", flush=True)
    turn = 0
    for name in SETS:
        for start in range(0, half, TURN):
            order = keys[turn % len(keys):] + keys[: turn % len(keys)]
            turn += 1
            for key in order:
                teacher = teachers[key]
                for x in probe[name][start : start + TURN]:
                    t0 = time.perf_counter()
                    sol = teacher.solve(x)
                    records[key][name].append((time.perf_counter() - t0, sol))
    out = {}
    for key, by_set in records.items():
        sols = [s for name in SETS for _, s in by_set[name]]
        out[key] = {
            **info[key],
            "wall_s": {name: summarise(t for t, _ in by_set[name]) for name in SETS},
            "solve_time_s": {name: summarise(s.solve_time_s for _, s in by_set[name]) for name in SETS},
            "failures": sum(not s.success for s in sols),
            "fallbacks": sum(s.solver != info[key]["solver"] for s in sols),
            "stages": dict(Counter(s.stage for s in sols)),
            "mean_iterations": float(np.mean([max(s.iterations, 0) for s in sols])),
        }
    return {"states_per_set": half, "configs": out}


# ---------------------------------------------------------------------------- output
def _x(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def print_tables(results: dict) -> None:
    """Print the Rich tables of parts (a) and (b)."""
    con = console()
    a = results["labels"]
    rows = []
    for r in a["runs"]:
        rnd, cl, e2e = r["sets"]["random"], r["sets"]["closed-loop"], r["end_to_end"]
        rows.append([f"{r['backend']} x{r['workers']}", f"{r['startup_s']:.2f}", r["warmed_processes"],
                     f"{rnd['labels_per_s']:.0f}", _x(rnd["speedup_vs_local_1"]), ms(rnd["mean_solve_time_s"], 3),
                     f"{cl['labels_per_s']:.0f}", _x(cl["speedup_vs_local_1"]), ms(cl["mean_solve_time_s"], 3),
                     f"{e2e['labels_per_s']:.0f}", _x(e2e["speedup_vs_local_1"]),
                     rnd["failures"] + cl["failures"], rnd["fallbacks"] + cl["fallbacks"]])
    n_r, n_c = results["states"]["random"]["n"], results["states"]["closed-loop"]["n"]
    con.print(table(
        f"(a) Labels per second of the default teacher ({results['label_config']['solver']}, N="
        f"{results['label_config']['horizon']}) on {n_r} random + {n_c} closed-loop states, chunks of "
        f"{results['args']['chunk']}",
        ["executor", "start-up s", "procs", "random l/s", "x local-1", "solve ms", "closed-loop l/s",
         "x local-1", "solve ms", "end-to-end l/s", "x local-1", "fail", "fallb."], rows))
    same = max(max(v.values()) for v in a["max_abs_du_vs_first_executor"].values())
    con.print("start-up = make_executor + a warm-up task per worker (each builds its teacher from the on-disk "
              "C cache); l/s = steady state (jobs.label_states); end-to-end = start-up + both sets; solve ms = "
              "mean Solution.solve_time_s inside the workers (grows when the cores are shared). "
              f"Labels identical across executors: max |du| = {same:.1e}; closed-loop states relabelled vs the "
              f"controls applied: max |du| = {a['closed_loop_relabel_max_abs_du']:.1e}.")
    b = results["horizon"]
    base = {}
    for key, r in b["configs"].items():
        if r["horizon"] == 20:
            base[r["solver"]] = r["wall_s"]["random"]["median"]
    rows = []
    for key, r in b["configs"].items():
        w = r["wall_s"]
        ratio = w["random"]["median"] / base[r["solver"]] if r["solver"] in base else None
        rows.append([key, f"{r['build_time_s']:.2f}", ms(w["random"]["median"], 3), ms(w["random"]["p95"], 3),
                     ms(w["closed-loop"]["median"], 3), ms(w["closed-loop"]["p95"], 3), _x(ratio),
                     r["failures"], r["fallbacks"], f"{r['mean_iterations']:.1f}"])
    con.print(table(f"(b) Per-solve wall time of teacher.solve(x) over the horizon, one core, on "
                    f"{b['states_per_set']} random + {b['states_per_set']} closed-loop states",
                    ["config", "build s", "random med ms", "p95", "closed-loop med ms", "p95",
                     "random med / N=20", "fail", "fallb.", "mean it"], rows))
    con.print("The machine may be shared with other work: compare rows of one run, not absolute times across runs "
              f"(load average at start {results['machine']['load_average_at_start']}, at the end "
              f"{results['machine']['load_average']}).")


# ---------------------------------------------------------------------------- main
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = parser(__doc__, "smoke run: 200 + 200 states, horizons 10 20, 20 states each; writes scaling-quick.json")
    p.add_argument("--states", type=int, default=3000, help="states per set for labels/s (default 3000)")
    p.add_argument("--steps", type=int, default=250, help="steps per closed-loop episode (default 250)")
    p.add_argument("--chunk", type=int, default=500,
                   help="states per labelling task (default 500, the chunk of ampc's label jobs and of the evaluator)")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="local worker counts (default 1 2)")
    p.add_argument("--ray-workers", type=int, default=2, help="CPUs of the local Ray instance (default 2)")
    p.add_argument("--no-ray", dest="ray_workers", action="store_const", const=0, help="skip the Ray backend")
    p.add_argument("--horizons", type=int, nargs="+", default=[10, 20, 40, 80], help="horizons N (default 10 20 40 80)")
    p.add_argument("--solvers", nargs="+", choices=["fatrop", "ipopt", "sqpmethod"], default=["fatrop", "ipopt"],
                   help="solvers timed over the horizon (default fatrop ipopt)")
    p.add_argument("--horizon-states", type=int, default=200,
                   help="states solved per horizon configuration, half from each set (default 200)")
    p.add_argument("--seed", type=int, default=0, help="seed of the states (default 0)")
    args = p.parse_args(argv)
    if args.quick:
        args.states, args.steps, args.chunk = 200, 100, 50
        args.horizons, args.horizon_states = [10, 20], 20
    if args.states < 1 or args.steps < 1 or args.chunk < 1 or args.horizon_states < 2:
        p.error("--states, --steps and --chunk must be at least 1, --horizon-states at least 2")
    if min(args.workers) < 1 or args.ray_workers < 0 or min(args.horizons) < 1:
        p.error("worker counts and horizons must be at least 1")
    args.horizon_states = min(args.horizon_states, 2 * args.states)
    return args


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    run = Run("scaling-quick" if args.quick else "scaling", args.results_dir)
    plant = load_plant(PLANT)
    config = MPCConfig()
    with scratch_cwd():
        print(f"[states] {args.states} random + {args.states} closed-loop (through a 2-process pool)", flush=True)
        states = benchmark_states(plant, config, args.states, args.steps, args.seed)
        results: dict[str, Any] = {
            "plant": PLANT, "label_config": {"horizon": OCP(plant).horizon, **asdict(config)}, "args": vars(args),
            "states": {"random": {"n": len(states["random"]), "region": "inside", "seed": args.seed},
                       "closed-loop": {"n": len(states["closed-loop"]), "episodes": states["episodes"],
                                       "steps": args.steps, "seed": args.seed + 1, "teacher": "default"}},
        }
        results["labels"] = part_a(plant, config, states, args)
        results["horizon"] = part_b(plant, states, args)
    run.finish(results, print_tables)
    return results


if __name__ == "__main__":
    main()
