"""Benchmark of ampc's MPC teacher on the bicycle, and of do-mpc on the same OCP.

Run from the repository root::

    python -m benchmarks.teacher            # full run (a few minutes)
    python -m benchmarks.teacher --quick    # smoke run (seconds)

Everything runs single-threaded (``OMP_NUM_THREADS=1`` etc. are set before NumPy/CasADi load).

What is measured
----------------
**Trajectories.**  ``--episodes`` initial states are drawn uniformly inside the training box
(``sample_initial_states(plant, n, "inside", default_rng(seed))``) and the reference teacher
(IPOPT) is run in closed loop for ``--steps`` steps with :func:`ampc.sim.rollout`.  The visited
states (``episodes x steps`` of them) are the benchmark set: every solver below solves exactly
these states, in closed-loop order (episode by episode, step by step), so that timings and
first controls can be compared state by state.  The configurations take turns episode by episode
(see :func:`measure`), so that other load on the machine affects them alike; the ratios are
therefore more trustworthy than the absolute times on a shared machine.

**1. Per-solve time of ampc's teacher**, for each solver configuration (``--solvers``):

* ``ipopt``             -- ``MPCConfig(solver="ipopt")``, the reference;
* ``fatrop``            -- ``MPCConfig(solver="fatrop")``, the default: the reduced OCPs (no bounds,
  then no state bounds), then the full OCP, then the IPOPT polish or fallback (see
  :mod:`ampc.teacher.mpc`), with the problem's functions compiled to C and cached on disk
  (``jit=None``: when a C compiler is found);
* ``fatrop-vm``         -- the default with ``jit=False`` (CasADi's virtual machine, same labels);
* ``fatrop-nopresolve`` -- the default with ``presolve=False`` (fatrop on the full OCP, then refine,
  polish or fallback);
* ``fatrop-norefine``   -- the default with ``refine=False``: fatrop on the full OCP to
  ``fatrop_tol``, then polish or fallback -- the teacher before the refine step (step 3 of
  :mod:`ampc.teacher.mpc`) existed, so that one run compares before and after on the same states;
* ``sqpmethod``         -- ``MPCConfig(solver="sqpmethod")`` (SQP with qrqp; IPOPT fallback).

For each state, ``teacher.solve(x)`` is called once (ampc never warm-starts: every solve starts
from the deterministic LQR guess).  Reported: ``Solution.solve_time_s`` (the nlpsol call(s),
fallback included) as median / p95 / max; the wall time of the whole ``solve()`` call (guess,
solve, unpacking: the per-step cost a controller pays); failures (``success`` False, after the
fallback); fallbacks (labels produced by another solver than the configured one: IPOPT's
polish or fallback); the steps that produced the labels (``Solution.stage``: unbounded /
presolve / full / refine / polish / fallback), with the median and p95 of the ``solve()`` wall
time of each; mean iterations; the build time of the teacher
(``MPCTeacher(...)``: the C compiler's few seconds the first time a problem is compiled, then a
load from the cache -- the benchmark reports whichever happened); and the agreement of the
first control with the IPOPT configuration at the same state (max |du|, number of states with
|du| > 1e-6, and the worst few states with ampc's OCP cost of both predicted control sequences,
which tells a different local minimum from a discretisation difference).  One untimed warm-up
solve precedes each measurement.

**1b. Random states** (``--random N``, default 500 each): the same measurement of the
``--random-solvers`` configurations on ``N`` states drawn uniformly inside the box and ``N``
outside it (``sample_initial_states(plant, N, region, default_rng(seed + 10))`` for ``inside``,
``seed + 11`` for ``outside``), each state solved by every configuration in turn (the order
rotated state by state).  Random states are harder than closed-loop ones: about a quarter of the
inside ones and most outside ones have active state bounds, so the full OCP decides their label.
The tables add ``vs before``: each configuration's p95 and mean ``solve()`` wall time over those
of ``fatrop-norefine``.

**2. Labels per second** of the default teacher (``--label-solver``) on ``--label-states``
random inside states (seed + 1), split into chunks of ``--chunk`` states and labelled through
``ampc.parallel.make_executor(workers)`` for each ``--workers`` count.  The task function is
module level and calls ``MPCTeacher.shared(plant, config).label(chunk)``.  The time is end to end:
pool start-up and each worker's teacher build included.  Larger worker counts run first so that
no worker inherits a teacher built by the main process.  Also reported: the *steady* rate, labels
over the busiest worker's time inside ``label`` (pool start-up and teacher builds excluded: the
rate of a long labelling job), and the summed teacher build time.  ``--label-regions outside``
labels random outside states as well.

**3. do-mpc 5.1.2 on the same OCP** (optional dependency: ``pip install do-mpc==5.1.2``).  The
bicycle's continuous dynamics (ampc's own symbolic ``plant.xdot``), do-mpc's default
discretisation (orthogonal collocation, Radau, degree 2, one finite element per interval),
``n_horizon = N``, ``t_step = dt``, the same Q, R and terminal P (``ampc.teacher.lqr``), hard
control bounds, and soft state bounds.  do-mpc's soft constraints (``set_nl_cons(...,
soft_constraint=True, penalty_term_cons=rho1)``) add one slack vector per interval with a
*linear* penalty only, evaluated at the interval's start node x_k (k = 0..N-1; the default
``nl_cons_check_colloc_points=False``).  The closest equivalent of ampc's penalty
``rho2*s^2 + rho1*s`` on x_1..x_N is therefore:

* linear part: do-mpc's soft constraints ``x - high <= eps``, ``low - x <= eps`` with penalty
  ``rho1``, on x_0..x_{N-1} (x_0 is fixed, so its slack is a constant; x_N has no linear term);
* quadratic part: ``rho2 * |max(0, x - high, low - x)|^2`` added to the stage cost (on x_k,
  k = 0..N-1) and to the terminal cost (x_N), which at the optimum equals ``rho2 * |s|^2``.

IPOPT runs with ampc's tolerance and iteration limit (``ipopt.tol``, ``ipopt.max_iter``), printing
suppressed (``settings.supress_ipopt_output()``), rterm zero (no Delta-u penalty, as ampc).
Variants (``--dompc``):

* ``warm``        -- do-mpc as shipped: each ``make_step`` starts from the previous solution
  (do-mpc's warm start); at each episode start the guess is reset (x0 everywhere, u = 0);
* ``cold``        -- the guess is reset to do-mpc's ``set_initial_guess()`` (x0 everywhere,
  u = 0, slacks 0) before *every* step, so each step is independent of the last;
* ``warm-expand`` -- as ``warm`` with ``nlpsol_opts["expand"] = True`` (ampc expands, do-mpc
  does not by default; with an SX model do-mpc's NLP is already SX, so this should change
  little -- it checks that no speed is left on the table by do-mpc's defaults);
* ``warm-rk4``    -- as ``warm`` with a *discrete* do-mpc model whose map is ampc's RK4
  ``plant.discrete``: not do-mpc's default discretisation, but the same NLP as ampc's up to the
  soft-constraint mapping above, so its first controls should match ampc-IPOPT closely (a check
  that Q, R, P, bounds and slacks were carried over correctly).

Reported per variant: wall time of ``make_step`` (the per-step cost a do-mpc user pays),
IPOPT's own ``t_wall_total``, failures, mean iterations, max |du| to ampc-IPOPT at the same state
(nonzero by design: collocation is not ampc's RK4 map), and the ratio of the medians
do-mpc / ampc-fatrop (``make_step`` vs ``solve()`` wall, and ``t_wall_total`` vs
``solve_time_s``) measured in the same run.

Results: a Rich table on stdout and JSON in ``benchmarks/results/teacher.json``
(``teacher-quick.json`` with ``--quick``), with machine info and the command line.
"""

