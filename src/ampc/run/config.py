"""An experiment's configuration: the library's own frozen dataclasses, read from and written to TOML.

This module holds no default of its own.  Each TOML table is one dataclass of the stage it
configures, and its keys are that dataclass's fields::

    name = "dagger"          # a label for reports
    learner = "dagger"       # a registered learner (ampc.learners: bc, perturbed, dagger, falsify)
    plant = "bicycle"        # built-in name or module:factory
    teacher = "mod:fn"       # optional: a function returning a Teacher (replaces plant, [ocp] and [mpc])
    seed = 0                 # seeds data, training and the learners' rollouts

    [ocp]        ampc.ocp.config.OCPConfig       (what the MPC of the plant optimises)
    [mpc]        ampc.teacher.MPCConfig          (how it is solved)
    [data]       ampc.learners.common.DataConfig (teacher rollouts; every learner's split)
    [policy]     ampc.learners.common.PolicyConfig
    [train]      ampc.learn.TrainConfig          (seed and validation_fraction come from above)
    [evaluation] ampc.evaluate.EvaluationConfig  (workers comes from the command line)
    [<learner>]  the learner's own settings: [perturb], [dagger], [falsify] (ampc.learners)
    [parameters] the OCP's parameters, ampc.ocp.Parameter each: ``v_r = [0.5, 1.5]`` (a range)
                 or ``v_r = {low = 0.5, high = 1.5, unit = "m/s"}`` (its fields); a plant
                 parameter named here is an input of the MPC's model and of the policy

Unknown keys are errors (a typo must not silently fall back to a default), and so are values of
the wrong type; each error is one line naming the file and the key.  ``ampc config show`` prints
every default (:func:`default_toml`); ``--set section.key=value`` overrides one key
(:func:`apply_overrides`).  The config as run is written to each run directory as ``config.toml``.
Configs written before ``[ocp]`` existed gave the horizon, weights and slack penalties in
``[mpc]``: they are read as ``[ocp]`` keys (:data:`MOVED_TO_OCP`).
"""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping, Sequence

import tomli_w

from ampc.errors import AmpcError
from ampc.evaluate.config import EvaluationConfig
from ampc.files import read_toml
from ampc.learn.config import EXPERIMENT_FIELDS, TrainConfig
from ampc.learners.config import DataConfig, PolicyConfig
from ampc.ocp import Parameter
from ampc.ocp.config import OCPConfig
from ampc.run.overrides import parse_assignment
from ampc.teacher import MPCConfig

#: The tables every experiment has, with their dataclass and the fields that are not TOML keys.
CORE_SECTIONS: dict[str, tuple[type, tuple[str, ...]]] = {
    "ocp": (OCPConfig, ()),
    "mpc": (MPCConfig, ()),
    "data": (DataConfig, ()),
    "policy": (PolicyConfig, ()),
    "train": (TrainConfig, EXPERIMENT_FIELDS),
    "evaluation": (EvaluationConfig, ("workers",)),
}
TOP_LEVEL = ("name", "learner", "plant", "teacher", "seed")
#: ``[mpc]`` keys of older configs that are ``[ocp]`` keys now (what is optimised, not how).
MOVED_TO_OCP: tuple[str, ...] = ("horizon", "q", "r", "slack_quadratic", "slack_linear")
#: The table of the OCP's parameters (:func:`parse_parameters`): keys are parameter names.
PARAMETERS = "parameters"


def learner_sections() -> dict[str, type]:
    """The learners' own tables: ``{section: settings dataclass}`` from the registry."""
    from ampc.learners import registry

    return {spec.section: spec.settings for spec in registry().values() if spec.section is not None}


def _sections() -> dict[str, tuple[type, tuple[str, ...]]]:
    return {**CORE_SECTIONS, **{name: (cls, ()) for name, cls in learner_sections().items()}}


