"""The peer: do-mpc's approximate-MPC workflow beside ampc's pipeline, same OCP, same sample budget.

Run from the repository root::

    python -m benchmarks.peer            # 5000 labels each, evaluation 50 + 50 episodes (a few minutes)
    python -m benchmarks.peer --quick    # smoke run (about a minute)
    python -m benchmarks.peer --help     # budget, epochs, networks, evaluation size, workers
    python -m benchmarks.peer cstr [--quick] [--policy MODULE:FUNCTION]   # a do-mpc MPC as the teacher

``cstr``: do-mpc's own CSTR MPC (``examples/cstr_do_mpc.py``) and its ``approximateMPC`` (open-loop
``AMPCSampler`` on the teacher's box, ``--labels`` samples), against the MPC through
:func:`ampc.teacher.from_do_mpc`, ampc's policy and trainer on as many uniform labels of that
teacher (``ampc uniform``) and, with ``--policy``, any ampc policy (a function returning a
callable states -> controls), on the same seeded starts (:func:`closed_loop_on_starts`: success =
``|C_b - 0.6| <= 0.01`` at the end and never outside 1.05 x the box; control RMSE over the
policy's visited states).  JSON in ``benchmarks/results/peer-cstr.json``.

Needs do-mpc 5.1.2 with PyTorch (``pip install -e '.[bench]'``).  Everything but the final
evaluation runs in this process on one core (BLAS, OpenMP and torch pinned to one thread).

The pipelines (each with the same budget of ``--labels`` MPC labels, rounded up to whole episodes)
--------------------------------------------------------------------------------------------------
* **ampc BC** -- ampc's own workflow, :func:`ampc.learners.bc.behaviour_cloning`'s three steps timed
  one by one: ``jobs.collect`` of closed-loop MPC rollouts (``--steps`` steps per episode from
  uniform inside states, ``SerialExecutor``: one core), then ``split_by_episode`` (20% of the
  episodes held out) and ``fit`` with the one trainer (``TrainConfig(epochs=--epochs)``: Adam,
  batch 256, cosine learning rate) on ampc's default ``Policy`` (4-512-512-2 ReLU, normalisation
  and saturation inside).  Teacher: ``MPCConfig()`` (fatrop with presolve, IPOPT polish/fallback).
* **ampc uniform** -- the same teacher, trainer and network on *do-mpc's kind of data*: uniform
  random states inside the training box labelled by ``ampc.teacher.batch.label_states`` (one core), 20% held
  out at random.  It separates the effect of the data distribution from that of the tools.
* **do-mpc** -- do-mpc 5.1.2's ``do_mpc.approximateMPC`` as documented: the MPC of
  ``benchmarks/teacher.py`` (:func:`benchmarks.teacher.build_dompc`: the same OCP, orthogonal
  collocation, IPOPT with ampc's tolerance), ``AMPCSampler`` with its default open-loop sampling
  (``n_samples`` uniform states in the box, one cold ``make_step`` each, every sample written to
  its own file, then collected by do-mpc's ``DataHandler``), then for each network of ``--nets``
  an ``ApproxMPC`` trained by do-mpc's ``Trainer`` (Adam, its default batch 1000 -- or
  ``--dompc-batch-size`` -- and learning rate 1e-3, 20% random validation split, ``--epochs``
  epochs):

  - ``default``  -- ApproxMPC's default network: 3 hidden layers of 50, tanh;
  - ``relu-512`` -- 2 hidden layers of 512, ReLU: ampc's network, for a like-for-like comparison.

  What had to be set or worked around, all on do-mpc's public objects:

  - the sampling box and ApproxMPC's scaling box are ampc's training box (``settings.lbx/ubx``):
    the MPC's state bounds are soft, so do-mpc finds none and would refuse to set up;
  - ``mpc.flags["set_rterm"] = False`` after setup: the OCP has no input-change penalty (its rterm
    is zero), and with the flag do-mpc would feed the previous control to the network as a second
    input that the labels do not depend on; without it ApproxMPC takes the state alone, as ampc's
    policy does (not calling ``set_rterm`` would be equivalent but makes do-mpc's setup sleep 2 s);
  - do-mpc 5.1.2's open-loop sampler returns nothing (every sample is lost) when the solver records
    its time: the ``return`` of ``run_mpc_one_step`` sits inside the branch taken when
    ``t_wall_total`` is missing.  The benchmark's MPC records it, so this instance's ``make_step``
    is wrapped to take ``t_wall_total`` out of ``solver_stats`` (keeping it for the table);
  - seeds: ``np.random.seed`` before sampling (the plan draws from NumPy's global generator),
    ``torch.manual_seed`` before each ``ApproxMPC.setup`` and the trainer's split generator seeded;
  - do-mpc writes its samples as pickle files and its ``Trainer`` reads them back with ``pickle``:
    that happens inside do-mpc, on files this process wrote moments before in a private temporary
    folder (ampc itself never unpickles);
  - one untimed throwaway training precedes the timed ones (torch's first-call costs);
  - ApproxMPC's ``setup`` calls ``torch.set_default_device``, a global torch mode that stays on; it
    is left on while do-mpc's networks run and switched off while ampc's do.

Reported per pipeline: MPC build time, sampling wall time, labels per second (requested samples /
sampling wall; the samples whose solve failed are dropped by both), failures, the mean solve time
inside it and so the share of the
sampling time spent outside the solver (ampc: ``Solution.solve_time_s``, its solver calls; do-mpc:
IPOPT's ``t_wall_total``; the JSON also has do-mpc's ``make_step`` wall); per network: training wall time (do-mpc's includes its
``load_data``: reading the pickled samples) and Adam steps.

Closed loop: every policy, and the MPC, through ampc's evaluator
(``ampc.evaluate.evaluate(policy_act, ...)``, SPEC section 5) from the same seeded evaluation states
(``--eval-inside`` inside and ``--eval-outside`` outside the box, ``--eval-steps`` steps; the MPC
reference and the labels of the visited states on ``--workers`` processes; the reference is cached
on disk like every evaluation's).  The do-mpc policies are called through ``ApproxMPC.make_step``
on the whole batch of states (it accepts ``(n, 4)`` and clips to the control bounds).  Reported:
success rate inside / outside (SPEC 5), control RMSE on the policy's own states, median closed-loop
cost ratio to the MPC, diverged episodes, and the batch-1 latency the evaluator measures.

Results: Rich tables on stdout and JSON in ``benchmarks/results/peer.json`` (``peer-quick.json``
with ``--quick``), with machine info, versions and the command line.  The machine may be shared:
the times are comparable within one run only.
"""

