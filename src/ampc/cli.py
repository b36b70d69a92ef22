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

class _Commands(typer.core.TyperGroup):
    """The command list with each command's whole first paragraph, wrapped (click cuts it at the
    first sentence or ~45 characters with "...")."""

    def format_commands(self, ctx, formatter) -> None:
        rows = []
        for name in self.list_commands(ctx):
            cmd = self.get_command(ctx, name)
            if cmd is not None and not cmd.hidden:
                text = (cmd.short_help or cmd.help or "").strip().split("\n\n")[0]
                rows.append((name, " ".join(text.split())))
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)


# rich_markup_mode=None: click's plain help, which wraps long words and never truncates them (Rich
# cut a module path with an ellipsis at 80 columns) nor eats "[data]" as markup
app = typer.Typer(
    add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False, rich_markup_mode=None, cls=_Commands,
    help="ampc: turn a slow MPC into a fast neural-network policy by imitation learning.",
)
console = Console()
err_console = Console(stderr=True)

# ---------------------------------------------------------------------- shared options
def _default(cls: type, name: str):
    """A dataclass field's default: every default lives once, in the library's dataclasses."""
    import dataclasses

    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    return f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]


def _mpc_default(name: str):
    from ampc.teacher.config import MPCConfig

    return _default(MPCConfig, name)


PLANT = typer.Option(None, "--plant", help="Built-in plant name (see `ampc plants`) or an import path module:factory (default: bicycle).")
SENSITIVITIES = typer.Option(False, "--sensitivities", help="Also write each label's sensitivity du0*/dx0 (exact, from the KKT system at the solution) as columns d<u>_d<x>, and sensitivity_degenerate (then they are nan); ampc's MPC teacher only.")
TEACHER = typer.Option(None, "--teacher", help="An import path module:function returning an ampc Teacher (your MPC: ampc.teacher.MPCTeacher on an OCP, from_do_mpc(...), CallableTeacher); it names its plant, so --plant and the MPC options do not apply.")
SOLVER = typer.Option(None, "--solver", show_default=False, help=f"NLP solver of the MPC: fatrop (fast), ipopt (reference) or sqpmethod (default: [mpc] solver, {_mpc_default('solver')}).")
HORIZON = typer.Option(None, "--horizon", min=1, show_default=False, help="MPC prediction horizon N (control intervals; default: [ocp] horizon, see `ampc config show`).")
MAX_ITER = typer.Option(None, "--max-iter", min=1, show_default=False, help=f"Iteration limit of one MPC solve (default: [mpc] max_iter, {_mpc_default('max_iter')}).")
GUESSES = typer.Option(None, "--guesses", show_default=False, help=f"Comma-separated deterministic initial guesses (lqr, zero); the cheapest solution is kept (default: [mpc] guesses, {','.join(_mpc_default('guesses'))}).")
JIT = typer.Option(None, "--jit/--no-jit", show_default=False, help="Compile the MPC's functions with the C compiler, cached on disk, before the first label (default: [mpc] jit; unset: when a compiler is found, in the background while the first labels come from CasADi's VM, the same labels).")
FALLBACK = typer.Option(None, "--fallback", show_default=False, help=f"Solver that retries a failed solve from the same guess, or 'none' (default: [mpc] fallback, {_mpc_default('fallback')}).")
def _safety_default(name: str):
    from ampc.safety.config import SafetyConfig

    return _default(SafetyConfig, name)


LOOKAHEAD = typer.Option(_safety_default("lookahead"), "--lookahead", min=1, help="With --fallback: steps of the monitor's look-ahead on the model (the next state, then the policy's own closed loop); the MPC acts where the predicted states leave 1.05x the box.")
WORKERS = typer.Option(None, "--workers", min=1, help="Processes that solve MPCs in parallel (default: every core).")
BACKEND = typer.Option("local", "--backend", help="Where workers run: local (process pool) or ray (a Ray cluster).")
ADDRESS = typer.Option(None, "--address", help="Ray cluster address HOST:PORT (with --backend ray).")
ALLOW_FAILURES = typer.Option(False, "--allow-failures", help="Exit 0 even if some MPC solves failed (they are still recorded, marked).")
QUIET = typer.Option(False, "--quiet", help="No progress bars.")
SET = typer.Option(None, "--set", help="Override one config key, e.g. --set dagger.iterations=3 --set mpc.solver=ipopt (repeatable; see `ampc config show`).")
FORCE = typer.Option(False, "--force", help="Replace a run of another configuration in --out (it is removed first) instead of refusing.")


def _version(value: bool) -> None:
    if value:
        import ampc

        console.print(f"ampc {ampc.__version__}")
        raise typer.Exit()


#: Warnings of other libraries that say nothing about the user's work, hidden unless --verbose:
#: (category, message regex, module regex).
LIBRARY_NOISE: tuple[tuple[type[Warning], str, str], ...] = (
    (UserWarning, r"The opcua feature is not available", r"do_mpc"),  # do-mpc without its optional OPC UA
    (FutureWarning, r"", r"casadi"),  # CasADi on NumPy 2's deprecations
    (DeprecationWarning, r"", r"casadi"),
)


def quiet_libraries() -> None:
    """Hide :data:`LIBRARY_NOISE` (once, at start-up; ``ampc --verbose`` keeps it)."""
    import warnings

    for category, message, module in LIBRARY_NOISE:
        warnings.filterwarnings("ignore", message=message, category=category, module=module)


