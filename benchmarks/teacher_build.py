"""Benchmark: a cold teacher's time to its first label, and its label times before and after the
background compile.

Run from the repository root::

    python -m benchmarks.teacher_build --quick                      # the bicycle, N = 10, 5 states
    python -m benchmarks.teacher_build --systems bicycle quadrotor chain-3 --samples 50
    python -m benchmarks.teacher_build --systems chain-6 --wait 3600

Per system (as in ``benchmarks/scaling_dimension.py``: the built-in ``bicycle``, the
``quadrotor`` of ``examples/quadrotor.py`` and the chains ``chain-3`` .. ``chain-6`` of
``examples/chain_mass.py``), horizon ``--horizon`` and ampc's default solver settings (the fatrop
fast path, ``jit=None``), in a fresh process with an empty cache (``AMPC_CACHE_DIR`` a new
temporary folder):

* **ready**: the wall time of ``MPCTeacher(OCP(plant, horizon=N), config)`` (and its CPU time in
  the JSON, ``ready_cpu_s``: on a loaded machine the wall time is mostly waiting), and **first label**:
  that plus the first label's solve.  The teacher labels on CasADi's virtual machine while the
  C compile of its libraries runs in the background;
* **compiled**: the wall time from the start of the build until the compiled libraries replaced
  the virtual machine (``MPCTeacher.wait_compiled`` after the first pass);
* **label before / after**: median and 95th percentile of ``Labels.solve_time_s`` over
  ``--samples`` states drawn uniformly in the training box (seeded), labelled one at a time from
  the build on (the labels made before the switch count as *before*), then all of them again on
  the compiled libraries (*after*), one core;
* **identical**: whether both passes gave bitwise the same controls, iterations, statuses,
  solvers and costs;
* the compile's CPU time (the user + system time of the compilers that have ended), the largest compiler's peak
  resident memory, the compilers that ran at once and their estimated memory, and the size of
  the generated C.

The numbers depend on the machine's load: the JSON records the load average at the start.
Output: a Rich table and ``benchmarks/results/teacher_build.json``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time

from benchmarks._common import Run, console, parser, single_thread, summarise, table

SYSTEMS = ("bicycle", "quadrotor", "chain-3", "chain-4", "chain-5", "chain-6")
FIELDS = ("controls", "iterations", "status", "solver", "cost")


def measure(system: str, horizon: int, samples: int, wait: float | None, seed: int = 0) -> dict:
    """One row, in this process (which must start with an empty cache; see :func:`row`)."""
    import resource

    import numpy as np

    from ampc.ocp import OCP
    from ampc.teacher import MPCConfig, MPCTeacher
    from benchmarks.scaling_dimension import make_plant

    plant = make_plant(system)
    ocp = OCP(plant, horizon=horizon)
    begin, cpu = time.perf_counter(), time.process_time()
    teacher = MPCTeacher(ocp, MPCConfig())
    ready, ready_cpu = time.perf_counter() - begin, time.process_time() - cpu
    compiles = teacher.compiling  # what the build left compiling (None: nothing to compile)
    rng = np.random.default_rng(seed)
    states = rng.uniform(plant.state_low, plant.state_high, (samples, plant.nx))
    first, on_vm = [], []
    for i, x in enumerate(states):
        on_vm.append(not teacher.compiled)
        first.append(teacher.label(x[None]))
        if i == 0:
            first_label = time.perf_counter() - begin
    compiled = teacher.wait_compiled(wait)
    compiled_s = time.perf_counter() - begin
    before = {f: np.concatenate([getattr(lab, f) for lab in first]) for f in FIELDS + ("success",)}
    identical, after_times, success = None, np.empty(0), float(np.mean(before["success"]))
    if compiled:
        after = teacher.label(states)
        identical = all(np.array_equal(before[f], getattr(after, f), equal_nan=f in ("controls", "cost"))
                        for f in FIELDS)
        after_times, success = after.solve_time_s, float(np.mean(after.success))
    children = resource.getrusage(resource.RUSAGE_CHILDREN)  # the compilers that have ended
    t_before = np.concatenate([lab.solve_time_s for lab in first])
    on_vm = np.asarray(on_vm)
    return {
        "system": system, "nx": plant.nx, "nu": plant.nu, "horizon": horizon, "samples": samples,
        "ready_s": ready, "ready_cpu_s": ready_cpu, "first_label_s": first_label, "compiled": bool(compiled),
        "compiled_s": compiled_s if compiled else None,
        "labels_before_switch": int(on_vm.sum()),
        "label_before_s": summarise(t_before[on_vm]), "label_after_s": summarise(after_times),
        "identical": identical, "success": success,
        "compile_cpu_s": children.ru_utime + children.ru_stime,
        "compiler_max_rss_mb": children.ru_maxrss / 1024,
        "libraries_compiled": 0 if compiles is None else len(compiles.jobs),
        "source_mb": 0.0 if compiles is None else sum(len(s) for job in compiles.jobs for s in job[2]) / 1e6,
        "compilers_at_once": None if compiles is None else compiles.peak[0],
        "estimated_compiler_mb": None if compiles is None else [e / 2**20 for e in compiles.estimates],
        "memory_bound_mb": None if compiles is None or compiles.memory is None else compiles.memory / 2**20,
    }


def row(system: str, horizon: int, samples: int, wait: float | None) -> dict:
    """:func:`measure` in a fresh process with an empty cache (a cold start)."""
    with tempfile.TemporaryDirectory(prefix="ampc-build-cache-") as cache:
        env = {**os.environ, "AMPC_CACHE_DIR": cache}
        cmd = [sys.executable, "-m", "benchmarks.teacher_build", "--row", system, "--horizon", str(horizon),
               "--samples", str(samples)] + ([] if wait is None else ["--wait", str(wait)])
        begin = time.perf_counter()
        # a session of its own: a compile still running after --wait is ended with it
        child = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                 start_new_session=True)
        stdout, stderr = child.communicate()
        try:
            os.killpg(child.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        if child.returncode != 0:
            raise SystemExit(f"{system}: the measuring process failed:\n{stderr[-3000:]}")
        out = json.loads(stdout.strip().splitlines()[-1])
        out["process_s"] = time.perf_counter() - begin
        return out


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__, "the bicycle only, N = 10, 5 states")
    p.add_argument("--systems", nargs="+", default=["bicycle", "quadrotor", "chain-3"], choices=SYSTEMS)
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--samples", type=int, default=None, help="random box states labelled per system (default 50)")
    p.add_argument("--wait", type=float, default=None, help="seconds to wait for a compile (default: until it ends)")
    p.add_argument("--row", choices=SYSTEMS, help=argparse_suppress())
    args = p.parse_args(argv)
    if args.quick:
        args.systems, args.horizon = ["bicycle"], 10
    args.samples = args.samples or (5 if args.quick else 50)
    if args.row:  # the child process of row()
        single_thread()
        out = measure(args.row, args.horizon, args.samples, args.wait)
        print(json.dumps(out), flush=True)
        if not out["compiled"]:  # --wait ran out: leave without waiting for the compile (row() ends it)
            os._exit(0)
        return 0
    run = Run("teacher_build", args.results_dir)
    rows = []
    for system in args.systems:
        r = row(system, args.horizon, args.samples, args.wait)
        rows.append(r)
        print(f"{system}: ready {r['ready_s']:.1f} s, first label {r['first_label_s']:.1f} s, compiled "
              f"{r['compiled_s'] if r['compiled_s'] is None else round(r['compiled_s'], 1)} s, label median "
              f"{1e3 * r['label_before_s']['median']:.1f} -> {1e3 * r['label_after_s'].get('median', float('nan')):.1f} ms, "
              f"identical {r['identical']}", flush=True)
    results = {"rows": rows, "settings": {"systems": args.systems, "horizon": args.horizon,
                                          "samples": args.samples, "wait": args.wait, "quick": args.quick}}

    def show(res: dict) -> None:
        def ms(s: dict) -> str:
            return "-" if not s.get("n") else f"{1e3 * s['median']:.1f} / {1e3 * s['p95']:.1f}"

        console().print(table(
            "Cold teacher build (empty cache, fatrop fast path): first label, background compile, label times",
            ["system", "nx,nu", "N", "ready s", "CPU s", "1st label s", "compiled s", "on VM", "VM ms med/p95",
             "C ms med/p95", "same", "cc CPU s", "cc MB", "cc at once", "C MB"],
            [[r["system"], f"{r['nx']},{r['nu']}", r["horizon"], f"{r['ready_s']:.1f}", f"{r['ready_cpu_s']:.1f}",
              f"{r['first_label_s']:.1f}",
              "-" if r["compiled_s"] is None else f"{r['compiled_s']:.0f}", r["labels_before_switch"],
              ms(r["label_before_s"]), ms(r["label_after_s"]), r["identical"], f"{r['compile_cpu_s']:.0f}",
              f"{r['compiler_max_rss_mb']:.0f}", r["compilers_at_once"], f"{r['source_mb']:.1f}"] for r in res["rows"]]))

    run.finish(results, show)
    return 0


def argparse_suppress() -> str:
    import argparse

    return argparse.SUPPRESS


if __name__ == "__main__":
    raise SystemExit(main())
