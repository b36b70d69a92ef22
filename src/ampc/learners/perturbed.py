"""BC on Gaussian-perturbed states: the BC data set's states, shaken, relabelled by the MPC.

1. take the states of a BC data set (``episodes`` MPC rollouts from inside the box);
2. add Gaussian noise, ``sigma`` times the box half-width per state;
3. label every perturbed state with the MPC;
4. train on the perturbed states and their new labels (and on the clean ones if asked).

The noise of episode ``e`` is drawn from ``default_rng([seed, e])``, so the perturbed 800k data
set is the first 3200 episodes of the perturbed 1400k one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from ampc import jobs
from ampc.data import Dataset, table_arrays
from ampc.learn import TrainConfig, TrainResult
from ampc.learners.common import Split, episodes_up_to, fit, split_by_episode
from ampc.parallel import Executor
from ampc.plants import Plant
from ampc.policy import Policy
from ampc.teacher import MPCConfig


def perturb_states(plant: Plant, states: np.ndarray, episode: np.ndarray, *, sigma: float, seed: int) -> np.ndarray:
    """``states`` plus N(0, (sigma * half-width)^2) noise, drawn per episode from ``[seed, e]``."""
    half = (plant.state_box[:, 1] - plant.state_box[:, 0]) / 2
    noisy = np.array(states, dtype=float, copy=True)
    for e in np.unique(episode):
        rows = np.flatnonzero(episode == e)
        noise = np.random.default_rng([seed, int(e)]).standard_normal((len(rows), plant.nx))
        noisy[rows] += noise * sigma * half
    return noisy


def perturbed_behaviour_cloning(
    *, plant: Plant, teacher: MPCConfig, bc_dataset: Dataset, perturbed_dataset: Dataset, policy: Policy,
    train_config: TrainConfig, episodes: int, steps: int, sigma: float = 0.1, include_clean: bool = False,
    region: str = "inside", seed: int = 0, validation_fraction: float = 0.2, chunk_episodes: int = 20,
    executor: Executor | None = None, log_path: Path | None = None, progress: bool = False,
) -> TrainResult:
    """Train ``policy`` on perturbed, relabelled states of ``episodes`` MPC rollouts.

    :param bc_dataset: the clean MPC rollouts (collected if missing).
    :param perturbed_dataset: the perturbed states and their MPC labels (labelled if missing).
    :param sigma: noise standard deviation as a fraction of each state's box half-width.
    :param include_clean: train on the clean rollouts as well.
    Other parameters as in :func:`ampc.learners.bc.behaviour_cloning`.
    """
    # 1. the BC data set's states
    jobs.collect(plant, teacher, bc_dataset, episodes=episodes, steps=steps, region=region, seed=seed,
                 executor=executor, chunk_episodes=chunk_episodes, progress=progress)
    # 2. perturb the visited states (rows are in episode order)
    clean = bc_dataset.table(keys=episodes_up_to(bc_dataset, episodes))
    states, _ = table_arrays(clean, plant.state_names, plant.control_names, successful_only=False)
    episode, step = clean.column("episode").to_numpy(), clean.column("step").to_numpy()
    noisy = perturb_states(plant, states, episode, sigma=sigma, seed=seed)
    # 3. relabel with the MPC, in chunks keyed by row offset: a prefix of a larger run is reused
    jobs.label_into(plant, teacher, perturbed_dataset, noisy, source="perturbed", seed=seed,
                    key_prefix="perturbed", executor=executor, chunk_size=1000,
                    episode=episode, step=step, progress=progress)
    # 4. train
    table = perturbed_dataset.table()
    table = table.filter(pa.array(table.column("episode").to_numpy() < episodes))
    if include_clean:
        table = pa.concat_tables([table, clean])
    split: Split = split_by_episode(table, plant.state_names, plant.control_names, validation_fraction)
    return fit(policy, split, train_config, log_path=log_path, progress=progress)