from __future__ import annotations

from benchmarks._common import single_thread

single_thread()  # before NumPy / CasADi are imported

import argparse  # noqa: E402
import gc  # noqa: E402
import os  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from collections import Counter  # noqa: E402
from dataclasses import asdict, dataclass  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from ampc.data.sampling import sample_initial_states  # noqa: E402
from ampc.parallel import make_executor  # noqa: E402
from ampc.plants import Plant, load_plant  # noqa: E402
from ampc.sim import rollout  # noqa: E402
from ampc.teacher import MPCConfig, MPCTeacher, lqr  # noqa: E402
from benchmarks._common import (  # noqa: E402
    RESULTS_DIR, command_line, load_average, machine_info, summarise, write_json,
)

PLANT = "bicycle"

#: The ampc solver configurations benchmarked, by name.
CONFIGS: dict[str, MPCConfig] = {
    "ipopt": MPCConfig(solver="ipopt"),
    "fatrop": MPCConfig(solver="fatrop"),
    "fatrop-vm": MPCConfig(solver="fatrop", jit=False),
    "fatrop-nopresolve": MPCConfig(solver="fatrop", presolve=False),
    "fatrop-norefine": MPCConfig(solver="fatrop", refine=False),
    "sqpmethod": MPCConfig(solver="sqpmethod"),
}
REFERENCE = "ipopt"
BASELINE = "fatrop"  # denominator of the do-mpc ratios
BEFORE = "fatrop-norefine"  # the teacher before the refine step: denominator of "vs before"
RANDOM_SOLVERS = ("ipopt", "fatrop", "fatrop-norefine")
STAGES = ("unbounded", "presolve", "full", "refine", "polish", "fallback")
DOMPC_VARIANTS = ("warm", "cold", "warm-expand", "warm-rk4")
AGREE_TOL = 1e-6  # SPEC section 2: solvers must agree with IPOPT to 1e-6 on the first control
WORST = 5  # worst-disagreement states kept in the JSON


