"""Run one experiment (a config) into a run directory: data, learner, evaluation, report.

Run directory (SPEC section 6)::

    RUN/config.toml        the configuration as run
    RUN/policy/            policy.safetensors, policy.json, policy.onnx (the final policy)
    RUN/train_log.csv      per-epoch log (for DAgger: every iteration, with an iteration column)
    RUN/metrics.json       SPEC section 5 metrics of the final policy
    RUN/plots/*.png        MPC-vs-network state plots (inside, outside); RMSE per iteration
    RUN/report.html        all of it, self-contained
    RUN/iterations/itNN/   DAgger: each iteration's policy, training log and metrics

Data sets of MPC rollouts live under ``data_root`` (default ``RUN/data``) and are shared between
experiments that use the same plant, teacher, seed and episode length.
"""

from __future__ import annotations

import csv
import hashlib
import json
import shutil
import time
from pathlib import Path

from ampc.config import ExperimentConfig
from ampc.data import Dataset
from ampc.data.dataset import atomic_write_text
from ampc.errors import AmpcError
from ampc.parallel import Executor, make_executor
from ampc.plants import Plant, load_plant
from ampc.policy import Policy, load_policy, numpy_runtime


def _short_hash(obj: object) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:10]


def rollout_dataset(data_root: Path, plant: Plant, config: ExperimentConfig) -> Dataset:
    """The shared data set of MPC rollouts for this plant, teacher, region, seed and length."""
    d = config.data
    spec = {"job": "mpc_rollouts", "plant": config.plant, "steps": d.steps, "region": d.region,
            "seed": config.seed, "chunk_episodes": d.chunk_episodes, "mpc": config.mpc.model_dump()}
    name = f"rollouts-{plant.name}-{d.region}-seed{config.seed}-{_short_hash(spec)}"
    return Dataset.create(data_root / name, plant, config=spec)


def perturbed_dataset(data_root: Path, plant: Plant, config: ExperimentConfig) -> Dataset:
    d = config.data
    spec = {"job": "perturbed", "plant": config.plant, "steps": d.steps, "region": d.region, "seed": config.seed,
            "sigma": config.perturb.sigma, "chunk_episodes": d.chunk_episodes, "mpc": config.mpc.model_dump()}
    name = f"perturbed-{plant.name}-sigma{config.perturb.sigma:g}-seed{config.seed}-{_short_hash(spec)}"
    return Dataset.create(data_root / name, plant, config=spec)


def new_policy_factory(plant: Plant, config: ExperimentConfig):
    def make() -> Policy:
        import torch

        torch.manual_seed(config.seed)
        return Policy.from_plant(plant, hidden=tuple(config.policy.hidden), activation=config.policy.activation)

    return make


def evaluate_policy(policy, plant: Plant, config: ExperimentConfig, out: Path, *, executor: Executor,
                    title: str, plots: bool = True, safety=None) -> dict:
    """Evaluate with the one evaluator, write ``metrics.json`` and the state plots into ``out``.

    ``policy`` is a :class:`~ampc.policy.Policy` (its batch-1 latency is timed on the NumPy
    runtime of its weights, what a controller loop runs), a batch controller, or ``"mpc"``.
    ``safety`` (a :class:`ampc.safety.SafetyConfig`) also evaluates the policy with the MPC as fallback.
    """
    from ampc.evaluate import evaluate, json_ready, plot_state_comparison

    out.mkdir(parents=True, exist_ok=True)
    policy_act, timing_act = policy, None
    if isinstance(policy, Policy):
        policy_act, timing_act = policy.act, numpy_runtime(policy).act
    ev = evaluate(policy_act, plant, config.mpc.build(), config.evaluation.build(executor.workers), executor=executor,
                  safety=safety, timing_act=timing_act)
    metrics = json_ready(dict(ev))
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2))
    if plots:
        (out / "plots").mkdir(exist_ok=True)
        for region in ev.rollouts:
            plot_state_comparison(plant, ev.episode(region, "mpc"), ev.episode(region, "policy"),
                                  out / "plots" / f"states_{region}.png",
                                  title=f"{title}: MPC vs network from an {region} initial state")
    return metrics


def _figures(run: Path) -> list[tuple[Path, str]]:
    captions = {"states_inside": "MPC vs network, initial state inside the training box",
                "states_outside": "MPC vs network, initial state outside the training box",
                "rmse_by_iteration": "Control RMSE on the policy's own states per DAgger iteration"}
    return [(p, captions.get(p.stem, p.stem)) for p in sorted((run / "plots").glob("*.png"))]


