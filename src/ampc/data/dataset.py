"""The data set: labelled states in Parquet chunks with a manifest (SPEC section 6).

A data set is a directory::

    DIR/manifest.json            what it is: plant, config, versions, counts, content hash
    DIR/chunks/<key>.parquet     one chunk per unit of work (e.g. 50 episodes), written atomically

Each row is one labelled state: the state columns, the control columns, and provenance
(``episode``, ``step``, ``source``, ``iteration``, ``solver_status``, ``solver_iterations``,
``solve_time_s``, ``seed``, plus ``solver`` and ``cost``).  A chunk is written to a temporary file
and renamed into place, then the manifest is rewritten the same way, so a killed job leaves only
complete chunks; :meth:`Dataset.open` adopts any complete chunk the manifest missed.  A job that
resumes skips the chunks that exist (:meth:`Dataset.has_chunk`), so nothing is lost or duplicated.
Appending (DAgger) is writing more chunks.

Rows are read in chunk-key order, so the same chunks give the same table whatever order they
were written in.  The content hash covers every column except ``solve_time_s`` (wall-clock
timing, which differs between runs); equal hashes mean equal data.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ampc.errors import DataError
from ampc.plants import Plant

FORMAT = "ampc-dataset/1"
SOURCES = ("mpc_rollout", "perturbed", "dagger", "falsifier", "label")
PROVENANCE: dict[str, pa.DataType] = {
    "episode": pa.int64(),
    "step": pa.int64(),
    "source": pa.string(),
    "iteration": pa.int64(),
    "solver_status": pa.string(),
    "solver_iterations": pa.int64(),
    "solve_time_s": pa.float64(),
    "seed": pa.int64(),
    "solver": pa.string(),
    "cost": pa.float64(),
}
UNHASHED = ("solve_time_s",)


def schema_for(plant: Plant) -> pa.Schema:
    """The Arrow schema of a data set of ``plant``."""
    fields = [pa.field(n, pa.float64()) for n in (*plant.state_names, *plant.control_names)]
    fields += [pa.field(n, t) for n, t in PROVENANCE.items()]
    return pa.schema(fields)


def labelled_table(
    plant: Plant, states: np.ndarray, labels, *, source: str, seed: int,
    episode: np.ndarray | int = -1, step: np.ndarray | int = -1, iteration: np.ndarray | int = 0,
) -> pa.Table:
    """Rows for ``states`` and their teacher ``labels`` (:class:`ampc.teacher.Labels`)."""
    if source not in SOURCES:
        raise ValueError(f"unknown source {source!r}")
    states = np.asarray(states, dtype=float).reshape(-1, plant.nx)
    n = len(states)
    cols: dict[str, object] = {}
    for j, name in enumerate(plant.state_names):
        cols[name] = states[:, j]
    controls = np.asarray(labels.controls, dtype=float).reshape(n, plant.nu)
    for j, name in enumerate(plant.control_names):
        cols[name] = controls[:, j]
    full = lambda v: np.broadcast_to(np.asarray(v, dtype=np.int64), (n,))  # noqa: E731
    cols.update(
        episode=full(episode), step=full(step), source=[source] * n, iteration=full(iteration),
        solver_status=[str(s) for s in labels.status],
        solver_iterations=np.asarray(labels.iterations, dtype=np.int64),
        solve_time_s=np.asarray(labels.solve_time_s, dtype=float), seed=full(seed),
        solver=[str(s) for s in labels.solver], cost=np.asarray(labels.cost, dtype=float),
    )
    return pa.table(cols, schema=schema_for(plant))


def table_hash(table: pa.Table) -> str:
    """SHA-256 of a table's content, column by column, ignoring ``solve_time_s``."""
    h = hashlib.sha256()
    for name in table.column_names:
        if name in UNHASHED:
            continue
        col = table.column(name).combine_chunks()
        h.update(name.encode())
        if pa.types.is_string(col.type):
            h.update("\x1f".join(col.to_pylist()).encode())
        else:
            h.update(np.ascontiguousarray(col.to_numpy(zero_copy_only=False)).tobytes())
    return h.hexdigest()