@app.callback()
def _main(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="Print ampc's version and exit."),
          verbose: bool = typer.Option(False, "--verbose", help="Also show other libraries' warnings (do-mpc's "
                                       "missing OPC UA, CasADi's NumPy deprecations), hidden by default.")) -> None:
    """ampc: turn a slow MPC into a fast neural-network policy by imitation learning."""
    if not verbose:
        quiet_libraries()


def _default_data(name: str):
    from ampc.learners.config import DataConfig

    return _default(DataConfig, name)


def _preflight(config: Optional[Path], overrides: Optional[list[str]]) -> None:
    """Refuse a config path that is not a TOML file, a malformed ``--set`` and a bad ``[train]`` value
    (the file's with ``--set``'s) before any heavy import (the run layer's config pulls in the
    learners): a typo answers at once."""
    from ampc.files import read_toml
    from ampc.run.overrides import parse_assignment

    assignments = [parse_assignment(item) for item in overrides or ()]
    doc = read_toml(config) if config is not None else {}
    train = doc.get("train", {})
    if isinstance(train, dict):
        from ampc.learn.config import check_train_table

        for key, value in assignments:
            section, _, name = key.rpartition(".")
            if section == "train":
                train = {**train, name: value}
        try:
            check_train_table(train)
        except AmpcError as exc:
            source = "--set" if config is None else f"{config} with --set" if overrides else str(config)
            raise AmpcError(f"{source}: [train] {exc}") from None


def _job_config(config: Optional[Path], overrides: Optional[list[str]], *, plant: Optional[str],
                teacher: Optional[str], mpc_flags: dict, data_flags: Optional[dict] = None, seed: Optional[int] = None):
    """The experiment config of ``collect`` / ``label``: ``--config`` (or the defaults) with ``--set``,
    then the command's own flags where given (they are aliases of config keys, and win)."""
    if teacher and plant:
        raise AmpcError("--teacher names its own plant: drop --plant (or drop --teacher to use ampc's MPC of the plant)")
    cfg = _load_experiment(config, overrides=overrides)  # --config with --set (checked before heavy imports)
    top = {k: v for k, v in (("plant", plant), ("teacher", teacher), ("seed", seed)) if v is not None}
    mpc = {k: v for k, v in mpc_flags.items() if v is not None}
    ocp = {"horizon": mpc.pop("horizon")} if "horizon" in mpc else {}  # --horizon: the OCP's, not the solver's
    if "guesses" in mpc:
        mpc["guesses"] = [g.strip() for g in mpc["guesses"].split(",") if g.strip()]
    if "fallback" in mpc and str(mpc["fallback"]).lower() == "none":
        mpc["fallback"] = None
    data = {k: v for k, v in (data_flags or {}).items() if v is not None}
    if mpc.get("fallback", 0) is None:  # TOML has no null: set it after parsing
        import dataclasses

        del mpc["fallback"]
        cfg = cfg.with_updates(**top, ocp=ocp, mpc=mpc, data=data)
        return dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, fallback=None))
    return cfg.with_updates(**top, ocp=ocp, mpc=mpc, data=data)


def _teacher(cfg, *, quiet: bool):
    """The teacher of a command's config: ``teacher``, else ampc's MPC of ``plant`` (``[ocp]``, ``[mpc]``)."""
    from ampc.run.build import build_teacher

    return build_teacher(cfg, progress=not quiet), (cfg.teacher or cfg.plant)


def _failures_exit(failed: int, total: int, statuses: dict, allow: bool, where: str) -> None:
    if failed and not allow:
        detail = ", ".join(f"{k} x{v}" for k, v in sorted(statuses.items()))
        raise AmpcError(f"{failed} of {total} MPC solves failed ({detail}); they are recorded in {where} "
                        "with their solver_status; pass --allow-failures to accept them")


