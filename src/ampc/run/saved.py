"""Saved runs: a run's policy (at any precision) with its teacher, evaluated or validated into a folder."""

from __future__ import annotations

import json
from pathlib import Path

from ampc.data import Dataset
from ampc.data.sampling import REGIONS
from ampc.errors import AmpcError, DataError
from ampc.evaluate.evaluator import MPC
from ampc.evaluate.parameters import in_policy_order
from ampc.evaluate.validation import (check_confidence, compare_validations, read_validation, samples_needed, validate,
                                     write_validation)
from ampc.export.quantized import PRECISIONS, quantize
from ampc.files import atomic_write_text
from ampc.parallel import make_executor
from ampc.policy import load_policy, sha256_file
from ampc.policy.io import WEIGHTS_FILE
from ampc.policy.sidecar import resolve_policy_dir
from ampc.run.build import build_teacher
from ampc.run.config import ExperimentConfig, load_config
from ampc.run.folders import prepare_run, release_run, writing
from ampc.run.record import evaluate_policy, write_run_report
from ampc.safety import SafetyConfig


# ---------------------------------------------------------------------- a run's policy
def load_run_policy(policy_path: str | Path, config: str | Path | None = None, evaluation: dict | None = None,
                    teacher: str | None = None):
    """A saved policy, the experiment it belongs to and its teacher.

    :param policy_path: a run directory (with ``policy/`` and ``config.toml``) or a policy folder.
    :param config: experiment TOML for the teacher and evaluation settings (default: the run's
        ``config.toml``, else the defaults for the policy's plant).
    :param evaluation: overrides of the config's ``[evaluation]`` section.
    :param teacher: ``module:function`` of a teacher, replacing the config's.
    :returns: ``(policy, policy folder, config, teacher)``.
    """

    policy_path = Path(policy_path)
    policy_dir = resolve_policy_dir(policy_path)
    policy = load_policy(policy_dir)
    if config is None and (policy_path / "config.toml").exists():
        config = policy_path / "config.toml"
    if config is not None:
        cfg = load_config(config)
    else:
        plant_ref = getattr(policy.spec, "plant_ref", None) or policy.spec.plant
        cfg = ExperimentConfig(plant=plant_ref)
    if evaluation:
        cfg = cfg.with_updates(evaluation=evaluation)
    if teacher:
        cfg = cfg.with_updates(teacher=teacher)
    built = build_teacher(cfg)
    plant = built.plant
    if tuple(plant.state_names) != tuple(policy.spec.state_names):
        raise AmpcError(f"the policy's states {list(policy.spec.state_names)} are not the teacher's plant "
                        f"{plant.name!r}'s {list(plant.state_names)}; pass --teacher or --config of its experiment")
    return policy, policy_dir, cfg, built


