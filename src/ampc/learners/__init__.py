"""The learners: BC, perturbed BC, DAgger and the counterexample-guided falsifier.

Each is one module over the shared parts (:mod:`ampc.learners.common`: data splits, fitting,
saving; :mod:`ampc.learners.rounds`: the round loop of DAgger and the falsifier) and defines
``LEARNER = LearnerSpec(...)`` (:mod:`ampc.learners.base`).  :func:`registry` finds them: adding
a learner is adding one module here (or naming a module of your own in the environment variable
``AMPC_LEARNERS``, comma-separated import paths).
"""

from __future__ import annotations

import importlib
import os
import pkgutil
from functools import lru_cache

from ampc.learners.base import LearnerResult, LearnerSpec, RunContext


@lru_cache(maxsize=None)
def _registry(extra: str) -> dict[str, LearnerSpec]:
    from ampc.errors import AmpcError

    names = [f"{__name__}.{m.name}" for m in pkgutil.iter_modules(__path__)]
    names += [n.strip() for n in extra.split(",") if n.strip()]
    found: dict[str, LearnerSpec] = {}
    for name in names:
        try:
            module = importlib.import_module(name)
        except ImportError as exc:
            raise AmpcError(f"cannot import learner module {name!r}: {exc}") from None
        spec = getattr(module, "LEARNER", None)
        if isinstance(spec, LearnerSpec):
            if spec.name in found:
                raise AmpcError(f"two learners are named {spec.name!r} ({name})")
            found[spec.name] = spec
    return dict(sorted(found.items()))


def registry() -> dict[str, LearnerSpec]:
    """Every learner by name: the modules of this package and those in ``AMPC_LEARNERS``."""
    return _registry(os.environ.get("AMPC_LEARNERS", ""))


__all__ = ["LearnerResult", "LearnerSpec", "RunContext", "registry"]