def write_run_report(run: Path, config: ExperimentConfig, metrics: dict, extra_tables: list | None = None) -> Path:
    from ampc.evaluate import metrics_tables, write_report

    tables = list(extra_tables or []) + metrics_tables(metrics)
    return write_report(run, title=f"ampc: {config.name} ({config.learner}, {config.plant})",
                        config_toml_text=config.to_toml(), metrics=tables, figures=_figures(run))


def _run_data_config(path: Path, job: str, config: ExperimentConfig) -> dict:
    """The config recorded in a run's own data set: ``config`` itself, or the one already recorded
    in ``path`` when it is the same experiment (parsed, with defaults; the name aside), so that a
    data set written before a defaulted key existed, or under another run name, resumes."""
    from ampc.config import parse_config

    wanted = {"job": job, "config": config.model_dump()}
    manifest = path / "manifest.json"
    if manifest.is_file():
        recorded = json.loads(manifest.read_text()).get("config") or {}
        try:
            same = (recorded.get("job") == job
                    and parse_config(recorded["config"]).model_copy(update={"name": config.name}) == config)
        except (AmpcError, KeyError, TypeError, AttributeError):
            same = False
        if same:
            return recorded
    return wanted


WALL_TIME = "wall_time.json"


def add_wall_time(run: Path, seconds: float, *, new_run: bool = True) -> None:
    """Add one invocation's wall time to ``run/wall_time.json`` (a resumed run's total is the sum
    over its invocations, so a rerun that only resumes does not pass for the run's cost).

    ``new_run`` says whether this invocation began the run.  A run resumed without a
    ``wall_time.json`` (begun before runs recorded it) gets a record marked ``"complete": false``:
    its earlier invocations' time is unknown."""
    path = Path(run) / WALL_TIME
    if path.is_file():
        record = json.loads(path.read_text())
    else:
        record = {"seconds": 0.0, "invocations": 0, "complete": bool(new_run)}
    record = {**record, "seconds": round(record["seconds"] + seconds, 1), "invocations": record["invocations"] + 1}
    atomic_write_text(path, json.dumps(record))


def wall_time(run: Path) -> float | None:
    """The run's total wall time over its invocations (``None`` if it never recorded one, or if
    its record is incomplete: the run began before it recorded wall times)."""
    path = Path(run) / WALL_TIME
    if not path.is_file():
        return None
    record = json.loads(path.read_text())
    return record["seconds"] if record.get("complete", True) else None


def _same_config(path: Path, config: ExperimentConfig) -> bool:
    """Whether the run's ``config.toml`` is ``config``: compared as parsed configs, so that a run
    written before a section or key with a default was added still matches (and resumes)."""
    from ampc.config import load_config

    if path.read_text() == config.to_toml():
        return True
    try:
        return load_config(path) == config
    except AmpcError:
        return False


def run_experiment(
    config: ExperimentConfig, out: str | Path, *, data_root: str | Path | None = None,
    executor: Executor | None = None, workers: int | None = None, backend: str = "local",
    address: str | None = None, progress: bool = True,
) -> dict:
    """Run ``config`` into the run directory ``out``; returns the final metrics (resumable)."""
    from ampc.learners.bc import behaviour_cloning
    from ampc.learners.perturbed import perturbed_behaviour_cloning

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    config_path = out / "config.toml"
    new_run = not config_path.exists()
    if config_path.exists() and not _same_config(config_path, config):
        raise AmpcError(f"{out} holds a run with another configuration; choose another --out")
    atomic_write_text(config_path, config.to_toml())
    if config.learner in ("bc", "perturbed") and (out / "metrics.json").exists() and (out / "policy").is_dir():
        # finished in an earlier run with this very config (checked above): nothing to redo
        load_policy(out / "policy")  # refuses a damaged policy
        return json.loads((out / "metrics.json").read_text())
    data_root = Path(data_root) if data_root is not None else out / "data"
    plant = load_plant(config.plant)
    teacher = config.mpc.build()
    train_config = config.train.build(config.seed)
    own_executor = executor is None
    executor = executor or make_executor(workers, backend, address)
    started = time.perf_counter()
    try:
        if config.learner == "dagger":
            return _run_dagger(config, out, plant, teacher, train_config, executor, progress, started)
        if config.learner == "falsify":
            return _run_falsify(config, out, plant, teacher, train_config, executor, progress, started)
        policy = new_policy_factory(plant, config)()
        rollouts = rollout_dataset(data_root, plant, config)
        common = dict(plant=plant, teacher=teacher, policy=policy, train_config=train_config,
                      episodes=config.data.episodes, steps=config.data.steps, region=config.data.region,
                      seed=config.seed, validation_fraction=config.data.validation_fraction,
                      chunk_episodes=config.data.chunk_episodes, executor=executor,
                      log_path=out / "train_log.csv", progress=progress)
        if config.learner == "bc":
            result = behaviour_cloning(dataset=rollouts, **common)
            trained_on = rollouts
        else:
            trained_on = perturbed_dataset(data_root, plant, config)
            result = perturbed_behaviour_cloning(bc_dataset=rollouts, perturbed_dataset=trained_on,
                                                 sigma=config.perturb.sigma,
                                                 include_clean=config.perturb.include_clean, **common)
        from ampc.learners.common import save

        save(policy, out / "policy", dataset=trained_on, result=result)
        metrics = evaluate_policy(policy, plant, config, out, executor=executor, title=config.name)
        metrics["run"] = {"seconds": round((wall_time(out) or 0.0) + time.perf_counter() - started, 1), "learner": config.learner,
                          "train_loss": result.train_loss, "val_loss": result.val_loss,
                          "labels": trained_on.rows}
        atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2))
        write_run_report(out, config, metrics)
        return metrics
    finally:
        if own_executor:
            executor.close()
        add_wall_time(out, time.perf_counter() - started, new_run=new_run)