def evaluate_run(policy_path: str | Path, out: str | Path, *, config: str | Path | None = None,
                 evaluation: dict | None = None, workers: int | None = None, backend: str = "local",
                 address: str | None = None, safety=None, teacher: str | None = None, force: bool = False,
                 precision: str = "float32", calibration: str | Path | None = None) -> dict:
    """Evaluate a saved policy (a run directory or a policy folder) into ``out``.

    ``safety`` (a :class:`ampc.safety.SafetyConfig`) also evaluates it with the MPC as fallback.
    ``out`` is refused if it holds another run or evaluation (unless ``force``), and so is an
    evaluation of the same policy at another ``precision``: each precision needs its own ``out``.

    :param precision: ``"float32"`` (the network as trained), or ``"int16"`` / ``"int8"``: the
        policy quantized as ``ampc export --precision`` quantizes it, evaluated through the NumPy
        reference of the integer arithmetic (bit for bit the exported C); see
        :func:`precision_policy`. ``metrics.json`` then records it under ``policy_precision``.
    :param calibration: a data set folder whose states calibrate the quantization (as
        ``ampc export --calibration``); ``None``: the export's default calibration.
    """

    _check_precision(precision, calibration)
    calibration_states = calibration_states_of(calibration)  # a folder that is no data set: refused at once
    out = Path(out)
    prepare_run(out, "", force=force, what="evaluation", config_name="evaluation.toml", check_only=True,
                same=lambda path: True)
    policy, policy_dir, cfg, built = load_run_policy(policy_path, config, evaluation, teacher)
    if out.resolve() == Path(policy_path).resolve() or out.resolve() == Path(policy_dir).resolve():
        raise AmpcError(f"--out {out} is the policy's own folder: choose another folder for the evaluation")
    record = (cfg.to_toml() + f"\n# policy = {Path(policy_dir).resolve()} "
              f"sha256 {sha256_file(Path(policy_dir) / WEIGHTS_FILE)}\n# fallback = {safety is not None}\n")
    if safety is not None and safety.lookahead != 1:  # (the default's record stays as it was: its folders resume)
        record += f"# fallback lookahead = {safety.lookahead}\n"
    controller, described = policy, None
    if precision != "float32":  # a float32 evaluation's record stays as it was (its folder resumes)
        controller = precision_policy(policy, precision, calibration_states,
                                      calibration_params=calibration_params_of(calibration, policy.spec.parameter_names))
        described = _precision_record(controller, calibration)
        # a TOML table, not a comment: a refusal of another precision's folder names it
        record += (f"\n[evaluated_policy]\nprecision = {json.dumps(precision)}\n"
                   f"calibration = {json.dumps(json.dumps(described['calibration'], sort_keys=True))}\n")
    prepare_run(out, record, force=force, what="evaluation", config_name="evaluation.toml")
    try:
        title = f"{cfg.name} (evaluation{'' if described is None else ', ' + precision})"
        with make_executor(workers, backend, address) as executor:
            metrics = evaluate_policy(controller, built, cfg, out, executor=executor, title=title, safety=safety)
        if described is not None:
            metrics["policy_precision"] = described
            atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2))
        atomic_write_text(out / "config.toml", cfg.to_toml())
        extra = None if described is None else [(
            "The evaluated policy: the network quantized as the C export computes it",
            ["precision", "controller", "calibration"],
            [[precision, described["controller"], described["calibration"].get("source", "")]])]
        write_run_report(out, cfg, metrics, extra_tables=extra)
        return metrics
    finally:
        release_run(out)


def _check_precision(precision: str, calibration: str | Path | None) -> None:
    """Refuse an unknown precision, or a calibration where nothing is quantized, before any work."""

    if precision not in PRECISIONS:
        raise AmpcError(f"unknown precision {precision!r}: use one of {', '.join(PRECISIONS)}")
    if calibration is not None and precision == "float32":
        raise AmpcError("--calibration calibrates a quantized policy: pass --precision int16 or int8, "
                        "or drop --calibration")


def calibration_states_of(calibration: str | Path | None):
    """The states ``(n, nx)`` of the data set folder ``calibration`` (every row, failed solves
    too: a calibration needs the states, not the labels), or ``None`` for the default calibration.

    :raises DataError: when the folder is not a data set.
    """
    if calibration is None:
        return None

    states, _ = Dataset.open(calibration).arrays(successful_only=False)
    return states


def calibration_params_of(calibration: str | Path | None, parameter_names=()):
    """The parameters ``(n, np)`` of the data set folder ``calibration``'s rows (those of
    :func:`calibration_states_of`), columns ``parameter_names`` in that order (a parametric
    policy's); ``None`` without a data set or without parameter names.

    :raises DataError: when the folder is not a data set, or has no column of a parameter.
    """
    if calibration is None or not parameter_names:
        return None

    dataset = Dataset.open(calibration)
    missing = [n for n in parameter_names if n not in dataset.parameter_names]
    if missing:
        raise DataError(f"the calibration data set {calibration} has no parameter column(s) {missing} of the "
                        f"policy (it has {', '.join(dataset.parameter_names) or 'none'}): calibrate with a data set "
                        "of the policy's experiment, or drop --calibration")
    _, params, _ = dataset.parameter_arrays(successful_only=False)
    return params[:, [dataset.parameter_names.index(n) for n in parameter_names]]


