"""Benchmark: the cost of a label's sensitivities ``du0*/dx0`` against the label's solve.

Run from the repository root::

    python -m benchmarks.sensitivity            # 200 closed-loop, 200 inside, 200 outside states
    python -m benchmarks.sensitivity --quick    # 40 of each (seconds)

Single-threaded (``OMP_NUM_THREADS=1`` etc.).  The teacher is ``MPCTeacher(make_bicycle(),
MPCConfig())`` (fatrop with its presolve and refine steps, N = 20).  The states:

* ``closed-loop`` -- the states the teacher visits in closed loop (:func:`ampc.sim.rollout`) from
  ``--episodes`` random inside starts (``default_rng(seed)``), ``--steps`` steps each;
* ``inside`` / ``outside`` -- ``--random`` states drawn uniformly inside / outside the training box
  (``sample_initial_states(plant, n, region, default_rng(seed + 1 / + 2))``).

Each state is solved once (``teacher.solve(x)``, timed: the solve alone), and at its solution
each of these computes the sensitivity, as a label pays for it (from the solution: the full
NLP's point, then the systems), in the six orders of the three taken state by state in turn, so
that other load on the machine, and what one leaves in the CPU's caches for the next, affect them
alike:

* ``old``  -- ``MPCTeacher.sensitivity`` before this benchmark existed (commit 9ce1bed):
  ``teacher._full_vector`` (a CasADi call with DMs) and the previous ``KKTSensitivity``, kept as
  the test reference in ``tests/teacher/sensitivity_reference.py`` (the full KKT system with
  identity rows for the active bounds, ``scipy.sparse`` assembly, SuperLU, CasADi's virtual
  machine);
* ``new``  -- ``MPCTeacher.sensitivity`` now (:class:`ampc.teacher.sensitivity.KKTSensitivity`):
  one instance for all states, so an active set met before reuses its positions in the band;
* ``new, uncached`` -- the same with that cache emptied before each call (every active set new:
  the cost on states whose active sets never repeat).

Reported per set: the median and p95 of each time (ms per label), the speed-up of ``new`` over
``old`` (ratio of the medians, and the median of the per-state ratios), the sensitivity's time
relative to the solve's, how many states ``new`` found in its cache, and the agreement: states
whose flags or active sets differ (must be 0) and the largest relative difference of the
jacobians (``max |J_new - J_old| / max(1e-6, max |J_old|)``).  The machine may be shared: compare
the columns of one run only; the JSON records the load average at the start and the end.
"""

from __future__ import annotations

from benchmarks._common import single_thread

single_thread()  # before NumPy / CasADi are imported

import itertools  # noqa: E402
import time  # noqa: E402
from typing import Any, Callable  # noqa: E402

import numpy as np  # noqa: E402

from ampc.data import sample_initial_states  # noqa: E402
from ampc.plants import make_bicycle  # noqa: E402
from ampc.sim import rollout  # noqa: E402
from ampc.teacher import MPCConfig, MPCTeacher  # noqa: E402
from ampc.teacher.sensitivity import KKTSensitivity, Sensitivity  # noqa: E402
from benchmarks._common import Run, console, load_average, parser, summarise, table  # noqa: E402

METHODS = ("old", "new", "new, uncached")
#: the orders the methods run in, state by state in turn
ORDERS = tuple(itertools.permutations(METHODS))


def _states(teacher: MPCTeacher, args: Any) -> dict[str, np.ndarray]:
    plant = teacher.plant
    starts = sample_initial_states(plant, args.episodes, "inside", np.random.default_rng(args.seed))
    closed = rollout(teacher.label, plant, starts, args.steps).states[:, :-1].reshape(-1, plant.nx)
    return {"closed-loop": closed,
            "inside": sample_initial_states(plant, args.random, "inside", np.random.default_rng(args.seed + 1)),
            "outside": sample_initial_states(plant, args.random, "outside", np.random.default_rng(args.seed + 2))}


def _timed(f: Callable[[], Sensitivity]) -> tuple[Sensitivity, float]:
    t0 = time.perf_counter()
    out = f()
    return out, time.perf_counter() - t0


