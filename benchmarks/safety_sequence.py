"""Benchmark: safety-augmented sequence prediction on the bicycle (ampc.safety.sequence).

Run from the repository root::

    python -m benchmarks.safety_sequence            # about ten minutes on two busy cores
    python -m benchmarks.safety_sequence --quick    # a smoke run

1. **Data**: the MPC (SPEC section 2, N = 20) in closed loop from ``--episodes`` starts inside
   the box, ``--steps`` steps each, storing the whole control sequence (``ampc collect
   --sequence``'s job).
2. **Network**: a 4-H-H-40 ReLU sequence policy trained by BC on it (``train_sequence_policy``,
   last 20% of the episodes held out).
3. **Closed loop on the model** (:func:`ampc.evaluate.sequence_safety.evaluate_sequence_safety`)
   from the evaluator's inside starts: MPC, the plain network (its first control), the safe
   policy, and the plain network under the MPC-fallback monitor.
4. **C**: the network and the check exported (:mod:`ampc.export.safety_c`), compiled with the
   host's ``cc -O2``, and timed per call on the states of the safe policy's closed loop: the
   network alone (``ampc_policy``), the check alone (``ampc_safe_decide`` with the held state)
   and both (``ampc_safe_step``).

The check: ``--lqr-steps M`` (x_N reaches Omega within M steps of the clipped LQR law, the set
``X_M``) and ``--box-scale`` (the check's box relative to B).  ``--keep DIR`` keeps the data set
and the network, ``--policy DIR/policy`` evaluates a kept network under another check (no data,
no training), ``--cache-dir`` keeps the MPC's reference closed loops between runs.  The README
section "Safety-augmented sequence prediction" lists the runs and their commands.

Output: Rich tables and ``benchmarks/results/safety_sequence*.json``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import json  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from benchmarks._common import Run, console, parser, table  # noqa: E402

BENCH_C = r"""
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "ampc_policy.h"
#include "ampc_safety.h"

static double now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + 1e-9 * t.tv_nsec; }

