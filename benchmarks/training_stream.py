"""Training streamed from a data set's row groups against training in memory: optimiser steps per
second, the time to prepare the data, the rows held and the peak memory of each.

Run from the repository root::

    python -m benchmarks.training_stream            # 800 rollouts x 250 steps (200,000 rows), 3 epochs, seeds 0 1
    python -m benchmarks.training_stream --quick    # 80 rollouts (20,000 rows), 1 epoch, seed 0

The data set is the double integrator's closed-loop rollouts under a saturated linear feedback
(a :class:`ampc.teacher.CallableTeacher`: no MPC solve, the labels are not the point), collected
once into a temporary folder in chunks of ``--chunk-episodes`` episodes (one Parquet row group
each).  Each (loading, seed) trains a fresh default policy (``[policy]``'s defaults) in its own
process, so that its peak resident memory (``ru_maxrss``) is its own: ``training_data`` (the
split, in memory or as a :class:`ampc.learners.streaming.DatasetStream`) is timed apart from
``fit`` (the epochs).  Steps per second are the optimiser steps of all epochs over ``fit``'s wall
time: the streaming path reads, decodes and normalises each row group while training (one row
group read ahead in a thread), the in-memory path slices tensors it already holds.  A streaming
rate close to the in-memory one means reading does not starve the optimiser on this machine's
cores.  The machine's load is recorded: the other work on a shared machine skews the rates.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks._common import Run, console, parser, table


def _lqr_like(states):
    import numpy as np

    return np.clip(-0.5 * states[:, [0, 2]] - states[:, [1, 3]], -1, 1)


def _collect(path: Path, episodes: int, steps: int, chunk_episodes: int) -> dict:
    from ampc import jobs
    from ampc.data import Dataset
    from ampc.plants import load_plant
    from ampc.teacher import CallableTeacher

    plant = load_plant("double_integrator")
    started = time.perf_counter()
    with Dataset.create(path, plant, config={"job": "benchmark"}) as ds:
        jobs.collect(CallableTeacher(plant, _lqr_like), ds, episodes=episodes, steps=steps, region="inside", seed=0,
                     chunk_episodes=chunk_episodes)
        groups = ds.row_groups()
        return {"rows": ds.rows, "row_groups": len(groups), "uncompressed_bytes": sum(g.bytes for g in groups),
                "collect_s": time.perf_counter() - started}


def _one(path: str, loading: str, seed: int, epochs: int, batch: int, buffer: int, threads: int) -> dict:
    """One training run (in this process): what the parent prints as JSON."""
    import math

    import torch

    if threads:
        torch.set_num_threads(threads)

    from ampc.data import Dataset
    from ampc.learn import TrainConfig
    from ampc.learners.common import fit, training_data
    from ampc.learners.config import PolicyConfig
    from ampc.plants import load_plant
    from ampc.policy import Policy

    plant = load_plant("double_integrator")
    ds = Dataset.open(path)
    config = TrainConfig(epochs=epochs, batch_size=batch, seed=seed, loading=loading, shuffle_buffer=buffer)
    t0 = time.perf_counter()
    data = training_data(ds, plant, config, 0.2)
    prepare = time.perf_counter() - t0
    policy = Policy.from_plant(plant, hidden=PolicyConfig().hidden, seed=seed)
    t0 = time.perf_counter()
    result = fit(policy, data, config, log_path=None, progress=False)
    seconds = time.perf_counter() - t0
    steps = math.ceil(data.sizes["train"] / batch) * epochs
    return {"loading": result.loading, "seed": seed, "prepare_s": prepare, "fit_s": seconds, "steps": steps,
            "steps_per_s": steps / seconds, "train_rows": data.sizes["train"],
            "validation_rows": data.sizes["validation"], "peak_rows": result.peak_rows,
            "train_loss": result.train_loss, "val_loss": result.val_loss,
            "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "torch_threads": torch.get_num_threads()}


def main(argv: list[str] | None = None) -> dict:
    p = parser(__doc__, "80 rollouts, 1 epoch, seed 0")
    p.add_argument("--episodes", type=int, default=800, help="rollouts of the data set")
    p.add_argument("--steps", type=int, default=250, help="steps per rollout")
    p.add_argument("--chunk-episodes", type=int, default=20, help="episodes per chunk (one row group)")
    p.add_argument("--epochs", type=int, default=3)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--shuffle-buffer", type=int, default=65536, help="rows of the streaming path's shuffle buffer")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--threads", type=int, default=0, help="torch's threads (default 0: torch's own choice)")
    p.add_argument("--one", nargs=2, metavar=("PATH", "LOADING"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.one:
        print(json.dumps(_one(args.one[0], args.one[1], args.seeds[0], args.epochs, args.batch_size,
                              args.shuffle_buffer, args.threads)))
        return {}
    if args.quick:
        args.episodes, args.epochs, args.seeds = 80, 1, [0]
    run = Run("training_stream-quick" if args.quick else "training_stream", args.results_dir)
    with tempfile.TemporaryDirectory(prefix="ampc-stream-") as tmp:
        path = Path(tmp) / "data"
        data = _collect(path, args.episodes, args.steps, args.chunk_episodes)
        runs = []
        for seed in args.seeds:
            for loading in ("memory", "stream"):
                cmd = [sys.executable, "-m", "benchmarks.training_stream", "--one", str(path), loading,
                       "--seeds", str(seed), "--epochs", str(args.epochs), "--batch-size", str(args.batch_size),
                       "--shuffle-buffer", str(args.shuffle_buffer), "--threads", str(args.threads)]
                done = subprocess.run(cmd, capture_output=True, text=True, check=True, timeout=3600)
                runs.append(json.loads(done.stdout.strip().splitlines()[-1]))
    ratios = {}
    for seed in args.seeds:
        by = {r["loading"]: r for r in runs if r["seed"] == seed}
        ratios[str(seed)] = by["stream"]["steps_per_s"] / by["memory"]["steps_per_s"]
    results = {"data": data, "epochs": args.epochs, "threads": args.threads, "batch_size": args.batch_size,
               "shuffle_buffer": args.shuffle_buffer, "seeds": args.seeds, "runs": runs,
               "stream_over_memory_steps_per_s": ratios}
    run.finish(results, show=_show)
    return results


def _show(results: dict) -> None:
    d = results["data"]
    console().print(table(
        f"training on {d['rows']} rows in {d['row_groups']} row groups ({d['uncompressed_bytes'] / 1e6:.1f} MB "
        f"uncompressed), {results['epochs']} epoch(s) of batch {results['batch_size']}, shuffle buffer "
        f"{results['shuffle_buffer']} (load at start {results['machine']['load_average_at_start']})",
        ("loading", "seed", "prepare s", "fit s", "steps", "steps/s", "peak rows held", "max RSS MB", "train loss"),
        [(r["loading"], r["seed"], f"{r['prepare_s']:.2f}", f"{r['fit_s']:.2f}", r["steps"],
          f"{r['steps_per_s']:.1f}", r["peak_rows"], f"{r['max_rss_mb']:.0f}", f"{r['train_loss']:.3g}")
         for r in results["runs"]]))
    for seed, ratio in results["stream_over_memory_steps_per_s"].items():
        print(f"seed {seed}: streaming steps/s = {ratio:.2f} x in memory")


if __name__ == "__main__":
    main()