# ---------------------------------------------------------------------- commands
@app.command()
def plants(plant_ref: Optional[str] = typer.Option(None, "--plant", help="Describe this plant (a built-in name or module:factory) instead of listing the built-in ones.")) -> None:
    """List the built-in plants: their states with units and training box, controls and dt."""
    from ampc.plants import BUILTIN, load_plant

    chosen = {plant_ref: lambda: load_plant(plant_ref)} if plant_ref else BUILTIN
    for factory in chosen.values():
        plant = factory()
        table = Table(title=f"{plant.name}: {plant.description} (dt = {plant.dt} s)", title_justify="left")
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
    plant: Optional[str] = PLANT, teacher: Optional[str] = TEACHER,
    episodes: Optional[int] = typer.Option(None, "--episodes", min=1, show_default=False, help=f"Number of closed-loop MPC episodes (default: [data] episodes, {_default_data('episodes')})."),
    steps: Optional[int] = typer.Option(None, "--steps", min=1, show_default=False, help=f"Control steps per episode (default: [data] steps, {_default_data('steps')})."),
    region: Optional[str] = typer.Option(None, "--region", show_default=False, help=f"Initial states: inside the training box, or outside it (in 1.5x the box; default: [data] region, {_default_data('region')})."),
    seed: Optional[int] = typer.Option(None, "--seed", show_default=False, help="Seed of the initial states (same seed, same data set; default: the config's seed, 0)."),
    chunk_episodes: Optional[int] = typer.Option(None, "--chunk-episodes", min=1, show_default=False, help=f"Episodes per chunk file (the unit of resumption; default: [data] chunk_episodes, {_default_data('chunk_episodes')})."),
    solver: Optional[str] = SOLVER, horizon: Optional[int] = HORIZON, max_iter: Optional[int] = MAX_ITER,
    guesses: Optional[str] = GUESSES, jit: Optional[bool] = JIT, fallback: Optional[str] = FALLBACK,
    workers: Optional[int] = WORKERS, backend: str = BACKEND,
    address: Optional[str] = ADDRESS, allow_failures: bool = ALLOW_FAILURES, quiet: bool = QUIET,
    sequence: bool = typer.Option(_mpc_default("sequence"), "--sequence", help="Also store the MPC's whole control sequence u_0..u_{N-1} (columns <control>_<k> for k >= 1), to train a sequence policy (ampc.safety.sequence)."),
    sensitivities: bool = SENSITIVITIES,
    config: Optional[Path] = typer.Option(None, "--config", help="Experiment TOML file: its plant or teacher, seed, [ocp], [mpc] and [data] (every key: `ampc config show`); the flags above override it."),
    overrides: Optional[list[str]] = typer.Option(None, "--set", help="Override one config key, e.g. --set data.episodes=10 --set mpc.solver=ipopt (repeatable)."),
) -> None:
    """Run the MPC in closed loop and write every visited state with its label to a data set."""
    import dataclasses

    if region is not None and region not in ("inside", "outside"):
        raise AmpcError(f"unknown region {region!r}: use inside or outside")
    cfg = _job_config(config, overrides, plant=plant, teacher=teacher, seed=seed,
                      mpc_flags={"solver": solver, "horizon": horizon, "max_iter": max_iter, "guesses": guesses,
                                 "jit": jit, "fallback": fallback},
                      data_flags={"episodes": episodes, "steps": steps, "region": region,
                                  "chunk_episodes": chunk_episodes})
    if sequence and cfg.teacher:
        raise AmpcError("--sequence needs ampc's MPC (it returns the whole control sequence): drop --teacher")
    if sequence:
        cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, sequence=True))
    from ampc import jobs
    from ampc.data import Dataset
    from ampc.parallel import make_executor

    mpc, d, seed, teacher = cfg.mpc, cfg.data, cfg.seed, cfg.teacher
    episodes, steps, region, chunk_episodes = d.episodes, d.steps, d.region, d.chunk_episodes
    t, ref = _teacher(cfg, quiet=quiet)
    t = _with_sensitivities(t) if sensitivities else t
    config = {"job": "collect", "plant": ref, "episodes": episodes, "steps": steps, "region": region,
              "seed": seed, "chunk_episodes": chunk_episodes, "teacher": t.describe()}
    if teacher:
        config["teacher_ref"] = teacher
    else:
        config["ocp"], config["mpc"] = _plain_settings(cfg.ocp), _plain_settings(mpc)
    if sensitivities:
        config["sensitivities"] = True
    from ampc.sim import teacher_parameters

    # a teacher whose OCP declares parameters: each episode draws its own, stored beside the states
    ds = Dataset.create(out, t.plant, config=config, sequence=cfg.ocp.horizon if sequence else 0,
                        sensitivities=sensitivities, parameters=teacher_parameters(t))
    executor = make_executor(workers, backend, address)
    t0 = time.perf_counter()
    try:
        jobs.collect(t, ds, episodes=episodes, steps=steps, region=region, seed=seed,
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


def _with_sensitivities(teacher):
    """``teacher`` labelling with sensitivities (ampc's MPC teacher only), else one line."""
    from ampc.teacher import MPCTeacher

    if not isinstance(teacher, MPCTeacher):
        raise AmpcError("--sensitivities needs ampc's MPC teacher (the default, or --teacher returning an "
                        f"ampc.teacher.MPCTeacher); this teacher is a {type(teacher).__name__}")
    return teacher.with_sensitivities()


def _plain_settings(settings) -> dict:
    import dataclasses

    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(settings).items()
            if k != "sequence" or v}  # recorded only when set


