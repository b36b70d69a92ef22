"""End to end: the wall time of ``ampc demo`` and of ``ampc reproduce``, run as a user runs them.

Run from the repository root::

    python -m benchmarks.end_to_end                          # ampc demo, fresh caches (~2 min)
    python -m benchmarks.end_to_end --from runs/reproduce-full   # and the per-part times of that run
    python -m benchmarks.end_to_end --reproduce-full         # and ampc reproduce --scale full now (~20 min
                                                             # on 2 cores)
    python -m benchmarks.end_to_end --quick                  # smoke run: reproduce --scale small
                                                             # --only bc-400k (well under a minute)

Each command runs as a subprocess (the ``ampc`` script beside this interpreter) into a temporary
folder (``--keep DIR`` keeps the outputs), its output going to a log file there.  Timed: the
subprocess's wall time, from start to exit (interpreter start and imports included), beside the
time the command reports itself (the demo's ``metrics.json`` ``run.seconds``, reproduce's
``summary.json`` ``total_seconds``).

Caches.  ampc caches the teacher's compiled C functions and the MPC reference rollouts of
evaluations under ``$AMPC_CACHE_DIR`` (default ``~/.cache/ampc``).  With ``--cache cold`` (the
default) every command gets a fresh, empty cache folder: the time a user sees on a fresh clone,
compilation and reference rollouts included.  ``--cache warm`` uses the caches as they are.

Per-part times of a reproduction come from its ``summary.json`` (``seconds``: the wall time of
each experiment, as ``ampc reproduce`` records it after each one).  An experiment's time includes
collecting the shared MPC data sets it is the first to need (``bc-400k`` collects the rollouts
that ``bc-800k`` and ``bc-1400k`` then extend; ``perturbed-*`` add their perturbed sets).  The table
says where each number comes from: "measured now" (``--reproduce-full`` or ``--quick``) or "read
from DIR, produced at <the file's modification time>" (``--from DIR``), with that run's scale and
seeds.

The machine may be shared with other work: the JSON (``benchmarks/results/end_to_end.json``,
``end_to_end-quick.json`` with ``--quick``) records its load average at the start and at the end.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks._common import Run, console, parser, table

ROOT = Path(__file__).resolve().parent.parent
LOG_TAIL = 20  # lines of a failed command's log printed


def ampc_command() -> list[str]:
    """The ``ampc`` console script of this interpreter's environment (or the CLI through ``-c``)."""
    script = Path(sys.executable).with_name("ampc")
    if script.exists():
        return [str(script)]
    return [sys.executable, "-c", "from ampc.cli import main; main()"]


def run_command(args: list[str], out: Path, *, cache: str, log: Path) -> dict[str, Any]:
    """Run ``ampc <args>`` once; returns its wall time, exit code and log path.

    :param args: the arguments after ``ampc``; ``--out`` must be ``out``.
    :param out: the command's output folder (a cold cache folder goes beside it).
    :param cache: ``cold`` (a fresh ``$AMPC_CACHE_DIR``) or ``warm`` (the environment's).
    :param log: file receiving the command's stdout and stderr.
    """
    env = dict(os.environ)
    cache_dir = None
    if cache == "cold":
        cache_dir = Path(tempfile.mkdtemp(prefix="ampc-cache-", dir=out.parent))
        env["AMPC_CACHE_DIR"] = str(cache_dir)
    cmd = [*ampc_command(), *args]
    print(f"[run] ampc {' '.join(args)}  (cache {cache}; log {log})", flush=True)
    with log.open("w") as f:
        t0 = time.perf_counter()
        code = subprocess.call(cmd, cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT)
        wall = time.perf_counter() - t0
    if cache_dir is not None:
        shutil.rmtree(cache_dir, ignore_errors=True)
    if code != 0:
        tail = log.read_text(errors="replace").splitlines()[-LOG_TAIL:]
        print("\n".join(tail), file=sys.stderr)
    i = args.index("--out")
    shown = [*args[:i], *args[i + 2:]]  # the temporary --out folder says nothing
    return {"command": "ampc " + " ".join(shown), "argv": cmd, "exit_code": code, "wall_s": wall,
            "cache": cache, "log": str(log)}


