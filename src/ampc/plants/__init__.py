"""Plants: the :class:`Plant` type, the built-in plants and loading a user's plant.

``load_plant("bicycle")`` returns a built-in plant; ``load_plant("mypkg.mymodule:make_plant")``
imports ``mypkg.mymodule`` and calls ``make_plant()`` (or takes the attribute if it already is a
:class:`Plant`).  Nothing in ampc needs to change to add a plant.
"""

from __future__ import annotations

from typing import Callable

from ampc.errors import PlantError
from ampc.plants.base import Plant, previous_control_names, rk4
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
    from ampc.imports import call_factory, import_object

    obj = import_object(ref, what="plant", error=PlantError)
    plant = obj if isinstance(obj, Plant) else call_factory(ref, obj, what="plant", error=PlantError)
    if not isinstance(plant, Plant):
        raise PlantError(f"{ref} gave a {type(plant).__name__}, not an ampc.plants.Plant")
    return check_plant(plant, ref)


def check_plant(plant: Plant, ref: str | None = None) -> Plant:
    """``plant`` if its dynamics build and can be sent to worker processes; else one PlantError line.

    Builds the discrete map once (an error inside the dynamics, such as a parameter name that
    ``params`` lacks, surfaces here rather than in a worker) and pickles the plant (a lambda or
    a function defined inside another cannot be sent to a worker).
    """
    import pickle

    where = f"plant {plant.name!r}" + (f" ({ref})" if ref else "")
    try:
        plant.discrete
    except KeyError as exc:
        raise PlantError(f"{where}: its dynamics use parameter {exc} that its params {sorted(plant.params)} "
                         "lack; add it to params or fix the name") from None
    except Exception as exc:
        raise PlantError(f"{where}: its dynamics do not build: {type(exc).__name__}: {exc}") from None
    if plant.discrete.size1_out(0) != plant.nx:
        raise PlantError(f"{where}: its dynamics return {plant.discrete.size1_out(0)} values for {plant.nx} states")
    try:
        pickle.dumps(plant)
    except Exception as exc:
        raise PlantError(f"{where}: its dynamics cannot be sent to worker processes ({type(exc).__name__}: "
                         f"{exc}); define them as a module-level function, not a lambda or a nested function") from None
    return plant


__all__ = ["BUILTIN", "Plant", "check_plant", "load_plant", "make_bicycle", "make_double_integrator",
           "previous_control_names", "rk4"]