@app.command()
def label(
    states: Path = typer.Option(..., "--states", help="States to label: .csv or .parquet with one column per state name, or .npy of shape (n, nx)."),
    out: Path = typer.Option(..., "--out", help="Parquet file to write: the states, the controls and the solver's record."),
    plant: Optional[str] = PLANT, teacher: Optional[str] = TEACHER,
    solver: Optional[str] = SOLVER, horizon: Optional[int] = HORIZON, max_iter: Optional[int] = MAX_ITER,
    guesses: Optional[str] = GUESSES, jit: Optional[bool] = JIT, fallback: Optional[str] = FALLBACK,
    workers: Optional[int] = WORKERS, backend: str = BACKEND,
    address: Optional[str] = ADDRESS, allow_failures: bool = ALLOW_FAILURES, quiet: bool = QUIET,
    sensitivities: bool = SENSITIVITIES,
    config: Optional[Path] = typer.Option(None, "--config", help="Experiment TOML file: its plant or teacher, [ocp] and [mpc] (every key: `ampc config show`); the flags above override it."),
    overrides: Optional[list[str]] = typer.Option(None, "--set", help="Override one config key, e.g. --set mpc.solver=ipopt (repeatable)."),
    check_optimality: int = typer.Option(1, "--check-optimality", min=1, help="Solve each state also from K-1 more deterministic guesses (zero controls, the clipped LQR law, seeded random control sequences) and write best_cost and cost_excess = (cost - best_cost) / max(1, |best_cost|); 1: no check. ampc's MPC teacher only."),
) -> None:
    """Label arbitrary states with the MPC's first control.

    Work is written in chunks to OUT.parts/ as it finishes, so an interrupted run resumes; the
    output file is written atomically at the end.
    """
    import hashlib
    import shutil

    from ampc.statesio import check_writable, read_states, write_parquet

    if out.suffix.lower() != ".parquet":
        raise AmpcError(f"--out must be a .parquet file, got {out}")
    if out.exists():
        raise AmpcError(f"--out {out} exists: choose another file, or remove it first")
    check_writable(out)
    cfg = _job_config(config, overrides, plant=plant, teacher=teacher,
                      mpc_flags={"solver": solver, "horizon": horizon, "max_iter": max_iter, "guesses": guesses,
                                 "jit": jit, "fallback": fallback})
    if config is None and plant is None and teacher is None:  # the default plant only for its own column names
        from ampc.plants import load_plant

        read_states(states, load_plant(cfg.plant), plant_given=False)
    import numpy as np

    from ampc import jobs
    from ampc.data import Dataset
    from ampc.errors import DataError
    from ampc.parallel import make_executor

    t, ref = _teacher(cfg, quiet=quiet)
    t = _with_sensitivities(t) if sensitivities else t
    if check_optimality > 1 and not hasattr(t, "resolve_from"):
        raise AmpcError("--check-optimality needs ampc's MPC teacher (it solves from more initial guesses); "
                        f"this teacher is a {type(t).__name__}")
    x = read_states(states, t.plant)
    parts = out.with_name(out.name + ".parts")
    digest = hashlib.sha256(np.ascontiguousarray(x).tobytes()).hexdigest()
    config = {"job": "label", "plant": ref, "states_sha256": digest, "teacher": t.describe()}
    if sensitivities:
        config["sensitivities"] = True
    try:
        ds = Dataset.create(parts, t.plant, config=config, sensitivities=sensitivities)
    except DataError as exc:
        if not (parts / "manifest.json").is_file():
            raise
        raise AmpcError(f"{parts} holds the partial labels of another labelling into {out} ({exc}); delete "
                        f"{parts} to start over, or label into another --out") from None
    executor = make_executor(workers, backend, address)
    t0 = time.perf_counter()
    try:
        jobs.label_into(t, ds, x, source="label", seed=0, key_prefix="label", executor=executor,
                        progress=not quiet)
        table = ds.table()
        if check_optimality > 1:
            from ampc.teacher.optimality import OptimalityConfig, optimality_columns

            optimality = optimality_columns(t, table, OptimalityConfig(guesses=check_optimality), executor,
                                            progress=not quiet)
    finally:
        executor.close()
    p = t.plant
    keep = [*p.state_names, *p.control_names, "solver_status", "solver_iterations", "solve_time_s", "solver", "cost"]
    if sensitivities:
        from ampc.data.schema import SENSITIVITY_DEGENERATE, sensitivity_columns

        keep += [*sensitivity_columns(p), SENSITIVITY_DEGENERATE]
    table = table.select(keep)
    if check_optimality > 1:
        for name, column in optimality.items():
            table = table.append_column(name, column)
    write_parquet(table, out)
    shutil.rmtree(parts, ignore_errors=True)
    status = table.column("solver_status").to_numpy(zero_copy_only=False)
    failed = int(np.sum(status != "ok"))
    console.print(f"labelled {len(x)} states in {time.perf_counter() - t0:.1f} s -> {out}")
    vals, cnt = np.unique(status[status != "ok"], return_counts=True)
    _failures_exit(failed, len(x), dict(zip(vals, cnt.tolist())), allow_failures, str(out))


# ---------------------------------------------------------------------- learning
CONFIG = typer.Option(None, "--config", help="Experiment TOML file (see configs/; every key and default: `ampc config show`).")
DATA_ROOT = typer.Option(None, "--data-root", help="Folder of shared MPC data sets (default: RUN/data).")


def _learner_commands() -> dict[str, str]:
    """The command that runs an experiment of each learner (from the registry)."""
    from ampc.learners import registry

    return {name: spec.command for name, spec in registry().items()}


def _load_experiment(config: Optional[Path], learner: Optional[str] = None, *, teacher: Optional[str] = None,
                     overrides: Optional[list[str]] = None):
    _preflight(config, overrides)
    from ampc.run.config import ExperimentConfig, apply_overrides, load_config

    cfg = load_config(config, overrides or ()) if config is not None else ExperimentConfig()
    if learner is not None and cfg.learner != learner:
        if config is not None:
            raise AmpcError(f"{config} is a {cfg.learner!r} experiment; run it with "
                            f"`ampc {_learner_commands()[cfg.learner]} --config {config}`")
        cfg = cfg.with_updates(learner=learner)
    if teacher:
        cfg = cfg.with_updates(teacher=teacher)
    if overrides and config is None:
        cfg = apply_overrides(cfg, overrides)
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
    data: Optional[Path] = typer.Option(None, "--data", help="Train on this existing data set (from `ampc collect`) instead of collecting; its plant and teacher come from its manifest."),
    config: Optional[Path] = CONFIG, teacher: Optional[str] = TEACHER, set_: Optional[list[str]] = SET,
    data_root: Optional[Path] = DATA_ROOT, force: bool = FORCE,
    workers: Optional[int] = WORKERS, backend: str = BACKEND, address: Optional[str] = ADDRESS, quiet: bool = QUIET,
) -> None:
    """Behaviour cloning (plain or perturbed, per the config): data, training, evaluation, report."""
    if data is not None and not data.is_dir():
        raise AmpcError(f"--data {data} is not a data set folder (from `ampc collect`)")
    cfg = _load_experiment(config, teacher=teacher, overrides=set_)
    from ampc.run.experiment import run_experiment, train_on_dataset

    command = _learner_commands()[cfg.learner]
    if command != "train":
        raise AmpcError(f"{config} is a {cfg.learner!r} experiment; run it with `ampc {command} --config {config}`")
    if data is not None:
        if force:
            raise AmpcError("--force with --data is not supported: choose a new --out")
        metrics = train_on_dataset(cfg, data, out, workers=workers, backend=backend, address=address,
                                   progress=not quiet)
    else:
        metrics = run_experiment(cfg, out, data_root=data_root, workers=workers, backend=backend, address=address,
                                 progress=not quiet, force=force)
    console.print(_summary_table(metrics, f"{cfg.name}: {out}"))
    console.print(f"report: {out / 'report.html'}")