def demo(base: Path, args: argparse.Namespace) -> dict[str, Any]:
    """``ampc demo --quiet`` into ``base/demo``; its wall time and final metrics."""
    out = base / "demo"
    extra = ["--workers", str(args.workers)] if args.workers else []
    row = run_command(["demo", "--out", str(out), "--quiet", *extra], out, cache=args.cache, log=base / "demo.log")
    metrics_file = out / "metrics.json"
    if row["exit_code"] == 0 and metrics_file.exists():
        m = json.loads(metrics_file.read_text())
        pol = m.get("policy", {})
        row.update({
            "reported_s": m.get("run", {}).get("seconds"), "labels": m.get("run", {}).get("labels"),
            "success_inside": pol.get("inside", {}).get("success_rate"),
            "success_outside": pol.get("outside", {}).get("success_rate"),
            "rmse_inside": pol.get("inside", {}).get("rmse_policy_states"),
            "rmse_outside": pol.get("outside", {}).get("rmse_policy_states"),
        })
    return row


def reproduce(base: Path, args: argparse.Namespace, scale: str, only: list[str] | None) -> tuple[dict, Path]:
    """``ampc reproduce --scale SCALE`` into ``base/reproduce-SCALE``; its wall time and output dir."""
    out = base / f"reproduce-{scale}"
    cmd = ["reproduce", "--scale", scale, "--out", str(out), "--seeds", str(args.seeds)]
    cmd += ["--workers", str(args.workers)] if args.workers else []
    cmd += ["--only", ",".join(only)] if only else []
    cmd += ["--quiet"]
    row = run_command(cmd, out, cache=args.cache, log=base / f"reproduce-{scale}.log")
    return row, out


def per_part(directory: Path, source: str) -> dict[str, Any]:
    """The per-experiment wall times recorded in ``directory/summary.json``."""
    from ampc.errors import AmpcError

    summary_file = directory / "summary.json"
    if not summary_file.is_file():
        raise AmpcError(f"{summary_file} not found: --from must be the --out folder of an `ampc reproduce` run")
    summary = json.loads(summary_file.read_text())
    if not isinstance(summary.get("seconds"), dict):
        raise AmpcError(f"{summary_file} records no per-experiment 'seconds': not an `ampc reproduce` summary")
    produced = dt.datetime.fromtimestamp(summary_file.stat().st_mtime).astimezone().isoformat(timespec="seconds")
    label = "measured now" if source == "now" else f"read from {directory}, produced at {produced}"
    learners = summary.get("learners", {})
    return {
        "source": label, "directory": str(directory), "produced_at": produced, "scale": summary.get("scale"),
        "seeds": summary.get("seeds"), "total_s": summary.get("total_seconds"),
        "complete": "total_seconds" in summary,  # written last: a missing total means the run stopped early
        "parts": {name: {"wall_s": s, "labels": learners.get(name, {}).get("labels")}
                  for name, s in summary["seconds"].items()},
    }


# ---------------------------------------------------------------------------- output
def _s(v: Any) -> str:
    return "-" if v is None else f"{v:.1f}"