@dataclass
class Step:
    """The record of one solve."""

    solve_time_s: float  # the solver's own time (ampc: Solution.solve_time_s; do-mpc: t_wall_total)
    step_wall_s: float  # wall time of the call a controller makes (teacher.solve / mpc.make_step)
    success: bool
    iterations: int
    control: np.ndarray  # first control
    cost: float  # ampc's OCP cost of the solver's predicted control sequence from this state
    solver: str  # solver that produced the control
    status: str
    stage: str = "-"  # ampc: the step that produced the label (Solution.stage)


@dataclass
class Run:
    """The per-state records of one solver configuration over the benchmark states."""

    name: str
    build_time_s: float
    steps: list[Step]

    def column(self, field: str, dtype: Any = None) -> np.ndarray:
        return np.array([getattr(s, field) for s in self.steps], dtype=dtype)


# ---------------------------------------------------------------------------- trajectories
def reference_states(teacher: MPCTeacher, episodes: int, steps: int, seed: int) -> np.ndarray:
    """States visited by the reference teacher in closed loop: ``(episodes, steps, nx)``."""
    x0 = sample_initial_states(teacher.plant, episodes, "inside", np.random.default_rng(seed))
    return rollout(teacher.label, teacher.plant, x0, steps).states[:, :-1]


def ocp_cost_function(teacher: MPCTeacher) -> Any:
    """``cost(x0, U)``: ampc's OCP objective of the control sequence ``U`` (nu, N) from ``x0``.

    States follow the RK4 map and each slack is at its optimal value max(0, x - high, low - x).
    For ampc's solutions this is ``Solution.cost`` up to IPOPT's ``bound_relax_factor`` (its
    slacks sit at about -1e-8, which lowers ``Solution.cost`` by ~1e-8 * rho1 * N * nx = 8e-5);
    for do-mpc it scores the predicted control sequence on ampc's OCP, which tells which local
    minimum is cheaper.
    """
    import casadi as ca

    plant, cfg = teacher.plant, teacher.config
    x0 = ca.SX.sym("x0", plant.nx)
    us = ca.SX.sym("U", plant.nu, cfg.horizon)
    lo, hi = ca.DM(plant.state_low), ca.DM(plant.state_high)
    x, cost = x0, 0
    for k in range(cfg.horizon):
        u = us[:, k]
        cost += ca.bilin(ca.DM(teacher.q), x) + ca.bilin(ca.DM(teacher.r), u)
        x = plant.discrete(x, u)
        slack = ca.fmax(0, ca.fmax(x - hi, lo - x))
        cost += cfg.slack_quadratic * ca.sumsqr(slack) + cfg.slack_linear * ca.sum1(slack)
    cost += ca.bilin(ca.DM(teacher.P), x)
    return ca.Function("ocp_cost", [x0, us], [cost])


# ---------------------------------------------------------------------------- 1. ampc
class AmpcBench:
    """ampc's teacher under one configuration: ``step(x)`` times one ``teacher.solve(x)``."""

    def __init__(self, name: str, plant: Plant, config: MPCConfig) -> None:
        self.name = name
        start = time.perf_counter()
        self.teacher = MPCTeacher(plant, config)
        self.teacher.wait_compiled()  # a cold cache: the build includes the compile, the solves are compiled
        self.build_time_s = time.perf_counter() - start
        self.cost = ocp_cost_function(self.teacher)

    def start_episode(self, x0: np.ndarray) -> None:
        """ampc never warm-starts: nothing carries over between solves."""

    def step(self, x: np.ndarray) -> Step:
        t0 = time.perf_counter()
        sol = self.teacher.solve(x)
        wall = time.perf_counter() - t0
        # The cost is re-evaluated with ocp_cost_function (not Solution.cost) so that every
        # configuration, do-mpc included, is scored by the same function.
        return Step(sol.solve_time_s, wall, sol.success, sol.iterations, sol.control,
                    float(self.cost(x, sol.controls.T)), sol.solver, sol.status, sol.stage)