@app.command()
def finetune(
    policy: Path = typer.Option(..., "--policy", help="A finished run (with policy/, config.toml and data/) whose policy is fine-tuned."),
    out: Path = typer.Option(..., "--out", help="Run directory of the fine-tuned policy (config.toml, policy/, finetune.json, metrics.json, report.html)."),
    config: Optional[Path] = typer.Option(None, "--config", help="Experiment TOML (default: the run's config.toml); [finetune] holds the fine-tuning's settings (`ampc config show --learner finetune`)."),
    set_: Optional[list[str]] = SET, force: bool = FORCE,
    workers: Optional[int] = WORKERS, backend: str = BACKEND, address: Optional[str] = ADDRESS, quiet: bool = QUIET,
) -> None:
    """Fine-tune a finished run's policy on the closed loop of the plant's differentiable model (no MPC solve), then evaluate it against the MPC."""
    if not policy.is_dir():
        raise AmpcError(f"--policy {policy} is not a run folder: give the folder of a finished `ampc train` / `ampc dagger` run")
    base = config if config is not None else policy / "config.toml"
    if config is None and not base.is_file():
        raise AmpcError(f"{policy} has no config.toml: give the run's experiment with --config")
    _preflight(base, set_)
    cfg = _load_experiment(base, overrides=set_)
    cfg = cfg.with_updates(learner="finetune", finetune={"start": str(policy)})
    from ampc.run.experiment import run_experiment

    metrics = run_experiment(cfg, out, workers=workers, backend=backend, address=address, progress=not quiet,
                             force=force)
    console.print(_summary_table(metrics, f"{cfg.name} fine-tuned: {out}"))
    console.print(f"report: {out / 'report.html'}")


@app.command()
def dpc(
    out: Path = typer.Option(..., "--out", help="Run directory to write (config.toml, policy/, dpc.json, metrics.json, report.html)."),
    config: Optional[Path] = CONFIG, teacher: Optional[str] = TEACHER, set_: Optional[list[str]] = SET,
    force: bool = FORCE,
    workers: Optional[int] = WORKERS, backend: str = BACKEND, address: Optional[str] = ADDRESS, quiet: bool = QUIET,
) -> None:
    """Differentiable predictive control: train a fresh policy on the closed loop of the plant's differentiable model (the OCP's costs and penalties; no MPC solve, no label), then evaluate it against the MPC."""
    cfg = _load_experiment(config, "dpc", teacher=teacher, overrides=set_)
    from ampc.run.experiment import run_experiment

    metrics = run_experiment(cfg, out, workers=workers, backend=backend, address=address, progress=not quiet,
                             force=force)
    console.print(_summary_table(metrics, f"{cfg.name} (DPC): {out}"))
    console.print(f"report: {out / 'report.html'}")


def _rows_table(title: str, rows: list[dict], columns: dict[str, str]) -> Table:
    """A per-iteration (or per-round) table: ``columns`` maps row keys to headers."""
    table = Table(title=title, title_justify="left")
    for head in columns.values():
        table.add_column(head, justify="right")
    fmt = lambda v: "-" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v)  # noqa: E731
    for r in rows:
        table.add_row(*(fmt(r.get(c)) for c in columns))
    return table


def _round_learner_command(name: str):
    """The CLI command of a round learner of the registry (``ampc dagger``, ``ampc falsify``, ...)."""
    def command(
        config: Optional[Path] = CONFIG,
        out: Path = typer.Option(..., "--out", help="Run directory (resumed from the last finished round if it exists)."),
        teacher: Optional[str] = TEACHER, set_: Optional[list[str]] = SET, force: bool = FORCE,
        workers: Optional[int] = WORKERS, backend: str = BACKEND, address: Optional[str] = ADDRESS, quiet: bool = QUIET,
    ) -> None:
        cfg = _load_experiment(config, name, teacher=teacher, overrides=set_)
        from ampc.learners import registry
        from ampc.run.experiment import run_experiment

        spec = registry()[name]
        metrics = run_experiment(cfg, out, workers=workers, backend=backend, address=address, progress=not quiet,
                                 force=force)
        columns = {spec.round_name: spec.round_name, **{c: c.replace("_", " ") for c in spec.round_columns},
                   "labels": "labels", "rmse_inside": "RMSE inside", "rmse_outside": "RMSE outside",
                   "success_inside": "success inside", "success_outside": "success outside"}
        console.print(_rows_table(spec.title or f"{name}: control RMSE on the policy's own states per "
                                  f"{spec.round_name}", metrics[name], columns))
        stopped = metrics["run"].get("stopped_at")
        if stopped is not None:
            console.print(f"stopped at {spec.round_name} {stopped}: the learner found nothing to add")
        console.print(f"report: {out / 'report.html'}")

    return command


