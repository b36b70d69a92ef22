"""The learners: BC, perturbed BC, DAgger and the counterexample-guided falsifier.

Each is one module over the shared parts (:mod:`ampc.learners.common`: data splits, fitting,
saving; :mod:`ampc.learners.rounds`: the round loop of DAgger and the falsifier) and defines
``LEARNER = LearnerSpec(...)`` (:mod:`ampc.learners.base`).  :func:`registry` finds them: adding
a learner is adding one module here (or naming a module of your own in the environment variable
``AMPC_LEARNERS``, comma-separated import paths).
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import os
import pkgutil
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

from ampc.errors import AmpcError
from ampc.imports import lazy_exports

if TYPE_CHECKING:
    from ampc.learners.base import LearnerResult, LearnerSpec, RunContext  # noqa: F401

#: Modules of this package that are shared parts, not learners.
_PARTS = ("base", "common", "config", "rounds", "streaming")


def _module_names(extra: str) -> list[str]:
    names = [f"{__name__}.{m.name}" for m in pkgutil.iter_modules(__path__) if m.name not in _PARTS]
    return names + [n.strip() for n in extra.split(",") if n.strip()]


@lru_cache(maxsize=None)
def _registry(extra: str) -> dict[str, LearnerSpec]:
    from ampc.learners.base import LearnerSpec

    found: dict[str, LearnerSpec] = {}
    for name in _module_names(extra):
        module = _import(name)
        spec = getattr(module, "LEARNER", None)
        if isinstance(spec, LearnerSpec):
            if spec.name in found:
                raise AmpcError(f"two learners are named {spec.name!r} ({name})")
            found[spec.name] = spec
    return dict(sorted(found.items()))


def registry() -> dict[str, LearnerSpec]:
    """Every learner by name: the modules of this package and those in ``AMPC_LEARNERS``."""
    return _registry(os.environ.get("AMPC_LEARNERS", ""))


@dataclass(frozen=True)
class CatalogueEntry:
    """What the command line lists of a learner before it imports it.

    :param module: the learner's module.
    :param name: ``LearnerSpec.name``.
    :param command: ``LearnerSpec.command``.
    :param summary: ``LearnerSpec.summary``.
    :param rounds: whether it is a round learner (``LearnerSpec.rounds`` is given).
    """

    module: str
    name: str
    command: str
    summary: str
    rounds: bool


def catalogue() -> dict[str, CatalogueEntry]:
    """Every learner by name, read from its module's source (its ``LEARNER = LearnerSpec(...)``
    with literal ``name``, ``command`` and ``summary``) without importing it, so that ``ampc
    --help`` lists the learners' commands in a fraction of a second.  A module whose spec is not
    written that way is imported (:func:`registry`'s answer).  ``tests/learners`` checks that the
    two agree."""
    return _catalogue(os.environ.get("AMPC_LEARNERS", ""))


@lru_cache(maxsize=None)
def _catalogue(extra: str) -> dict[str, CatalogueEntry]:
    found: dict[str, CatalogueEntry] = {}
    for module in _module_names(extra):
        entry = _read_entry(module)
        if entry is None:
            spec = getattr(_import(module), "LEARNER", None)
            from ampc.learners.base import LearnerSpec

            if not isinstance(spec, LearnerSpec):
                continue
            entry = CatalogueEntry(module, spec.name, spec.command, spec.summary, spec.rounds is not None)
        found[entry.name] = entry
    return dict(sorted(found.items()))


def _import(module: str):
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise AmpcError(f"cannot import learner module {module!r}: {exc}") from None


def _read_entry(module: str) -> CatalogueEntry | None:
    """The entry of ``module`` from its source, or ``None`` where it cannot be read that way."""
    try:
        found = importlib.util.find_spec(module)
    except (ImportError, ValueError):
        return None
    if found is None or not found.origin or not found.origin.endswith(".py"):
        return None
    try:
        with open(found.origin, encoding="utf-8") as f:
            tree = ast.parse(f.read())
    except (OSError, SyntaxError, UnicodeDecodeError):
        return None
    for node in tree.body:
        if (isinstance(node, ast.Assign) and [getattr(t, "id", None) for t in node.targets] == ["LEARNER"]
                and isinstance(node.value, ast.Call) and getattr(node.value.func, "id", None) == "LearnerSpec"):
            kw = {k.arg: k.value for k in node.value.keywords if k.arg}
            text = {k: v.value for k, v in kw.items() if isinstance(v, ast.Constant) and isinstance(v.value, str)}
            if not {"name", "command"} <= set(text):
                return None
            rounds = "rounds" in kw and not (isinstance(kw["rounds"], ast.Constant) and kw["rounds"].value is None)
            return CatalogueEntry(module, text["name"], text["command"], text.get("summary", ""), rounds)
    return None


_HOMES = dict.fromkeys(("LearnerResult", "LearnerSpec", "RunContext"), "base")
__all__ = ["CatalogueEntry", "LearnerResult", "LearnerSpec", "RunContext", "catalogue", "registry"]
__getattr__, __dir__ = lazy_exports(__name__, _HOMES)