# ---------------------------------------------------------------------------- 3. do-mpc
def build_dompc(plant: Plant, teacher: MPCTeacher, *, expand: bool = False, rk4: bool = False) -> Any:
    """do-mpc's MPC for the OCP of ``teacher`` (see the module docstring for the mapping).

    :param expand: evaluate the NLP with SX (``nlpsol_opts["expand"] = True``).
    :param rk4: a discrete-time do-mpc model whose map is ampc's RK4 ``plant.discrete`` instead of
        the continuous model with collocation (a check that the OCPs are the same).
    """
    import casadi as ca
    import do_mpc

    cfg = teacher.config
    model = do_mpc.model.Model("discrete" if rk4 else "continuous", "SX")
    x = ca.vertcat(*[model.set_variable("_x", n) for n in plant.state_names])
    u = ca.vertcat(*[model.set_variable("_u", n) for n in plant.control_names])
    rhs = plant.discrete(x, u) if rk4 else plant.xdot(x, u)
    for i, n in enumerate(plant.state_names):
        model.set_rhs(n, rhs[i])
    model.setup()
    x, u = model.x.cat, model.u.cat  # after setup(), expressions must use the model's own symbols

    mpc = do_mpc.controller.MPC(model)
    s = mpc.settings
    s.n_horizon = teacher.ocp.horizon
    s.t_step = plant.dt
    # do-mpc defaults kept: state_discretization='collocation', collocation_type='radau',
    # collocation_deg=2, collocation_ni=1, nl_cons_check_colloc_points=False, store_full_solution=False.
    s.supress_ipopt_output()
    # record_time: keep CasADi's t_wall_total in the stats although print_time is off.
    s.nlpsol_opts.update({"ipopt.tol": cfg.tol, "ipopt.max_iter": cfg.max_iter, "record_time": True})
    if expand:
        s.nlpsol_opts["expand"] = True

    lo, hi = ca.DM(plant.state_low), ca.DM(plant.state_high)
    violation = ca.fmax(0, ca.fmax(x - hi, lo - x))
    quad = teacher.ocp.slack_quadratic * ca.sumsqr(violation)
    mpc.set_objective(
        lterm=ca.bilin(ca.DM(teacher.q), x) + ca.bilin(ca.DM(teacher.r), u) + quad,
        mterm=ca.bilin(ca.DM(teacher.P), x) + quad,
    )
    mpc.set_rterm(**{n: 0.0 for n in plant.control_names})
    for i, n in enumerate(plant.control_names):
        mpc.bounds["lower", "_u", n] = plant.u_low[i]
        mpc.bounds["upper", "_u", n] = plant.u_high[i]
    mpc.set_nl_cons("x_above_box", x - hi, ub=0.0, soft_constraint=True, penalty_term_cons=teacher.ocp.slack_linear)
    mpc.set_nl_cons("x_below_box", lo - x, ub=0.0, soft_constraint=True, penalty_term_cons=teacher.ocp.slack_linear)
    mpc.setup()
    return mpc


class DompcBench:
    """do-mpc on the same OCP: ``step(x)`` times one ``mpc.make_step(x)``.

    :param variant: ``warm``, ``cold``, ``warm-expand`` or ``warm-rk4`` (module docstring).
    """

    def __init__(self, name: str, plant: Plant, teacher: MPCTeacher, variant: str) -> None:
        self.name, self.plant = name, plant
        self.cold = variant == "cold"
        start = time.perf_counter()
        with warnings.catch_warnings():
            # do-mpc's setup() calls np.any on casadi values: casadi 3.8 prints a notice about it.
            warnings.filterwarnings("ignore", message=r"\s*casadi: a numpy function", category=FutureWarning)
            self.mpc = build_dompc(plant, teacher, expand=variant.endswith("expand"),
                                   rk4=variant.endswith("rk4"))
        self.build_time_s = time.perf_counter() - start
        self.cost = ocp_cost_function(teacher)

    def _reset_guess(self, x0: np.ndarray) -> None:
        """do-mpc's own cold initial guess: x0 at every node, u = 0, everything else 0."""
        import casadi as ca

        mpc = self.mpc
        mpc.opt_x_num.master = ca.DM.zeros(mpc.opt_x_num.shape[0])
        mpc.x0 = x0
        mpc.u0 = np.zeros(mpc.model.n_u)
        mpc.set_initial_guess()

    def start_episode(self, x0: np.ndarray) -> None:
        """A new episode: clear do-mpc's history and start from its cold guess."""
        self.mpc.reset_history()
        self._reset_guess(x0)

    def step(self, x: np.ndarray) -> Step:
        mpc = self.mpc
        if self.cold:
            self._reset_guess(x)
        t0 = time.perf_counter()
        u = mpc.make_step(x)
        wall = time.perf_counter() - t0
        stats = mpc.solver_stats
        n = mpc.settings.n_horizon
        useq = np.hstack([np.asarray(mpc.opt_x_num["_u", k, 0]).reshape(-1, 1) for k in range(n)])
        success = bool(stats["success"])
        return Step(float(stats["t_wall_total"]), wall, success, int(stats["iter_count"]),
                    np.asarray(u, dtype=float).ravel(), float(self.cost(x, useq)), "do-mpc/ipopt",
                    "ok" if success else str(stats["return_status"]))


def measure(benches: list[Any], states: np.ndarray) -> dict[str, Run]:
    """Solve every state of ``states`` (episodes, steps, nx) with every bench.

    The benches take turns episode by episode (in an order rotated every episode), so that a
    change of load on the machine during the run affects all of them alike; within an episode each
    bench solves the states in closed-loop order (what do-mpc's warm start relies on).  One
    untimed warm-up step per bench precedes the measurement.
    """
    for b in benches:
        b.start_episode(states[0, 0])
        b.step(states[0, 0])
    records: dict[str, list[Step]] = {b.name: [None] * states.shape[0] * states.shape[1] for b in benches}
    for e, episode in enumerate(states):
        k = e % len(benches)
        for b in benches[k:] + benches[:k]:
            b.start_episode(episode[0])
            for t, x in enumerate(episode):
                records[b.name][e * states.shape[1] + t] = b.step(x)
    return {b.name: Run(b.name, b.build_time_s, records[b.name]) for b in benches}


