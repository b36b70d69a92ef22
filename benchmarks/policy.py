"""Benchmark: the policy's latency and throughput against the MPC it replaces.

Run from the repository root::

    python -m benchmarks.policy            # a few minutes
    python -m benchmarks.policy --quick    # seconds

Measured in one process so that ratios are meaningful on a shared machine:

1. **Batch-1 latency** (one state in, one control out, median and p95 over ``--samples`` calls
   at random inside states, after warm-up) of the 4-512-512-2 policy in PyTorch
   (``Policy.act``), ONNX Runtime and NumPy (:mod:`ampc.runtime`, one thread), and of one MPC
   solve with each solver at the same states (``MPCTeacher.solve``: a label from the
   deterministic guess, what a controller would pay per step); ratios MPC / policy.  The C
   export (``ampc export --format c``, needs gcc and make) is timed twice: its example program's
   ``--bench`` loop (pure C, calls timed one by one with ``clock_gettime``), built portable
   (``-O2``) and for this machine (``-O3 -march=native``), and through ``ctypes`` from a shared
   library of the same source (Python's call overhead included, float64 in and out as ``act``).
2. **Batched throughput** at batch 4096 (states per second) for each runtime, against the floor
   that the arithmetic implies: the MLP does 265,216 multiply-adds per state, so at the
   machine's measured float32 matrix-product rate (a 2048^3 ``numpy`` sgemm on the same cores)
   a batch cannot run faster than ``rate / (2 * 265216)`` states per second.

Weights are random (a trained policy costs the same).  Output: a Rich table and
``benchmarks/results/policy.json``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one thread everywhere, the sgemm floor included

import argparse  # noqa: E402
import json  # noqa: E402
import ctypes  # noqa: E402
import platform  # noqa: E402
import re  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402


def _latency(fn, states: np.ndarray, warmup: int = 20) -> np.ndarray:
    for x in states[:warmup]:
        fn(x)
    out = np.empty(len(states))
    for i, x in enumerate(states):
        t = time.perf_counter()
        fn(x)
        out[i] = time.perf_counter() - t
    return out


def _throughput(fn, batch: np.ndarray, repeats: int) -> float:
    fn(batch)
    t = time.perf_counter()
    for _ in range(repeats):
        fn(batch)
    return repeats * len(batch) / (time.perf_counter() - t)


#: Compiler flags of the C timings: the export's portable build and the one for this machine.
C_BUILDS = {"-O2": "-O2 -std=c99", "-O3 native": "-O3 -march=native -std=c99"}


class _CtypesPolicy:
    """The exported C policy loaded from a shared library: ``act`` is float64 in and out like the
    other runtimes (one float32 conversion each way), the call itself through ctypes."""

    def __init__(self, library: Path, nx: int, nu: int) -> None:
        self._lib = ctypes.CDLL(str(library))
        self._fn = self._lib.ampc_policy
        self._fn.argtypes, self._fn.restype = [ctypes.c_void_p, ctypes.c_void_p], None
        self._x, self._u = np.zeros(nx, np.float32), np.zeros(nu, np.float32)
        self._px, self._pu = self._x.ctypes.data, self._u.ctypes.data

    def act(self, state: np.ndarray) -> np.ndarray:
        self._x[:] = state
        self._fn(self._px, self._pu)
        return self._u.astype(np.float64)


def _c_policy(policy_folder: Path, samples: int, states: np.ndarray,
              controls: np.ndarray) -> tuple[dict, _CtypesPolicy | None, str | None]:
    """Export the policy to C, build it with each of :data:`C_BUILDS`, run each ``--bench`` loop.

    :param policy_folder: the saved policy.
    :param samples: calls per ``--bench`` loop.
    :param states: a few states, and ``controls`` PyTorch's controls at them: the ctypes policy
        must reproduce them (to 1e-4) before it is timed.
    :returns: per-build stats in microseconds (``mean_us``, ``median_us``, ``p95_us``), the ctypes
        policy (built with the last flags), and a note when gcc or make is missing.
    """
    from ampc.export import export_policy

    if shutil.which("make") is None or shutil.which("gcc") is None:
        return {}, None, "gcc or make not found: the C policy is not timed"
    folder = policy_folder.parent / (policy_folder.name + "-c")
    export_policy(policy_folder, folder, format="c")
    loops = {}
    for label, flags in C_BUILDS.items():
        subprocess.run(["make", "-s", "-C", str(folder), "clean", "ampc_policy_example", "shared", "CC=gcc",
                        f"CFLAGS={flags} -Wall -Wextra -Werror"], check=True, capture_output=True, timeout=600)
        out = subprocess.run([str(folder / "ampc_policy_example"), "--bench", str(samples)], check=True,
                             capture_output=True, text=True, timeout=600).stdout
        found = re.search(r"([0-9.]+) ns per call; one by one: median ([0-9.]+) ns, p95 ([0-9.]+) ns", out)
        if found is None:
            raise RuntimeError(f"unexpected --bench output: {out!r}")
        mean, median, p95 = (float(v) / 1e3 for v in found.groups())
        loops[label] = {"mean_us": mean, "median_us": median, "p95_us": p95, "flags": flags}
    c_policy = _CtypesPolicy(folder / "libampc_policy.so", states.shape[1], controls.shape[1])
    got = np.array([c_policy.act(x) for x in states])
    if np.max(np.abs(got - controls)) > 1e-4:
        raise RuntimeError("the C policy disagrees with PyTorch by more than 1e-4: not timing it")
    return loops, c_policy, None


def _sgemm_rate(n: int = 2048, repeats: int = 5) -> float:
    a = np.random.default_rng(0).standard_normal((n, n)).astype(np.float32)
    b = a.copy()
    a @ b
    t = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * n**3 * repeats / (time.perf_counter() - t)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--samples", type=int, default=1000, help="batch-1 calls per runtime (default 1000)")
    p.add_argument("--mpc-samples", type=int, default=300, help="MPC solves per solver (default 300)")
    p.add_argument("--batch", type=int, default=4096)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--quick", action="store_true", help="small sample counts (a smoke run)")
    p.add_argument("--output", type=Path, default=Path("benchmarks/results/policy.json"))
    args = p.parse_args(argv)
    if args.quick:
        args.samples, args.mpc_samples, args.repeats = 200, 40, 3

    import torch
    from rich.console import Console
    from rich.table import Table

    from ampc import runtime
    from ampc.data import sample_initial_states
    from ampc.plants import load_plant
    from ampc.policy import Policy, save_policy
    from ampc.teacher import MPCConfig, MPCTeacher

    torch.set_num_threads(1)
    plant = load_plant("bicycle")
    rng = np.random.default_rng(0)
    states = sample_initial_states(plant, args.samples, "inside", rng)
    policy = Policy.from_plant(plant, seed=0)
    folder = Path("benchmarks/results/policy-bench")
    save_policy(policy, folder)
    runtimes = {"pytorch": policy.act, "onnxruntime": runtime.load(folder, "onnx").act,
                "numpy": runtime.load(folder, "numpy").act}
    lat = {name: _latency(fn, states) for name, fn in runtimes.items()}
    c_loops, c_policy, c_note = _c_policy(folder, 20 * args.samples, states[:20], policy.act(states[:20]))
    if c_policy is not None:
        lat[f"C ctypes ({list(C_BUILDS)[-1]})"] = _latency(c_policy.act, states)
    mpc_states = states[: args.mpc_samples]
    solvers = {"fatrop": MPCConfig(), "ipopt": MPCConfig(solver="ipopt", fallback=None)}
    mpc_lat = {name: _latency(MPCTeacher(plant, cfg).solve, mpc_states, warmup=3) for name, cfg in solvers.items()}
    batch = sample_initial_states(plant, args.batch, "inside", rng)
    thr = {name: _throughput(fn, batch, args.repeats) for name, fn in runtimes.items()}
    rate = _sgemm_rate()
    floor = rate / (2 * 265_216)

    def stats(a):
        return {"median_us": float(np.median(a) * 1e6), "p95_us": float(np.percentile(a, 95) * 1e6)}

    batch1 = {**{k: stats(v) for k, v in lat.items()}, **{f"C loop ({k})": v for k, v in c_loops.items()}}
    mpc = {k: stats(v) for k, v in mpc_lat.items()}

    result = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
                    "torch": torch.__version__, "load_average": os.getloadavg()},
        "command": " ".join([sys.executable, "-m", "benchmarks.policy", *(argv or sys.argv[1:])]),
        "batch1": batch1, "mpc": mpc,
        "speedup_median": {f"{s}/{r}": mpc[s]["median_us"] / batch1[r]["median_us"] for s in mpc for r in batch1},
        "c": {"loop_calls": 20 * args.samples, "builds": C_BUILDS, "note": c_note},
        "throughput_states_per_s": thr, "sgemm_flops": rate, "arithmetic_floor_states_per_s": floor,
        "batch": args.batch,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(result, indent=2))

    console = Console()
    t1 = Table(title="Batch-1 latency: policy vs one MPC solve (bicycle, 1 thread)", title_justify="left")
    for c in ("controller", "median us", "p95 us", "fatrop / this", "ipopt / this"):
        t1.add_column(c, justify="right")
    for name, row in {**batch1, **{f"MPC {k}": v for k, v in mpc.items()}}.items():
        med = row["median_us"]
        t1.add_row(name, f"{med:.1f}", f"{row['p95_us']:.1f}",
                   f"{mpc['fatrop']['median_us'] / med:.1f}x", f"{mpc['ipopt']['median_us'] / med:.1f}x")
    console.print(t1)
    if c_note:
        console.print(c_note)
    else:
        console.print(f"C loop: the example program's --bench over {20 * args.samples:,} calls timed one by one "
                      "(clock_gettime in C); C ctypes: from Python, float64 in and out, like the rows above")
    t2 = Table(title=f"Throughput at batch {args.batch} (1 thread) vs the arithmetic floor "
                     f"({rate / 1e9:.1f} GFLOP/s sgemm -> {floor:,.0f} states/s)", title_justify="left")
    for c in ("runtime", "states/s", "share of floor"):
        t2.add_column(c, justify="right")
    for name, v in thr.items():
        t2.add_row(name, f"{v:,.0f}", f"{v / floor:.0%}")
    console.print(t2)
    console.print(f"JSON: {args.output}")
    return result


if __name__ == "__main__":
    main()
