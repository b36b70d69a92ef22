"""The ``ampc`` command line: thin wrappers that parse options and call the library."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from ampc.errors import AmpcError

app = typer.Typer(
    add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
    help="ampc: turn a slow MPC into a fast neural-network policy by imitation learning.",
)
console = Console()
err_console = Console(stderr=True)

# ---------------------------------------------------------------------- shared options
PLANT = typer.Option("bicycle", "--plant", help="Built-in plant name (see `ampc plants`) or an import path module:factory.")
SOLVER = typer.Option("fatrop", "--solver", help="NLP solver of the MPC: fatrop (fast, default), ipopt (reference) or sqpmethod.")
HORIZON = typer.Option(20, "--horizon", min=1, help="MPC prediction horizon N (control intervals).")
MAX_ITER = typer.Option(200, "--max-iter", min=1, help="Iteration limit of one MPC solve.")
GUESSES = typer.Option("lqr", "--guesses", help="Comma-separated deterministic initial guesses (lqr, zero); the cheapest solution is kept.")
JIT = typer.Option(None, "--jit/--no-jit", help="Compile the MPC's functions with the C compiler, cached on disk (default: when a compiler is found).")
FALLBACK = typer.Option("ipopt", "--fallback", help="Solver that retries a failed solve from the same guess, or 'none'.")
WORKERS = typer.Option(None, "--workers", min=1, help="Processes that solve MPCs in parallel (default: every core).")
BACKEND = typer.Option("local", "--backend", help="Where workers run: local (process pool) or ray (a Ray cluster).")
ADDRESS = typer.Option(None, "--address", help="Ray cluster address HOST:PORT (with --backend ray).")
ALLOW_FAILURES = typer.Option(False, "--allow-failures", help="Exit 0 even if some MPC solves failed (they are still recorded, marked).")
QUIET = typer.Option(False, "--quiet", help="No progress bars.")


def _mpc_config(solver: str, horizon: int, max_iter: int, guesses: str, jit: Optional[bool], fallback: str):
    from ampc.teacher import MPCConfig

    return MPCConfig(
        solver=solver, horizon=horizon, max_iter=max_iter, jit=jit,
        guesses=tuple(g.strip() for g in guesses.split(",") if g.strip()),
        fallback=None if fallback.lower() == "none" else fallback,
    )


def _failures_exit(failed: int, total: int, statuses: dict, allow: bool, where: str) -> None:
    if failed and not allow:
        detail = ", ".join(f"{k} x{v}" for k, v in sorted(statuses.items()))
        raise AmpcError(f"{failed} of {total} MPC solves failed ({detail}); they are recorded in {where} "
                        "with their solver_status; pass --allow-failures to accept them")


# ---------------------------------------------------------------------- commands
@app.command()
def plants() -> None:
    """List the built-in plants: their states with units and training box, controls and dt."""
    from ampc.plants import BUILTIN

    for name, factory in BUILTIN.items():
        plant = factory()
        table = Table(title=f"{name}: {plant.description} (dt = {plant.dt} s)", title_justify="left")
        for col in ("kind", "name", "unit", "low", "high"):
            table.add_column(col)
        for s in plant.describe()["states"]:
            table.add_row("state", s["name"], s["unit"], f"{s['low']:g}", f"{s['high']:g}")
        for c in plant.describe()["controls"]:
            table.add_row("control", c["name"], c["unit"], f"{c['low']:g}", f"{c['high']:g}")
        console.print(table)
    console.print("A plant of your own: --plant mypkg.mymodule:make_plant (see examples/).")


@app.command()
def collect(
    out: Path = typer.Option(..., "--out", help="Data set directory to write (resumed if it exists)."),
    plant: str = PLANT,
    episodes: int = typer.Option(1600, "--episodes", min=1, help="Number of closed-loop MPC episodes."),
    steps: int = typer.Option(250, "--steps", min=1, help="Control steps per episode."),
    region: str = typer.Option("inside", "--region", help="Initial states: inside the training box, or outside it (in 1.5x the box)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the initial states (same seed, same data set)."),
    chunk_episodes: int = typer.Option(20, "--chunk-episodes", min=1, help="Episodes per chunk file (the unit of resumption)."),
    solver: str = SOLVER, horizon: int = HORIZON, max_iter: int = MAX_ITER, guesses: str = GUESSES,
    jit: Optional[bool] = JIT, fallback: str = FALLBACK, workers: Optional[int] = WORKERS, backend: str = BACKEND,
    address: Optional[str] = ADDRESS, allow_failures: bool = ALLOW_FAILURES, quiet: bool = QUIET,
) -> None:
    """Run the MPC in closed loop and write every visited state with its label to a data set."""
    from ampc import jobs
    from ampc.data import Dataset
    from ampc.parallel import make_executor
    from ampc.plants import load_plant

    p = load_plant(plant)
    if region not in ("inside", "outside"):
        raise AmpcError(f"unknown region {region!r}: use inside or outside")
    mpc = _mpc_config(solver, horizon, max_iter, guesses, jit, fallback)
    config = {"job": "collect", "plant": plant, "episodes": episodes, "steps": steps, "region": region,
              "seed": seed, "chunk_episodes": chunk_episodes, "mpc": jobs.mpc_config_dict(mpc)}
    ds = Dataset.create(out, p, config=config)
    executor = make_executor(workers, backend, address)
    t0 = time.perf_counter()
    try:
        jobs.collect(p, mpc, ds, episodes=episodes, steps=steps, region=region, seed=seed,
                     executor=executor, chunk_episodes=chunk_episodes, progress=not quiet)
    finally:
        executor.close()
    elapsed = time.perf_counter() - t0
    ds.set_info(last_run_seconds=round(elapsed, 2), workers=executor.workers, backend=backend)
    counts = ds.manifest["counts"]
    console.print(f"wrote {counts['rows']} labelled states ({episodes} episodes x {steps} steps) to {out} "
                  f"in {elapsed:.1f} s; content hash {ds.content_hash[:16]}")
    if counts["failed"]:
        import numpy as np

        status = ds.table().column("solver_status").to_numpy(zero_copy_only=False)
        vals, cnt = np.unique(status[status != "ok"], return_counts=True)
        _failures_exit(counts["failed"], counts["rows"], dict(zip(vals, cnt.tolist())), allow_failures, str(out))


@app.command()
def label(
    states: Path = typer.Option(..., "--states", help="States to label: .csv or .parquet with one column per state name, or .npy of shape (n, nx)."),
    out: Path = typer.Option(..., "--out", help="Parquet file to write: the states, the controls and the solver's record."),
    plant: str = PLANT,
    solver: str = SOLVER, horizon: int = HORIZON, max_iter: int = MAX_ITER, guesses: str = GUESSES,
    jit: Optional[bool] = JIT, fallback: str = FALLBACK, workers: Optional[int] = WORKERS, backend: str = BACKEND,
    address: Optional[str] = ADDRESS, allow_failures: bool = ALLOW_FAILURES, quiet: bool = QUIET,
) -> None:
    """Label arbitrary states with the MPC's first control.

    Work is written in chunks to OUT.parts/ as it finishes, so an interrupted run resumes; the
    output file is written atomically at the end.
    """
    import shutil

    import numpy as np

    from ampc import jobs
    from ampc.data import Dataset
    from ampc.parallel import make_executor
    from ampc.plants import load_plant
    from ampc.statesio import check_writable, read_states, write_parquet

    p = load_plant(plant)
    if out.suffix.lower() != ".parquet":
        raise AmpcError(f"--out must be a .parquet file, got {out}")
    x = read_states(states, p)
    check_writable(out)
    mpc = _mpc_config(solver, horizon, max_iter, guesses, jit, fallback)
    parts = out.with_name(out.name + ".parts")
    import hashlib

    digest = hashlib.sha256(np.ascontiguousarray(x).tobytes()).hexdigest()
    config = {"job": "label", "plant": plant, "states_sha256": digest, "mpc": jobs.mpc_config_dict(mpc)}
    ds = Dataset.create(parts, p, config=config)
    executor = make_executor(workers, backend, address)
    t0 = time.perf_counter()
    try:
        jobs.label_into(p, mpc, ds, x, source="label", seed=0, key_prefix="label",
                        executor=executor, progress=not quiet)
    finally:
        executor.close()
    table = ds.table()
    keep = [*p.state_names, *p.control_names, "solver_status", "solver_iterations", "solve_time_s", "solver", "cost"]
    write_parquet(table.select(keep), out)
    shutil.rmtree(parts, ignore_errors=True)
    status = table.column("solver_status").to_numpy(zero_copy_only=False)
    failed = int(np.sum(status != "ok"))
    console.print(f"labelled {len(x)} states in {time.perf_counter() - t0:.1f} s -> {out}")
    vals, cnt = np.unique(status[status != "ok"], return_counts=True)
    _failures_exit(failed, len(x), dict(zip(vals, cnt.tolist())), allow_failures, str(out))


# ---------------------------------------------------------------------- learning
CONFIG = typer.Option(None, "--config", help="Experiment TOML file (see configs/report/); its defaults are in ampc.config.")
DATA_ROOT = typer.Option(None, "--data-root", help="Folder of shared MPC data sets (default: RUN/data).")


#: The command that runs an experiment of each learner.
LEARNER_COMMANDS = {"bc": "train", "perturbed": "train", "dagger": "dagger", "falsify": "falsify"}


def _load_experiment(config: Optional[Path], learner: Optional[str] = None):
    from ampc.config import ExperimentConfig, load_config

    cfg = load_config(config) if config is not None else ExperimentConfig()
    if learner is not None and cfg.learner != learner:
        if config is not None:
            raise AmpcError(f"{config} is a {cfg.learner!r} experiment; run it with "
                            f"`ampc {LEARNER_COMMANDS[cfg.learner]} --config {config}`")
        cfg = cfg.with_updates(learner=learner)
    return cfg


def _summary_table(metrics: dict, title: str) -> Table:
    table = Table(title=title, title_justify="left")
    for col in ("region", "MPC success", "policy success", "success bound", "RMSE (policy states)",
                "RMSE (MPC states)", "cost ratio (median)"):
        table.add_column(col, justify="right")
    for region, pol in metrics.get("policy", {}).items():
        fmt = lambda v: "-" if v is None else f"{v:.4g}"  # noqa: E731
        table.add_row(region, fmt(metrics["mpc"][region]["success_rate"]), fmt(pol["success_rate"]),
                      fmt(pol.get("success_upper_bound")),
                      fmt(pol["rmse_policy_states"]), fmt(pol["rmse_expert_states"]),
                      fmt((pol.get("cost_ratio") or {}).get("median")))
    table.caption = ("success bound: share of starts that some control sequence holds in 1.05 x B "
                     "(no controller succeeds more often; '-': not checked, e.g. outside starts)")
    return table


@app.command()
def train(
    out: Path = typer.Option(..., "--out", help="Run directory to write (config.toml, policy/, metrics.json, report.html)."),
    data: Optional[Path] = typer.Option(None, "--data", help="Train on this existing data set (from `ampc collect`) instead of collecting."),
    config: Optional[Path] = CONFIG,
    data_root: Optional[Path] = DATA_ROOT,
    workers: Optional[int] = WORKERS, backend: str = BACKEND, address: Optional[str] = ADDRESS, quiet: bool = QUIET,
) -> None:
    """Behaviour cloning (plain or perturbed, per the config): data, training, evaluation, report."""
    from ampc.experiment import run_experiment, train_on_dataset

    cfg = _load_experiment(config)
    if LEARNER_COMMANDS[cfg.learner] != "train":
        raise AmpcError(f"{config} is a {cfg.learner!r} experiment; run it with "
                        f"`ampc {LEARNER_COMMANDS[cfg.learner]} --config {config}`")
    if data is not None:
        metrics = train_on_dataset(cfg, data, out, workers=workers, backend=backend, address=address, progress=not quiet)
    else:
        metrics = run_experiment(cfg, out, data_root=data_root, workers=workers, backend=backend, address=address,
                                 progress=not quiet)
    console.print(_summary_table(metrics, f"{cfg.name}: {out}"))
    console.print(f"report: {out / 'report.html'}")


def _rows_table(title: str, rows: list[dict], columns: dict[str, str]) -> Table:
    """A per-iteration (or per-round) table: ``columns`` maps row keys to headers."""
    table = Table(title=title, title_justify="left")
    for head in columns.values():
        table.add_column(head, justify="right")
    fmt = lambda v: "-" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v)  # noqa: E731
    for r in rows:
        table.add_row(*(fmt(r[c]) for c in columns))
    return table


@app.command()
def dagger(
    config: Optional[Path] = CONFIG,
    out: Path = typer.Option(..., "--out", help="Run directory (resumed from the last finished iteration if it exists)."),
    workers: Optional[int] = WORKERS, backend: str = BACKEND, address: Optional[str] = ADDRESS, quiet: bool = QUIET,
) -> None:
    """DAgger with the MPC as expert: D0, then N iterations of rollout, label, aggregate, retrain."""
    from ampc.experiment import run_experiment

    cfg = _load_experiment(config, "dagger")
    metrics = run_experiment(cfg, out, workers=workers, backend=backend, address=address, progress=not quiet)
    console.print(_rows_table("DAgger: control RMSE on the policy's own states", metrics["dagger"], {
        "iteration": "iteration", "labels": "labels", "rmse_inside": "RMSE inside", "rmse_outside": "RMSE outside",
        "success_inside": "success inside", "success_outside": "success outside"}))
    console.print(f"report: {out / 'report.html'}")


@app.command()
def falsify(
    config: Optional[Path] = CONFIG,
    out: Path = typer.Option(..., "--out", help="Run directory (resumed from the last finished round if it exists)."),
    workers: Optional[int] = WORKERS, backend: str = BACKEND, address: Optional[str] = ADDRESS, quiet: bool = QUIET,
) -> None:
    """Counterexample-guided learning: D0, then rounds of falsify the policy, label the counterexamples, retrain."""
    from ampc.experiment import run_experiment

    cfg = _load_experiment(config, "falsify")
    metrics = run_experiment(cfg, out, workers=workers, backend=backend, address=address, progress=not quiet)
    console.print(_rows_table("Counterexample-guided learning: counterexamples found per round", metrics["falsify"], {
        "round": "round", "counterexamples": "found", "by_gradient": "by gradient", "labels_added": "labels +",
        "labels": "labels", "rmse_inside": "RMSE in", "rmse_outside": "RMSE out", "success_inside": "success in",
        "success_outside": "success out"}))
    stopped = metrics["run"]["stopped_at"]
    console.print(f"stopped at round {stopped}: the falsifier found no counterexample" if stopped is not None
                  else f"ran every round; the last policy (round {metrics['run']['last_round']}) is in {out / 'policy'}")
    console.print(f"report: {out / 'report.html'}")


@app.command()
def evaluate(
    policy: Path = typer.Option(..., "--policy", help="A run directory (with policy/ and config.toml) or a policy folder."),
    out: Path = typer.Option(..., "--out", help="Directory for metrics.json, plots and report.html."),
    config: Optional[Path] = typer.Option(None, "--config", help="Experiment TOML for the teacher and evaluation settings (default: the run's config.toml)."),
    episodes_inside: Optional[int] = typer.Option(None, "--episodes-inside", min=0, help="Evaluation episodes from inside the box."),
    episodes_outside: Optional[int] = typer.Option(None, "--episodes-outside", min=0, help="Evaluation episodes from outside the box."),
    steps: Optional[int] = typer.Option(None, "--steps", min=1, help="Steps per evaluation episode."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed of the evaluation's initial states."),
    fallback: bool = typer.Option(False, "--fallback", help="Also run the policy with the MPC as fallback (ampc.safety); its numbers go under policy_with_fallback."),
    workers: Optional[int] = WORKERS, backend: str = BACKEND, address: Optional[str] = ADDRESS,
) -> None:
    """Evaluate a policy in closed loop against the MPC (SPEC section 5) and write a report."""
    from ampc.experiment import evaluate_run
    from ampc.safety import SafetyConfig

    overrides = {k: v for k, v in dict(episodes_inside=episodes_inside, episodes_outside=episodes_outside,
                                       steps=steps, seed=seed).items() if v is not None}
    metrics = evaluate_run(policy, out, config=config, evaluation=overrides, workers=workers, backend=backend,
                           address=address, safety=SafetyConfig() if fallback else None)
    console.print(_summary_table(metrics, f"evaluation of {policy}"))
    for region, fb in metrics.get("policy_with_fallback", {}).items():
        console.print(f"{region}, with MPC fallback: success {fb['success_rate']:.4g}, fallback rate "
                      f"{fb['fallback_rate']:.4g} of steps, {fb['episodes_with_fallback']} of {fb['episodes']} episodes")
    console.print(f"report: {out / 'report.html'}")


@app.command()
def validate(
    policy: str = typer.Option(..., "--policy", help="A run directory or policy folder, or `mpc` to validate the teacher itself."),
    out: Path = typer.Option(..., "--out", help="Directory for validation.json, failing_states.parquet and report.html."),
    samples: int = typer.Option(..., "--samples", help="Independent initial states (episodes) N."),
    confidence: float = typer.Option(0.99, "--confidence", help="Confidence 1 - delta of the lower bounds, in (0, 1)."),
    margin: float = typer.Option(0.01, "--margin", help="Hoeffding margin for samples_needed: N >= ln(1/delta) / (2 margin^2)."),
    region: str = typer.Option("inside", "--region", help="Initial states: inside the training box, or outside it (in 1.5x the box)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the initial states (a stream no learner or evaluation uses)."),
    steps: Optional[int] = typer.Option(None, "--steps", help="Steps per episode (default: the config's evaluation steps, 250)."),
    fallback: bool = typer.Option(False, "--fallback", help="Validate the policy with the MPC as fallback (ampc.safety)."),
    holdable_horizon: Optional[int] = typer.Option(None, "--holdable-horizon", help="Steps of the check whether any controller could hold a failing inside start in 1.05x the box (default: the config's, 60; 0 skips)."),
    config: Optional[Path] = CONFIG,
    workers: Optional[int] = WORKERS, backend: str = BACKEND, address: Optional[str] = ADDRESS, quiet: bool = QUIET,
) -> None:
    """Statistical validation: success rate from N random initial states, with Hoeffding and Clopper-Pearson lower bounds."""
    from ampc.evaluate.validation import validate_run

    r = validate_run(policy, out, samples=samples, confidence=confidence, region=region, seed=seed, margin=margin,
                     fallback=fallback, steps=steps, config=config, workers=workers, backend=backend, address=address,
                     progress=not quiet, holdable_horizon=holdable_horizon)
    table = Table(title=f"validation of {policy} ({r['region']}, {r['steps']} steps)", title_justify="left")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    rows = [("samples", r["samples"]), ("successes", r["successes"]), ("success rate", f"{r['success_rate']:.4g}"),
            ("confidence", f"{r['confidence']:g}"), ("Hoeffding lower bound", f"{r['hoeffding_lower_bound']:.4g}"),
            ("Clopper-Pearson lower bound", f"{r['clopper_pearson_lower_bound']:.4g}"),
            (f"samples needed for margin {r['margin']:g}", r["samples_needed"])]
    if r.get("success_upper_bound") is not None:
        rows += [("starts no controller can hold", r["unholdable"]),
                 ("success upper bound (any controller)", f"{r['success_upper_bound']:.4g}"),
                 ("success rate on holdable starts", f"{r['success_rate_holdable']:.4g}")]
    if r.get("fallback"):
        rows += [("MPC fallback rate (steps)", f"{r['fallback']['fallback_rate']:.4g}"),
                 ("episodes with fallback", r["fallback"]["episodes_with_fallback"])]
    for name, value in rows:
        table.add_row(name, str(value))
    console.print(table)
    console.print(f"report: {out / 'report.html'}")


@app.command()
def export(
    policy: Path = typer.Option(..., "--policy", help="A run directory (with policy/) or a policy folder."),
    format: str = typer.Option(..., "--format", help="onnx (policy.onnx + policy.json) or c (C99 source, header, example main.c, Makefile)."),
    out: Path = typer.Option(..., "--out", help="Directory to write the exported files into (created if needed)."),
) -> None:
    """Export a trained policy for deployment: ONNX, or dependency-free C99 with an example and a Makefile."""
    from ampc.export import export_policy

    for path in export_policy(policy, out, format=format.lower()):
        console.print(f"wrote {path} ({path.stat().st_size:,} bytes)")


@app.command()
def reproduce(
    out: Path = typer.Option(..., "--out", help="Directory for every experiment's run and the combined report."),
    scale: str = typer.Option("small", "--scale", help="small (minutes, for CI) or full (the report's sizes)."),
    seeds: int = typer.Option(3, "--seeds", min=1, help="DAgger seeds (mean and spread over them)."),
    only: Optional[str] = typer.Option(None, "--only", help="Comma-separated experiment names to run (default: all of the report's)."),
    variants: bool = typer.Option(False, "--variants", help="Also run the variants beyond the report (configs/variants/)."),
    workers: Optional[int] = WORKERS, backend: str = BACKEND, address: Optional[str] = ADDRESS, quiet: bool = QUIET,
) -> None:
    """Run every experiment of the report (configs/report/) and write one report beside the report's numbers."""
    from ampc.reproduce import reproduce as run_reproduce

    if scale not in ("small", "full"):
        raise AmpcError(f"unknown scale {scale!r}: use small or full")
    result = run_reproduce(out, scale=scale, seeds=seeds, only=only.split(",") if only else None, variants=variants,
                           workers=workers, backend=backend, address=address, progress=not quiet)
    console.print(result["summary_table"])
    console.print(f"report: {result['report']}  ({result['seconds']:.0f} s)")