# ---------------------------------------------------------------------------- 2. labels/s
def _label_chunk(task: tuple[str, MPCConfig, np.ndarray]) -> dict[str, float]:
    """Worker task: label one chunk with this process's cached teacher; return its counts, its
    process id, and the wall times of getting the teacher (a build on a worker's first task) and
    of labelling."""
    plant_name, config, chunk = task
    start = time.perf_counter()
    teacher = MPCTeacher.shared(load_plant(plant_name), config)
    teacher.wait_compiled()  # a cold cache: the worker's build includes the compile
    built = time.perf_counter()
    labels = teacher.label(chunk)
    return {
        "pid": os.getpid(), "teacher_s": built - start, "label_s": time.perf_counter() - built,
        "states": len(labels),
        "failures": int((~labels.success).sum()),
        "fallbacks": int((labels.solver != config.solver).sum()),
        "iterations": int(labels.iterations.clip(min=0).sum()),
        "solve_time_s": float(labels.solve_time_s.sum()),
    }


def labels_per_second(config: MPCConfig, n_states: int, chunk: int, workers: int, seed: int,
                      region: str = "inside") -> dict:
    """Label ``n_states`` random ``region`` states through ``make_executor(workers)``, end to end;
    also the steady rate (labels over the busiest worker's time inside ``label``)."""
    plant = load_plant(PLANT)
    states = sample_initial_states(plant, n_states, region, np.random.default_rng(seed))
    tasks = [(PLANT, config, states[i : i + chunk]) for i in range(0, n_states, chunk)]
    start = time.perf_counter()
    executor = make_executor(workers)
    try:
        results = [r for _, r in executor.run(_label_chunk, tasks)]
    finally:
        executor.close()
    elapsed = time.perf_counter() - start
    counts = ("states", "failures", "fallbacks", "iterations", "solve_time_s", "teacher_s")
    total = {k: sum(r[k] for r in results) for k in counts} if results else {}
    busy: dict[int, float] = {}
    for r in results:
        busy[r["pid"]] = busy.get(r["pid"], 0.0) + r["label_s"]
    done = total.get("states", 0)
    return {
        "workers": workers, "region": region, "states": done, "chunks": len(tasks), "chunk": chunk,
        "elapsed_s": elapsed, "labels_per_s": done / elapsed,
        "steady_labels_per_s": done / max(busy.values()) if busy else float("nan"),
        "teacher_build_s": total.get("teacher_s", 0.0),
        "failures": total.get("failures", 0), "fallbacks": total.get("fallbacks", 0),
        "mean_iterations": total.get("iterations", 0) / max(done, 1),
        "summed_solve_time_s": total.get("solve_time_s", 0.0),
    }


# ---------------------------------------------------------------------------- summaries
def summarise_run(run: Run, ref: Run | None, solver_name: str | None, steps: int) -> dict:
    """JSON summary of one run; ``ref`` is the IPOPT run for the control agreement.

    ``steps`` (per episode) locates the worst states as (episode, step)."""
    success, iterations = run.column("success", bool), run.column("iterations")
    solver, status = run.column("solver", object), run.column("status", object)
    out: dict[str, Any] = {
        "build_time_s": run.build_time_s,
        "solve_time_s": summarise(run.column("solve_time_s")),
        "step_wall_s": summarise(run.column("step_wall_s")),
        "failures": int((~success).sum()),
        "mean_iterations": float(iterations[iterations >= 0].mean()),
        "statuses": dict(Counter(status.tolist())),
        "stages": dict(Counter(run.column("stage", object).tolist())),
        "by_stage": stage_summary(run),
    }
    if solver_name is not None:
        out["fallbacks"] = int((solver != solver_name).sum())
        out["produced_by"] = dict(Counter(solver.tolist()))
    if ref is not None and ref is not run:
        u, u_ref = run.column("control", float), ref.column("control", float)
        cost, cost_ref = run.column("cost", float), ref.column("cost", float)
        both = success & ref.column("success", bool)
        du = np.where(both, np.max(np.abs(u - u_ref), axis=1), np.nan)
        worst = np.argsort(-np.nan_to_num(du, nan=-1.0))[:WORST]
        far = both & (du > 1e-2)  # a different local minimum, not a discretisation difference
        out["vs_ipopt"] = {
            "compared": int(both.sum()),
            "max_abs_du": float(np.nanmax(du)) if both.any() else float("nan"),
            "median_abs_du": float(np.nanmedian(du)) if both.any() else float("nan"),
            f"n_above_{AGREE_TOL:g}": int((du > AGREE_TOL).sum()),
            "n_above_1e-2": int(far.sum()),
            "n_above_1e-2_cheaper_than_ipopt": int((far & (cost < cost_ref - 1e-9 * np.abs(cost_ref))).sum()),
            "worst": [
                {"episode": int(i) // steps, "step": int(i) % steps, "abs_du": float(du[i]),
                 "u": u[i].tolist(), "u_ipopt": u_ref[i].tolist(), "ocp_cost": float(cost[i]),
                 "ocp_cost_ipopt": float(cost_ref[i]), "solver": str(solver[i])}
                for i in worst if np.isfinite(du[i]) and du[i] > AGREE_TOL
            ],
        }
    return out