def _register_learner_commands() -> None:
    """A command per round learner, from the learners' catalogue (read without importing them: the
    command imports its learner when it runs)."""
    from ampc.learners import catalogue

    for name, entry in catalogue().items():
        if entry.rounds:
            app.command(name=entry.command, help=entry.summary)(_round_learner_command(name))


@app.command()
def evaluate(
    policy: Path = typer.Option(..., "--policy", help="A run directory (with policy/ and config.toml) or a policy folder."),
    out: Path = typer.Option(..., "--out", help="Directory for metrics.json, plots and report.html (refused if it holds another run or evaluation)."),
    config: Optional[Path] = typer.Option(None, "--config", help="Experiment TOML for the teacher and evaluation settings (default: the run's config.toml)."),
    teacher: Optional[str] = TEACHER,
    episodes_inside: Optional[int] = typer.Option(None, "--episodes-inside", min=0, help="Evaluation episodes from inside the box."),
    episodes_outside: Optional[int] = typer.Option(None, "--episodes-outside", min=0, help="Evaluation episodes from outside the box."),
    steps: Optional[int] = typer.Option(None, "--steps", min=1, help="Steps per evaluation episode."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed of the evaluation's initial states."),
    fallback: bool = typer.Option(False, "--fallback", help="Also run the policy with the MPC as fallback (ampc.safety); its numbers go under policy_with_fallback."),
    lookahead: int = LOOKAHEAD,
    precision: str = typer.Option("float32", "--precision", help="float32 (the network as trained), or int16 / int8: the policy quantized as `ampc export --precision` does, run through the NumPy reference of the exported C (give each precision its own --out)."),
    calibration: Optional[Path] = typer.Option(None, "--calibration", help="With --precision int16/int8: a data set (from `ampc collect`) whose states calibrate the quantized activations, as for `ampc export` (default: the export's, 1.5x the box)."),
    force: bool = FORCE,
    workers: Optional[int] = WORKERS, backend: str = BACKEND, address: Optional[str] = ADDRESS,
) -> None:
    """Evaluate a policy in closed loop against the MPC and write a report (what is measured: docs/definitions.md)."""
    from ampc.run.saved import evaluate_run
    from ampc.safety import SafetyConfig

    overrides = {k: v for k, v in dict(episodes_inside=episodes_inside, episodes_outside=episodes_outside,
                                       steps=steps, seed=seed).items() if v is not None}
    metrics = evaluate_run(policy, out, config=config, evaluation=overrides, workers=workers, backend=backend,
                           address=address, safety=SafetyConfig(lookahead=lookahead) if fallback else None, teacher=teacher,
                           force=force, precision=precision, calibration=calibration)
    at = "" if precision == "float32" else f" at {precision} (NumPy reference of the C)"
    console.print(_summary_table(metrics, f"evaluation of {policy}{at}"))
    for region, fb in metrics.get("policy_with_fallback", {}).items():
        console.print(f"{region}, with MPC fallback: success {fb['success_rate']:.4g}, fallback rate "
                      f"{fb['fallback_rate']:.4g} of steps, {fb['episodes_with_fallback']} of {fb['episodes']} episodes")
    console.print(f"report: {out / 'report.html'}")


def _seq_default(name: str):
    from ampc.safety.config import SequencePolicyConfig

    return _default(SequencePolicyConfig, name)


def _eval_default(name: str):
    from ampc.evaluate.config import EvaluationConfig

    return _default(EvaluationConfig, name)


@app.command(name="train-sequence")
def train_sequence(
    data: Path = typer.Option(..., "--data", help="A data set of control sequences (`ampc collect --sequence`)."),
    out: Path = typer.Option(..., "--out", help="Policy folder to write (refused if it exists)."),
    hidden: str = typer.Option(",".join(map(str, _seq_default("hidden"))), "--hidden", help="Comma-separated hidden-layer widths."),
    epochs: int = typer.Option(_seq_default("epochs"), "--epochs", min=1, help="Training epochs."),
    seed: int = typer.Option(_seq_default("seed"), "--seed", help="Seed of the initial weights and the shuffling."),
    quiet: bool = QUIET,
) -> None:
    """Train a sequence policy (the MPC's whole control sequence, N * nu outputs) by BC, for `ampc safety`."""
    from ampc.safety.sequence import SequencePolicyConfig, train_sequence_policy

    try:
        widths = tuple(int(h) for h in hidden.split(",") if h.strip())
    except ValueError:
        raise AmpcError(f"--hidden must be comma-separated integers, got {hidden!r}") from None
    policy = train_sequence_policy(data, out, SequencePolicyConfig(hidden=widths, epochs=epochs, seed=seed),
                                   progress=not quiet)
    console.print(f"wrote the sequence policy {out} ({policy.spec.nx}-{'-'.join(map(str, widths))}-"
                  f"{policy.spec.output_width}, horizon {policy.spec.sequence_horizon})")


@app.command()
def safety(
    policy: Path = typer.Option(..., "--policy", help="A sequence policy folder (`ampc train-sequence`)."),
    out: Path = typer.Option(..., "--out", help="Folder for metrics.json (refused if it holds one)."),
    episodes_inside: int = typer.Option(_eval_default("episodes_inside"), "--episodes-inside", min=1, help="Closed-loop episodes from inside the box (the evaluator's starts)."),
    steps: int = typer.Option(_eval_default("steps"), "--steps", min=1, help="Steps per episode."),
    seed: int = typer.Option(_eval_default("seed"), "--seed", help="Seed of the evaluator's initial states."),
    monitor: bool = typer.Option(False, "--monitor", help="Also run the network under the MPC-fallback monitor (MPC solves online)."),
    workers: Optional[int] = WORKERS,
) -> None:
    """Closed loop of the safety-augmented sequence policy (ampc.safety.sequence) beside the network and the MPC."""
    from ampc.evaluate import EvaluationConfig
    from ampc.evaluate.sequence_safety import evaluate_sequence_safety
    from ampc.plants import load_plant
    from ampc.policy import load_policy
    from ampc.ocp import OCP
    from ampc.teacher import MPCTeacher

    if (out / "metrics.json").exists():
        raise AmpcError(f"{out / 'metrics.json'} exists: choose another --out")
    pol = load_policy(policy)
    plant = load_plant(pol.spec.plant_ref or pol.spec.plant)
    cfg = EvaluationConfig(episodes_inside=episodes_inside, episodes_outside=0, steps=steps, seed=seed, workers=workers)
    horizon = pol.spec.sequence_horizon  # the MPC the network imitates predicts this many controls
    ocp = OCP(plant, horizon=horizon) if horizon else OCP(plant)
    metrics = evaluate_sequence_safety(pol, MPCTeacher.shared(ocp), cfg, monitor=monitor)
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    table = Table(title=f"safety-augmented sequence policy {policy} ({steps} steps, inside starts)", title_justify="left")
    for col in ("controller", "success", "success (holdable)", "episodes leaving 1.05 B", "accepted", "fallback"):
        table.add_column(col, justify="right")
    fmt = lambda v: "-" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v)  # noqa: E731
    for name, m in metrics["inside"].items():
        if isinstance(m, dict):
            table.add_row(name, fmt(m["success_rate"]), fmt(m["success_rate_holdable"]), fmt(m["violation_episodes"]),
                          fmt(m.get("accepted_rate")), fmt(m.get("fallback_rate")))
    console.print(table)
    console.print(f"metrics: {out / 'metrics.json'}")


