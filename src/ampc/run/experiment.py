"""The run layer: one experiment (a config) into a run directory, above every stage.

Run directory::

    RUN/config.toml        the configuration as run
    RUN/policy/            policy.safetensors, policy.json, policy.onnx (the final policy)
    RUN/train_log.csv      per-epoch log (for round learners: every round, with an iteration column)
    RUN/metrics.json       the evaluation's metrics of the final policy
    RUN/plots/*.png        MPC-vs-network state plots (inside, outside); RMSE per round
    RUN/report.html        all of it, self-contained
    RUN/iterations/itNN/   round learners (DAgger, the falsifier): each round's policy, log and metrics

Any learner of the registry (:func:`ampc.learners.registry`) runs through :func:`run_experiment`;
the learner supplies its steps, this layer the teacher, data sets, evaluation and the report.
Data sets of teacher rollouts live under ``data_root`` (default ``RUN/data``) and are shared
between experiments with the same teacher, seed and episode length.

A run directory is never overwritten silently (:func:`ampc.run.folders.prepare_run`): the same
experiment resumes, another one is refused unless ``force``.
"""

from __future__ import annotations

import csv
import hashlib
import json
import shutil
import time
from pathlib import Path


from ampc.data import Dataset, check_parameters, read_manifest
from ampc.errors import AmpcError
from ampc.evaluate import plot_rmse_by_iteration
from ampc.files import atomic_write_text
from ampc.learn import resolve_device
from ampc.learners import LearnerResult, LearnerSpec, RunContext, registry
from ampc.learners.common import fit, needs_jacobians, save, training_data
from ampc.learners.rounds import read_state
from ampc.parallel import Executor, make_executor
from ampc.policy import Policy, load_policy
from ampc.run.build import build_teacher, labelling_teacher, new_policy_factory
from ampc.run.config import CORE_SECTIONS, MOVED_TO_OCP, ExperimentConfig, load_config, parse_config, parse_section
from ampc.run.folders import add_wall_time, begin_wall_time, prepare_run, release_run, wall_time
from ampc.run.record import (
    dagger_table, evaluate_policy, round_labels, round_reference, round_table, write_run_report,
)
from ampc.sim import teacher_parameters
from ampc.teacher import Teacher


def _short_hash(obj: object) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:10]


# ---------------------------------------------------------------------- the teacher of a config


# ---------------------------------------------------------------------- evaluation into a folder


def _run_data_config(path: Path, job: str, config: ExperimentConfig) -> dict:
    """The config recorded in a run's own data set: ``config`` itself, or the one already recorded
    in ``path`` when it is the same experiment (parsed, with defaults; the name aside), so that a
    data set written before a defaulted key existed, or under another run name, resumes."""


    wanted = {"job": job, "config": config.to_dict()}
    manifest = path / "manifest.json"
    if manifest.is_file():
        recorded = read_manifest(path).get("config") or {}  # a damaged manifest: one line, what to do
        try:
            same = (recorded.get("job") == job
                    and parse_config(recorded["config"]).with_updates(name=config.name) == config)
        except (AmpcError, KeyError, TypeError, AttributeError, ValueError):
            same = False
        if same:
            return recorded
    return wanted


# ---------------------------------------------------------------------- per-round tables


