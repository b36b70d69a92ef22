"""A data set larger than memory, read a Parquet row group at a time for the trainer.

:class:`DatasetStream` is what :func:`ampc.learn.train_stream` reads: the training rows of a
data set's chunks (row groups in a seeded random order each epoch, one read ahead in a thread
while the optimiser works) and its validation rows (in chunk order), held out by episode by the
rule of :func:`ampc.learners.common.split_by_episode` (:func:`held_out_episodes`,
:func:`held_out_rows`), so that the validation set is the in-memory path's, row for row.
Building one reads the data set twice, a chunk at a time: once whole (checksums and the label
check, as :meth:`ampc.data.Dataset.table` reads it) to learn each (source, iteration) group's
episodes, once the provenance columns alone to count the rows of each part.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Iterator, Sequence

import numpy as np
import pyarrow as pa

from ampc.data import Dataset, RowGroup

#: The provenance columns that decide a row's part: its group, episode and whether it was solved.
SPLIT_COLUMNS = ("source", "iteration", "episode", "solver_status")


def held_out_episodes(episodes: np.ndarray, fraction: float) -> set:
    """The validation episodes of one (source, iteration) group: the last ``fraction`` of its
    distinct episode numbers."""
    uniq = np.unique(episodes)
    n_val = int(round(len(uniq) * fraction))
    return set(uniq[len(uniq) - n_val:].tolist()) if n_val else set()


def held_out_rows(rows: int, fraction: float) -> int:
    """How many of the last rows of a group without episode numbers are validation rows."""
    return int(round(rows * fraction))


@dataclass
class _Group:
    episodes: set = field(default_factory=set)
    rows: int = 0
    numbered: bool = True  # every row has an episode (>= 0)


@dataclass
class _Part:
    group: RowGroup
    offsets: dict  # (source, iteration) -> rows of the group before this row group
    train: int = 0
    validation: int = 0


class DatasetStream:
    """The training and validation rows of ``dataset`` (its ``keys``) as :class:`ampc.learn.Stream`.

    :param dataset: the data set.
    :param state_names: its state columns.
    :param control_names: its control columns (the labels).
    :param validation_fraction: the share of each group's episodes held out (the last ones).
    :param parameter_names: parameter columns, inputs after the states.
    :param keys: the chunks to read (default: all).
    :param max_iteration: only rows of ``iteration <= max_iteration`` (a round learner's aggregate).
    :param seed: seeds the order of the row groups in each epoch.
    :param check: a :class:`ampc.data.checks.LabelChecker` that sees every chunk once.
    """

    def __init__(self, dataset: Dataset, state_names: Sequence[str], control_names: Sequence[str],
                 validation_fraction: float, parameter_names: Sequence[str] = (), *,
                 keys: Sequence[str] | None = None, max_iteration: int | None = None, seed: int = 0,
                 check: Any = None) -> None:
        self.dataset, self.seed, self.max_iteration = dataset, seed, max_iteration
        self.fraction = validation_fraction
        self.input_names = [*state_names, *parameter_names]
        self.control_names = list(control_names)
        self.columns = list(dict.fromkeys([*self.input_names, *self.control_names, *SPLIT_COLUMNS]))
        self.train_jacobians = None  # the Jacobian terms need the data in memory
        groups: dict[tuple, _Group] = {}
        by_chunk: dict[str, list[RowGroup]] = {}
        for rg in dataset.row_groups(keys):
            by_chunk.setdefault(rg.key, []).append(rg)
        self.parts: list[_Part] = []
        for key, table in dataset.chunk_tables(keys=keys, check=check):  # checksums and labels, a chunk at a time
            start = 0
            for rg in by_chunk.get(key, []):
                offsets = {}
                for gkey, ep in self._groups_of(table.slice(start, rg.rows)):
                    g = groups.setdefault(gkey, _Group())
                    offsets[gkey] = g.rows
                    g.rows += len(ep)
                    g.numbered &= bool((ep >= 0).all())
                    g.episodes.update(np.unique(ep[ep >= 0]).tolist())
                self.parts.append(_Part(rg, offsets))
                start += rg.rows
        self.held = {k: held_out_episodes(np.fromiter(g.episodes, dtype=np.int64), validation_fraction)
                     if g.numbered else None for k, g in groups.items()}
        self.last_rows = {k: g.rows - held_out_rows(g.rows, validation_fraction) for k, g in groups.items()}
        for part in self.parts:  # count each part's rows from the provenance columns alone
            train, val = self._masks(part, dataset.read_row_group(part.group, SPLIT_COLUMNS))
            part.train, part.validation = int(train.sum()), int(val.sum())
        self.train_rows = sum(p.train for p in self.parts)
        self.validation_rows = sum(p.validation for p in self.parts)

    @property
    def sizes(self) -> dict[str, int]:
        return {"train": self.train_rows, "validation": self.validation_rows}

    def _groups_of(self, table: pa.Table) -> Iterator[tuple[tuple, np.ndarray]]:
        """``((source, iteration), episodes)`` of each group in ``table``'s kept rows, in row order."""
        src = table.column("source").to_numpy(zero_copy_only=False)
        it = table.column("iteration").to_numpy()
        ep = table.column("episode").to_numpy()
        keep = np.ones(len(it), dtype=bool) if self.max_iteration is None else it <= self.max_iteration
        for gkey in dict.fromkeys(zip(src[keep].tolist(), it[keep].tolist())):
            yield gkey, ep[keep & (src == gkey[0]) & (it == gkey[1])]

    def _masks(self, part: _Part, table: pa.Table) -> tuple[np.ndarray, np.ndarray]:
        """The training and validation rows of one row group (failed solves in neither)."""
        src = table.column("source").to_numpy(zero_copy_only=False)
        it = table.column("iteration").to_numpy()
        ep = table.column("episode").to_numpy()
        ok = table.column("solver_status").to_numpy(zero_copy_only=False) == "ok"
        keep = np.ones(len(it), dtype=bool) if self.max_iteration is None else it <= self.max_iteration
        val = np.zeros(len(it), dtype=bool)
        for gkey, offset in part.offsets.items():
            rows = keep & (src == gkey[0]) & (it == gkey[1])
            held = self.held[gkey]
            if held is not None:
                val |= rows & np.isin(ep, list(held))
            else:
                position = offset + np.cumsum(rows) - 1
                val |= rows & (position >= self.last_rows[gkey])
        return keep & ~val & ok, keep & val & ok

    def _arrays(self, part: _Part, table: pa.Table, which: int) -> tuple[np.ndarray, np.ndarray]:
        mask = self._masks(part, table)[which]
        inputs = np.column_stack([table.column(n).to_numpy() for n in self.input_names]).astype(float)[mask]
        controls = np.column_stack([table.column(n).to_numpy() for n in self.control_names]).astype(float)[mask]
        return inputs, controls

    def _blocks(self, parts: list[_Part], which: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """The rows of ``parts`` (``which``: 0 training, 1 validation), the next part read in a thread
        while the caller works on the current one."""
        if not parts:
            return
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="ampc-stream") as pool:
            read = lambda p: self.dataset.read_row_group(p.group, self.columns)  # noqa: E731
            pending = pool.submit(read, parts[0])
            for i, part in enumerate(parts):
                table = pending.result()
                if i + 1 < len(parts):
                    pending = pool.submit(read, parts[i + 1])
                yield self._arrays(part, table, which)

    def train_blocks(self, epoch: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Each row group's training rows, the row groups in the order the seed and ``epoch`` draw."""
        parts = [p for p in self.parts if p.train]
        order = np.random.default_rng([self.seed, epoch]).permutation(len(parts))
        return self._blocks([parts[i] for i in order], 0)

    def validation_blocks(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Each row group's validation rows, in chunk order."""
        return self._blocks([p for p in self.parts if p.validation], 1)


__all__ = ["SPLIT_COLUMNS", "DatasetStream", "held_out_episodes", "held_out_rows"]