@app.command()
def validate(
    policy: str = typer.Option(..., "--policy", help="A run directory or policy folder, or `mpc` to validate the teacher itself."),
    out: Path = typer.Option(..., "--out", help="Directory for validation.json, failing_states.parquet and report.html."),
    samples: int = typer.Option(..., "--samples", help="Independent initial states (episodes) N."),
    confidence: float = typer.Option(0.99, "--confidence", help="Confidence 1 - delta of the lower bounds, in (0, 1)."),
    margin: float = typer.Option(0.01, "--margin", help="Hoeffding margin for samples_needed: N >= ln(1/delta) / (2 margin^2)."),
    region: str = typer.Option("inside", "--region", help="Initial states: inside the training box, or outside it (in 1.5x the box)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the initial states (a stream no learner or evaluation uses)."),
    steps: Optional[int] = typer.Option(None, "--steps", help="Steps per episode (default: the config's evaluation steps)."),
    fallback: bool = typer.Option(False, "--fallback", help="Validate the policy with the MPC as fallback (ampc.safety)."),
    lookahead: int = LOOKAHEAD,
    holdable_horizon: Optional[int] = typer.Option(None, "--holdable-horizon", help="Steps of the check whether any controller could hold a failing inside start in 1.05x the box (default: the config's; 0 skips)."),
    against: Optional[Path] = typer.Option(None, "--against", help="Another validation's --out folder on the same starts (the MPC's): pair the two start by start (starts lost and gained, closed-loop cost ratios)."),
    config: Optional[Path] = CONFIG, teacher: Optional[str] = TEACHER,
    workers: Optional[int] = WORKERS, backend: str = BACKEND, address: Optional[str] = ADDRESS, quiet: bool = QUIET,
    force: bool = typer.Option(False, "--force", help="Replace a validation already in --out instead of refusing."),
) -> None:
    """Statistical validation: success rate from N random initial states, with Hoeffding and Clopper-Pearson lower bounds."""
    from ampc.run.saved import validate_run
    from ampc.safety import SafetyConfig

    r = validate_run(policy, out, samples=samples, confidence=confidence, region=region, seed=seed, margin=margin,
                     fallback=fallback, steps=steps, config=config, workers=workers, backend=backend, address=address,
                     progress=not quiet, holdable_horizon=holdable_horizon, teacher=teacher,
                     safety=SafetyConfig(lookahead=lookahead) if fallback else None, against=against, force=force)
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
    cost = r.get("closed_loop_cost")
    if cost:
        rows.append(("closed-loop cost: median / p95 / sum", f"{cost['median']:.4g} / {cost['p95']:.4g} / {cost['sum']:.4g}"))
    for key, label in (("episodes_outside_box", "episodes outside the box after entering it"),
                       ("episodes_violating_path", "episodes violating a path constraint")):
        if key in (r.get("constraint_violations") or {}):
            rows.append((label, r["constraint_violations"][key]))
    cmp = r.get("comparison")
    if cmp:
        rows.append(("starts lost / gained (against --against)", f"{cmp['lost']} / {cmp['gained']}"))
        ratio = cmp.get("cost_ratio") or {}
        priced = cmp.get("cost_with_penalty_ratio") or {}
        for label, part in (("cost ratio (median / p95 / of the sums)", ratio),
                            ("... on the starts both succeed on", ratio.get("both_succeed") or {}),
                            ("cost + soft-constraint penalties, ratio", priced)):
            if part.get("median") is not None:
                rows.append((label, f"{part['median']:.4f} / {part['p95']:.4f} / {part['sum']:.4f}"))
    for name, entry in (r.get("by_parameter") or {}).items():  # per bin of each parameter's range
        for b in entry["bins"]:
            held = b.get("success_rate_holdable")
            rows.append((f"{name} in [{b['low']:.4g}, {b['high']:.4g}]: success"
                         + (" (on holdable starts)" if "holdable" in b else ""),
                         f"{b['successes']}/{b['samples']}" + (f" ({held:.4g})" if held is not None else "")))
    for name, value in rows:
        table.add_row(name, str(value))
    console.print(table)
    console.print(f"report: {out / 'report.html'}")