def precision_policy(policy, precision: str, calibration=None, *, calibration_params=None):
    """The controller of ``policy`` at ``precision``, as the C export computes it.

    :param policy: an :class:`ampc.policy.Policy`.
    :param precision: ``"float32"`` (``policy`` itself) or ``"int16"`` / ``"int8"``: the
        :class:`ampc.export.quantized.QuantizedPolicy` of :func:`ampc.export.quantized.quantize`,
        whose ``act`` is the NumPy reference of the exported C's integer arithmetic.
    :param calibration: calibration states ``(n, nx)``, or ``None`` for the export's default.
    :param calibration_params: a parametric policy's parameters ``(n, np)`` of the calibration
        states (:func:`calibration_params_of`); ``None`` with the default calibration.
    :raises AmpcError: on an unknown precision, or a network the integer export refuses.
    """

    _check_precision(precision, None)
    if precision == "float32":
        return policy
    return quantize(policy, precision, calibration, calibration_params=calibration_params)


def _precision_record(quantized, calibration: str | Path | None) -> dict:
    """What ``metrics.json`` says of the quantized policy it evaluated."""
    described = dict(quantized.calibration)
    if calibration is not None:
        described["data_set"] = str(Path(calibration).resolve())
    return {"precision": quantized.precision, "calibration": described,
            "activation_ranges": list(quantized.activation_ranges),
            "controller": "ampc.export.quantized.QuantizedPolicy.act (NumPy reference, bit for bit the exported C)"}