def measure(teacher: MPCTeacher, states: np.ndarray, old: Any) -> dict[str, Any]:
    """Times of the solve and of each method on ``states``, and the agreement of new and old."""
    par = np.zeros(0)
    new = _kkt(teacher)
    times: dict[str, list[float]] = {m: [] for m in ("solve", *METHODS)}
    hits = differing = degenerate = 0
    worst = 0.0
    for i, x in enumerate(states.tolist()):
        t0 = time.perf_counter()
        sol = teacher.solve(x)
        solve = time.perf_counter() - t0
        if not sol.success:
            continue
        calls = {"old": lambda: old(teacher._full_vector(sol.states, sol.controls, par), x, par),
                 "new": lambda: teacher.sensitivity(x, sol), "new, uncached": lambda: _uncached(teacher, x, sol)}
        out: dict[str, Sensitivity] = {}
        for method in ORDERS[i % len(ORDERS)]:
            if method == "new, uncached":
                saved = dict(new._sets)
                out[method], seconds = _timed(calls[method])
                new._sets.clear()
                new._sets.update(saved)  # the cache as the plain "new" call finds it
            else:
                known = set(new._sets)
                out[method], seconds = _timed(calls[method])
                if method == "new":
                    hits += set(new._sets) == known  # its active set was in the cache
            times[method].append(seconds)
        times["solve"].append(solve)
        a, b = out["new"], out["old"]
        differing += a.degenerate != b.degenerate or a.active_set != b.active_set
        degenerate += b.degenerate
        if not (a.degenerate or b.degenerate):
            scale = max(1e-6, float(np.abs(b.jacobian_state).max()))
            worst = max(worst, float(np.abs(a.jacobian_state - b.jacobian_state).max()) / scale)
    ratios = np.asarray(times["old"]) / np.asarray(times["new"])
    return {"states": len(states), "labels": len(times["solve"]),
            "ms": {m: {k: 1e3 * v for k, v in summarise(t).items() if k != "n"} for m, t in times.items()},
            "speedup_median_ratio": float(np.median(times["old"]) / np.median(times["new"])),
            "speedup_per_state_median": float(np.median(ratios)),
            "speedup_uncached_median_ratio": float(np.median(times["old"]) / np.median(times["new, uncached"])),
            "new_over_solve_median": float(np.median(times["new"]) / np.median(times["solve"])),
            "cache_hits": int(hits), "degenerate": int(degenerate),
            "differing_flags_or_active_sets": int(differing), "max_relative_jacobian_difference": worst}


def _kkt(teacher: MPCTeacher) -> KKTSensitivity:
    """The teacher's :class:`KKTSensitivity` (built by its first ``sensitivity`` call)."""
    kkt = teacher._sensitivity
    assert isinstance(kkt, KKTSensitivity)
    return kkt


def _uncached(teacher: MPCTeacher, x: list[float], sol: Any) -> Sensitivity:
    _kkt(teacher)._sets.clear()
    out: Sensitivity = teacher.sensitivity(x, sol)
    return out


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__, "40 closed-loop (4 x 10), 40 inside and 40 outside states")
    p.add_argument("--episodes", type=int, default=10, help="closed-loop episodes (default 10)")
    p.add_argument("--steps", type=int, default=20, help="steps per episode (default 20)")
    p.add_argument("--random", type=int, default=200, help="random states inside and outside each (default 200)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.quick:
        args.episodes, args.steps, args.random = 4, 10, 40
    run = Run("sensitivity-quick" if args.quick else "sensitivity", args.results_dir)
    from tests.teacher.sensitivity_reference import ReferenceSensitivity

    teacher = MPCTeacher(make_bicycle(), MPCConfig())
    teacher.wait_compiled()  # a cold cache: time the compiled solves
    prob = teacher.problem
    x = [0.0] * prob.nx
    t0 = time.perf_counter()
    teacher.sensitivity(x, teacher.solve(x))  # builds the teacher's KKTSensitivity
    build_new = time.perf_counter() - t0
    t0 = time.perf_counter()
    old = ReferenceSensitivity(prob.full, prob.nx, prob.n_params, prob.u_index[0])
    build_old = time.perf_counter() - t0
    sets = {name: measure(teacher, states, old) for name, states in _states(teacher, args).items()}
    results = {"teacher": "MPCTeacher(make_bicycle(), MPCConfig())", "horizon": teacher.ocp.horizon,
               "new_compiled": _kkt(teacher).compiled, "build_s": {"old": build_old, "new": build_new},
               "sets": sets, "load_average_at_end": load_average()}
    run.finish(results, show=_show)
    return 0


def _show(results: dict[str, Any]) -> None:
    rows = []
    for name, s in results["sets"].items():
        t = s["ms"]
        rows.append([name, s["labels"], f"{t['solve']['median']:.2f} / {t['solve']['p95']:.2f}",
                     f"{t['old']['median']:.2f} / {t['old']['p95']:.2f}",
                     f"{t['new']['median']:.3f} / {t['new']['p95']:.3f}",
                     f"{t['new, uncached']['median']:.3f} / {t['new, uncached']['p95']:.3f}",
                     f"{s['speedup_median_ratio']:.1f}x", f"{s['speedup_uncached_median_ratio']:.1f}x",
                     f"{s['new_over_solve_median']:.2f}", s["cache_hits"], s["degenerate"],
                     s["differing_flags_or_active_sets"], f"{s['max_relative_jacobian_difference']:.1e}"])
    console().print(table(
        f"Sensitivity du0/dx0 per label, bicycle N = {results['horizon']}: ms, median / p95 "
        f"(new compiled: {results['new_compiled']})",
        ["states", "labels", "solve", "old", "new", "new uncached", "old/new", "old/uncached", "new/solve",
         "cache hits", "degenerate", "differ", "max rel diff"], rows))


if __name__ == "__main__":
    raise SystemExit(main())