@dataclass(frozen=True)
class ExperimentConfig:
    """One experiment: a learner, its teacher, data, network, training and evaluation.

    :param name: a label for reports.
    :param learner: the learner (a name in :func:`ampc.learners.registry`).
    :param plant: the plant: a built-in name or ``module:factory``.
    :param teacher: ``module:function`` returning a :class:`ampc.teacher.Teacher`; when given,
        the teacher names the plant and ``[ocp]`` and ``[mpc]`` are not used.
    :param seed: seeds data, training and the learners' rollouts.
    :param ocp: what ampc's MPC of ``plant`` optimises (without ``teacher``).
    :param mpc: how ampc's MPC solves it.
    :param data: teacher rollouts (BC's data set, D0) and the validation split.
    :param policy: the network.
    :param train: the one trainer.
    :param evaluation: the one evaluator.
    :param sections: the learners' own settings by table name (``perturb``, ``dagger``,
        ``falsify``, ...), each its learner's dataclass; read them as attributes (``cfg.dagger``).
    :param parameters: the OCP's parameters (the ``[parameters]`` table): each drawn per
        episode in its range and an input of the labels and the policy; a plant parameter
        (a key of the plant's ``params``) is also an input of the MPC's prediction model.
    """

    name: str = "experiment"
    learner: str = "bc"
    plant: str = "bicycle"
    teacher: str | None = None
    seed: int = 0
    ocp: OCPConfig = field(default_factory=OCPConfig)
    mpc: MPCConfig = field(default_factory=MPCConfig)
    data: DataConfig = field(default_factory=DataConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    sections: Mapping[str, Any] = field(default_factory=dict)
    parameters: tuple[Parameter, ...] = ()

    def __post_init__(self) -> None:
        from ampc.learners import registry

        object.__setattr__(self, "parameters", tuple(self.parameters))
        for p in self.parameters:
            if not isinstance(p, Parameter):
                raise AmpcError(f"parameters must be ampc.ocp.Parameter objects, got a {type(p).__name__}")
        if self.parameters and self.teacher:
            raise AmpcError("[parameters] are for ampc's MPC of a plant; a teacher given as module:function "
                            "declares its own in its OCP (ampc.ocp.OCP(parameters=...)): remove [parameters]")

        learners = registry()
        if self.learner not in learners:
            raise AmpcError(f"unknown learner {self.learner!r}: use one of {', '.join(sorted(learners))}")
        given = dict(self.sections)
        for name, cls in learner_sections().items():
            value = given.get(name)
            if value is None:
                given[name] = cls()
            elif isinstance(value, Mapping):
                given[name] = parse_section(cls, dict(value), name, ())
            elif not isinstance(value, cls):
                raise AmpcError(f"section [{name}] must be a {cls.__name__}, got a {type(value).__name__}")
        unknown = set(given) - set(learner_sections())
        if unknown:
            raise AmpcError(f"unknown section(s) {sorted(unknown)}")
        object.__setattr__(self, "sections", dict(sorted(given.items())))

    def __getattr__(self, name: str) -> Any:  # cfg.dagger, cfg.falsify, ... (the learners' tables)
        sections = self.__dict__.get("sections", {})
        if name in sections:
            return sections[name]
        raise AttributeError(name)

    # ------------------------------------------------------------------ derived settings
    def train_config(self) -> TrainConfig:
        """The trainer's settings: ``[train]`` with the experiment's seed (validation is by
        episode, done by the learners, so the trainer holds none out itself)."""
        return dataclasses.replace(self.train, seed=self.seed, validation_fraction=0.0)

    def evaluation_config(self, workers: int | None = None) -> EvaluationConfig:
        return dataclasses.replace(self.evaluation, workers=workers)

    # ------------------------------------------------------------------ TOML
    def to_dict(self) -> dict:
        """Plain data: top-level keys, then one table per section (``None`` values omitted)."""
        out: dict[str, Any] = {k: getattr(self, k) for k in TOP_LEVEL if getattr(self, k) is not None}
        for name, (_, exclude) in _sections().items():
            out[name] = _plain(getattr(self, name), exclude)
        if self.parameters:  # absent without parameters: such a config reads as before they existed
            out[PARAMETERS] = parameters_table(self.parameters)
        return out

    def to_toml(self) -> str:
        return tomli_w.dumps(self.to_dict())

    def with_updates(self, **changes: Any) -> "ExperimentConfig":
        """A copy with some keys replaced, e.g. ``with_updates(data={"episodes": 10}, seed=1)``."""
        data = self.to_dict()
        for key, value in changes.items():
            if isinstance(value, Mapping):
                data[key] = {**data.get(key, {}), **value}
            else:
                data[key] = value
        return parse_config(data, source="config")


def _plain(obj: Any, exclude: tuple[str, ...] = ()) -> dict:
    out = {}
    for f in fields(obj):
        if not f.init or f.name in exclude:
            continue
        value = getattr(obj, f.name)
        if value is None:
            continue
        out[f.name] = list(value) if isinstance(value, tuple) else value
    return out


def _did_you_mean(key: str, known: Sequence[str]) -> str:
    """`` (did you mean 'x'?)`` for the nearest known key, or nothing."""
    import difflib

    near = difflib.get_close_matches(key, list(known), n=1, cutoff=0.6)
    return f" (did you mean {near[0]!r}?)" if near else ""


def parse_section(cls: type, raw: Any, where: str, exclude: tuple[str, ...]) -> Any:
    """The dataclass ``cls`` from a TOML table, each value checked against the field's type."""
    from pydantic import TypeAdapter, ValidationError

    if not isinstance(raw, Mapping):
        raise AmpcError(f"{where} must be a table, got {type(raw).__name__}")
    hints = typing.get_type_hints(cls)
    known = [f.name for f in fields(cls) if f.init and f.name not in exclude]
    values = {}
    for key, value in raw.items():
        if key not in known:
            raise AmpcError(f"{where}.{key}: unknown key{_did_you_mean(key, known)}; known keys: {', '.join(known)}")
        try:
            values[key] = TypeAdapter(hints[key]).validate_python(value, strict=isinstance(value, str))
        except ValidationError as err:
            raise AmpcError(f"{where}.{key}: {err.errors()[0]['msg']} (got {value!r})") from None
    try:
        return cls(**values)
    except AmpcError as exc:
        raise AmpcError(f"[{where}] {exc}") from None


def parameters_table(parameters: tuple[Parameter, ...]) -> dict:
    """The ``[parameters]`` table of ``parameters``: ``name = [low, high]``, or the inline table
    of the :class:`~ampc.ocp.Parameter` fields where a unit or nominal value is set."""
    out: dict[str, Any] = {}
    default = {f.name: f.default for f in fields(Parameter) if f.name not in ("name", "low", "high")}
    for p in parameters:
        extra = {k: getattr(p, k) for k in default if getattr(p, k) != default[k]}
        if "nominal" in extra and extra["nominal"] == (p.low + p.high) / 2:
            del extra["nominal"]
        out[p.name] = {"low": p.low, "high": p.high, **extra} if extra else [p.low, p.high]
    return out


def parse_parameters(raw: Any, where: str = PARAMETERS) -> tuple[Parameter, ...]:
    """The ``[parameters]`` table as :class:`~ampc.ocp.Parameter` objects (one-line errors)."""
    if not isinstance(raw, Mapping):
        raise AmpcError(f"{where} must be a table of name = [low, high], got {type(raw).__name__}")
    out = []
    for name, value in raw.items():
        if isinstance(value, (list, tuple)):
            if len(value) != 2:
                raise AmpcError(f"{where}.{name}: a range is [low, high], got {value!r}")
            value = {"low": value[0], "high": value[1]}
        elif not isinstance(value, Mapping):
            raise AmpcError(f"{where}.{name}: give [low, high] or {{low = ..., high = ...}}, got {value!r}")
        if "name" in value:
            raise AmpcError(f"{where}.{name}: the key is the name; remove name = ...")
        p = parse_section(Parameter, {**value, "name": name}, f"{where}.{name}", ())
        if not p.low < p.high:
            raise AmpcError(f"{where}.{name}: range [{p.low}, {p.high}] is empty or inverted; give low < high")
        out.append(p)
    return tuple(out)


def parse_config(raw: Mapping, *, source: str = "config") -> ExperimentConfig:
    """An :class:`ExperimentConfig` from parsed TOML; errors name ``source`` and the key."""
    if not isinstance(raw, Mapping):
        raise AmpcError(f"{source}: a config is a table of keys, got {type(raw).__name__}")
    sections = _sections()
    raw = _moved_to_ocp(raw, source)
    top, tables, own = {}, {}, {}
    parameters: tuple[Parameter, ...] = ()
    for key, value in raw.items():
        if key in TOP_LEVEL:
            top[key] = value
        elif key == PARAMETERS:
            try:
                parameters = parse_parameters(value)
            except AmpcError as exc:
                raise AmpcError(f"{source}: {exc}") from None
        elif key in sections:
            cls, exclude = sections[key]
            target = tables if key in CORE_SECTIONS else own
            try:
                target[key] = parse_section(cls, value, key, exclude)
            except AmpcError as exc:
                raise AmpcError(f"{source}: {exc}") from None
        else:
            known = (*TOP_LEVEL, *sections, PARAMETERS)
            raise AmpcError(f"{source}: {key}: unknown key{_did_you_mean(key, known)}; known: {', '.join(known)}")
    for key in ("name", "learner", "plant", "teacher"):
        if key in top and not isinstance(top[key], str):
            raise AmpcError(f"{source}: {key} must be a string, got {top[key]!r}")
    if "seed" in top and (not isinstance(top["seed"], int) or isinstance(top["seed"], bool)):
        raise AmpcError(f"{source}: seed must be an integer, got {top['seed']!r}")
    try:
        return ExperimentConfig(**top, **tables, sections=own, parameters=parameters)
    except AmpcError as exc:
        raise AmpcError(f"{source}: {exc}") from None


def _moved_to_ocp(raw: Mapping, source: str) -> Mapping:
    """``raw`` with the ``[mpc]`` keys of :data:`MOVED_TO_OCP` moved into ``[ocp]`` (refused
    when both tables give the key different values)."""
    mpc = raw.get("mpc")
    if not isinstance(mpc, Mapping) or not set(mpc) & set(MOVED_TO_OCP):
        return raw
    ocp = raw.get("ocp", {})
    if not isinstance(ocp, Mapping):
        return raw  # parse_section names the bad [ocp]
    ocp = dict(ocp)
    for key in MOVED_TO_OCP:
        if key in mpc:
            if key in ocp and ocp[key] != mpc[key]:
                raise AmpcError(f"{source}: mpc.{key} = {mpc[key]!r} and ocp.{key} = {ocp[key]!r}: the OCP's "
                                f"{key} belongs in [ocp]; remove it from [mpc]")
            ocp[key] = mpc[key]
    return {**raw, "mpc": {k: v for k, v in mpc.items() if k not in MOVED_TO_OCP}, "ocp": ocp}


def load_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> ExperimentConfig:
    """Read and validate an experiment TOML file, with ``--set`` ``overrides`` applied to the file's
    values *before* validation (so a bad value in the file can be corrected from the command line);
    errors name the file (or ``--set``) and the key."""
    path = Path(path)
    raw = read_toml(path)
    if overrides:
        raw = _set_values(raw, overrides)
    return parse_config(raw, source=f"{path} with --set" if overrides else str(path))


def apply_overrides(config: ExperimentConfig, assignments: list[str] | tuple[str, ...]) -> ExperimentConfig:
    """``config`` with ``--set key=value`` / ``--set section.key=value`` applied in order.

    Values are TOML values (``10``, ``1e-3``, ``true``, ``"ipopt"``, ``[256, 256]``); a bare word
    that is not TOML is taken as a string (``--set mpc.solver=ipopt``).
    """
    return parse_config(_set_values(config.to_dict(), assignments), source="--set")


def _set_values(data: dict, assignments: list[str] | tuple[str, ...]) -> dict:
    """A copy of the raw TOML table ``data`` with the ``--set`` assignments applied in order."""
    import copy

    data = copy.deepcopy(dict(data))
    for item in assignments:
        key, value = parse_assignment(item)
        section, dot, name = key.rpartition(".")
        if dot:
            table = data.setdefault(section, {})
            if not isinstance(table, dict):
                raise AmpcError(f"--set {item!r}: {section} is not a table")
            table[name] = value
        else:
            data[name] = value
    return data


def default_toml(learner: str | None = None) -> str:
    """Every default as TOML (for ``ampc config show``): the tables a ``learner`` reads, or all."""
    cfg = ExperimentConfig(learner=learner) if learner else ExperimentConfig()
    data = cfg.to_dict()
    if learner:
        from ampc.learners import registry

        own = registry()[learner].section
        data = {k: v for k, v in data.items() if k in TOP_LEVEL or k in CORE_SECTIONS or k == own}
    data.setdefault(PARAMETERS, {})  # none by default; e.g. v_r = [0.5, 1.5] (see parse_parameters)
    return tomli_w.dumps(data)


def field_docs(cls: type) -> dict[str, str]:
    """Each field's meaning, one line: the first sentence of its ``:param name:`` in ``cls``'s
    docstring (the dataclasses document every field so), or in a base class's for a field that
    ``cls`` inherits without documenting it again."""
    import inspect
    import re

    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        own = klass.__dict__.get("__doc__")
        current = None
        for line in inspect.cleandoc(own).splitlines() if isinstance(own, str) else []:
            m = re.match(r"\s*:param (\w+):\s*(.*)", line)
            if m:
                current = m.group(1)
                docs[current] = m.group(2)
            elif current and line.strip() and not line.lstrip().startswith(":"):
                docs[current] += " " + line.strip()
            else:
                current = None
    for name, text in docs.items():
        docs[name] = _first_sentence(text)
    return docs


def _first_sentence(text: str) -> str:
    """Plain text up to the first ``. `` or ``; `` outside parentheses."""
    import re

    text = " ".join(text.split()).replace("``", "")
    text = re.sub(r":(?:class|func|mod|data|meth|attr):`~?([^`]+)`", r"\1", text)
    depth = 0
    for i, ch in enumerate(text):
        depth += {"(": 1, ")": -1}.get(ch, 0)
        if depth == 0 and ch in ".;" and (i + 1 == len(text) or text[i + 1] == " "):
            return text[:i]
    return text.rstrip(".;")


def explained_toml(cfg: ExperimentConfig, learner: str | None = None) -> str:
    """``cfg`` as TOML with every key's meaning beside it (``ampc config show``): the tables
    ``learner`` reads, or all; ``[data]`` keys a learner does not read say which table decides."""
    from ampc.learners import registry

    specs = registry()
    data = cfg.to_dict()
    if learner:
        own = specs[learner].section
        data = {k: v for k, v in data.items() if k in TOP_LEVEL or k in CORE_SECTIONS or k == own}
    data.setdefault(PARAMETERS, {})
    sections = {**{k: v[0] for k, v in CORE_SECTIONS.items()}, **learner_sections()}
    top_docs = field_docs(ExperimentConfig)
    readers = {name: spec for name, spec in specs.items() if spec.data_keys is not None}

    def inline(value: Any) -> str:
        if isinstance(value, dict):
            return "{ " + ", ".join(f"{k} = {inline(v)}" for k, v in value.items()) + " }"
        if isinstance(value, (list, tuple)):
            return "[" + ", ".join(inline(v) for v in value) + "]"
        return tomli_w.dumps({"v": value}).strip()[len("v = "):]

    def line(key: str, value: Any, meaning: str) -> str:
        text = f"{key} = {inline(value)}"
        return f"{text}  # {meaning}" if meaning else text

    def unset(given: Mapping, keys: Sequence[str], docs: Mapping[str, str]) -> list[str]:
        """The keys that are unset (``None``: TOML has no null), as comments with their meaning."""
        return [f"# {k} = (unset)  # {docs.get(k, '')}" for k in keys if k not in given]

    out = ["# Every key with its default (or the given config's value) and its meaning; `--set table.key=value`",
           "# overrides one.  Definitions of success and the metrics: docs/definitions.md.", ""]
    for key, value in data.items():
        if not isinstance(value, dict):
            out.append(line(key, value, top_docs.get(key, "")))
    out += unset(data, TOP_LEVEL, top_docs)
    for table, values in data.items():
        if not isinstance(values, dict):
            continue
        cls = sections.get(table)
        summary = _first_sentence((cls.__doc__ or "").strip().split("\n\n")[0]) if cls else ""
        out += ["", f"[{table}]" + (f"  # {summary}" if summary and table != PARAMETERS else
                                   "  # none by default; e.g. v_r = [0.5, 1.5] (name = [low, high])"
                                   if table == PARAMETERS else "")]
        docs = field_docs(cls) if cls else {}
        for key, value in values.items():
            meaning = docs.get(key, "")
            if table == "data":
                skip = [n for n, spec in readers.items() if key not in (spec.data_keys or ())
                        and (learner is None or n == learner)]
                if skip:
                    meaning += (f" (not read by {', '.join(skip)}: "
                                f"{'; '.join(f'[{specs[n].section}] decides' for n in skip)})")
            out.append(line(key, value, meaning))
        if cls is not None and table != PARAMETERS:
            exclude = CORE_SECTIONS[table][1] if table in CORE_SECTIONS else ()
            out += unset(values, [f.name for f in fields(cls) if f.init and f.name not in exclude], docs)
    return "\n".join(out) + "\n"


__all__ = ["CORE_SECTIONS", "PARAMETERS", "ExperimentConfig", "apply_overrides", "default_toml", "explained_toml",
           "field_docs", "learner_sections", "load_config", "parameters_table", "parse_config", "parse_parameters"]


def run_config_toml(config_toml_text: str) -> str:
    """A run's TOML without the tables of learners other than its own (``config.toml`` holds
    every learner's table; the run read only ``learner``'s, :attr:`ampc.learners.LearnerSpec.section`).
    Text that is not TOML, or names no known learner, is returned as it is."""
    try:
        data = tomllib.loads(config_toml_text)
    except tomllib.TOMLDecodeError:
        return config_toml_text
    from ampc.learners import registry

    specs = registry()
    if data.get("learner") not in specs:
        return config_toml_text
    own = specs[data["learner"]].section
    others = {spec.section for spec in specs.values() if spec.section and spec.section != own}
    if not others & set(data):
        return config_toml_text
    return tomli_w.dumps({k: v for k, v in data.items() if k not in others})
