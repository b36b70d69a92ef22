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

3. **Parametric against state-only** (``--parametric NP``, issue 11): the same network with ``NP``
   parameter inputs after the states (``4+NP-512-512-2``, the bicycle's ``v_r`` in [0.5, 1.5]
   for ``NP = 1``) beside the state-only ``4-512-512-2`` of the same seed, with the state-only
   network's weights (the parameters' first-layer column from its own initialisation, so that
   the two differ by the parameter input, not by how many ReLUs a random draw leaves active), per
   call at batch 1: the C example program's ``--bench`` (the median of its calls timed one by
   one, robust to the calls another process interrupts; both builds of :data:`C_BUILDS`),
   ONNX Runtime's ``session.run`` and ``ampc.runtime``'s ``act`` on the ONNX backend.  The two
   are measured in ``--rounds`` alternating rounds (so that a change of the machine's load hits
   both alike); the ratios parametric / state-only are of the medians over rounds and of the
   minima over rounds (the rounds least disturbed by other processes).  Where the Arm
   toolchain and QEMU are installed, also the instructions per call of the Cortex-M4 build
   (``make qemu``: an instruction count under ``-icount``, not cycles, but free of the host's load).
   ``--parametric-only`` runs this part alone (seconds).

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
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402


def _compiled_teacher(plant: Any, config: Any) -> Any:
    """An ``MPCTeacher`` with its compiled libraries (a cold cache: after their compile)."""
    from ampc.teacher import MPCTeacher

    teacher = MPCTeacher(plant, config)
    teacher.wait_compiled()
    return teacher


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


def _c_bench(folder: Path, flags: str, calls: int) -> float:
    """Build the example program of the C export in ``folder`` with ``flags``; its ``--bench``
    mean nanoseconds per call over ``calls`` calls (it checks its test vectors first)."""
    subprocess.run(["make", "-s", "-C", str(folder), "clean", "ampc_policy_example", "CC=gcc",
                    f"CFLAGS={flags} -Wall -Wextra -Werror"], check=True, capture_output=True, timeout=600)
    return _bench_mean(folder, calls)


def _bench_mean(folder: Path, calls: int, which: str = "mean") -> float:
    """The ``--bench`` loop's ``mean`` ns per call, or the ``median`` of its calls timed one by one."""
    out = subprocess.run([str(folder / "ampc_policy_example"), "--bench", str(calls)], check=True,
                         capture_output=True, text=True, timeout=600).stdout
    found = re.search(r"([0-9.]+) ns per call; one by one: median ([0-9.]+) ns", out)
    if found is None:
        raise RuntimeError(f"unexpected --bench output: {out!r}")
    return float(found.group(1 if which == "mean" else 2))


def _m4_instructions(folder: Path) -> float | None:
    """Instructions per call of the export in ``folder`` built for the Cortex-M4 and run on QEMU's
    mps2-an386 (``make qemu``), or ``None`` where the Arm toolchain or QEMU is missing."""
    if any(shutil.which(tool) is None for tool in ("arm-none-eabi-gcc", "qemu-system-arm")):
        return None
    run = subprocess.run(["make", "-s", "-C", str(folder), "qemu", "QEMU_CALLS=20"], capture_output=True, text=True,
                         timeout=600)
    found = re.search(r"ampc_policy: ([0-9]+) instructions per call", run.stdout)
    if run.returncode != 0 or found is None:
        raise RuntimeError(f"make qemu failed: {run.stdout[-500:]} {run.stderr[-500:]}")
    return float(found.group(1))


def _parametric(plant, n_params: int, samples: int, rounds: int, root: Path) -> dict:
    """The per-call cost of a policy with ``n_params`` parameter inputs beside the state-only one
    (same seed, same hidden layers), in C and ONNX, measured in alternating rounds.

    :returns: per variant and runtime the median over rounds (``us``), each round's value, and
        the ratios parametric / state-only.
    """
    import onnxruntime as ort

    from ampc import runtime
    from ampc.data import sample_initial_states
    from ampc.export import export_policy
    from ampc.policy import Policy, save_policy

    if n_params == 1 and plant.name == "bicycle":
        names, ranges, units = ("v_r",), ((0.5, 1.5),), ("m/s",)
    else:
        names, ranges, units = tuple(f"p{i}" for i in range(n_params)), ((0.0, 1.0),) * n_params, ("1",) * n_params
    policies = {"state-only": Policy.from_plant(plant, seed=0),
                "parametric": Policy.from_plant(plant, seed=0, parameter_names=names, parameter_ranges=ranges,
                                                parameter_units=units)}
    import torch

    with torch.no_grad():  # the state-only network's weights; the parameter column keeps its init
        state_only, parametric = policies["state-only"].net, policies["parametric"].net
        for k, layer in enumerate(state_only):
            if isinstance(layer, torch.nn.Linear):
                target = parametric[k].weight[:, :plant.nx] if k == 0 else parametric[k].weight
                target.copy_(layer.weight)
                parametric[k].bias.copy_(layer.bias)
    rng = np.random.default_rng(5)
    states = sample_initial_states(plant, samples, "inside", rng).astype(np.float32)
    box = np.asarray(ranges)
    params = rng.uniform(box[:, 0], box[:, 1], size=(samples, n_params)).astype(np.float32)
    have_c = shutil.which("make") is not None and shutil.which("gcc") is not None
    timers: dict[str, dict[str, Any]] = {}
    for variant, policy in policies.items():
        folder = root / f"policy-bench-{variant}"
        save_policy(policy, folder)
        options = ort.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = 1, 1
        session = ort.InferenceSession(str(folder / "policy.onnx"), options, providers=["CPUExecutionProvider"])
        act = runtime.load(folder, "onnx").act
        feeds = [{"state": states[i:i + 1], **({"param": params[i:i + 1]} if variant == "parametric" else {})}
                 for i in range(samples)]
        fns: dict[str, Any] = {
            "ONNX Runtime session.run": lambda i, s=session, f=feeds: s.run(["control"], f[i]),
            "ampc.runtime onnx act": (lambda i, a=act: a(states[i], params[i])) if variant == "parametric"
            else (lambda i, a=act: a(states[i]))}
        timers[variant] = {"fns": fns}
        if have_c:
            cfolder = root / f"policy-bench-{variant}-c"
            export_policy(folder, cfolder, format="c")
            builds = {}
            for label, flags in C_BUILDS.items():
                build = root / f"policy-bench-{variant}-c-{label.replace(' ', '-')}"
                shutil.rmtree(build, ignore_errors=True)
                shutil.copytree(cfolder, build)
                _c_bench(build, flags, 1000)  # build, and a first check of the test vectors
                builds[f"C loop ({label})"] = build
            timers[variant]["c"] = builds
            timers[variant]["m4"] = _m4_instructions(cfolder)
    values: dict[str, dict[str, list[float]]] = {v: {} for v in policies}
    for _ in range(rounds):
        for variant, timer in timers.items():
            for name, fn in timer["fns"].items():
                per_call = _latency(lambda i: fn(int(i)), np.arange(samples))
                values[variant].setdefault(name, []).append(float(np.median(per_call) * 1e6))
            for name, build in timer.get("c", {}).items():
                values[variant].setdefault(name, []).append(_bench_mean(build, 20 * samples, "median") / 1e3)
    medians = {v: {name: float(np.median(vals)) for name, vals in rows.items()} for v, rows in values.items()}
    minima = {v: {name: float(np.min(vals)) for name, vals in rows.items()} for v, rows in values.items()}
    m4 = {v: timer.get("m4") for v, timer in timers.items()}
    return {"parameters": list(names), "widths": {v: [p.spec.n_inputs, *p.spec.hidden, p.spec.nu]
                                                  for v, p in policies.items()},
            "rounds": rounds, "calls_per_round": samples, "c_loop_calls_per_round": 20 * samples,
            "median_us": medians, "min_us": minima, "per_round_us": values,
            "ratio_parametric_over_state_only": {name: medians["parametric"][name] / medians["state-only"][name]
                                                 for name in medians["state-only"]},
            "ratio_of_minima": {name: minima["parametric"][name] / minima["state-only"][name]
                                for name in minima["state-only"]},
            "c_note": None if have_c else "gcc or make not found: the C policies are not timed",
            "m4_instructions_per_call": m4,
            "m4_ratio": m4["parametric"] / m4["state-only"] if None not in m4.values() else None}


def _print_parametric(console, result: dict) -> None:
    from rich.table import Table

    widths = result["widths"]
    table = Table(title=f"Parametric ({'-'.join(map(str, widths['parametric']))}, parameters "
                        f"{', '.join(result['parameters'])}) vs state-only ({'-'.join(map(str, widths['state-only']))}): "
                        f"per call at batch 1, median of {result['rounds']} alternating rounds", title_justify="left")
    for c in ("runtime", "state-only us", "parametric us", "ratio of medians", "ratio of minima"):
        table.add_column(c, justify="right")
    for name, ratio in result["ratio_parametric_over_state_only"].items():
        table.add_row(name, f"{result['median_us']['state-only'][name]:.2f}",
                      f"{result['median_us']['parametric'][name]:.2f}", f"{ratio:.3f}",
                      f"{result['ratio_of_minima'][name]:.3f}")
    console.print(table)
    m4 = result["m4_instructions_per_call"]
    if result["m4_ratio"] is not None:
        console.print(f"Cortex-M4 build on QEMU: {m4['state-only']:,.0f} instructions per call state-only, "
                      f"{m4['parametric']:,.0f} parametric, ratio {result['m4_ratio']:.4f}")
    if result["c_note"]:
        console.print(result["c_note"])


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
    p.add_argument("--parametric", type=int, default=0, metavar="NP",
                   help="also time the network with NP parameter inputs beside the state-only one (default 0: not)")
    p.add_argument("--parametric-only", action="store_true", help="only the parametric comparison (needs --parametric)")
    p.add_argument("--rounds", type=int, default=5, help="alternating rounds of the parametric comparison (default 5)")
    p.add_argument("--output", type=Path, default=Path("benchmarks/results/policy.json"))
    args = p.parse_args(argv)
    if args.quick:
        args.samples, args.mpc_samples, args.repeats = 200, 40, 3
    if args.parametric < 0 or (args.parametric_only and not args.parametric):
        p.error("--parametric takes a positive number of parameters (and --parametric-only needs it)")

    import torch
    from rich.console import Console
    from rich.table import Table

    from ampc import runtime
    from ampc.data import sample_initial_states
    from ampc.plants import load_plant
    from ampc.policy import Policy, save_policy
    from ampc.teacher import MPCConfig

    torch.set_num_threads(1)
    plant = load_plant("bicycle")
    if args.parametric_only:
        parametric = _parametric(plant, args.parametric, args.samples, args.rounds, Path("benchmarks/results"))
        result = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                              "python": platform.python_version(), "torch": torch.__version__,
                              "load_average": os.getloadavg()},
                  "command": " ".join([sys.executable, "-m", "benchmarks.policy", *(argv or sys.argv[1:])]),
                  "parametric": parametric}
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(result, indent=2))
        _print_parametric(Console(), parametric)
        Console().print(f"JSON: {args.output}")
        return result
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
    mpc_lat = {name: _latency(_compiled_teacher(plant, cfg).solve, mpc_states, warmup=3) for name, cfg in solvers.items()}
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
    if args.parametric:
        result["parametric"] = _parametric(plant, args.parametric, args.samples, args.rounds, folder.parent)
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
    if args.parametric:
        _print_parametric(console, result["parametric"])
    console.print(f"JSON: {args.output}")
    return result


if __name__ == "__main__":
    main()