def _run_dagger(config, out, plant, teacher, train_config, executor, progress, started) -> dict:
    from ampc.evaluate import REPORT_TABLE1, plot_rmse_by_iteration
    from ampc.learners.dagger import beta_schedule, dagger

    dc = config.dagger
    dataset = Dataset.create(out / "data", plant, config=_run_data_config(out / "data", "dagger", config))
    last = dc.iterations

    def on_iteration(i: int, policy: Policy, info: dict) -> None:
        if i % dc.evaluate_every == 0 or i == last:
            it = out / "iterations" / f"it{i:02d}"
            evaluate_policy(policy, plant, config, it, executor=executor, title=f"{config.name} iteration {i}",
                            plots=i in (0, last // 2, last))

    policy = dagger(
        plant=plant, teacher=teacher, dataset=dataset, new_policy=new_policy_factory(plant, config),
        train_config=train_config, run_dir=out, iterations=dc.iterations, d0_episodes=dc.d0_episodes,
        episodes_per_iteration=dc.episodes_per_iteration, steps=dc.steps, beta=beta_schedule(dc.beta),
        retrain=dc.retrain, rollout_region=dc.rollout_region,
        validation_fraction=config.data.validation_fraction, max_box_scale=dc.max_box_scale,
        seed=config.seed, chunk_episodes=config.data.chunk_episodes, executor=executor,
        on_iteration=on_iteration, progress=progress,
    )
    metrics = _publish_final(out, last)
    per_iter = dagger_table(out)
    metrics["dagger"] = per_iter
    metrics["run"] = {"seconds": round((wall_time(out) or 0.0) + time.perf_counter() - started, 1), "learner": "dagger", "labels": dataset.rows}
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2))
    its = [r["iteration"] for r in per_iter]
    plot_rmse_by_iteration(its, {"inside": [r["rmse_inside"] for r in per_iter],
                                 "outside": [r["rmse_outside"] for r in per_iter]},
                           out / "plots" / "rmse_by_iteration.png", reference=REPORT_TABLE1)
    _merge_train_logs(out, last)
    rows = [[r["iteration"], r["labels"], r["rmse_inside"], r["rmse_outside"], r["success_inside"],
             r["success_outside"], REPORT_TABLE1.get(r["iteration"])] for r in per_iter]
    table = ("DAgger: RMSE on the policy's own states per iteration (report: Table 1)",
             ["iteration", "labels", "RMSE inside", "RMSE outside", "success inside", "success outside", "report"], rows)
    write_run_report(out, config, metrics, extra_tables=[table])
    load_policy(out / "policy")  # the copy is intact
    return metrics


def _publish_final(out: Path, last: int) -> dict:
    """Copy iteration ``last``'s policy and plots to the top of the run directory; its metrics."""
    final = out / "iterations" / f"it{last:02d}"
    if (out / "policy").exists():
        shutil.rmtree(out / "policy")
    shutil.copytree(final / "policy", out / "policy")
    (out / "plots").mkdir(exist_ok=True)
    for png in (final / "plots").glob("*.png"):
        shutil.copy(png, out / "plots" / png.name)
    return json.loads((final / "metrics.json").read_text())