from __future__ import annotations

from benchmarks._common import single_thread

single_thread()  # before NumPy / CasADi / torch are imported

import argparse  # noqa: E402
import contextlib  # noqa: E402
import io  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any, Callable  # noqa: E402

import numpy as np  # noqa: E402

from ampc import jobs  # noqa: E402
from ampc.data import Dataset, sample_initial_states  # noqa: E402
from ampc.evaluate import EvaluationConfig, evaluate  # noqa: E402
from ampc.learn import TrainConfig, train  # noqa: E402
from ampc.learners.common import fit, split_by_episode  # noqa: E402
from ampc.parallel import SerialExecutor, make_executor  # noqa: E402
from ampc.plants import Plant, load_plant  # noqa: E402
from ampc.policy import Policy  # noqa: E402
from ampc.teacher import MPCConfig, MPCTeacher  # noqa: E402
from ampc.teacher.batch import label_states  # noqa: E402
from benchmarks._common import Run, console, ms, parser, scratch_cwd, table  # noqa: E402

PLANT = "bicycle"
#: do-mpc networks: name -> (hidden layers, neurons per layer, activation).
NETS: dict[str, tuple[int, int, str]] = {"default": (3, 50, "tanh"), "relu-512": (2, 512, "relu")}


def _quiet():
    """Silence do-mpc's prints (progress bars, the network) and its libraries' warnings."""
    stack = contextlib.ExitStack()
    stack.enter_context(contextlib.redirect_stdout(io.StringIO()))
    stack.enter_context(warnings.catch_warnings())
    warnings.simplefilter("ignore")
    return stack


def _torch_default_device(device: str | None) -> None:
    import torch

    torch.set_default_device(device)