def stage_summary(run: Run) -> dict[str, dict]:
    """Per step of ``Solution.stage``: how many labels, and their ``solve()`` wall time."""
    stage, wall = run.column("stage", object), run.column("step_wall_s", float)
    return {name: summarise(wall[stage == name]) for name in STAGES if (stage == name).any()}


def _ms(v: float) -> str:
    return f"{1e3 * v:.2f}" if np.isfinite(v) else "-"


def _solve_table(console: Any, title: str, runs: dict[str, dict], base: dict | None, before: dict | None) -> None:
    """One table of per-solve times (rows: configurations), and one of their stage mixes."""
    from rich.table import Table

    table = Table(title=title, title_justify="left")
    cols = ["config", "build s", "solve med ms", "p95", "max", "step med ms", "step p95", "step mean",
            "fail", "fallb.", "presolved", "mean it", "max|du| vs ipopt", f">{AGREE_TOL:g}", "step / fatrop"]
    if before is not None:
        cols += ["p95 vs before", "mean vs before"]
    for col in cols:
        table.add_column(col, justify="left" if col == "config" else "right", no_wrap=col == "config")
    for name, r in runs.items():
        vs = r.get("vs_ipopt")
        ratio = r["step_wall_s"]["median"] / base["step_wall_s"]["median"] if base else float("nan")
        row = [
            name, f"{r['build_time_s']:.2f}",
            _ms(r["solve_time_s"]["median"]), _ms(r["solve_time_s"]["p95"]), _ms(r["solve_time_s"]["max"]),
            _ms(r["step_wall_s"]["median"]), _ms(r["step_wall_s"]["p95"]), _ms(r["step_wall_s"]["mean"]),
            str(r["failures"]), str(r.get("fallbacks", "-")),
            str(sum(v for k, v in r.get("stages", {}).items() if k in ("unbounded", "presolve")) if r.get("stages") else "-"),
            f"{r['mean_iterations']:.1f}",
            f"{vs['max_abs_du']:.1e}" if vs else "(ref)", str(vs[f"n_above_{AGREE_TOL:g}"]) if vs else "-",
            f"{ratio:.2f}",
        ]
        if before is not None:
            row += [f"{r['step_wall_s'][k] / before['step_wall_s'][k]:.2f}" for k in ("p95", "mean")]
        table.add_row(*row)
    console.print(table)
    mix = Table(title=f"{title}: labels by step (Solution.stage): count, step med / p95 ms", title_justify="left")
    mix.add_column("config", no_wrap=True)
    for stage in STAGES:
        mix.add_column(stage, justify="right")
    for name, r in runs.items():
        by = r.get("by_stage") or {}
        if not by:
            continue
        mix.add_row(name, *(f"{by[st]['n']}: {_ms(by[st]['median'])} / {_ms(by[st]['p95'])}" if st in by else "-"
                            for st in STAGES))
    if mix.row_count:
        console.print(mix)