def print_tables(results: dict) -> None:
    con = console()
    rows = []
    for r in results["commands"]:
        rows.append([r["command"], r["cache"], "ok" if r["exit_code"] == 0 else f"exit {r['exit_code']}",
                     _s(r["wall_s"]), _s(r.get("reported_s")), r.get("labels"),
                     "-" if r.get("success_inside") is None else f"{r['success_inside']:.3g} / {r['success_outside']:.3g}",
                     "-" if r.get("rmse_inside") is None else f"{r['rmse_inside']:.3g} / {r['rmse_outside']:.3g}"])
    con.print(table("End to end: each command as a subprocess, measured now",
                    ["command", "cache", "result", "wall s", "reported s", "labels", "success in / out",
                     "RMSE in / out"], rows))
    for p in results["reproductions"]:
        rows = [[name, _s(v["wall_s"]), v["labels"]] for name, v in p["parts"].items()]
        rows.append(["total (reproduce's own)", _s(p["total_s"]), None])
        state = "" if p["complete"] else " -- INCOMPLETE (no total: the run stopped early)"
        con.print(f"[bold]ampc reproduce --scale {p['scale']} --seeds {p['seeds']}[/], per part: {p['source']}{state}",
                  highlight=False)
        con.print(table("", ["experiment", "wall s", "labels"], rows))
    con.print("wall s = the subprocess from start to exit; reported s = what the command records itself (demo: "
              "run.seconds; reproduce: total_seconds). A reproduce part includes collecting the shared data sets "
              "it is the first to need. Shared, noisy machine: load average "
              f"{results['machine']['load_average_at_start']} at the start, {results['machine']['load_average']} "
              "at the end.")


# ---------------------------------------------------------------------------- main
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = parser(__doc__, "smoke run: `ampc reproduce --scale small --only bc-400k --seeds 1` only; "
                        "writes end_to_end-quick.json")
    p.add_argument("--reproduce-full", action="store_true",
                   help="also run `ampc reproduce --scale full` now (about 20 minutes on 2 cores)")
    p.add_argument("--from", dest="from_dir", type=Path, default=None,
                   help="also show the per-part times recorded by an earlier `ampc reproduce --out DIR`")
    p.add_argument("--no-demo", dest="demo", action="store_false", help="skip `ampc demo`")
    p.add_argument("--cache", choices=["cold", "warm"], default="cold",
                   help="cold (default): a fresh, empty $AMPC_CACHE_DIR per command; warm: the caches as they are")
    p.add_argument("--workers", type=int, default=None, help="--workers of every command (default: theirs)")
    p.add_argument("--seeds", type=int, default=3, help="--seeds of reproduce (default 3, as the report)")
    p.add_argument("--keep", type=Path, default=None, help="write the commands' outputs here and keep them")
    args = p.parse_args(argv)
    if args.workers is not None and args.workers < 1:
        p.error("--workers must be at least 1")
    if args.seeds < 1:
        p.error("--seeds must be at least 1")
    if args.quick:
        args.demo, args.reproduce_full, args.seeds = False, False, 1
    return args


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    run = Run("end_to_end-quick" if args.quick else "end_to_end", args.results_dir)
    results: dict[str, Any] = {"args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
                               "commands": [], "reproductions": []}
    if args.from_dir is not None:
        from ampc.errors import AmpcError

        try:
            results["reproductions"].append(per_part(args.from_dir.resolve(), "from"))
        except AmpcError as exc:
            print(f"error: {exc}", file=sys.stderr)
            sys.exit(2)
    if args.keep is not None:
        args.keep.mkdir(parents=True, exist_ok=True)
    base_ctx = tempfile.TemporaryDirectory(prefix="ampc-e2e-") if args.keep is None else None
    base = Path(base_ctx.name) if base_ctx else args.keep.resolve()
    try:
        if args.quick:
            row, out = reproduce(base, args, "small", ["bc-400k"])
            results["commands"].append(row)
            if row["exit_code"] == 0:
                results["reproductions"].append(per_part(out, "now"))
                row["reported_s"] = results["reproductions"][-1]["total_s"]
        if args.demo:
            results["commands"].append(demo(base, args))
        if args.reproduce_full:
            row, out = reproduce(base, args, "full", None)
            results["commands"].append(row)
            if (out / "summary.json").exists():
                results["reproductions"].append(per_part(out, "now"))
                row["reported_s"] = results["reproductions"][-1]["total_s"]
    finally:
        if base_ctx is not None:
            base_ctx.cleanup()
    run.finish(results, print_tables)
    if any(r["exit_code"] != 0 for r in results["commands"]):
        sys.exit(1)
    return results


if __name__ == "__main__":
    main()