# ---------------------------------------------------------------------- validation of a run
def validate_run(
    policy: str | Path, out: str | Path, *, samples: int, confidence: float = 0.99, region: str = "inside",
    seed: int = 0, margin: float = 0.01, fallback: bool = False, steps: int | None = None,
    config: str | Path | None = None, workers: int | None = None, backend: str = "local",
    address: str | None = None, progress: bool = False, holdable_horizon: int | None = None,
    teacher: str | None = None, safety=None, against: str | Path | None = None, force: bool = False,
) -> dict:
    """Validate a saved policy (or the MPC) and write the validation files into ``out``.

    :param policy: a run directory or policy folder, or ``"mpc"`` for the teacher itself.
    :param out: output directory (``validation.json``, ``failing_states.parquet``, ``report.html``).
    :param samples: number of independent initial states.
    :param confidence: ``1 - delta`` of the bounds.
    :param region: ``inside`` or ``outside``.
    :param seed: seed of the initial states.
    :param margin: margin for ``samples_needed``.
    :param fallback: validate the policy with the MPC as fallback (``safety``, default
        :class:`SafetyConfig`).
    :param safety: the fallback monitor's settings (:class:`ampc.safety.SafetyConfig`), with ``fallback``.
    :param steps: steps per episode (default the config's evaluation steps: 250).
    :param config: experiment TOML for the teacher (default the run's ``config.toml``).
    :param workers: processes for MPC solves (default every core).
    :param backend: ``local`` or ``ray``.
    :param address: Ray cluster address.
    :param progress: show a Rich progress bar.
    :param holdable_horizon: steps of the check of failing inside starts (0 skips it; default the
        config's ``[evaluation] holdable_horizon``, see :func:`ampc.evaluate.validation.validate`).
    :param teacher: ``module:function`` of a teacher, replacing the config's.
    :param against: the folder of another validation on the same starts (the MPC's, typically):
        the result's ``comparison`` pairs the two start by start
        (:func:`ampc.evaluate.validation.compare_validations`: starts lost and gained, closed-loop
        cost ratios, constraint violations).
    :param force: replace a validation already in ``out`` (else refused).
    :returns: the ``validation.json`` dict.
    """
    import ampc

    # Cheap checks first, before torch is imported, a policy loaded or a worker started.
    check_confidence(confidence)
    samples_needed(margin, confidence)
    if samples < 1:
        raise AmpcError(f"samples must be at least 1, got {samples}")
    if region not in REGIONS:
        raise AmpcError(f"unknown region {region!r}: use inside or outside")
    if steps is not None and steps < 1:
        raise AmpcError(f"steps must be at least 1, got {steps}")
    if holdable_horizon is not None and holdable_horizon < 0:
        raise AmpcError(f"holdable horizon must be >= 0 (0 skips the check), got {holdable_horizon}")
    if str(policy) == MPC and fallback:
        raise AmpcError("the MPC fallback wraps a policy; the MPC itself needs none (drop --fallback)")
    reference = None
    if against is not None:
        reference = read_validation(against)
        differ = [f"{k} ({reference[0].get(k)} there)" for k, v in (("region", region), ("seed", seed), ("samples", samples))
                  if reference[0].get(k) != v]
        if differ:
            raise AmpcError(f"--against {against} was validated on other starts: {', '.join(differ)}")
    if (Path(out) / "validation.json").exists() and not force:
        raise AmpcError(f"{out} already holds a validation: choose another --out, or pass --force to replace it")
    with writing(out, "validation"):
        pass  # refused now, before any work, if another process writes the folder

    if str(policy) == MPC:
        cfg = load_config(config) if config is not None else ExperimentConfig()
        if teacher:
            cfg = cfg.with_updates(teacher=teacher)
        built, controller = build_teacher(cfg), MPC
        policy_info = {"path": MPC, "sha256": None}
    else:
        net, policy_dir, cfg, built = load_run_policy(policy, config, teacher=teacher)
        controller = net.act
        if net.spec.np:  # a parametric policy: each episode's p, in the OCP's order (ampc.evaluate.parameters)

            controller = in_policy_order(net.act, net, built)
        policy_info = {"path": str(Path(policy_dir).resolve()), "sha256": sha256_file(Path(policy_dir) / WEIGHTS_FILE),
                       "sha256_of": WEIGHTS_FILE}
    if reference is not None:
        n_steps = steps if steps is not None else cfg.evaluation.steps
        differ = [f"{k} ({reference[0].get(k)} there, {v} here)" for k, v in (("steps", n_steps), ("plant", built.plant.name))
                  if reference[0].get(k) != v]
        if differ:
            raise AmpcError(f"--against {against} was validated on other starts: {', '.join(differ)}")
    with make_executor(workers, backend, address) as executor:
        result = validate(controller, built, samples=samples, confidence=confidence, region=region,
                          seed=seed, steps=steps if steps is not None else cfg.evaluation.steps, margin=margin,
                          safety=(safety or SafetyConfig()) if fallback else None, executor=executor, progress=progress,
                          holdable_horizon=(cfg.evaluation.holdable_horizon if holdable_horizon is None
                                            else holdable_horizon),
                          holdable_random_guesses=cfg.evaluation.holdable_random_guesses,
                          controller_parameters=str(policy) != MPC and bool(net.spec.np),
                          parameter_bins=cfg.evaluation.parameter_bins)
    provenance = {"policy": policy_info, "teacher": built.describe(), "ampc": ampc.__version__,
                  "experiment": cfg.name}
    if reference is not None:
        table = result.episodes_table()
        mine = {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}
        provenance["comparison"] = {"against": str(Path(against).resolve()),  # type: ignore[arg-type]
                                    **compare_validations(result.to_dict(), mine, *reference)}
    what = "the MPC" if str(policy) == MPC else f"{cfg.name}{' with MPC fallback' if fallback else ''}"
    with writing(out, "validation"):
        return write_validation(result, out, state_names=built.plant.state_names, provenance=provenance,
                                config_toml_text=cfg.to_toml(), title=f"ampc: statistical validation of {what}")