def print_tables(results: dict, n_states: int) -> None:
    """Print the Rich tables of the per-solve and labels/s results."""
    from rich.console import Console
    from rich.table import Table

    console = Console(width=max(Console().width, 170))
    runs = {**results["ampc"], **results.get("dompc", {})}
    _solve_table(console, f"MPC per-solve time on {n_states} closed-loop states (bicycle, N={results['horizon']}, "
                 "1 thread)", runs, results["ampc"].get(BASELINE), results["ampc"].get(BEFORE))
    for region, block in results.get("random", {}).items():
        _solve_table(console, f"MPC per-solve time on {block['states']['n']} random {region} states (1 thread)",
                     block["ampc"], block["ampc"].get(BASELINE), block["ampc"].get(BEFORE))
    console.print("solve = the solver's own time (ampc Solution.solve_time_s, do-mpc IPOPT t_wall_total); "
                  "step = wall time of teacher.solve(x) / mpc.make_step(x); presolved = labels from the "
                  "reduced OCPs of step 1 of ampc.teacher.mpc (no bounds / no state bounds); before = "
                  f"{BEFORE} (the teacher without the refine step).")

    if results.get("labels"):
        lt = Table(title=f"Labels per second ({results['labels_config']}, end to end)", title_justify="left")
        for col in ("region", "workers", "states", "elapsed s", "labels/s", "steady labels/s", "builds s",
                    "failures", "fallbacks", "mean it", "vs 1 worker", "mean solve ms"):
            lt.add_column(col, justify="right")
        for row in results["labels"]:
            lt.add_row(row.get("region", "inside"), str(row["workers"]), str(row["states"]), f"{row['elapsed_s']:.2f}",
                       f"{row['labels_per_s']:.1f}", f"{row['steady_labels_per_s']:.1f}",
                       f"{row['teacher_build_s']:.2f}", str(row["failures"]), str(row["fallbacks"]),
                       f"{row['mean_iterations']:.1f}",
                       f"{row.get('speedup_vs_1', float('nan')):.2f}",
                       _ms(row["summed_solve_time_s"] / max(row["states"], 1)))
        console.print(lt)
        console.print("mean solve = summed Solution.solve_time_s / labels, inside the workers: if it grows "
                      "with the worker count, the cores are shared with other work.  steady = labels over the "
                      "busiest worker's time in label() (pool start-up and teacher builds excluded); builds = "
                      "summed time of the workers' MPCTeacher.shared() calls.")
    for name, ratio in results.get("dompc_ratios", {}).items():
        console.print(f"{name} / ampc-fatrop (medians): make_step/solve() wall {ratio['step_wall']:.2f}x, "
                      f"IPOPT t_wall_total/solve_time_s {ratio['solve_time']:.2f}x")


# ---------------------------------------------------------------------------- main
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=20, help="closed-loop episodes (default 20)")
    p.add_argument("--steps", type=int, default=50, help="steps per episode (default 50)")
    p.add_argument("--seed", type=int, default=0, help="seed of the initial states (default 0)")
    p.add_argument("--solvers", nargs="+", choices=list(CONFIGS), default=list(CONFIGS),
                   help="ampc configurations to time (ipopt is always run: it is the reference)")
    p.add_argument("--dompc", nargs="*", choices=DOMPC_VARIANTS, default=list(DOMPC_VARIANTS),
                   help="do-mpc variants (none: skip do-mpc)")
    p.add_argument("--label-states", type=int, default=2000, help="states labelled for labels/s (default 2000)")
    p.add_argument("--chunk", type=int, default=100, help="states per labelling task (default 100)")
    p.add_argument("--workers", type=int, nargs="*", default=[1, 2], help="worker counts for labels/s (default 1 2)")
    p.add_argument("--label-solver", choices=list(CONFIGS), default="fatrop",
                   help="configuration labelled for labels/s (default fatrop)")
    p.add_argument("--label-regions", nargs="+", choices=("inside", "outside"), default=["inside"],
                   help="regions of the random states labelled for labels/s (default inside)")
    p.add_argument("--random", type=int, default=500,
                   help="random inside and outside states timed per configuration (default 500 each; 0: none)")
    p.add_argument("--random-solvers", nargs="+", choices=list(CONFIGS), default=list(RANDOM_SOLVERS),
                   help=f"configurations timed on the random states (default {' '.join(RANDOM_SOLVERS)})")
    p.add_argument("--quick", action="store_true",
                   help="smoke run: 2 episodes x 10 steps, 200 label states; writes teacher-quick.json")
    p.add_argument("--output", type=Path, default=None, help="JSON path (default benchmarks/results/teacher.json)")
    args = p.parse_args(argv)
    if args.quick:
        args.episodes, args.steps, args.label_states, args.chunk = 2, 10, 200, 50
        args.random = min(args.random, 40)
    if REFERENCE not in args.solvers:
        args.solvers.insert(0, REFERENCE)
    if REFERENCE not in args.random_solvers:
        args.random_solvers.insert(0, REFERENCE)
    return args