# ---------------------------------------------------------------------------- ampc
def ampc_pipelines(plant: Plant, config: MPCConfig, args: argparse.Namespace, scratch: Path) -> dict:
    """ampc BC (closed-loop rollouts) and ampc uniform (random box states), one core each."""
    out: dict[str, Any] = {}
    # torch's first-call costs (kernels, allocator) are paid by an untimed throwaway training
    warm = np.zeros((16, plant.nx))
    train(Policy.from_plant(plant, seed=args.seed), warm, np.zeros((16, plant.nu)),
          TrainConfig(epochs=1, validation_fraction=0.0), progress=False)
    t0 = time.perf_counter()
    MPCTeacher.shared(plant, config)
    build = time.perf_counter() - t0
    serial = SerialExecutor()

    # ampc BC: collect, split by episode, fit (behaviour_cloning's steps)
    ds = Dataset.create(scratch / "ampc-rollouts", plant, config={"job": "peer-benchmark"})
    t0 = time.perf_counter()
    jobs.collect(MPCTeacher.shared(plant, config), ds, episodes=args.episodes, steps=args.steps, region="inside", seed=args.seed,
                 executor=serial, chunk_episodes=max(1, args.episodes // 4))
    sampling = time.perf_counter() - t0
    tab = ds.table()
    split = split_by_episode(tab, plant.state_names, plant.control_names, 0.2)
    policy = Policy.from_plant(plant, seed=args.seed)
    tcfg = TrainConfig(epochs=args.epochs, seed=args.seed)
    t0 = time.perf_counter()
    result = fit(policy, split, tcfg, log_path=None, progress=False)
    trained = time.perf_counter() - t0
    solve = tab.column("solve_time_s").to_numpy()
    ok = np.array([s == "ok" for s in tab.column("solver_status").to_pylist()])
    out["ampc BC"] = {
        "policy": policy,
        "sampling": {"how": f"jobs.collect: {args.episodes} closed-loop episodes x {args.steps} steps",
                     "requested": args.budget, "labels": int(tab.num_rows), "failures": int((~ok).sum()),
                     "build_s": build, "sampling_s": sampling, "labels_per_s": tab.num_rows / sampling,
                     "mean_solve_s": float(solve.mean())},
        "training": {"network": "4-512-512-2 relu", "epochs": args.epochs, "batch_size": tcfg.batch_size,
                     "train_samples": split.sizes["train"], "train_s": trained,
                     "adam_steps": args.epochs * -(-split.sizes["train"] // tcfg.batch_size),
                     "train_loss": result.train_loss, "val_loss": result.val_loss},
    }

    # ampc uniform: the same teacher and trainer on uniform box states (do-mpc's sampling plan)
    states = sample_initial_states(plant, args.budget, "inside", np.random.default_rng(args.seed))
    t0 = time.perf_counter()
    labels = label_states(MPCTeacher.shared(plant, config), states, executor=serial, chunk_size=500)
    sampling = time.perf_counter() - t0
    policy = Policy.from_plant(plant, seed=args.seed)
    t0 = time.perf_counter()
    result = train(policy, states[labels.success], labels.controls[labels.success], tcfg, progress=False)
    trained = time.perf_counter() - t0
    n_train = int(round(labels.success.sum() * (1 - tcfg.validation_fraction)))
    out["ampc uniform"] = {
        "policy": policy,
        "sampling": {"how": f"label_states: {args.budget} uniform inside states", "requested": args.budget,
                     "labels": len(labels), "failures": int((~labels.success).sum()), "build_s": 0.0,
                     "sampling_s": sampling, "labels_per_s": len(labels) / sampling,
                     "mean_solve_s": float(labels.solve_time_s.mean())},
        "training": {"network": "4-512-512-2 relu", "epochs": args.epochs, "batch_size": tcfg.batch_size,
                     "train_samples": n_train, "train_s": trained,
                     "adam_steps": args.epochs * -(-n_train // tcfg.batch_size),
                     "train_loss": result.train_loss, "val_loss": result.val_loss},
    }
    return out


# ---------------------------------------------------------------------------- do-mpc
class _TimedSteps:
    """Wraps one do-mpc MPC's ``make_step``: records each solve; hides ``t_wall_total`` (see docstring)."""

    def __init__(self, mpc: Any) -> None:
        self.mpc, self._make_step = mpc, mpc.make_step
        self.wall: list[float] = []
        self.ipopt: list[float] = []
        self.success: list[bool] = []
        mpc.make_step = self

    def __call__(self, x0: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        u = self._make_step(x0)
        self.wall.append(time.perf_counter() - t0)
        stats = self.mpc.solver_stats
        self.ipopt.append(float(stats.pop("t_wall_total", np.nan)))
        self.success.append(bool(stats["success"]))
        return u


def dompc_pipeline(plant: Plant, config: MPCConfig, args: argparse.Namespace, scratch: Path) -> dict:
    """do-mpc's sampler, then its trainer for each network of ``--nets``."""
    from ampc.teacher import MPCTeacher
    from benchmarks.teacher import build_dompc

    with _quiet():
        import do_mpc

    lo, hi = plant.state_low.reshape(-1, 1), plant.state_high.reshape(-1, 1)
    t0 = time.perf_counter()
    with _quiet():
        mpc = build_dompc(plant, MPCTeacher(plant, config))
    build = time.perf_counter() - t0
    mpc.flags["set_rterm"] = False  # rterm is zero: the network takes the state alone (see docstring)
    timed = _TimedSteps(mpc)
    mpc.x0 = np.zeros(plant.nx)
    mpc.set_initial_guess()

    data_dir, name = scratch / "dompc-sampling", "bicycle"
    sampling = _dompc_sample(mpc, args.budget, args.seed, lo, hi, data_dir, name)
    n = len(timed.wall)
    out: dict[str, Any] = {"version": do_mpc.__version__, "sampling": {
        "how": f"AMPCSampler open loop: {args.budget} uniform inside states, one cold make_step each",
        "requested": args.budget, "labels": n, "failures": int(n - sum(timed.success)), "build_s": build,
        "sampling_s": sampling, "labels_per_s": args.budget / sampling,
        "mean_solve_s": float(np.nanmean(timed.ipopt)) if n else float("nan"),
        "mean_make_step_s": float(np.mean(timed.wall)) if n else float("nan"),
    }, "nets": {}}

    for net in args.nets:
        layers, neurons, act = NETS[net]
        approx, trainer, trained = _dompc_train(mpc, net, lo, hi, epochs=args.epochs, batch_size=args.dompc_batch_size,
                                                seed=args.seed, data_dir=data_dir, name=name,
                                                results_dir=scratch / f"dompc-training-{net}")
        ts = trainer.settings
        n_ok = int(sum(timed.success))
        n_train = int(round(n_ok * (1 - ts.val)))
        out["nets"][net] = {
            "approx": approx,
            "training": {"network": f"4-{'-'.join([str(neurons)] * layers)}-2 {act}", "epochs": args.epochs,
                         "batch_size": ts.batch_size, "train_samples": n_train, "train_s": trained,
                         "adam_steps": args.epochs * -(-n_train // ts.batch_size),
                         "train_loss": trainer.history["train_loss"][-1],
                         "val_loss": trainer.history.get("val_loss", [None])[-1]},
        }
    return out


def _dompc_sample(mpc: Any, budget: int, seed: int, lo: np.ndarray, hi: np.ndarray, data_dir: Path, name: str) -> float:
    """do-mpc's ``AMPCSampler`` open loop: ``budget`` uniform states in ``[lo, hi]``; its wall seconds."""
    with _quiet():
        from do_mpc.approximateMPC import AMPCSampler

    np.random.seed(seed)  # do-mpc's sampling plan draws from NumPy's global generator
    sampler = AMPCSampler(mpc)
    sampler.settings.n_samples = budget
    sampler.settings.dataset_name = name
    sampler.settings.data_dir = str(data_dir)
    sampler.settings.lbx, sampler.settings.ubx = lo, hi
    t0 = time.perf_counter()
    with _quiet():
        sampler.setup()
        sampler.default_sampling()
    return time.perf_counter() - t0


def _dompc_train(mpc: Any, net: str, lo: np.ndarray, hi: np.ndarray, *, epochs: int, batch_size: int | None,
                 seed: int, data_dir: Path, name: str, results_dir: Path) -> tuple[Any, Any, float]:
    """An ``ApproxMPC`` of network ``net`` trained by do-mpc's ``Trainer`` on the sampler's data set
    ``name``; returns it, the trainer and the training's wall seconds."""
    import torch

    with _quiet():
        from do_mpc.approximateMPC import ApproxMPC, Trainer

    layers, neurons, act = NETS[net]
    torch.manual_seed(seed)
    approx = ApproxMPC(mpc)
    s = approx.settings
    s.n_hidden_layers, s.n_neurons, s.act_fn, s.device = layers, neurons, act, "cpu"
    s.lbx, s.ubx = torch.tensor(lo), torch.tensor(hi)
    trainer = Trainer(approx)
    ts = trainer.settings
    ts.dataset_name, ts.data_dir, ts.n_epochs = name, str(data_dir), epochs
    if batch_size is not None:
        ts.batch_size = batch_size
    ts.results_dir = str(results_dir)
    with _quiet():
        approx.setup()
        trainer.setup()
    trainer.generator.manual_seed(seed)
    t0 = time.perf_counter()
    with _quiet():
        trainer.default_training()
    return approx, trainer, time.perf_counter() - t0


def dompc_act(approx: Any, nu: int) -> Callable[[np.ndarray], np.ndarray]:
    """ampc's batch controller interface over ``ApproxMPC.make_step`` (which clips to the bounds)."""

    def act(states: np.ndarray) -> np.ndarray:
        return approx.make_step(np.asarray(states, dtype=float)).reshape(-1, nu)

    return act


# ---------------------------------------------------------------------------- evaluation
def closed_loop(policy_act: Any, plant: Plant, config: MPCConfig, ev_cfg: EvaluationConfig, executor: Any) -> dict:
    """The evaluator's metrics that the table shows (and the full metrics for the JSON)."""
    m = evaluate(policy_act, MPCTeacher.shared(plant, config), ev_cfg, executor=executor)
    pol, mpc = m["policy"], m["mpc"]
    get = lambda region, *keys: _dig(pol.get(region, {}), keys)  # noqa: E731
    return {
        "success_inside": get("inside", "success_rate"), "success_outside": get("outside", "success_rate"),
        "mpc_success_inside": _dig(mpc.get("inside", {}), ("success_rate",)),
        "mpc_success_outside": _dig(mpc.get("outside", {}), ("success_rate",)),
        "rmse_inside": get("inside", "rmse_policy_states"), "rmse_outside": get("outside", "rmse_policy_states"),
        "cost_ratio_inside": get("inside", "cost_ratio", "median"),
        "cost_ratio_outside": get("outside", "cost_ratio", "median"),
        "diverged_inside": get("inside", "diverged_rate"), "diverged_outside": get("outside", "diverged_rate"),
        "latency_s": _dig(m, ("time_per_step_s", "policy", "median")),
        "mpc_latency_s": _dig(m, ("time_per_step_s", "mpc", "median")),
        "metrics": m.metrics,
    }


def _dig(d: Any, keys: tuple) -> Any:
    for k in keys:
        d = d.get(k) if isinstance(d, dict) else None
    return d


# ---------------------------------------------------------------------------- output
def _f(v: Any, spec: str = ".3g") -> str:
    return "-" if v is None else format(v, spec)


def print_tables(results: dict) -> None:
    con = console()
    rows = []
    for name, s in results["sampling"].items():
        outside = 1 - s["labels"] * s["mean_solve_s"] / s["sampling_s"] if s["sampling_s"] else None
        rows.append([name, s["requested"], s["labels"] - s["failures"], s["failures"], f"{s['build_s']:.2f}",
                     f"{s['sampling_s']:.1f}", f"{s['labels_per_s']:.0f}", ms(s["mean_solve_s"], 2),
                     _f(outside, ".0%"), s["how"]])
    con.print(table(f"Sampling: MPC labels for the same budget, one core (bicycle, N={results['horizon']})",
                    ["pipeline", "requested", "usable", "failed", "build s", "sampling s", "labels/s",
                     "solver ms", "outside solver", "how"], rows))
    rows = [[name, t["network"], t["epochs"], t["batch_size"], t["train_samples"], t["adam_steps"],
             f"{t['train_s']:.1f}"] for name, t in results["training"].items()]
    con.print(table("Training, one core", ["policy", "network", "epochs", "batch", "train samples",
                                           "Adam steps", "train s"], rows))
    ev = results["evaluation"]
    rows = []
    for name, r in results["closed_loop"].items():
        rows.append([name, _f(r["success_inside"]), _f(r["success_outside"]), _f(r["rmse_inside"], ".4g"),
                     _f(r["rmse_outside"], ".4g"), _f(r["cost_ratio_inside"], ".4g"),
                     _f(r["cost_ratio_outside"], ".4g"), _f(r["diverged_inside"]), _f(r["diverged_outside"]),
                     _f(None if r["latency_s"] is None else 1e6 * r["latency_s"], ".0f")])
    con.print(table(f"Closed loop through ampc's evaluator: {ev['episodes_inside']} inside + "
                    f"{ev['episodes_outside']} outside episodes of {ev['steps']} steps (seed {ev['seed']})",
                    ["policy", "success in", "success out", "RMSE in", "RMSE out", "cost ratio in",
                     "cost ratio out", "diverged in", "diverged out", "batch-1 us"], rows))
    con.print("usable = labels whose solve succeeded (both pipelines train on those only); solver ms = the solver's "
              "own time per label (ampc Solution.solve_time_s, do-mpc IPOPT t_wall_total); outside solver = share "
              "of the sampling wall time not spent in it (guesses, simulation, sampler, files). RMSE on the "
              "policy's own states; cost ratio = policy / MPC closed-loop cost (median). Shared, noisy machine: "
              f"load average {results['machine']['load_average_at_start']} at the start, "
              f"{results['machine']['load_average']} at the end.")


# ---------------------------------------------------------------------------- main
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = parser(__doc__, "smoke run: 400 labels, 4 + 4 evaluation episodes of 60 steps; writes peer-quick.json")
    p.add_argument("--labels", type=int, default=5000,
                   help="MPC labels per pipeline, rounded up to whole --steps episodes (default 5000)")
    p.add_argument("--steps", type=int, default=250, help="steps per ampc rollout episode (default 250)")
    p.add_argument("--epochs", type=int, default=5, help="training epochs of every network (default 5)")
    p.add_argument("--nets", nargs="*", choices=list(NETS), default=list(NETS), help="do-mpc networks (default both)")
    p.add_argument("--dompc-batch-size", type=int, default=None,
                   help="batch size of do-mpc's Trainer (default: do-mpc's own, 1000; ampc's is 256)")
    p.add_argument("--eval-inside", type=int, default=50, help="evaluation episodes inside the box (default 50)")
    p.add_argument("--eval-outside", type=int, default=50, help="evaluation episodes outside it (default 50)")
    p.add_argument("--eval-steps", type=int, default=250, help="steps per evaluation episode (default 250)")
    p.add_argument("--workers", type=int, default=2, help="processes for the evaluation's MPC solves (default 2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the training data and networks (default 0)")
    args = p.parse_args(argv)
    if args.quick:
        args.labels, args.steps, args.eval_inside, args.eval_outside, args.eval_steps = 400, 100, 4, 4, 60
    if min(args.labels, args.steps, args.epochs, args.eval_steps, args.workers, args.dompc_batch_size or 1) < 1:
        p.error("--labels, --steps, --epochs, --eval-steps, --workers and --dompc-batch-size must be at least 1")
    if args.eval_inside < 0 or args.eval_outside < 0 or args.eval_inside + args.eval_outside == 0:
        p.error("--eval-inside and --eval-outside must be non-negative and not both 0")
    args.episodes = -(-args.labels // args.steps)
    args.budget = args.episodes * args.steps
    return args


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    import importlib.util

    if importlib.util.find_spec("do_mpc") is None:
        print("error: do-mpc is not installed: pip install -e '.[bench]' (do-mpc==5.1.2)", file=sys.stderr)
        sys.exit(2)
    run = Run("peer-quick" if args.quick else "peer", args.results_dir)
    plant = load_plant(PLANT)
    config = MPCConfig()
    ev_cfg = EvaluationConfig(episodes_inside=args.eval_inside, episodes_outside=args.eval_outside,
                              steps=args.eval_steps, seed=0, timing_samples=100)
    with scratch_cwd() as scratch:
        print(f"[ampc] collect {args.budget} labels ({args.episodes} episodes), train; label {args.budget} "
              "uniform states, train", flush=True)
        ampc = ampc_pipelines(plant, config, args, scratch)
        print(f"[do-mpc] AMPCSampler {args.budget} samples, train {', '.join(args.nets) or 'no network'}",
              flush=True)
        dompc = dompc_pipeline(plant, config, args, scratch)
        policies: dict[str, tuple[Any, str | None]] = {"MPC (ampc teacher)": ("mpc", None)}
        policies.update({name: (r["policy"].act, None) for name, r in ampc.items()})
        policies.update({f"do-mpc {net}": (dompc_act(r["approx"], plant.nu), "cpu")
                         for net, r in dompc["nets"].items()})
        closed: dict[str, dict] = {}
        with make_executor(args.workers) as executor:
            for name, (act, device) in policies.items():
                print(f"[evaluate] {name}", flush=True)
                _torch_default_device(device)  # do-mpc's global torch mode only while its networks run
                closed[name] = closed_loop(act, plant, config, ev_cfg, executor)
        _torch_default_device(None)

    import torch

    results: dict[str, Any] = {
        "plant": PLANT, "horizon": MPCTeacher.shared(plant, config).ocp.horizon, "budget": args.budget, "args": vars(args),
        "dompc_version": dompc["version"], "torch_threads": torch.get_num_threads(),
        "sampling": {**{n: r["sampling"] for n, r in ampc.items()}, "do-mpc": dompc["sampling"]},
        "training": {**{n: r["training"] for n, r in ampc.items()},
                     **{f"do-mpc {n}": r["training"] for n, r in dompc["nets"].items()}},
        "evaluation": {"episodes_inside": ev_cfg.episodes_inside, "episodes_outside": ev_cfg.episodes_outside,
                       "steps": ev_cfg.steps, "seed": ev_cfg.seed, "workers": args.workers},
        "closed_loop": closed,
    }
    run.finish(results, print_tables)
    return results


# ---------------------------------------------------------------------------- CSTR: a do-mpc MPC as the teacher
#: The CSTR's target set: C_b within 0.01 mol/l of the MPC's set-point 0.6 (the other states free).
CSTR_TARGET: dict[str, tuple[float, float]] = {"C_b": (0.6, 0.01)}


def closed_loop_on_starts(policy_act: Callable[[np.ndarray], np.ndarray] | None, teacher: Any, starts: np.ndarray, *,
                          steps: int, target: dict[str, tuple[float, float]],
                          exit_scale: float = 1.05) -> dict:
    """Closed-loop success and control RMSE of a policy (or, with ``policy_act=None``, the teacher's MPC).

    Simulates ``steps`` steps of ``teacher.plant`` (for an input-rate MPC its states carry
    ``u_prev``) from each of ``starts`` under ``policy_act(states) -> controls`` (clipped to the
    control bounds), and labels every visited state with the teacher.

    :param policy_act: any callable from ``(n, nx)`` states to ``(n, nu)`` controls, e.g. an ampc
        ``Policy.act``; ``None``: the teacher's own labels (its RMSE is 0).
    :param teacher: an ampc teacher (e.g. ``examples.cstr_do_mpc.make_teacher()``).
    :param starts: ``(n, nx)`` initial states.
    :param steps: control steps per episode.
    :param target: state name -> (centre, half-width) that the final state must be within; states
        not named are free.
    :param exit_scale: an episode fails once it leaves this multiple of the training box.
    :returns: success rate, RMSE of the controls over the policy's visited states (raw per
        control and over each control's range), failed labels, and the trajectories.
    """
    plant = teacher.plant
    n = len(starts)
    states = np.empty((n, steps + 1, plant.nx))
    states[:, 0] = starts
    u_pol = np.empty((n, steps, plant.nu))
    u_mpc = np.empty((n, steps, plant.nu))
    ok = np.empty((n, steps), bool)
    for k in range(steps):
        x = states[:, k]
        labels = teacher.label(x)
        u_mpc[:, k], ok[:, k] = labels.controls, labels.success
        u = labels.controls if policy_act is None else np.asarray(policy_act(x), dtype=float).reshape(n, plant.nu)
        u_pol[:, k] = np.clip(np.nan_to_num(u, nan=0.0), plant.u_low, plant.u_high)
        states[:, k + 1] = plant.step(x, u_pol[:, k])
    names = list(plant.state_names)
    final = states[:, -1]
    with np.errstate(invalid="ignore"):
        in_target = np.ones(n, bool)
        for name, (centre, half) in target.items():
            in_target &= np.abs(final[:, names.index(name)] - centre) <= half
        stays = plant.in_box(states, exit_scale).all(axis=1)
    success = np.all(np.isfinite(states), axis=(1, 2)) & in_target & stays
    du = (u_mpc - u_pol)[ok]
    span = plant.u_high - plant.u_low
    return {"episodes": n, "steps": steps, "success_rate": float(success.mean()), "success": success.tolist(),
            "rmse_policy_states": np.sqrt(np.mean(du ** 2, axis=0)).tolist() if len(du) else None,
            "rmse_policy_states_over_range": float(np.sqrt(np.mean((du / span) ** 2))) if len(du) else None,
            "failed_labels": int((~ok).sum()), "states": states, "controls": u_pol}


def dompc_approx_mpc(mpc: Any, teacher: Any, *, budget: int, epochs: int, seed: int, scratch: Path,
                     net: str = "default", batch_size: int | None = None) -> dict:
    """do-mpc's own approximate MPC of ``mpc``: ``AMPCSampler`` open loop (``budget`` uniform
    ``(x0, u_prev)`` in the teacher's box, one fresh ``make_step`` each), ``ApproxMPC`` + ``Trainer``.

    :returns: ``act`` (batch states incl. u_prev -> controls, through ``ApproxMPC.make_step``),
        and the sampling and training records.
    """
    import torch

    plant, nx = teacher.plant, teacher.plant.base_nx
    lo, hi = plant.state_low[:nx].reshape(-1, 1), plant.state_high[:nx].reshape(-1, 1)
    timed = _TimedSteps(mpc)
    data_dir = scratch / "dompc-cstr-sampling"
    sampling = _dompc_sample(mpc, budget, seed, lo, hi, data_dir, "cstr")
    layers, neurons, act_fn = NETS[net]
    approx, trainer, trained = _dompc_train(mpc, net, lo, hi, epochs=epochs, batch_size=batch_size, seed=seed,
                                            data_dir=data_dir, name="cstr", results_dir=scratch / "dompc-cstr-training")
    ts = trainer.settings
    _torch_default_device(None)

    def act(states: np.ndarray) -> np.ndarray:
        _torch_default_device("cpu")
        try:
            with torch.no_grad():
                return np.array([np.asarray(approx.make_step(x[:nx].reshape(-1, 1), u_prev=x[nx:].reshape(-1, 1)))
                                 .ravel() for x in np.asarray(states, dtype=float)])
        finally:
            _torch_default_device(None)

    n = len(timed.wall)
    return {"act": act, "sampling": {
        "how": f"AMPCSampler open loop: {budget} uniform (x0, u_prev), one fresh make_step each",
        "requested": budget, "labels": n, "failures": int(n - sum(timed.success)), "sampling_s": sampling,
        "mean_make_step_s": float(np.mean(timed.wall)) if n else float("nan")},
        "training": {"network": f"{plant.nx}-{'-'.join([str(neurons)] * layers)}-{plant.nu} {act_fn}",
                     "epochs": epochs, "batch_size": ts.batch_size, "train_s": trained,
                     "train_loss": trainer.history["train_loss"][-1]}}


def ampc_uniform(teacher: Any, *, budget: int, epochs: int, seed: int) -> dict:
    """ampc's default ``Policy`` and trainer on ``budget`` uniform states of the teacher's box (with
    u_prev), labelled by the teacher: do-mpc's kind of data, ampc's tools (DAgger comes with
    ``ampc dagger --teacher``).  Failed labels are dropped."""
    plant = teacher.plant
    states = np.random.default_rng(seed).uniform(plant.state_low, plant.state_high, (budget, plant.nx))
    t0 = time.perf_counter()
    labels = teacher.label(states)
    sampling = time.perf_counter() - t0
    policy = Policy.from_plant(plant, seed=seed)
    config = TrainConfig(epochs=epochs, seed=seed)
    t0 = time.perf_counter()
    result = train(policy, states[labels.success], labels.controls[labels.success], config, progress=False)
    return {"policy": policy, "sampling": {"labels": budget, "failures": int((~labels.success).sum()),
                                           "sampling_s": sampling, "mean_label_s": float(labels.solve_time_s.mean())},
            "training": {"network": f"{plant.nx}-512-512-{plant.nu} relu", "epochs": epochs,
                         "batch_size": config.batch_size, "train_s": time.perf_counter() - t0,
                         "train_loss": result.train_loss, "val_loss": result.val_loss}}


def cstr_main(argv: list[str] | None = None) -> dict:
    """do-mpc's approximate MPC of the CSTR (``examples/cstr_do_mpc.py``) against its MPC, and any
    ampc policy given by ``--policy MODULE:FUNCTION`` (returning a callable states -> controls),
    on the same seeded starts: ``python -m benchmarks.peer cstr [--quick]``."""
    from ampc.imports import import_object
    from examples.cstr_do_mpc import make_mpc, make_teacher

    p = parser(cstr_main.__doc__, "smoke run: 60 labels, 2 epochs, 2 starts of 10 steps; writes peer-cstr-quick.json")
    p.add_argument("--labels", type=int, default=2000, help="MPC labels of each approximation (default 2000)")
    p.add_argument("--epochs", type=int, default=200, help="training epochs of do-mpc's network (default 200)")
    p.add_argument("--net", choices=list(NETS), default="default", help="do-mpc network (default: its default)")
    p.add_argument("--starts", type=int, default=20, help="closed-loop episodes (default 20)")
    p.add_argument("--steps", type=int, default=60, help="steps per episode (default 60: 0.3 h)")
    p.add_argument("--seed", type=int, default=0, help="seed of the samples, the network and the starts")
    p.add_argument("--ampc-epochs", type=int, default=50,
                   help="epochs of ampc uniform: ampc's Policy and trainer on uniform labels of the teacher (default 50)")
    p.add_argument("--policy", default=None, help="MODULE:FUNCTION returning an ampc policy's act (optional)")
    args = p.parse_args(argv)
    if args.quick:
        args.labels, args.epochs, args.ampc_epochs, args.starts, args.steps = 60, 2, 2, 2, 10
    run = Run("peer-cstr-quick" if args.quick else "peer-cstr", args.results_dir)
    teacher = make_teacher()
    box = teacher.plant.state_box
    starts = np.random.default_rng(args.seed).uniform(box[:, 0], box[:, 1], (args.starts, teacher.plant.nx))
    policies: dict[str, Any] = {"MPC (do-mpc, through from_do_mpc)": None}
    with scratch_cwd() as scratch:
        print(f"[do-mpc] AMPCSampler {args.labels} samples, train {args.net} for {args.epochs} epochs", flush=True)
        dompc = dompc_approx_mpc(make_mpc(), teacher, budget=args.labels, epochs=args.epochs, seed=args.seed,
                                 scratch=scratch, net=args.net)
        policies[f"do-mpc ApproxMPC {args.net}"] = dompc["act"]
        print(f"[ampc uniform] label {args.labels} uniform states with the teacher, train {args.ampc_epochs} epochs",
              flush=True)
        uniform = ampc_uniform(teacher, budget=args.labels, epochs=args.ampc_epochs, seed=args.seed)
        policies["ampc uniform (same budget)"] = uniform.pop("policy").act
        if args.policy:
            policies[f"ampc {args.policy}"] = import_object(args.policy, what="policy")()
        closed = {}
        for name, act in policies.items():
            print(f"[closed loop] {name}", flush=True)
            r = closed_loop_on_starts(act, teacher, starts, steps=args.steps, target=CSTR_TARGET)
            r.pop("states"), r.pop("controls")
            closed[name] = r
    results = {"teacher": teacher.describe(), "budget": args.labels, "args": vars(args), "target": CSTR_TARGET,
               "do-mpc": {k: v for k, v in dompc.items() if k != "act"}, "ampc uniform": uniform,
               "closed_loop": closed}

    def show(res: dict) -> None:
        rows = [[name, _f(r["success_rate"]), _f(r["rmse_policy_states_over_range"], ".4g"),
                 " / ".join(_f(v, ".4g") for v in r["rmse_policy_states"] or []), r["failed_labels"]]
                for name, r in res["closed_loop"].items()]
        title = f"CSTR closed loop: {args.starts} starts x {args.steps} steps, target |C_b - 0.6| <= 0.01"
        console().print(table(title, ["policy", "success", "RMSE / range", "RMSE F / Q_dot", "failed labels"], rows))

    run.finish(results, show)
    return results


if __name__ == "__main__":
    if sys.argv[1:2] == ["cstr"]:
        cstr_main(sys.argv[2:])
    else:
        main()
