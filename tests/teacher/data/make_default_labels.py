"""Make ``default_labels.npz``: labels of SPEC section 2's default OCP on stored bicycle states.

The stored file was made with the teacher at commit ade70ed (before the OCP was generalised):
``git worktree add /tmp/ampc-ade70ed ade70ed && cd /tmp/ampc-ade70ed && PYTHONPATH=src python
tests/teacher/data/make_default_labels.py OUT.npz``.  ``tests/teacher/test_default_ocp.py``
checks that today's teacher gives the same labels to 1e-9.  Run it again only on purpose (a
deliberate change of the default teacher), never to make that test pass.
"""

import sys

import numpy as np

from ampc.data import sample_initial_states
from ampc.plants import load_plant
from ampc.teacher import MPCConfig, MPCTeacher

#: the teachers whose labels are stored: the default (fatrop with presolve, refine, polish,
#: IPOPT fallback) and the reference (IPOPT alone)
CONFIGS = {"fatrop": {}, "ipopt": {"solver": "ipopt", "fallback": None}}


def main(out: str) -> None:
    plant = load_plant("bicycle")
    rng = np.random.default_rng(20261217)
    states = np.concatenate([sample_initial_states(plant, 20, "inside", rng),
                             sample_initial_states(plant, 20, "outside", rng)])
    data = {"states": states}
    for name, kwargs in CONFIGS.items():
        teacher = MPCTeacher(plant, MPCConfig(**kwargs))
        sols = [teacher.solve(x) for x in states]
        data[f"{name}_controls"] = np.array([s.control for s in sols])
        data[f"{name}_cost"] = np.array([s.cost for s in sols])
        data[f"{name}_success"] = np.array([s.success for s in sols])
        data[f"{name}_status"] = np.array([s.status for s in sols], dtype=str)
        data[f"{name}_solver"] = np.array([s.solver for s in sols], dtype=str)
        data[f"{name}_stage"] = np.array([s.stage for s in sols], dtype=str)
        data[f"{name}_first_states"] = np.array([s.states[1] for s in sols])
    np.savez(out, **data)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "default_labels.npz")
