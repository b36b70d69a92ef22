"""Plants: the :class:`Plant` type, the built-in plants and loading a user's plant.

``load_plant("bicycle")`` returns a built-in plant; ``load_plant("mypkg.mymodule:make_plant")``
imports ``mypkg.mymodule`` and calls ``make_plant()`` (or takes the attribute if it already is a
:class:`Plant`).  Nothing in ampc needs to change to add a plant.
"""

from __future__ import annotations

import importlib
from typing import Callable

from ampc.errors import PlantError
from ampc.plants.base import Plant, rk4
from ampc.plants.bicycle import make_bicycle
from ampc.plants.double_integrator import make_double_integrator

#: Built-in plants by name.
BUILTIN: dict[str, Callable[[], Plant]] = {
    "bicycle": make_bicycle,
    "double_integrator": make_double_integrator,
}


def load_plant(ref: str) -> Plant:
    """A plant from a built-in name or an import path ``module.path:factory``."""
    if not isinstance(ref, str) or not ref.strip():
        raise PlantError("no plant given: pass a built-in name (see `ampc plants`) or module:factory")
    ref = ref.strip()
    if ref in BUILTIN:
        return BUILTIN[ref]()
    if ":" not in ref:
        raise PlantError(
            f"unknown plant {ref!r}: use one of {', '.join(sorted(BUILTIN))} "
            "or an import path like mypkg.mymodule:make_plant"
        )
    module_name, _, attr = ref.partition(":")
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:  # ImportError, or an error inside the user's module
        raise PlantError(f"cannot import plant module {module_name!r}: {exc}") from None
    try:
        obj = getattr(module, attr)
    except AttributeError:
        raise PlantError(f"module {module_name!r} has no attribute {attr!r}") from None
    plant = obj() if callable(obj) and not isinstance(obj, Plant) else obj
    if not isinstance(plant, Plant):
        raise PlantError(f"{ref} gave a {type(plant).__name__}, not an ampc.plants.Plant")
    return plant


__all__ = ["BUILTIN", "Plant", "load_plant", "make_bicycle", "make_double_integrator", "rk4"]