def run_benchmark(args: argparse.Namespace, plant: Plant) -> dict:
    """Parts 1-3 of the module docstring; returns the results (without machine info)."""
    ref_teacher = MPCTeacher(plant, CONFIGS[REFERENCE])
    states = reference_states(ref_teacher, args.episodes, args.steps, args.seed)
    n_states = states.shape[0] * states.shape[1]
    benches: list[Any] = []
    for name in args.solvers:
        print(f"[build] ampc {name}", flush=True)
        benches.append(AmpcBench(name, plant, CONFIGS[name]))
    dompc_names = []
    if args.dompc:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "opcua feature is not available"
            import do_mpc
        for variant in args.dompc:
            print(f"[build] do-mpc {variant}", flush=True)
            benches.append(DompcBench(f"do-mpc {variant}", plant, ref_teacher, variant))
            dompc_names.append(f"do-mpc {variant}")
    print(f"[measure] {len(benches)} configurations x {n_states} states, interleaved by episode",
          flush=True)
    runs = measure(benches, states)
    ref = runs[REFERENCE]
    results: dict[str, Any] = {
        "plant": PLANT, "horizon": ref_teacher.ocp.horizon,
        "states": {"episodes": args.episodes, "steps": args.steps, "seed": args.seed,
                   "region": "inside", "generated_by": f"ampc {REFERENCE} closed loop"},
        "configs": {name: asdict(CONFIGS[name]) for name in args.solvers},
        "ampc": {name: summarise_run(runs[name], ref, CONFIGS[name].solver, args.steps)
                 for name in args.solvers},
    }
    if dompc_names:
        results["dompc_version"] = do_mpc.__version__
        results["dompc"] = {n: summarise_run(runs[n], ref, None, args.steps) for n in dompc_names}
        base = results["ampc"].get(BASELINE)
        results["dompc_ratios"] = {
            n: {
                "step_wall": d["step_wall_s"]["median"] / base["step_wall_s"]["median"],
                "solve_time": d["solve_time_s"]["median"] / base["solve_time_s"]["median"],
                "step_wall_p95": d["step_wall_s"]["p95"] / base["step_wall_s"]["p95"],
            }
            for n, d in results["dompc"].items()
        } if base else {}
        results["dompc_settings"] = {
            "n_horizon": ref_teacher.ocp.horizon, "t_step": plant.dt,
            "state_discretization": "collocation", "collocation_type": "radau",
            "collocation_deg": 2, "collocation_ni": 1, "nl_cons_check_colloc_points": False,
            "soft_constraints": "set_nl_cons(x-high<=0 and low-x<=0, soft_constraint=True, "
                                "penalty_term_cons=slack_linear) on x_0..x_{N-1}; "
                                "slack_quadratic*|max(0,x-high,low-x)|^2 in lterm and mterm",
            "ipopt": {"tol": ref_teacher.config.tol, "max_iter": ref_teacher.config.max_iter,
                      "print_level": 0, "linear_solver": "mumps (casadi default)"},
            "rterm": 0.0,
            "warm_start": "do-mpc default (previous solution as the primal guess); "
                          "reset to x0 / u=0 at each episode start",
        }
    if args.random > 0:
        results["random"] = random_states_benchmark(args, plant, benches)
    benches.clear()  # free the solvers before forking workers
    gc.collect()

    results["labels_config"] = args.label_solver
    results["labels"] = []
    for r, region in enumerate(args.label_regions):
        for workers in sorted(set(args.workers), reverse=True):
            print(f"[labels] {workers} worker(s): {args.label_states} {region} states ...", flush=True)
            results["labels"].append(
                labels_per_second(CONFIGS[args.label_solver], args.label_states, args.chunk, workers,
                                  args.seed + 1 + 2 * r, region))
    results["labels"].sort(key=lambda row: (row["region"], row["workers"]))
    for row in results["labels"]:
        one = next((o for o in results["labels"] if o["workers"] == 1 and o["region"] == row["region"]), None)
        if one:
            row["speedup_vs_1"] = row["labels_per_s"] / one["labels_per_s"]
    return results


def random_states_benchmark(args: argparse.Namespace, plant: Plant, benches: list[Any]) -> dict:
    """Part 1b: the ``--random-solvers`` configurations on random inside and outside states."""
    by_name = {b.name: b for b in benches}
    chosen = [by_name.get(name) or AmpcBench(name, plant, CONFIGS[name]) for name in args.random_solvers]
    out = {}
    for offset, region in ((10, "inside"), (11, "outside")):
        states = sample_initial_states(plant, args.random, region, np.random.default_rng(args.seed + offset))
        print(f"[measure] {len(chosen)} configurations x {args.random} random {region} states", flush=True)
        runs = measure(chosen, states[:, None, :])  # one-step "episodes": the order rotates per state
        ref = runs[REFERENCE]
        out[region] = {
            "states": {"n": args.random, "region": region, "seed": args.seed + offset},
            "ampc": {name: summarise_run(runs[name], ref, CONFIGS[name].solver, 1) for name in args.random_solvers},
        }
    return out


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    output = args.output or RESULTS_DIR / ("teacher-quick.json" if args.quick else "teacher.json")
    plant = load_plant(PLANT)
    load_at_start = load_average()
    started = time.perf_counter()
    cwd = os.getcwd()
    # Run in a scratch folder so that nothing a solver might write lands in the tree (ampc's own
    # compiled functions live in the cache directory of ampc.teacher.jit).
    with tempfile.TemporaryDirectory(prefix="ampc-bench-") as scratch:
        os.chdir(scratch)
        try:
            results = run_benchmark(args, plant)
            gc.collect()
        finally:
            os.chdir(cwd)

    results["total_runtime_s"] = time.perf_counter() - started
    results["machine"] = machine_info()
    results["machine"]["load_average_at_start"] = load_at_start
    results["command"] = command_line()
    print_tables(results, args.episodes * args.steps)
    path = write_json(output.stem, results, output.parent)
    print(f"wrote {path}")
    return results


if __name__ == "__main__":
    main()