int main(int argc, char **argv)
{
    /* states.bin: n episodes x T steps of float32 states; prints ns per call of each part */
    int n = atoi(argv[2]), T = atoi(argv[3]), reps = atoi(argv[4]), r, e, t, i;
    float *x = malloc(sizeof(float) * n * T * AMPC_SAFE_NX), u[AMPC_SAFE_NU], seq[AMPC_NU];
    double xd[AMPC_SAFE_NX], seqd[AMPC_NU], ud[AMPC_SAFE_NU], t0, best_net = 1e9, best_chk = 1e9, best_all = 1e9;
    volatile float sink = 0.0f;
    ampc_safe_state s;
    FILE *f = fopen(argv[1], "rb");
    if (!f || fread(x, sizeof(float), (size_t)n * T * AMPC_SAFE_NX, f) != (size_t)n * T * AMPC_SAFE_NX) return 1;
    fclose(f);
    for (r = 0; r < reps; ++r) {
        t0 = now();
        for (e = 0; e < n * T; ++e) { ampc_policy(x + e * AMPC_SAFE_NX, seq); sink += seq[0]; }
        if ((now() - t0) / (n * T) < best_net) best_net = (now() - t0) / (n * T);
        /* the check alone, on the network's candidates computed beforehand per call */
        {
            double total = 0.0;
            for (e = 0; e < n; ++e) {
                ampc_safe_init(&s);
                for (t = 0; t < T; ++t) {
                    const float *xs = x + (e * T + t) * AMPC_SAFE_NX;
                    ampc_policy(xs, seq);
                    for (i = 0; i < AMPC_NU; ++i) seqd[i] = seq[i];
                    for (i = 0; i < AMPC_SAFE_NX; ++i) xd[i] = xs[i];
                    t0 = now();
                    ampc_safe_decide(&s, xd, seqd, ud);
                    total += now() - t0;
                    sink += (float)ud[0];
                }
            }
            if (total / (n * T) < best_chk) best_chk = total / (n * T);
        }
        t0 = now();
        for (e = 0; e < n; ++e) {
            ampc_safe_reset();
            for (t = 0; t < T; ++t) { ampc_safe_step(x + (e * T + t) * AMPC_SAFE_NX, u); sink += u[0]; }
        }
        if ((now() - t0) / (n * T) < best_all) best_all = (now() - t0) / (n * T);
    }
    printf("network_ns %.1f\ncheck_ns %.1f\nstep_ns %.1f\n", 1e9 * best_net, 1e9 * best_chk, 1e9 * best_all);
    return sink == 12345.0f;
}
"""


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__, "a few episodes and a small network (a smoke run)")
    p.add_argument("--episodes", type=int, default=60, help="MPC episodes of training data (default 60)")
    p.add_argument("--steps", type=int, default=100, help="steps per training episode (default 100)")
    p.add_argument("--random-states", type=int, default=0,
                   help="also label this many states drawn uniformly in the box (default 0)")
    p.add_argument("--hidden", type=int, default=128, help="width of the two hidden layers (default 128)")
    p.add_argument("--epochs", type=int, default=30, help="training epochs (default 30)")
    p.add_argument("--eval-episodes", type=int, default=100, help="inside starts of the closed loop (default 100)")
    p.add_argument("--horizon", type=int, default=20, help="the MPC's horizon N, the network's sequence length (default 20)")
    p.add_argument("--eval-steps", type=int, default=250, help="steps per closed-loop episode (default 250)")
    p.add_argument("--outside-episodes", type=int, default=0,
                   help="also run this many of the evaluator's outside starts (default 0)")
    p.add_argument("--lqr-steps", type=int, default=0,
                   help="terminal check: x_N must reach Omega within this many steps of the clipped LQR law, "
                        "staying in B (SequenceSafetyConfig.lqr_steps; default 0: x_N in Omega)")
    p.add_argument("--train-seed", type=int, default=0,
                   help="seed of the network's initial weights and shuffling (default 0)")
    p.add_argument("--box-scale", type=float, default=1.0,
                   help="the check's state box and Omega's, relative to B (SequenceSafetyConfig.box_scale; "
                        "default 1.0)")
    p.add_argument("--no-c", action="store_true", help="skip the C export and its timing")
    p.add_argument("--policy", type=Path, default=None,
                   help="evaluate this saved sequence policy (a --keep folder's policy/) instead of collecting "
                        "and training; its horizon must be --horizon")
    p.add_argument("--keep", type=Path, default=None,
                   help="keep the data set and the policy in this new folder (for --policy in a later run)")
    p.add_argument("--cache-dir", type=Path, default=None,
                   help="keep the MPC reference closed loops here between runs (default: a temporary folder)")
    args = p.parse_args(argv)
    if args.quick:
        args.episodes, args.steps, args.hidden, args.epochs, args.eval_episodes, args.eval_steps = 4, 30, 16, 2, 4, 40

    from ampc import jobs
    from ampc.data import Dataset
    from ampc.evaluate import EvaluationConfig
    from ampc.evaluate.sequence_safety import evaluate_sequence_safety
    from ampc.ocp import OCP
    from ampc.plants import load_plant
    from ampc.safety.sequence import (SafeSequencePolicy, SequencePolicyConfig, SequenceSafetyConfig,
                                      teacher_terminal_set, train_sequence_policy)
    from ampc.teacher import MPCConfig, MPCTeacher

    name = "safety_sequence" + ("" if args.horizon == 20 else f"-N{args.horizon}") + (
        f"-random{args.random_states}" if args.random_states else "") + (
        "" if args.hidden == 128 or args.policy else f"-h{args.hidden}") + (
        f"-from-{args.policy.resolve().parent.name}" if args.policy else "") + (
        "" if not args.lqr_steps else f"-lqr{args.lqr_steps}") + ("" if args.box_scale == 1.0 else f"-box{args.box_scale}") + (
        f"-seed{args.train_seed}" if args.train_seed else "")
    run = Run(name + "-quick" if args.quick else name, args.results_dir)
    plant = load_plant("bicycle")
    teacher = MPCTeacher.shared(OCP(plant, horizon=args.horizon), MPCConfig(sequence=True))
    results: dict = {"sizes": vars(args).copy()}
    results["sizes"].pop("results_dir")
    results["sizes"] = {k: str(v) if isinstance(v, Path) else v for k, v in results["sizes"].items()}
    if args.keep is not None and args.keep.exists():
        raise SystemExit(f"{args.keep} exists: choose another folder for --keep")
    with tempfile.TemporaryDirectory(prefix="ampc-safety-seq-") as tmp:
        tmp = Path(tmp)
        if args.policy is not None:
            from ampc.policy import load_policy

            policy = load_policy(args.policy)
            meta = json.loads((args.policy / "policy.json").read_text()) if (args.policy / "policy.json").exists() else {}
            results["data"] = {"rows": meta.get("training", {}).get("rows"), "from": str(args.policy)}
            widths = [policy.spec.nx, *policy.spec.hidden, policy.spec.output_width]
            results["training"] = {"network": "-".join(str(w) for w in widths), "from": str(args.policy),
                                   **{k: v for k, v in meta.get("training", {}).items() if k != "rows"}}
            if policy.spec.sequence_horizon != args.horizon:
                raise SystemExit(f"{args.policy} predicts {policy.spec.sequence_horizon} steps: pass --horizon "
                                 f"{policy.spec.sequence_horizon}")
        else:
            t0 = time.perf_counter()
            ds = Dataset.create(tmp / "data", plant, config={"job": "collect", "plant": "bicycle"},
                                sequence=args.horizon)
            jobs.collect(teacher, ds, episodes=args.episodes, steps=args.steps, region="inside", seed=0)
            if args.random_states:
                x = np.random.default_rng(7).uniform(plant.state_low, plant.state_high,
                                                     (args.random_states, plant.nx))
                jobs.label_into(teacher, ds, x, source="label", seed=7, key_prefix="random")
            results["data"] = {"rows": ds.rows, "seconds": time.perf_counter() - t0}
            t0 = time.perf_counter()
            policy = train_sequence_policy(tmp / "data", tmp / "policy",
                                           SequencePolicyConfig(hidden=(args.hidden, args.hidden),
                                                                epochs=args.epochs, seed=args.train_seed))
            results["training"] = {"seconds": time.perf_counter() - t0,
                                   "network": f"4-{args.hidden}-{args.hidden}-{2 * args.horizon}",
                                   "epochs": args.epochs}
            if args.keep is not None:
                args.keep.mkdir(parents=True)
                shutil.copytree(tmp / "data", args.keep / "data")
                shutil.copytree(tmp / "policy", args.keep / "policy")
        print(f"data {results['data']}, training {results['training']}", flush=True)
        cfg = EvaluationConfig(episodes_inside=args.eval_episodes, episodes_outside=args.outside_episodes,
                               steps=args.eval_steps, workers=1)
        safety = SequenceSafetyConfig(lqr_steps=args.lqr_steps, box_scale=args.box_scale)
        t0 = time.perf_counter()
        regions = ("inside", "outside") if args.outside_episodes else ("inside",)
        results["closed_loop"] = evaluate_sequence_safety(policy, teacher, cfg, safety=safety, regions=regions,
                                                          monitor=True, cache_dir=args.cache_dir or tmp / "cache")
        results["closed_loop"]["seconds"] = time.perf_counter() - t0
        print("closed loop done", flush=True)
        omega = teacher_terminal_set(teacher, safety)
        results["c"] = {"skipped": "--no-c"} if args.no_c else _c_timing(policy, plant, omega, tmp, cfg)
        # the Python check's time per step, batch 1, for comparison
        safe = SafeSequencePolicy(predict=policy.predict_sequence, plant=plant, terminal=omega)
        x0 = np.zeros((1, 4)) + 0.5
        safe.reset()
        times = []
        x = x0
        for _ in range(200):
            t1 = time.perf_counter()
            u = safe.act(x)
            times.append(time.perf_counter() - t1)
            x = plant.step(x, u)
        results["python_step_us_median"] = float(np.median(times) * 1e6)
    results["goal"] = {"fallback_rate_max": 0.05, "step_us_max": 50.0, "violations_first_accepted": 0}
    run.finish(results, show=_show)
    return 0


def _c_timing(policy, plant, omega, tmp: Path, cfg) -> dict:
    from ampc.evaluate import evaluation_states
    from ampc.export.safety_c import export_safety_c
    from ampc.safety.sequence import SafeSequencePolicy, safe_rollout

    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        return {"skipped": "no C compiler"}
    out = tmp / "c"
    export_safety_c(policy, plant, omega, out)
    (out / "bench.c").write_text(BENCH_C)
    x0 = evaluation_states(plant, cfg)["inside"]
    ro = safe_rollout(SafeSequencePolicy(predict=policy.predict_sequence, plant=plant, terminal=omega), x0, cfg.steps)
    states = np.ascontiguousarray(ro.states[:, :-1], dtype=np.float32)
    states.tofile(out / "states.bin")
    flags = ["-O2"]
    build = subprocess.run([cc, *flags, "-o", "bench", "bench.c", "ampc_policy.c", "ampc_model.c", "ampc_safety.c",
                            "-lm"], cwd=out, capture_output=True, text=True)
    if build.returncode:
        return {"skipped": f"build failed: {build.stderr[-500:]}"}
    res = subprocess.run(["./bench", "states.bin", str(states.shape[0]), str(states.shape[1]), "5"], cwd=out,
                         capture_output=True, text=True, timeout=600)
    vals = dict(line.split() for line in res.stdout.strip().splitlines())
    cc_version = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    return {"compiler": cc_version, "flags": " ".join(flags), "calls": int(states.shape[0] * states.shape[1]),
            "network_us": float(vals["network_ns"]) / 1e3, "check_us": float(vals["check_ns"]) / 1e3,
            "step_us": float(vals["step_ns"]) / 1e3, "timing": "best of 5 passes, mean per call"}


def _show(results: dict) -> None:
    for region in ("inside", "outside"):
        if region in results["closed_loop"]:
            _show_region(results, region)
    c = results["c"]
    if "step_us" in c:
        console().print(table(f"C per call ({c['compiler']}, {c['flags']}, {c['calls']} closed-loop states)",
                              ["part", "us per call"],
                              [["network", f"{c['network_us']:.2f}"], ["check + fallback", f"{c['check_us']:.2f}"],
                               ["ampc_safe_step (both)", f"{c['step_us']:.2f}"],
                               ["Python (batch 1)", f"{results['python_step_us_median']:.0f}"]]))
    else:
        console().print(f"C timing skipped: {c['skipped']}")


def _show_region(results: dict, region: str) -> None:
    cl = results["closed_loop"].get(region, {})
    rows = []
    for name, key in (("MPC", "mpc"), ("network (first control)", "policy"), ("safe sequence policy", "safe"),
                      ("network + MPC fallback", "policy_with_mpc_fallback")):
        m = cl.get(key)
        if not m:
            continue
        rows.append([name, m["episodes"], f"{m['success_rate']:.3f}",
                     "-" if m["success_rate_holdable"] is None else f"{m['success_rate_holdable']:.3f}",
                     f"{m['cost']['median']:.1f}", m["violation_episodes"],
                     f"{m.get('accepted_rate', float('nan')):.3f}" if "accepted_rate" in m else "-",
                     f"{m['fallback_rate']:.4f}" if "fallback_rate" in m else "-"])
    con = console()
    con.print(table(f"bicycle, {results['sizes']['eval_steps']} steps from {region} starts "
                    f"({cl.get('holdable_starts')} holdable); network {results['training']['network']} "
                    f"on {results['data']['rows']} labels",
                    ["controller", "episodes", "success", "success (holdable)", "cost median",
                     "episodes leaving 1.05 B", "accepted (steps)", "fallback (steps)"], rows))
    s = cl.get("safe", {})
    con.print(f"safe policy: first candidate accepted in {s.get('first_accepted_episodes')} episodes, "
              f"{s.get('violation_episodes_first_accepted')} of them left 1.05 B; unverified steps "
              f"{s.get('unverified_rate')}; fallback share in first-accepted episodes {s.get('fallback_rate_first_accepted')}; "
              f"success there {s.get('success_rate_first_accepted')} (MPC {s.get('mpc_success_rate_first_accepted')}), "
              f"on their holdable ones {s.get('success_rate_first_accepted_holdable')} "
              f"(MPC {s.get('mpc_success_rate_first_accepted_holdable')})")


if __name__ == "__main__":
    raise SystemExit(main())