def _run_falsify(config, out, plant, teacher, train_config, executor, progress, started) -> dict:
    from ampc.learners.falsify import counterexample_guided, last_round

    fc = config.falsify
    dataset = Dataset.create(out / "data", plant, config=_run_data_config(out / "data", "falsify", config))
    it_dir = lambda i: out / "iterations" / f"it{i:02d}"  # noqa: E731

    def evaluate_round(i: int, policy: Policy) -> None:
        evaluate_policy(policy, plant, config, it_dir(i), executor=executor, title=f"{config.name} round {i}")

    counterexample_guided(
        plant=plant, teacher=teacher, dataset=dataset, new_policy=new_policy_factory(plant, config),
        train_config=train_config, run_dir=out, falsifier=fc.build(), rounds=fc.rounds, d0_episodes=fc.d0_episodes,
        d0_steps=config.data.steps, max_counterexamples=fc.max_counterexamples, retrain=fc.retrain,
        validation_fraction=config.data.validation_fraction, max_box_scale=fc.max_box_scale, seed=config.seed,
        chunk_episodes=config.data.chunk_episodes, executor=executor, progress=progress,
        on_round=lambda i, policy, info: evaluate_round(i, policy) if i % fc.evaluate_every == 0 else None,
    )
    last = last_round(out)
    # every k-th round and the last one that trained a policy (also those a resumed run skipped)
    for i in sorted(json.loads((out / "state.json").read_text())["finished"]):
        if (i % fc.evaluate_every == 0 or i == last) and not (it_dir(i) / "metrics.json").exists():
            evaluate_round(i, load_policy(it_dir(i) / "policy"))
    metrics = _publish_final(out, last)
    per_round = falsify_table(out)
    metrics["falsify"] = per_round
    metrics["run"] = {"seconds": round((wall_time(out) or 0.0) + time.perf_counter() - started, 1), "learner": "falsify", "labels": dataset.rows,
                      "last_round": last, "stopped_at": per_round[-1]["round"] if not per_round[-1]["trained"] else None}
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2))
    _merge_train_logs(out, last)
    write_run_report(out, config, metrics, extra_tables=[falsify_report_table(per_round)])
    load_policy(out / "policy")  # the copy is intact
    return metrics


#: Columns of the per-round table of a counterexample-guided run (keys of :func:`falsify_table`'s rows).
FALSIFY_COLUMNS = ("round", "counterexamples", "by_gradient", "candidates_tried", "labels_added", "labels",
                   "rmse_inside", "rmse_outside", "success_inside", "success_outside")


def falsify_table(run: Path) -> list[dict]:
    """One row per round of a counterexample-guided run: what the falsifier found, and the policy after.

    The round at which the falsifier found nothing (if any) is the last row, with ``trained`` false;
    the metrics are ``None`` for rounds that were not evaluated.
    """
    state = json.loads((run / "state.json").read_text())
    evaluated = {r["iteration"]: r for r in dagger_table(run)}
    rows = []
    for key in sorted(state.get("iterations", {}), key=int):
        info, i = state["iterations"][key], int(key)
        ev = evaluated.get(i, {})
        rows.append({"round": i, "trained": i in state["finished"], "counterexamples": info.get("counterexamples", 0),
                     "by_gradient": info.get("by_gradient", 0), "candidates_tried": info.get("candidates_tried", 0),
                     "labels_added": info.get("labels_added", 0),
                     "labels": info.get("train_size", 0) + info.get("validation_size", 0),
                     **{k: ev.get(k) for k in ("rmse_inside", "rmse_outside", "success_inside", "success_outside")}})
    return rows


def falsify_report_table(rows: list[dict], caption: str | None = None) -> tuple:
    """The per-round rows as a report table."""
    return (caption or "Counterexample-guided learning: counterexamples found per round and the policy trained after",
            [c.replace("_", " ") for c in FALSIFY_COLUMNS], [[r[c] for c in FALSIFY_COLUMNS] for r in rows])


def dagger_table(run: Path) -> list[dict]:
    """One row per evaluated DAgger iteration of a run directory."""
    state = json.loads((run / "state.json").read_text())
    rows = []
    for it_dir in sorted((run / "iterations").glob("it*")):
        mfile = it_dir / "metrics.json"
        if not mfile.exists():
            continue
        i = int(it_dir.name[2:])
        m = json.loads(mfile.read_text())
        info = state.get("iterations", {}).get(str(i), {})
        pol = m["policy"]
        rows.append({
            "iteration": i, "labels": info.get("train_size", 0) + info.get("validation_size", 0),
            "rmse_inside": pol.get("inside", {}).get("rmse_policy_states"),
            "rmse_outside": pol.get("outside", {}).get("rmse_policy_states"),
            "success_inside": pol.get("inside", {}).get("success_rate"),
            "success_outside": pol.get("outside", {}).get("success_rate"),
        })
    return rows