def versions() -> dict[str, str]:
    """Versions of the packages that shape a data set."""
    import casadi

    import ampc

    return {
        "ampc": ampc.__version__, "casadi": casadi.__version__, "numpy": np.__version__,
        "pyarrow": pa.__version__, "python": platform.python_version(),
    }


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


@dataclass
class Dataset:
    """A data set directory; create with :meth:`create`, open with :meth:`open`."""

    path: Path
    manifest: dict

    # ------------------------------------------------------------------ opening
    @classmethod
    def create(cls, path: str | Path, plant: Plant, *, config: dict | None = None) -> "Dataset":
        """Open ``path`` for writing, creating it if needed.

        An existing data set is reopened (to resume or append) if it is of the same plant;
        ``config`` must then equal the recorded one, else :class:`DataError` says so.
        """
        path = Path(path)
        if (path / "manifest.json").exists():
            ds = cls.open(path)
            if ds.manifest["plant"]["name"] != plant.name or ds.manifest["plant"] != plant.describe():
                raise DataError(f"{path} holds a data set of another plant; choose another --out")
            if config is not None and ds.manifest.get("config") != _jsonable(config):
                raise DataError(
                    f"{path} holds a data set made with another configuration; "
                    "rerun with the same options to resume, or choose another --out"
                )
            return ds
        if path.exists() and not path.is_dir():
            raise DataError(f"{path} exists and is not a directory; choose another --out")
        try:
            (path / "chunks").mkdir(parents=True, exist_ok=True)
            probe = path / ".write-test"
            probe.write_text("")
            probe.unlink()
        except OSError as exc:
            raise DataError(f"cannot write to {path}: {exc.strerror or exc}; choose a writable --out") from None
        manifest = {
            "format": FORMAT, "plant": plant.describe(), "config": _jsonable(config or {}),
            "versions": versions(), "schema": [f.name for f in schema_for(plant)], "chunks": {},
        }
        ds = cls(path=path, manifest=manifest)
        ds._write_manifest()
        return ds

    @classmethod
    def open(cls, path: str | Path) -> "Dataset":
        """Open an existing data set; adopts complete chunks the manifest does not list yet."""
        path = Path(path)
        mf = path / "manifest.json"
        if not mf.exists():
            raise DataError(f"{path} is not an ampc data set (no manifest.json); run `ampc collect` first")
        try:
            manifest = json.loads(mf.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise DataError(f"{mf} is unreadable ({exc}); the data set is damaged") from None
        if manifest.get("format") != FORMAT:
            raise DataError(f"{mf} has format {manifest.get('format')!r}, expected {FORMAT!r}")
        ds = cls(path=path, manifest=manifest)
        ds._adopt_orphans()
        return ds

    def _adopt_orphans(self) -> None:
        changed = False
        for file in sorted((self.path / "chunks").glob("*.parquet")):
            key = file.stem
            if key in self.manifest["chunks"]:
                continue
            try:
                table = pq.read_table(file)
            except Exception:
                file.unlink()  # a chunk that cannot be read was never complete
                continue
            self.manifest["chunks"][key] = self._chunk_entry(table, extra={})
            changed = True
        if changed:
            self._write_manifest()

    # ------------------------------------------------------------------ writing
    def has_chunk(self, key: str) -> bool:
        return key in self.manifest["chunks"]

    def write_chunk(self, key: str, table: pa.Table, *, extra: dict | None = None) -> None:
        """Write one chunk atomically and record it in the manifest."""
        if not key.replace("-", "").replace("_", "").isalnum():
            raise ValueError(f"chunk key {key!r} must be alphanumeric with - or _")
        expected = self.manifest["schema"]
        if table.column_names != expected:
            raise DataError(f"chunk {key} has columns {table.column_names}, expected {expected}")
        sink = pa.BufferOutputStream()
        pq.write_table(table, sink, compression="zstd")
        atomic_write_bytes(self.path / "chunks" / f"{key}.parquet", sink.getvalue().to_pybytes())
        self.manifest["chunks"][key] = self._chunk_entry(table, extra=extra or {})
        self._write_manifest()

    def _chunk_entry(self, table: pa.Table, extra: dict) -> dict:
        status = table.column("solver_status").to_numpy(zero_copy_only=False)
        return {"rows": table.num_rows, "failed": int(np.sum(status != "ok")), "hash": table_hash(table), **extra}

    def _write_manifest(self) -> None:
        chunks = self.manifest["chunks"]
        self.manifest["chunks"] = dict(sorted(chunks.items()))
        self.manifest["counts"] = {
            "rows": int(sum(c["rows"] for c in chunks.values())),
            "failed": int(sum(c["failed"] for c in chunks.values())),
            "chunks": len(chunks),
        }
        h = hashlib.sha256()
        for key, c in self.manifest["chunks"].items():
            h.update(f"{key}:{c['hash']};".encode())
        self.manifest["content_hash"] = h.hexdigest()
        atomic_write_text(self.path / "manifest.json", json.dumps(self.manifest, indent=2, sort_keys=False))

    def set_info(self, **info: object) -> None:
        """Record extra top-level information in the manifest (e.g. wall time)."""
        self.manifest.setdefault("info", {}).update(_jsonable(info))
        self._write_manifest()

    # ------------------------------------------------------------------ reading
    @property
    def rows(self) -> int:
        return int(self.manifest.get("counts", {}).get("rows", 0))

    @property
    def content_hash(self) -> str:
        return self.manifest["content_hash"]

    def chunk_keys(self, prefix: str = "") -> list[str]:
        return [k for k in self.manifest["chunks"] if k.startswith(prefix)]

    def table(self, *, keys: Sequence[str] | None = None) -> pa.Table:
        """All rows (or those of ``keys``) as one Arrow table, in chunk-key order."""
        keys = list(self.manifest["chunks"]) if keys is None else sorted(keys)
        names = self.manifest["schema"]
        if not keys:
            return pa.table({n: [] for n in names}).cast(pa.schema(
                [pa.field(n, PROVENANCE.get(n, pa.float64())) for n in names]))
        tables = []
        for key in keys:
            file = self.path / "chunks" / f"{key}.parquet"
            try:
                tables.append(pq.read_table(file))
            except Exception as exc:
                raise DataError(f"chunk {file} is unreadable ({exc}); delete it and rerun to recollect") from None
        return pa.concat_tables(tables)

    def arrays(self, *, successful_only: bool = True, keys: Sequence[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(states, controls)`` as float64 arrays; failed solves dropped by default."""
        table = self.table(keys=keys)
        return table_arrays(table, self.state_names, self.control_names, successful_only=successful_only)

    @property
    def state_names(self) -> list[str]:
        return [s["name"] for s in self.manifest["plant"]["states"]]

    @property
    def control_names(self) -> list[str]:
        return [s["name"] for s in self.manifest["plant"]["controls"]]


def table_arrays(
    table: pa.Table, state_names: Iterable[str], control_names: Iterable[str], *, successful_only: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Split a data set table into ``(states, controls)`` arrays."""
    if successful_only and table.num_rows:
        ok = np.asarray(table.column("solver_status").to_numpy(zero_copy_only=False) == "ok")
        table = table.filter(pa.array(ok))
    states = np.column_stack([table.column(n).to_numpy() for n in state_names]) if table.num_rows else np.empty((0, len(list(state_names))))
    controls = np.column_stack([table.column(n).to_numpy() for n in control_names]) if table.num_rows else np.empty((0, len(list(control_names))))
    return states.astype(float), controls.astype(float)


def _jsonable(obj: object) -> object:
    """A JSON round trip, so configs compare equal after being written and read."""
    return json.loads(json.dumps(obj, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
