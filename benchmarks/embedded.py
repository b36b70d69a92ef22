"""Benchmark: the C export on Cortex-M, per precision (float32, int16, int8).

Run from the repository root::

    python -m benchmarks.embedded            # about two minutes
    python -m benchmarks.embedded --quick    # a 4-64-64-2 network, seconds
    python -m benchmarks.embedded --plant examples.quadrotor:make_plant --hidden 128 128   # the quadrotor's

Needs make, a host C compiler and Debian's gcc-arm-none-eabi, libnewlib-arm-none-eabi and
qemu-system-arm (``scripts/setup.sh`` installs them); a missing tool leaves its columns empty.

For the 4-512-512-2 ReLU network of ``Policy.from_plant(make_bicycle())`` (or ``--plant``'s, with
``--hidden``'s widths) with random weights (``torch.manual_seed(0)``; a trained network of that
architecture has the same size and the same instruction count), each precision is exported
(``export_policy(..., precision=P)``, default calibration) and measured:

0. **Time per call on this machine**: the median of the C example program's ``--bench`` calls
   timed one by one (the host build of the export's Makefile, ``-O2``, one core).

1. **Flash and RAM** (``arm-none-eabi-size``) of ``make m4`` (Cortex-M4F, hard float) and
   ``make m0plus`` (Cortex-M0+, soft float), ``-O2``: of the policy alone (``ampc_policy.o``:
   flash = text + data, static RAM = data + bss; the work arrays are on the stack, its size from
   the manifest) and of the whole example firmware (``ampc_policy.elf``: with newlib's printf,
   semihosting and the test vectors).
2. **Control error against the float policy** on 10,000 states uniform in twice the training box
   (about 94% outside it; the default calibration covers 1.5x the box, beyond it the input
   saturates): ``|u - u_float| / (u_high - u_low)``, max and RMS over states and controls, and
   the max over the states inside the box. The
   int precisions through the NumPy reference (bit-exact with the C), float32 through the C
   compiled for this machine.
3. **Instructions per call** of the M4 build on QEMU (``make qemu``: ``-M mps2-an386
   -icount shift=0``, SysTick ticks converted to instructions with a spin loop of known length)
   and of the M0+ build (``make qemu-m0plus``: on ``mps2-an385``, whose Cortex-M3 runs the
   ARMv6-M code unchanged; QEMU has no M0+ board with the memory), and the time a 170 MHz Cortex-M4 would need at one instruction per cycle: a lower bound, not a
   prediction (loads, taken branches, multiplies and flash wait states cost more cycles).

Output: a Rich table and ``benchmarks/results/embedded.json``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import re  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from benchmarks._common import Run, console, parser, table  # noqa: E402

PRECISIONS = ("float32", "int16", "int8")
TARGETS = ("m4", "m0plus")
CLOCK_HZ = 170e6
ENV = {k: v for k, v in os.environ.items() if k not in ("CC", "CFLAGS", "MAKEFLAGS", "ARM_CFLAGS")}


def _make(folder: Path, *args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run(["make", "-C", str(folder), *args], capture_output=True, text=True, env=ENV,
                          timeout=timeout)


def _size(path: Path) -> dict[str, int]:
    """``arm-none-eabi-size`` (Berkeley) of one file: text, data, bss, flash and static RAM."""
    out = subprocess.run(["arm-none-eabi-size", str(path)], capture_output=True, text=True, check=True).stdout
    text, data, bss = (int(v) for v in out.splitlines()[1].split()[:3])
    return {"text": text, "data": data, "bss": bss, "flash": text + data, "ram": data + bss}


def _host_controls(folder: Path, states: np.ndarray) -> np.ndarray:
    build = _make(folder)
    if build.returncode != 0:
        raise RuntimeError(build.stderr)
    text = "\n".join(" ".join(f"{v:.9g}" for v in row) for row in states) + "\n"
    proc = subprocess.run([str(folder / "ampc_policy_example")], input=text, capture_output=True, text=True,
                          timeout=900, check=True)
    return np.loadtxt(proc.stdout.splitlines(), ndmin=2)


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__, "a 4-64-64-2 network instead of 4-512-512-2")
    p.add_argument("--calls", type=int, default=10, help="timed calls per QEMU run (default 10)")
    p.add_argument("--plant", default="bicycle", help="the plant whose policy is exported: a built-in name or "
                                                      "module:factory (default bicycle)")
    p.add_argument("--hidden", type=int, nargs="+", help="hidden widths (default 512 512; 64 64 with --quick)")
    p.add_argument("--bench-calls", type=int, default=20_000, help="host --bench calls per precision (default 20000)")
    args = p.parse_args(argv)
    import torch

    from ampc.export import export_policy
    from ampc.export.manifest import read_manifest
    from ampc.export.quantized import quantize
    from ampc.plants import load_plant
    from ampc.policy import Policy, save_policy

    name = "embedded" + ("" if args.plant == "bicycle" else "-" + args.plant.rpartition(":")[0].rpartition(".")[2])
    run = Run(name + "-quick" if args.quick else name, args.results_dir)
    hidden = tuple(args.hidden) if args.hidden else (64, 64) if args.quick else (512, 512)
    torch.manual_seed(0)
    policy = Policy.from_plant(load_plant(args.plant), hidden=hidden, seed=None)
    spec = policy.spec
    box, bounds = np.asarray(spec.state_box), np.asarray(spec.control_bounds)
    centre, half = box.mean(axis=1), (box[:, 1] - box[:, 0]) / 2
    states = np.random.default_rng(1).uniform(centre - 2 * half, centre + 2 * half, size=(10_000, spec.nx))
    states32 = states.astype(np.float32)
    with torch.no_grad():
        reference = policy(torch.from_numpy(states32)).numpy().astype(np.float64)
    have_arm = all(shutil.which(t) for t in ("arm-none-eabi-gcc", "arm-none-eabi-size"))
    have_qemu = have_arm and shutil.which("qemu-system-arm") is not None
    rows = []
    with tempfile.TemporaryDirectory(prefix="ampc-embedded-") as tmp:
        tmp = Path(tmp)
        save_policy(policy, tmp / "policy")
        for precision in PRECISIONS:
            folder = tmp / precision
            export_policy(tmp / "policy", folder, format="c", precision=precision)
            manifest = read_manifest(folder)
            if precision == "float32":
                controls = _host_controls(folder, states32)
            else:
                controls = quantize(policy, precision).act(states)
                _make(folder)
            host_ns = _host_bench_ns(folder, args.bench_calls)
            error = np.abs(controls - reference) / (bounds[:, 1] - bounds[:, 0])
            inside = np.all(np.abs(states - centre) <= half, axis=1)
            row = {"precision": precision, "network": "-".join(map(str, manifest["architecture"]["widths"])),
                   "stack_bytes": manifest["stack_bytes"], "host_us_per_call_median": host_ns / 1e3,
                   "error_vs_float": {"max": float(error.max()), "rms": float(np.sqrt(np.mean(error ** 2))),
                                      "states": len(states), "region": "uniform in 2x the training box",
                                      # none inside in many dimensions (a share of 2^-nx of the states)
                                      "inside_box_max": float(error[inside].max()) if inside.any() else None,
                                      "inside_box_rms": (float(np.sqrt(np.mean(error[inside] ** 2)))
                                                         if inside.any() else None),
                                      "inside_box_states": int(inside.sum())}}
            if have_arm:
                for target in TARGETS:
                    build = _make(folder, target)
                    if build.returncode != 0:
                        raise RuntimeError(f"make {target} failed: {build.stderr}")
                    row[target] = {"policy": _size(folder / "build" / target / "ampc_policy.o"),
                                   "firmware": _size(folder / "build" / target / "ampc_policy.elf")}
            if have_qemu:
                row["qemu"] = {}
                for target, make_target in (("m4", "qemu"), ("m0plus", "qemu-m0plus")):
                    out = _make(folder, make_target, f"QEMU_CALLS={args.calls}", timeout=1800)
                    match = re.search(r"ampc_policy: (\d+) instructions per call", out.stdout)
                    passed = f"32 of 32 pass ({precision})" in out.stdout
                    entry = {"test_vectors_pass": passed, "returncode": out.returncode, "calls": args.calls,
                             "instructions_per_call": int(match.group(1)) if match else None,
                             "output": out.stdout.strip().splitlines()[-3:]}
                    if match:
                        entry["lower_bound_us_at_170MHz"] = int(match.group(1)) / CLOCK_HZ * 1e6
                    row["qemu"][target] = entry
            rows.append(row)
            print(f"{precision}: done", flush=True)
    results = {"plant": args.plant, "network": "-".join(map(str, (spec.nx, *hidden, spec.nu))), "precisions": rows,
               "toolchain": _versions(), "clock_hz_for_bound": CLOCK_HZ,
               "goal": {"int8_policy_flash_kib_max": 300}}
    run.finish(results, show=_show)
    return 0


def _host_bench_ns(folder: Path, calls: int) -> float:
    """The median ns of the host example program's ``--bench`` calls, timed one by one."""
    out = subprocess.run([str(folder / "ampc_policy_example"), "--bench", str(calls)], capture_output=True,
                         text=True, timeout=900, check=True).stdout
    found = re.search(r"one by one: median ([0-9.]+) ns", out)
    if not found:
        raise RuntimeError(f"unexpected --bench output: {out!r}")
    return float(found.group(1))