@app.command()
def demo(
    out: Path = typer.Option(Path("runs/demo"), "--out", help="Run directory."),
    workers: Optional[int] = WORKERS, quiet: bool = QUIET,
) -> None:
    """DAgger on the bicycle at a small scale (a few minutes): the quickest look at what ampc does."""
    from ampc.experiment import demo_config, run_experiment

    t0 = time.perf_counter()
    metrics = run_experiment(demo_config(), out, workers=workers, progress=not quiet)
    console.print(_summary_table(metrics, f"ampc demo: DAgger on the bicycle ({time.perf_counter() - t0:.0f} s)"))
    table = Table(title="RMSE per DAgger iteration (policy's own states)", title_justify="left")
    for col in ("iteration", "labels", "inside", "outside"):
        table.add_column(col, justify="right")
    for r in metrics["dagger"]:
        table.add_row(str(r["iteration"]), str(r["labels"]), f"{r['rmse_inside']:.4g}", f"{r['rmse_outside']:.4g}")
    console.print(table)
    console.print(f"report: {(out / 'report.html').resolve()}")


@app.command()
def bench(quick: bool = typer.Option(False, "--quick", help="Small sample counts (a smoke run of seconds).")) -> None:
    """Run the benchmark suite (teacher vs do-mpc, policy vs MPC, scaling, do-mpc's approximate MPC, end to end); tables print, JSON goes to benchmarks/results/."""
    import subprocess

    from ampc.reproduce import configs_dir

    root = configs_dir().parent.parent
    if not (root / "benchmarks" / "__main__.py").exists():
        raise AmpcError("benchmarks/ not found: run ampc bench from a checkout of the ampc repository")
    code = subprocess.call([sys.executable, "-m", "benchmarks", *(["--quick"] if quick else [])], cwd=root)
    if code:
        raise AmpcError(f"a benchmark failed (exit {code}); see its output above")


def main() -> None:
    """Entry point: user mistakes print one line and exit non-zero, without a traceback."""
    try:
        app()  # standalone mode: usage errors print a short message and exit 2
    except AmpcError as exc:
        err_console.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
        sys.exit(2)
    except KeyboardInterrupt:
        err_console.print("[bold red]interrupted[/]: finished chunks are saved; rerun the same command to resume")
        sys.exit(130)


if __name__ == "__main__":
    main()