def _merge_train_logs(out: Path, last: int) -> None:
    rows = []
    for i in range(last + 1):
        log = out / "iterations" / f"it{i:02d}" / "train_log.csv"
        if log.exists():
            with log.open() as f:
                for row in csv.DictReader(f):
                    rows.append({"iteration": i, **row})
    if rows:
        with (out / "train_log.csv").open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)


def train_on_dataset(config: ExperimentConfig, data: str | Path, out: str | Path, *, workers: int | None = None,
                     backend: str = "local", address: str | None = None, progress: bool = True) -> dict:
    """BC on an existing data set (every successful row), then evaluation and report."""
    from ampc.learners.common import fit, save, split_by_episode

    out = Path(out)
    dataset = Dataset.open(data)
    plant = load_plant(config.plant)
    if dataset.manifest["plant"] != plant.describe():
        from ampc.errors import AmpcError

        raise AmpcError(f"{data} holds data of plant {dataset.manifest['plant']['name']!r}, not {config.plant!r}; "
                        "pass --config with the right plant")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.toml", config.to_toml())
    policy = new_policy_factory(plant, config)()
    split = split_by_episode(dataset.table(), plant.state_names, plant.control_names, config.data.validation_fraction)
    result = fit(policy, split, config.train.build(config.seed), log_path=out / "train_log.csv", progress=progress)
    save(policy, out / "policy", dataset=dataset, result=result)
    with make_executor(workers, backend, address) as executor:
        metrics = evaluate_policy(policy, plant, config, out, executor=executor, title=config.name)
    metrics["run"] = {"learner": "bc", "train_loss": result.train_loss, "val_loss": result.val_loss,
                      "labels": dataset.rows, "data": str(data)}
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2))
    write_run_report(out, config, metrics)
    return metrics


def load_run_policy(policy_path: str | Path, config: str | Path | None = None,
                    evaluation: dict | None = None) -> tuple[Policy, Path, ExperimentConfig, Plant]:
    """A saved policy and the experiment it belongs to.

    :param policy_path: a run directory (with ``policy/`` and ``config.toml``) or a policy folder.
    :param config: experiment TOML for the teacher and evaluation settings (default: the run's
        ``config.toml``, else the defaults for the policy's plant).
    :param evaluation: overrides of the config's ``[evaluation]`` section.
    :returns: ``(policy, policy folder, config, plant)``.
    """
    from ampc.config import load_config
    from ampc.errors import AmpcError

    policy_path = Path(policy_path)
    from ampc.export import resolve_policy_dir

    policy_dir = resolve_policy_dir(policy_path)
    policy = load_policy(policy_dir)
    if config is None and (policy_path / "config.toml").exists():
        config = policy_path / "config.toml"
    cfg = load_config(config) if config is not None else ExperimentConfig(plant=policy.spec.plant)
    if evaluation:
        cfg = cfg.with_updates(evaluation=evaluation)
    plant = load_plant(cfg.plant)
    if tuple(plant.state_names) != tuple(policy.spec.state_names):
        raise AmpcError(f"the policy's states {policy.spec.state_names} are not plant {cfg.plant!r}'s {plant.state_names}")
    return policy, policy_dir, cfg, plant


def evaluate_run(policy_path: str | Path, out: str | Path, *, config: str | Path | None = None,
                 evaluation: dict | None = None, workers: int | None = None, backend: str = "local",
                 address: str | None = None, safety=None) -> dict:
    """Evaluate a saved policy (a run directory or a policy folder) into ``out``.

    ``safety`` (a :class:`ampc.safety.SafetyConfig`) also evaluates it with the MPC as fallback.
    """
    policy, _, cfg, plant = load_run_policy(policy_path, config, evaluation)
    out = Path(out)
    with make_executor(workers, backend, address) as executor:
        metrics = evaluate_policy(policy, plant, cfg, out, executor=executor, title=f"{cfg.name} (evaluation)",
                                  safety=safety)
    atomic_write_text(out / "config.toml", cfg.to_toml())
    write_run_report(out, cfg, metrics)
    return metrics


def demo_config() -> ExperimentConfig:
    """DAgger on the bicycle, small enough for a few minutes on two cores."""
    return ExperimentConfig(name="demo", learner="dagger").with_updates(
        data={"steps": 100},
        dagger={"iterations": 5, "episodes_per_iteration": 20, "steps": 100, "d0_episodes": 100,
                "evaluate_every": 1},
        evaluation={"episodes_inside": 50, "episodes_outside": 50, "steps": 100, "timing_samples": 100},
    )