config_app = typer.Typer(help="The experiment configuration: every key and its default.", no_args_is_help=True,
                         rich_markup_mode=None)
app.add_typer(config_app, name="config")


@config_app.command("show")
def config_show(
    learner: Optional[str] = typer.Option(None, "--learner", help="Only the tables this learner reads (default: every table)."),
    config: Optional[Path] = CONFIG, set_: Optional[list[str]] = SET,
) -> None:
    """Print the full configuration as TOML, every key with its meaning: the defaults, or a config file with overrides applied."""
    _preflight(config, set_)
    from ampc.learners import registry
    from ampc.run.config import ExperimentConfig, explained_toml

    if learner is not None and learner not in registry():
        raise AmpcError(f"unknown learner {learner!r}: use one of {', '.join(registry())}")
    if config is None and not set_:
        cfg = ExperimentConfig(learner=learner) if learner else ExperimentConfig()
    else:
        cfg = _load_experiment(config, learner, overrides=set_)
    sys.stdout.write(explained_toml(cfg, learner))


@app.command()
def export(
    policy: Path = typer.Option(..., "--policy", help="A run directory (with policy/) or a policy folder."),
    format: str = typer.Option(..., "--format", help="onnx (policy.onnx + policy.json) or c (C99 source, header, example main.c, Makefile)."),
    out: Path = typer.Option(..., "--out", help="Directory to write the exported files into (created if needed)."),
    precision: str = typer.Option("float32", "--precision", help="C only: float32, or int16 / int8 (post-training quantized, integer-only inner loops; calibrated on states of 1.5x the box unless --calibration)."),
    calibration: Optional[Path] = typer.Option(None, "--calibration", help="A data set (from `ampc collect`) whose states calibrate the quantized activations."),
) -> None:
    """Export a trained policy for deployment: ONNX, or dependency-free C99 (float or quantized) with test vectors, an example, a Makefile and Cortex-M targets."""
    from ampc.export import PRECISIONS, export_policy

    if precision not in PRECISIONS:
        raise AmpcError(f"unknown precision {precision!r}: use one of {', '.join(PRECISIONS)}")
    from ampc.run.saved import calibration_params_of, calibration_states_of

    states = calibration_states_of(calibration)  # the same calibration as `ampc evaluate --precision`
    params = None
    if calibration is not None:  # a parametric policy's calibration rows take their parameters too
        from ampc.policy.sidecar import read_sidecar, resolve_policy_dir

        names = read_sidecar(resolve_policy_dir(policy)).get("spec", {}).get("parameter_names", [])
        params = calibration_params_of(calibration, names)
    for path in export_policy(policy, out, format=format.lower(), precision=precision, calibration=states,
                              calibration_params=params):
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
    from ampc.run.reproduce import reproduce as run_reproduce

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
    from ampc.run.build import demo_config
    from ampc.run.experiment import run_experiment

    console.print(f"ampc demo: DAgger on the bicycle at a small scale, into {out.resolve()} (a rerun resumes "
                  "there; --out names another folder)", soft_wrap=True)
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

    from ampc.run.reproduce import configs_dir

    root = configs_dir().parent.parent
    if not (root / "benchmarks" / "__main__.py").exists():
        raise AmpcError("benchmarks/ not found: run ampc bench from a checkout of the ampc repository")
    code = subprocess.call([sys.executable, "-m", "benchmarks", *(["--quick"] if quick else [])], cwd=root)
    if code:
        raise AmpcError(f"a benchmark failed (exit {code}); see its output above")


_register_learner_commands()


_TERMINATED: list[bool] = []


def _on_sigterm(signum, frame) -> None:
    """SIGTERM is handled as Ctrl-C is (work in flight stops, finished chunks stay), then exit 143."""
    _TERMINATED.append(True)
    raise KeyboardInterrupt


def main() -> None:
    """Entry point: user mistakes print one line and exit non-zero, without a traceback."""
    import signal

    from rich.markup import escape

    signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        app()  # standalone mode: usage errors print a short message and exit 2
    except AmpcError as exc:
        err_console.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False, soft_wrap=True)
        sys.exit(2)
    except OSError as exc:  # a file system fault the library did not turn into its own error
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        err_console.print(f"[bold red]error:[/] {escape(str(exc.strerror or exc))}{escape(where)}; check the path and free space, "
                          "then rerun (finished chunks are kept)", highlight=False, soft_wrap=True)
        sys.exit(2)
    except KeyboardInterrupt:
        _interrupted()
    except SystemExit as exc:  # Typer turns Ctrl-C into a silent exit 130 (click: "Aborted!", 1)
        if exc.code == 130 or _TERMINATED:
            _interrupted()
        raise


def _interrupted() -> None:
    what, code = ("terminated", 143) if _TERMINATED else ("interrupted", 130)
    err_console.print(f"[bold red]{what}[/]: finished chunks are saved; rerun the same command to resume",
                      soft_wrap=True)
    sys.exit(code)


if __name__ == "__main__":
    main()
