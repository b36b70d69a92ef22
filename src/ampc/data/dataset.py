"""The data set: labelled states in Parquet chunks with a manifest.

A data set is a directory::

    DIR/manifest.json            what it is: plant, config, versions, counts, content hash, chunks
    DIR/chunks/<key>.parquet     one chunk per unit of work (e.g. 50 episodes), written atomically
    DIR/.lock                    the advisory lock a writer holds (``fcntl.flock``)

Each row is one labelled state: the state columns, the parameter columns of a parametric OCP
(their names, units and ranges in the manifest's ``parameters``), the control columns, and provenance
(``episode``, ``step``, ``source``, ``iteration``, ``solver_status``, ``solver_iterations``,
``solve_time_s``, ``seed``, plus ``solver`` and ``cost``).  A chunk is written to a temporary file
and renamed into place, then the manifest is rewritten the same way, so a killed job leaves only
complete chunks.

Writers and readers:

* :meth:`Dataset.create` opens a folder for writing.  It takes the folder's lock (a second writer
  is refused at once, with a line naming the folder), removes stale ``*.tmp`` files, checks the
  plant and configuration, verifies every chunk in full (SHA-256 of the file) and drops a chunk
  that is missing or altered from the manifest and the folder, so that the job that resumes
  collects it again.  It adopts a complete chunk the manifest missed (a kill between the chunk and
  the manifest) only if the chunk's provenance digest (plant, configuration -- seed included --
  recorded in its Parquet metadata) is the manifest's; a chunk of another data set in the folder
  is refused, with what to do.
* :meth:`Dataset.open` opens for reading only: it never writes (it works on a read-only folder),
  adopts nothing, and checks each chunk's size on open; :meth:`Dataset.table` checks each chunk's
  SHA-256 as it reads it, and :meth:`Dataset.verify` checks them all before training.

Rows are read in chunk-key order, so the same chunks give the same table whatever order they
were written in.  The content hash is a hash of the rows -- every column except ``solve_time_s``
(wall-clock timing, which differs between runs) -- that does not depend on how they are split
into chunks or in what order the chunks were written (see :func:`table_hash`); equal hashes mean
equal rows.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, NamedTuple, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ampc.errors import DataError, read_bytes
from ampc.data.hashing import PROVENANCE_KEY, combined_hash, provenance_digest, rows_digest, versions
from ampc.data.schema import (FORMAT, OLD_FORMATS, PROVENANCE, parameter_records, schema_for, table_arrays,
                              table_parameter_arrays)
from ampc.files import acquire_lock, atomic_write_bytes, atomic_write_text, probe_writable, release_lock, write_error
from ampc.plants import Plant

if TYPE_CHECKING:
    pass

log = logging.getLogger(__name__)

SOURCES = ("mpc_rollout", "perturbed", "dagger", "falsifier", "label")


# ---------------------------------------------------------------------- content hash


# ---------------------------------------------------------------------- writing files


# ---------------------------------------------------------------------- the writers' lock


# ---------------------------------------------------------------------- the manifest
def _damaged(mf: Path, reason: str) -> DataError:
    return DataError(f"{mf} is damaged ({reason}); move {mf.parent} away (or delete it) and rerun the "
                     "command that made it to collect the data set again")


#: The largest data-set manifest that is read (checked before it is parsed): ~250 bytes per chunk,
#: so 64 MiB holds ~250,000 chunks (5 million episodes of 20 per chunk); JSON parsing takes ~10x
#: the file's size in memory.  A manifest of 10**7 chunk entries was read until a MemoryError at 7.3 GB.
MAX_MANIFEST_BYTES = 64 * 2**20
_CHUNK_FIELDS = {"rows": int, "failed": int, "rows_digest": str, "bytes": int, "sha256": str}


def read_manifest(path: str | Path) -> dict[str, Any]:
    """The manifest of the data set at ``path``, checked for shape (nothing is written).

    Raises :class:`DataError`, one line: no data set there, a damaged manifest (not JSON, not an
    object, keys missing) with what to do, or a format of another ampc version.
    """
    path = Path(path)
    mf = path / "manifest.json"
    if not mf.is_file():
        if path.exists() and not path.is_dir():
            raise DataError(f"{path} is a file, not an ampc data set folder")
        raise DataError(f"{path} is not an ampc data set (no manifest.json); run `ampc collect` first")
    raw = read_bytes(mf, DataError, "check the folder's permissions", limit=MAX_MANIFEST_BYTES)
    try:
        manifest = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise _damaged(mf, "not JSON text") from None
    if not isinstance(manifest, dict):
        raise _damaged(mf, f"a JSON {type(manifest).__name__}, not an object")
    fmt = manifest.get("format")
    if fmt in OLD_FORMATS:
        raise DataError(f"{path} was written by an older ampc (format {fmt}, without chunk checksums); "
                        "collect it again into a new folder")
    if fmt != FORMAT:
        if "format" not in manifest:
            raise _damaged(mf, "no 'format'")
        raise DataError(f"{mf} has format {fmt!r}, expected {FORMAT!r}: it was written by another ampc version")
    for key, kind in (("plant", dict), ("config", (dict, list, str, int, float, bool, type(None))),
                      ("schema", list), ("chunks", dict), ("provenance", str)):
        if key not in manifest:
            raise _damaged(mf, f"no {key!r}")
        if not isinstance(manifest[key], kind):
            raise _damaged(mf, f"{key!r} is a JSON {type(manifest[key]).__name__}")
    plant = manifest["plant"]
    for part in ("states", "controls"):
        if not isinstance(plant.get(part), list) or not all(isinstance(s, dict) and isinstance(s.get("name"), str)
                                                          for s in plant[part]):
            raise _damaged(mf, f"'plant' has no list of {part}")
    if not all(isinstance(n, str) for n in manifest["schema"]):
        raise _damaged(mf, "'schema' is not a list of column names")
    params = manifest.get("parameters", [])
    if not isinstance(params, list) or not all(
            isinstance(q, dict) and isinstance(q.get("name"), str) and q["name"] in manifest["schema"]
            and all(isinstance(q.get(k), (int, float)) and not isinstance(q.get(k), bool) for k in ("low", "high"))
            for q in params):
        raise _damaged(mf, "'parameters' is not a list of {name, low, high} records of its columns")
    for name, entry in manifest["chunks"].items():
        if not isinstance(entry, dict) or any(not isinstance(entry.get(f), t) or isinstance(entry.get(f), bool)
                                              for f, t in _CHUNK_FIELDS.items()):
            raise _damaged(mf, f"the entry of chunk {name!r} lacks {', '.join(_CHUNK_FIELDS)}")
        if not _valid_key(name):
            raise _damaged(mf, f"chunk name {name!r} is not a chunk key")
    return manifest


def _valid_key(key: str) -> bool:
    return bool(key) and key.replace("-", "").replace("_", "").isalnum() and key.isascii()


def _first_difference(old: object, new: object, where: str = "") -> tuple[str, object, object] | None:
    """The first key (dotted) at which two JSON values differ, with both values."""
    if isinstance(old, dict) and isinstance(new, dict):
        for key in [*old, *(k for k in new if k not in old)]:
            sub = f"{where}.{key}" if where else str(key)
            if key not in old:
                return sub, "(not set)", new[key]
            if key not in new:
                return sub, old[key], "(not set)"
            found = _first_difference(old[key], new[key], sub)
            if found:
                return found
        return None
    return None if old == new else (where or "(the whole configuration)", old, new)


def _short(value: object) -> str:
    text = value if isinstance(value, str) and value == "(not set)" else json.dumps(value, default=str)
    return text if len(text) <= 60 else text[:57] + "..."


# ---------------------------------------------------------------------- the data set
class RowGroup(NamedTuple):
    """One Parquet row group of a chunk (:meth:`Dataset.row_groups`).

    :param key: the chunk's key.
    :param number: the row group's index in the chunk's file.
    :param rows: its rows.
    :param bytes: its uncompressed size (all columns).
    """

    key: str
    number: int
    rows: int
    bytes: int


@dataclass(eq=False, kw_only=True)
class Dataset:
    """A data set directory; create (for writing) with :meth:`create`, read with :meth:`open`.

    :param path: the data set's folder.
    :param manifest: its manifest (plant, config, versions, schema, chunks, counts, content hash).
    :param writable: whether this object may write (made by :meth:`create`, holding the lock).
    :param dropped: chunks a writer found missing or altered and removed, to be collected again,
        as ``(key, reason)``.
    :param _lock: the lock this writer holds (internal; released by :meth:`close`).
    """

    path: Path
    manifest: dict[str, Any]
    writable: bool = False
    dropped: list[tuple[str, str]] = field(default_factory=list)
    _lock: str | None = field(default=None, repr=False)

    # ------------------------------------------------------------------ opening
    @classmethod
    def create(cls, path: str | Path, plant: Plant, *, config: dict[str, Any] | None = None,
               sequence: int = 0, sensitivities: bool = False, parameters: Sequence[Any] = ()) -> "Dataset":
        """Open ``path`` for writing, creating it if needed; the object holds the folder's lock.

        An existing data set is reopened (to resume or append) if it is of the same plant;
        ``config`` must then equal the recorded one, else :class:`DataError` names the first key
        that differs.  A second writer of the same folder (another process) is refused at once.
        Each chunk is verified in full; a missing or altered one is removed (see :attr:`dropped`)
        so that the job that resumes collects it again.  Call :meth:`close` (or use ``with``) to
        release the lock early; it is released when the object is garbage collected otherwise.
        ``sequence``: the horizon of a data set of control sequences (:func:`schema_for`).
        With ``sensitivities`` a new data set has the sensitivity columns (:func:`schema_for`).
        ``parameters`` (:class:`ampc.ocp.Parameter` objects) are columns after the states, their
        names, units and ranges recorded in the manifest; reopening with others is refused.
        """
        path = Path(path)
        if path.exists() and not path.is_dir():
            raise DataError(f"{path} exists and is not a directory; choose another --out")
        try:
            (path / "chunks").mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise write_error(path, exc) from None
        lock = acquire_lock(path)
        try:
            probe_writable(path)
            _remove_stale_temporaries(path)
            if (path / "manifest.json").exists():
                ds = cls(path=path, manifest=read_manifest(path), writable=True)
                ds._check_same(plant, config)
                check_parameters(ds, parameters)
                ds._repair()
            else:
                manifest: dict[str, Any] = {
                    "format": FORMAT, "plant": plant.describe(), "config": _jsonable(config or {}),
                    "versions": versions(), "chunks": {},
                    "schema": [f.name for f in schema_for(plant, [p.name for p in parameters], sequence=sequence,
                                                          sensitivities=sensitivities)],
                }
                if parameters:  # absent without parameters: such a manifest is as before they existed
                    manifest["parameters"] = parameter_records(parameters)
                manifest["provenance"] = provenance_digest(manifest["plant"], manifest["config"])
                ds = cls(path=path, manifest=manifest, writable=True)
                ds._write_manifest()
            ds._lock = lock  # released by close(), or when the object is collected
            return ds
        except BaseException:
            release_lock(lock)
            raise

    @classmethod
    def open(cls, path: str | Path) -> "Dataset":
        """Open an existing data set for reading; writes nothing, so works on a read-only folder.

        Each chunk's file must exist with the size recorded at write (a cheap check); its SHA-256
        is checked when it is read (:meth:`table`) and by :meth:`verify`.
        """
        path = Path(path)
        ds = cls(path=path, manifest=read_manifest(path))
        for key in ds.manifest["chunks"]:
            problem = ds._size_problem(key)
            if problem:
                raise ds._damaged_chunk(key, problem)
        return ds

    def close(self) -> None:
        """Release the writer's lock (nothing to do for a reader); the object can no longer write."""
        if self._lock is not None:
            lock, self._lock = self._lock, None
            self.writable = False
            release_lock(lock)

    def __enter__(self) -> "Dataset":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass

    def _check_same(self, plant: Plant, config: dict[str, Any] | None) -> None:
        recorded = self.manifest["plant"]
        if recorded.get("name") != plant.name or recorded != _jsonable(plant.describe()):
            found = _first_difference(recorded, _jsonable(plant.describe()))
            what = f" ({found[0]} was {_short(found[1])}, now {_short(found[2])})" if found else ""
            raise DataError(f"{self.path} holds a data set of another plant{what}; choose another --out")
        if config is not None and self.manifest["config"] != _jsonable(config):
            key, old, new = _first_difference(self.manifest["config"], _jsonable(config)) or ("?", None, None)
            raise DataError(
                f"{self.path} holds a data set made with another configuration ({key} was {_short(old)}, "
                f"now {_short(new)}); rerun with the same options to resume, or choose another --out"
            )

    def _repair(self) -> None:
        """Adopt the complete chunks of this data set the manifest missed, and drop bad chunks.

        A chunk file of another data set in the folder is refused before anything changes.  A
        chunk of the manifest that is missing, of another size or another SHA-256 is removed from
        the manifest and the folder (with a warning), so that the job that resumes collects it.
        """
        adopted, foreign = {}, []
        for file in sorted((self.path / "chunks").glob("*.parquet")):
            key = file.stem
            if key in self.manifest["chunks"]:
                continue
            entry = self._adoptable(file) if _valid_key(key) else None
            if entry is None:
                foreign.append(file.name)
            else:
                adopted[key] = entry
        if foreign:
            raise DataError(
                f"{self.path / 'chunks'} holds {len(foreign)} chunk file(s) that are not part of this data set "
                f"(another plant, configuration or seed, or unreadable; first: {foreign[0]}); move them out of "
                "that folder and rerun"
            )
        changed = bool(adopted)
        for key in list(self.manifest["chunks"]):
            problem = self._size_problem(key) or self._hash_problem(key)
            if problem is None:
                continue
            if problem.startswith("cannot be read"):
                raise self._damaged_chunk(key, problem)
            self._file(key).unlink(missing_ok=True)
            del self.manifest["chunks"][key]
            self.dropped.append((key, problem))
            # the one notice (a command does not print its own): the chunk, the data set, what was wrong
            log.warning("ampc: chunk %s of %s %s; removed, to be collected again", key, self.path, problem)
            changed = True
        self.manifest["chunks"].update(adopted)
        if changed:
            self._write_manifest()

    def _adoptable(self, file: Path) -> dict[str, Any] | None:
        """The manifest entry of an orphan chunk if it belongs to this data set, else ``None``."""
        try:
            data = file.read_bytes()
            table = pq.read_table(pa.BufferReader(data))
        except Exception:
            return None
        meta = table.schema.metadata or {}
        if meta.get(PROVENANCE_KEY, b"").decode(errors="replace") != self.manifest["provenance"]:
            return None
        if table.column_names != self.manifest["schema"]:
            return None
        return self._chunk_entry(table, data, extra={})

    # ------------------------------------------------------------------ verifying
    def _file(self, key: str) -> Path:
        return self.path / "chunks" / f"{key}.parquet"

    def _size_problem(self, key: str) -> str | None:
        try:
            size = self._file(key).stat().st_size
        except FileNotFoundError:
            return "is missing"
        except OSError as exc:
            return f"cannot be read ({exc.strerror or exc})"
        expected = self.manifest["chunks"][key]["bytes"]
        return None if size == expected else f"has {size} bytes, not the {expected} written (truncated or replaced)"

    def _hash_problem(self, key: str, data: bytes | None = None) -> str | None:
        try:
            data = self._file(key).read_bytes() if data is None else data
        except OSError as exc:
            return f"cannot be read ({exc.strerror or exc})"
        if hashlib.sha256(data).hexdigest() != self.manifest["chunks"][key]["sha256"]:
            return "is not the file that was written (its SHA-256 differs: altered or replaced)"
        return None

    def _damaged_chunk(self, key: str, problem: str) -> DataError:
        if problem.startswith("cannot be read"):
            return DataError(f"chunk {self._file(key)} {problem}; check the permissions of {self.path}")
        return DataError(f"chunk {self._file(key)} {problem}; rerun the command that wrote {self.path} with the "
                         "same options to collect it again (it verifies every chunk and replaces a bad one)")

    def _unreadable(self, key: str, exc: Exception) -> DataError:
        return self._damaged_chunk(key, f"is unreadable ({str(exc).splitlines()[0] if str(exc) else exc})")

    def verify(self) -> None:
        """Check every chunk in full (size and SHA-256 of the file) before training on the data.

        Raises :class:`DataError`, one line naming the first bad chunk and what to do.
        """
        for key in self.manifest["chunks"]:
            problem = self._size_problem(key) or self._hash_problem(key)
            if problem:
                raise self._damaged_chunk(key, problem)

    # ------------------------------------------------------------------ writing
    def has_chunk(self, key: str) -> bool:
        return key in self.manifest["chunks"]

    def _check_writable(self) -> None:
        if not self.writable:
            raise DataError(f"{self.path} was opened for reading; open it with Dataset.create to write")

    def write_chunk(self, key: str, table: pa.Table, *, extra: dict[str, Any] | None = None) -> None:
        """Write one chunk atomically and record it (size, SHA-256, row digest) in the manifest."""
        self._check_writable()
        if not _valid_key(key):
            raise ValueError(f"chunk key {key!r} must be alphanumeric with - or _")
        expected = self.manifest["schema"]
        if table.column_names != expected:
            raise DataError(f"chunk {key} has columns {table.column_names}, expected {expected}")
        meta = dict(table.schema.metadata or {})
        meta[PROVENANCE_KEY] = self.manifest["provenance"].encode()
        sink = pa.BufferOutputStream()
        pq.write_table(table.replace_schema_metadata(meta), sink, compression="zstd")
        data = sink.getvalue().to_pybytes()
        atomic_write_bytes(self._file(key), data)
        self.manifest["chunks"][key] = self._chunk_entry(table, data, extra=extra or {})
        self._write_manifest()

    def _chunk_entry(self, table: pa.Table, data: bytes, extra: dict[str, Any]) -> dict[str, Any]:
        status = table.column("solver_status").to_numpy(zero_copy_only=False)
        return {"rows": table.num_rows, "failed": int(np.sum(status != "ok")),
                "rows_digest": f"{rows_digest(table):064x}", "bytes": len(data),
                "sha256": hashlib.sha256(data).hexdigest(), **extra}

    def _write_manifest(self) -> None:
        chunks = self.manifest["chunks"] = dict(sorted(self.manifest["chunks"].items()))
        self.manifest["counts"] = {
            "rows": int(sum(c["rows"] for c in chunks.values())),
            "failed": int(sum(c["failed"] for c in chunks.values())),
            "chunks": len(chunks),
        }
        self.manifest["content_hash"] = self.content_hash
        atomic_write_text(self.path / "manifest.json", json.dumps(self.manifest, indent=2, sort_keys=False))

    def set_info(self, **info: object) -> None:
        """Record extra top-level information in the manifest (e.g. wall time)."""
        self._check_writable()
        self.manifest.setdefault("info", {}).update(_jsonable(info))
        self._write_manifest()

    # ------------------------------------------------------------------ reading
    @property
    def rows(self) -> int:
        return int(sum(c["rows"] for c in self.manifest["chunks"].values()))

    @property
    def content_hash(self) -> str:
        """The :func:`table_hash` of all rows, from the chunks' row digests (no chunk is read)."""
        return combined_hash(self.manifest["schema"], [c["rows_digest"] for c in self.manifest["chunks"].values()])

    def chunk_keys(self, prefix: str = "") -> list[str]:
        return [k for k in self.manifest["chunks"] if k.startswith(prefix)]

    def table(self, *, keys: Sequence[str] | None = None, check: Any = None) -> pa.Table:
        """All rows (or those of ``keys``) as one Arrow table, in chunk-key order.

        Each chunk's SHA-256 is checked as it is read; a bad chunk is one :class:`DataError`.
        ``check``: a :class:`ampc.data.checks.LabelChecker` that sees every chunk and then refuses
        (one line naming the chunk, the column and the worst row) labels outside the teacher's
        bounds; an override it allows is recorded in the manifest's info (``bad_labels_allowed``)
        when the data set is open for writing.
        """
        keys = list(self.manifest["chunks"]) if keys is None else sorted(keys)
        names = self.manifest["schema"]
        if not keys:
            return pa.table({n: [] for n in names}).cast(pa.schema(
                [pa.field(n, PROVENANCE.get(n, pa.float64())) for n in names]))
        return pa.concat_tables([table for _, table in self.chunk_tables(keys=keys, check=check)])

    def chunk_tables(self, *, keys: Sequence[str] | None = None, check: Any = None) -> Iterator[tuple[str, pa.Table]]:
        """``(key, table)`` of each chunk (or those of ``keys``) in chunk-key order, one in memory at a
        time, checked as :meth:`table` checks them (``check`` finishes after the last chunk)."""
        keys = list(self.manifest["chunks"]) if keys is None else sorted(keys)
        for key in keys:
            if key not in self.manifest["chunks"]:
                raise DataError(f"{self.path} has no chunk {key!r}")
            problem = self._size_problem(key)
            data = None
            if problem is None:
                data = self._file(key).read_bytes()
                problem = self._hash_problem(key, data)
            if problem:
                raise self._damaged_chunk(key, problem)
            try:
                table = pq.read_table(pa.BufferReader(data))
            except Exception as exc:
                raise self._unreadable(key, exc) from None
            meta = {k: v for k, v in (table.schema.metadata or {}).items() if k != PROVENANCE_KEY}
            if check is not None:
                check.chunk(key, table)
            yield key, table.replace_schema_metadata(meta or None)
        if check is not None:
            check.finish(str(self.path))
            if check.override is not None:
                log.warning("ampc: %s: training on %d labelled rows outside the teacher's bounds (allowed); worst: "
                            "chunk %s, %s row %d", self.path, check.override["bad_rows"],
                            check.override["worst_chunk"], check.override["column"], check.override["row"])
                if self.writable:
                    self.set_info(bad_labels_allowed=check.override)

    def row_groups(self, keys: Sequence[str] | None = None) -> list[RowGroup]:
        """The Parquet row groups of the chunks (or those of ``keys``) in chunk-key order, from the
        files' footers (no rows are read): what a reader that streams the data set reads one at a time."""
        out = []
        for key in (list(self.manifest["chunks"]) if keys is None else sorted(keys)):
            try:
                meta = pq.ParquetFile(self._file(key)).metadata
            except Exception as exc:
                raise self._unreadable(key, exc) from None
            for i in range(meta.num_row_groups):
                group = meta.row_group(i)
                out.append(RowGroup(key, i, group.num_rows, group.total_byte_size))
        return out

    def read_row_group(self, group: RowGroup, columns: Sequence[str]) -> pa.Table:
        """The ``columns`` of one row group (:meth:`row_groups`); its chunk's size is checked (its
        SHA-256 is checked by :meth:`chunk_tables` and :meth:`verify`)."""
        problem = self._size_problem(group.key)
        if problem:
            raise self._damaged_chunk(group.key, problem)
        try:
            return pq.ParquetFile(self._file(group.key)).read_row_group(group.number, columns=list(columns))
        except Exception as exc:
            raise self._unreadable(group.key, exc) from None

    def arrays(self, *, successful_only: bool = True, keys: Sequence[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(states, controls)`` as float64 arrays; failed solves dropped by default."""
        table = self.table(keys=keys)
        return table_arrays(table, self.state_names, self.control_names, successful_only=successful_only)

    def parameter_arrays(self, *, successful_only: bool = True,
                         keys: Sequence[str] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(states, params, controls)`` as float64 arrays (``params`` ``(n, np)``, its columns
        :attr:`parameter_names`; ``(n, 0)`` without parameters); failed solves dropped by default."""
        table = self.table(keys=keys)
        return table_parameter_arrays(table, self.state_names, self.parameter_names, self.control_names,
                                      successful_only=successful_only)

    @property
    def parameters(self) -> list[dict[str, Any]]:
        """The manifest's parameters: ``name``, ``unit``, ``low``, ``high``, ``nominal`` each (none: ``[]``)."""
        return list(self.manifest.get("parameters", []))

    @property
    def parameter_names(self) -> list[str]:
        return [p["name"] for p in self.parameters]

    @property
    def state_names(self) -> list[str]:
        return [s["name"] for s in self.manifest["plant"]["states"]]

    @property
    def control_names(self) -> list[str]:
        return [s["name"] for s in self.manifest["plant"]["controls"]]


def _remove_stale_temporaries(path: Path) -> None:
    """Temporary files of a writer that was killed (the caller holds the lock: none is live)."""
    for tmp in [*path.glob(".manifest.json.*.tmp"), *(path / "chunks").glob("*.tmp")]:
        if tmp.is_file():
            try:
                tmp.unlink()
            except FileNotFoundError:
                pass
            except OSError as exc:
                raise write_error(tmp, exc) from None


def check_parameters(dataset: "Dataset", parameters: Sequence[Any]) -> None:
    """Refuse (one line) a data set whose parameter columns or ranges are not ``parameters``'
    (:class:`ampc.ocp.Parameter` objects, e.g. the config's ``[parameters]``)."""
    recorded = {p["name"]: p for p in dataset.parameters}
    wanted = {p["name"]: p for p in parameter_records(parameters)}
    if list(recorded) != list(wanted):
        have = ", ".join(recorded) or "none"
        raise DataError(f"{dataset.path} holds a data set with parameters {have}, but the config declares "
                        f"{', '.join(wanted) or 'none'}; use a data set made with these parameters, or choose another --out")
    for name, want in wanted.items():
        got = recorded[name]
        if (got["low"], got["high"]) != (want["low"], want["high"]):
            raise DataError(f"{dataset.path}: parameter {name!r} has the range [{got['low']}, {got['high']}] in the "
                            f"data set but [{want['low']}, {want['high']}] in the config; use a data set made with "
                            "this range, or choose another --out")


def _jsonable(obj: object) -> object:
    """A JSON round trip, so configs compare equal after being written and read."""
    return json.loads(json.dumps(obj, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