# ---------------------------------------------------------------------- one experiment
def run_experiment(
    config: ExperimentConfig, out: str | Path, *, data_root: str | Path | None = None,
    executor: Executor | None = None, workers: int | None = None, backend: str = "local",
    address: str | None = None, progress: bool = True, force: bool = False, teacher: Teacher | None = None,
) -> dict:
    """Run ``config`` into the run directory ``out``; returns the final metrics (resumable).

    :param force: replace a run of another configuration in ``out`` (it is removed first).
    :param teacher: the teacher, if already built (default :func:`build_teacher`).
    """
    spec = registry()[config.learner]
    out = Path(out)
    same = lambda path: _same_config(path, config)  # noqa: E731
    prepare_run(out, config.to_toml(), same=same, force=force, check_only=True)  # refuse before slow work
    resolve_device(config.train.device)  # [train] device = "cuda" where there is none: refused before the data
    if (spec.rounds is None and (out / "config.toml").is_file() and same(out / "config.toml")
            and (out / "metrics.json").exists() and (out / "policy").is_dir()):
        # a one-shot learner finished in an earlier run with this very config: nothing to redo
        load_policy(out / "policy")  # refuses a damaged policy
        return json.loads((out / "metrics.json").read_text())
    teacher = teacher or build_teacher(config, progress=progress)
    new_run = prepare_run(out, config.to_toml(), same=same, force=force)
    begin_wall_time(out, new_run=new_run)
    plant = teacher.plant
    # Sobolev training ([train] sobolev_weight or augment_points): the learner's teacher labels with
    # sensitivities (another fingerprint, so other shared data sets) into data sets with their columns;
    # the evaluation keeps the plain teacher
    sensitivities = needs_jacobians(config.train_config())
    labeller = labelling_teacher(teacher) if sensitivities else teacher
    declared = teacher_parameters(teacher)
    data_root = Path(data_root) if data_root is not None else out / "data"
    own_executor = executor is None
    executor = executor or make_executor(workers, backend, address)
    started = time.perf_counter()
    every = spec.evaluate_every(config) if spec.evaluate_every else 1
    last_expected = spec.rounds(config) if spec.rounds else None

    def shared_dataset(kind: str, data_spec: dict) -> Dataset:
        # named by the learner's kind, the plant and a hash of the spec and the teacher (one label map)
        full = {**data_spec, "plant": config.teacher or config.plant, "teacher": labeller.fingerprint()}
        return Dataset.create(data_root / f"{kind}-{plant.name}-{_short_hash(full)}", plant, config=full,
                              parameters=declared, sensitivities=sensitivities)

    def evaluate_round(i: int, policy: Policy, *, plots: bool | None = None) -> None:
        if i % every == 0 or i == last_expected:
            last = last_expected or i
            evaluate_policy(policy, teacher, config, out / "iterations" / f"it{i:02d}", executor=executor,
                            title=f"{config.name} {spec.round_name} {i}",
                            plots=plots if plots is not None else i in (0, last // 2, last),
                            label_budget=round_labels(out, i), progress=progress)

    ctx = RunContext(config=config, teacher=labeller, train_config=config.train_config(), executor=executor,
                     run_dir=out, new_policy=new_policy_factory(plant, config, declared), shared_dataset=shared_dataset,
                     run_dataset=lambda: Dataset.create(out / "data", plant, config=_run_data_config(
                         out / "data", spec.name, config), parameters=declared, sensitivities=sensitivities),
                     evaluate_round=evaluate_round, progress=progress)
    try:
        result: LearnerResult = spec.run(ctx)
        seconds = round((wall_time(out) or 0.0) + time.perf_counter() - started, 1)
        if result.rounds:
            return _finish_rounds(out, config, spec, result, teacher, executor, seconds)

        save(result.policy, out / "policy", dataset=result.dataset, result=result.training)
        metrics = evaluate_policy(result.policy, teacher, config, out, executor=executor, title=config.name,
                                  label_budget=result.dataset.rows, progress=progress)
        training = result.training
        metrics["run"] = {"seconds": seconds, "learner": config.learner, "labels": result.dataset.rows,
                          **({"train_loss": training.train_loss, "val_loss": training.val_loss} if training else {}),
                          **result.info}
        atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2))
        write_run_report(out, config, metrics)
        return metrics
    finally:
        if own_executor:
            executor.close()
        add_wall_time(out, time.perf_counter() - started, new_run=new_run)
        release_run(out)


def _finish_rounds(out: Path, config: ExperimentConfig, spec: LearnerSpec, result: LearnerResult,
                   teacher: Teacher, executor: Executor, seconds: float) -> dict:
    """A round learner's run: evaluate the rounds a resumed run skipped, publish the last one."""

    last = result.last_round
    every = spec.evaluate_every(config) if spec.evaluate_every else 1
    it_dir = lambda i: out / "iterations" / f"it{i:02d}"  # noqa: E731
    for i in sorted(read_state(out)["finished"]):
        if (i % every == 0 or i == last) and not (it_dir(i) / "metrics.json").exists():
            evaluate_policy(load_policy(it_dir(i) / "policy"), teacher, config, it_dir(i), executor=executor,
                            title=f"{config.name} {spec.round_name} {i}", plots=i in (0, last // 2, last),
                            label_budget=round_labels(out, i))
    metrics = _publish_final(out, last)
    rows = round_table(out, spec) if spec.round_columns else dagger_table(out)
    metrics[spec.name] = rows
    metrics["run"] = {"seconds": seconds, "learner": config.learner, "labels": result.dataset.rows, **result.info}
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2))
    evaluated = [r for r in rows if r.get("rmse_inside") is not None or r.get("rmse_outside") is not None]
    plot_rmse_by_iteration([r["iteration"] for r in evaluated],
                           {"inside": [r["rmse_inside"] for r in evaluated],
                            "outside": [r["rmse_outside"] for r in evaluated]},
                           out / "plots" / "rmse_by_iteration.png",
                           reference=round_reference(spec, teacher.plant))
    _merge_train_logs(out, last)
    write_run_report(out, config, metrics, extra_tables=[_rounds_report_table(spec, rows)])
    load_policy(out / "policy")  # the copy is intact
    return metrics


def _same_config(path: Path, config: ExperimentConfig) -> bool:
    """Whether the run's ``config.toml`` is ``config``: compared as parsed configs, so that a run
    written before a section or key with a default was added still matches (and resumes)."""

    if path.read_text() == config.to_toml():
        return True
    try:
        return load_config(path) == config
    except AmpcError:
        return False


