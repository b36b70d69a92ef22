"""Closed-loop simulation of any controller, batched over episodes.

A controller is any callable ``controller(states) -> controls`` taking a batch ``(n, nx)`` and
returning ``(n, nu)``.  A network steps the whole batch at once; the MPC teacher
(any :class:`ampc.teacher.Teacher`'s ``label``) returns :class:`~ampc.teacher.Labels`, whose solver
records are kept step by step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Union

import numpy as np

from ampc.parallel import Executor, SerialExecutor
from ampc.plants import Plant
from ampc.teacher import Labels, Teacher, cached_teacher

Controller = Callable[[np.ndarray], Union[np.ndarray, Labels]]


@dataclass(frozen=True)
class Rollout:
    """Closed-loop trajectories of a batch of episodes.

    ``states[i, t]`` is the state of episode ``i`` at step ``t`` (t = 0..T), ``controls[i, t]`` the
    control applied at step ``t`` (t = 0..T-1).  ``labels`` holds, for a teacher, the solver
    record of every step (flattened episode-major: row ``i * T + t``), else ``None``.
    """

    states: np.ndarray
    controls: np.ndarray
    labels: Labels | None = None

    @property
    def episodes(self) -> int:
        return self.states.shape[0]

    @property
    def steps(self) -> int:
        return self.controls.shape[1]

    def visited(self) -> np.ndarray:
        """The states at which a control was applied, ``(episodes * T, nx)``, episode-major."""
        return self.states[:, :-1].reshape(-1, self.states.shape[-1])


def rollout(
    controller: Controller, plant: Plant, initial_states: np.ndarray, steps: int,
    *, simulator: Plant | None = None,
) -> Rollout:
    """Run ``controller`` in closed loop from each initial state for ``steps`` steps.

    :param controller: batch controller, see the module docstring.
    :param plant: the plant (boxes, sizes).
    :param initial_states: ``(n, nx)`` initial states.
    :param steps: number of control steps T.
    :param simulator: the plant that is simulated, if not ``plant`` (a model mismatch).
    """
    sim = simulator or plant
    x = np.atleast_2d(np.asarray(initial_states, dtype=float))
    n = x.shape[0]
    states = np.empty((n, steps + 1, plant.nx))
    controls = np.empty((n, steps, plant.nu))
    parts: list[Labels] = []
    states[:, 0] = x
    for t in range(steps):
        out = controller(x)
        if isinstance(out, Labels):
            parts.append(out)
            u = out.controls
        else:
            u = np.asarray(out, dtype=float).reshape(n, plant.nu)
        # A controller's output is applied as the plant sees it: saturated at the hard bounds.
        u = np.clip(u, plant.u_low, plant.u_high)
        controls[:, t] = u
        x = sim.step(x, np.nan_to_num(u))
        states[:, t + 1] = x
    labels = None
    if parts:
        # parts[t] has one row per episode; reorder to episode-major (i * T + t).
        order = np.arange(n * steps).reshape(steps, n).T.ravel()
        labels = Labels.concatenate(parts)
        labels = labels.take(order)
    return Rollout(states=states, controls=controls, labels=labels)


def _teacher_rollout_task(task: tuple) -> Rollout:
    """Worker: the teacher in closed loop from a chunk of initial states."""
    teacher, x0, steps, simulator = task
    return rollout(cached_teacher(teacher).label, teacher.plant, x0, steps, simulator=simulator)


def teacher_rollout(
    teacher: Teacher, initial_states: np.ndarray, steps: int, *, executor: Executor | None = None,
    simulator: Plant | None = None, chunk_episodes: int | None = None,
) -> Rollout:
    """The teacher in closed loop from each initial state, chunks of episodes on ``executor``.

    :param chunk_episodes: episodes per task (default: enough tasks to keep every worker busy
        four times over, at least one episode each).
    :returns: the rollouts in the order of ``initial_states``, with the solver record of every step.
    """
    executor = executor or SerialExecutor()
    x0 = np.atleast_2d(np.asarray(initial_states, dtype=float))
    n = len(x0)
    size = chunk_episodes or max(1, -(-n // (4 * max(1, getattr(executor, "workers", 1)))))
    parts = [slice(i, min(i + size, n)) for i in range(0, n, size)]
    if not parts:
        return rollout(teacher.label, teacher.plant, x0, steps, simulator=simulator)
    done = dict(executor.run(_teacher_rollout_task, [(teacher, x0[s], steps, simulator) for s in parts]))
    pieces = [done[i] for i in range(len(parts))]
    # Each piece's labels are episode-major, so concatenating pieces keeps row i * T + t.
    return Rollout(states=np.concatenate([p.states for p in pieces]),
                   controls=np.concatenate([p.controls for p in pieces]),
                   labels=Labels.concatenate([p.labels for p in pieces]))