def _versions() -> dict[str, str | None]:
    out = {}
    for tool in ("arm-none-eabi-gcc", "qemu-system-arm"):
        try:
            out[tool] = subprocess.run([tool, "--version"], capture_output=True, text=True).stdout.splitlines()[0]
        except (OSError, IndexError):
            out[tool] = None
    return out


def _kib(size: dict | None, key: str) -> str:
    return "-" if size is None else f"{size[key] / 1024:.1f}"


def _show(results: dict) -> None:
    rows = []
    for r in results["precisions"]:
        m4, m0 = r.get("m4") or {}, r.get("m0plus") or {}
        q = r.get("qemu") or {}
        q4, q0 = q.get("m4") or {}, q.get("m0plus") or {}
        bound = q4.get("lower_bound_us_at_170MHz")
        rows.append([r["precision"], f"{r['host_us_per_call_median']:.2f}", _kib(m4.get("policy"), "flash"),
                     _kib(m0.get("policy"), "flash"),
                     _kib(m4.get("firmware"), "flash"), _kib(m4.get("firmware"), "ram"),
                     _kib(m0.get("firmware"), "flash"), f"{r['stack_bytes'] / 1024:.1f}",
                     f"{r['error_vs_float']['max']:.2e}", f"{r['error_vs_float']['rms']:.2e}",
                     "-" if r["error_vs_float"]["inside_box_max"] is None
                     else f"{r['error_vs_float']['inside_box_max']:.2e}",
                     q4.get("test_vectors_pass") and q0.get("test_vectors_pass"),
                     q4.get("instructions_per_call"), None if bound is None else f"{bound:.0f}",
                     q0.get("instructions_per_call")])
    console().print(table(
        f"C export of the {results['network']} policy on Cortex-M (arm-none-eabi-gcc -O2; sizes in KiB)",
        ["precision", "host us/call", "policy flash M4", "policy flash M0+", "firmware flash M4", "firmware RAM M4",
         "firmware flash M0+", "stack", "error max 2x box", "error RMS 2x box", "error max in box", "QEMU vectors",
         "insns/call M4", ">= us @170MHz M4", "insns/call M0+"], rows))


if __name__ == "__main__":
    raise SystemExit(main())