def train_on_dataset(config: ExperimentConfig, data: str | Path, out: str | Path, *, workers: int | None = None,
                     backend: str = "local", address: str | None = None, progress: bool = True,
                     force: bool = False) -> dict:
    """BC on an existing data set (every successful row), then evaluation and report.

    The plant (and, where the data set records one, the teacher) comes from the data set's
    manifest unless the config names another, which is refused.
    """

    out = Path(out)
    dataset = Dataset.open(data)
    config = _config_for_dataset(config, dataset, data)
    spec_text = config.to_toml() + f"\n# data = {Path(data).resolve()} ({dataset.content_hash})\n"
    prepare_run(out, spec_text, check_only=True)
    resolve_device(config.train.device)
    teacher = build_teacher(config, progress=progress)
    plant = teacher.plant
    if dataset.manifest["plant"] != plant.describe():
        raise AmpcError(f"{data} holds data of plant {dataset.manifest['plant']['name']!r}, not "
                        f"{config.teacher or config.plant!r}; pass --config with the right plant")
    declared = teacher_parameters(teacher)
    check_parameters(dataset, declared)  # the data set's parameter columns and ranges are the config's
    verify = getattr(dataset, "verify", None)
    if callable(verify):
        verify()
    split = training_data(dataset, plant, config.train_config(), config.data.validation_fraction,
                          [p.name for p in declared])  # bad labels are refused before the run folder exists
    new_run = prepare_run(out, spec_text)
    begin_wall_time(out, new_run=new_run)
    started = time.perf_counter()
    try:
        policy = new_policy_factory(plant, config, declared)()
        result = fit(policy, split, config.train_config(), log_path=out / "train_log.csv", progress=progress,
                     teacher=teacher)
        save(policy, out / "policy", dataset=dataset, result=result)
        with make_executor(workers, backend, address) as executor:
            metrics = evaluate_policy(policy, teacher, config, out, executor=executor, title=config.name,
                                      label_budget=dataset.rows, progress=progress)
        metrics["run"] = {"learner": "bc", "train_loss": result.train_loss, "val_loss": result.val_loss,
                          "labels": dataset.rows, "data": str(data)}
        atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2))
        write_run_report(out, config, metrics)
        return metrics
    finally:
        add_wall_time(out, time.perf_counter() - started, new_run=new_run)
        release_run(out)


def _config_for_dataset(config: ExperimentConfig, dataset: Dataset, data: str | Path) -> ExperimentConfig:
    """``config`` with the plant (and teacher settings) the data set's manifest records, where
    ``config`` left them at their defaults."""
    recorded = dataset.manifest.get("config") or {}
    plant_ref, teacher_ref = recorded.get("plant"), recorded.get("teacher_ref")
    updates: dict = {}
    if isinstance(teacher_ref, str) and not config.teacher:
        updates["teacher"] = teacher_ref
    elif (isinstance(plant_ref, str) and not config.teacher and config.plant == ExperimentConfig().plant
          and plant_ref != config.plant):
        updates["plant"] = plant_ref
    mpc = recorded.get("mpc") if isinstance(recorded.get("mpc"), dict) else None
    ocp = recorded.get("ocp") if isinstance(recorded.get("ocp"), dict) else {}
    if mpc is not None and not updates.get("teacher"):
        # a data set collected before [ocp] existed recorded the horizon, weights and slacks in mpc
        ocp = {**{k: v for k, v in mpc.items() if k in MOVED_TO_OCP}, **ocp}
        mpc = {k: v for k, v in mpc.items() if k not in MOVED_TO_OCP}
        for name, given, raw in (("ocp", config.ocp, ocp), ("mpc", config.mpc, mpc)):
            if given == getattr(ExperimentConfig(), name):
                try:
                    updates[name] = parse_section(CORE_SECTIONS[name][0], {k: v for k, v in raw.items()
                                                                           if v is not None}, name, ())
                except AmpcError:
                    pass
    if not updates:
        return config
    import dataclasses

    return dataclasses.replace(config, **updates)


def _rounds_report_table(spec: LearnerSpec, rows: list[dict]) -> tuple:
    cols = spec.table_columns()
    body = [[r.get(c) for c in cols] + ([spec.reference.get(r["iteration"])] if spec.reference else []) for r in rows]
    head = [c.replace("_", " ") for c in cols] + ([spec.reference_name] if spec.reference else [])
    return (spec.title or f"{spec.name}: RMSE on the policy's own states per {spec.round_name}", head, body)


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


def _publish_final(out: Path, last: int) -> dict:
    """Copy round ``last``'s policy and plots to the top of the run directory; its metrics."""
    final = out / "iterations" / f"it{last:02d}"
    if (out / "policy").exists():
        shutil.rmtree(out / "policy")
    shutil.copytree(final / "policy", out / "policy")
    (out / "plots").mkdir(exist_ok=True)
    for png in (final / "plots").glob("*.png"):
        shutil.copy(png, out / "plots" / png.name)
    return json.loads((final / "metrics.json").read_text())
