"""Reading files of states given by a user (.csv, .parquet, .npy) and writing label files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ampc.data.dataset import atomic_write_bytes
from ampc.errors import DataError
from ampc.plants import Plant


def read_states(path: str | Path, plant: Plant) -> np.ndarray:
    """States ``(n, nx)`` from a file whose columns are named as the plant's states.

    ``.csv`` and ``.parquet`` need a column per state name (other columns are ignored); ``.npy``
    must hold a plain float array of shape ``(n, nx)`` in state order (loaded without pickle).
    Raises :class:`DataError` for a missing or malformed file, missing columns, or NaN/inf values.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"states file {path} does not exist")
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            arr = np.load(path, allow_pickle=False)
            if arr.ndim != 2 or arr.shape[1] != plant.nx:
                raise DataError(f"{path} holds an array of shape {arr.shape}; expected (n, {plant.nx}) "
                                f"with columns {', '.join(plant.state_names)}")
            states = arr.astype(float)
        elif suffix in (".csv", ".parquet"):
            if suffix == ".csv":
                import pyarrow.csv as pcsv

                table = pcsv.read_csv(path)
            else:
                table = pq.read_table(path)
            missing = [n for n in plant.state_names if n not in table.column_names]
            if missing:
                raise DataError(f"{path} lacks column(s) {', '.join(missing)}; plant {plant.name!r} "
                                f"needs {', '.join(plant.state_names)}")
            try:
                states = np.column_stack([table.column(n).to_numpy(zero_copy_only=False).astype(float)
                                          for n in plant.state_names])
            except (ValueError, TypeError, pa.ArrowInvalid) as exc:
                raise DataError(f"{path}: state columns must be numeric ({exc})") from None
        else:
            raise DataError(f"unsupported states file type {suffix!r}: use .csv, .parquet or .npy")
    except DataError:
        raise
    except Exception as exc:
        raise DataError(f"cannot read states file {path}: {str(exc).splitlines()[0]}") from None
    if len(states) == 0:
        raise DataError(f"{path} holds no states")
    bad = ~np.all(np.isfinite(states), axis=1)
    if bad.any():
        rows = np.flatnonzero(bad)
        raise DataError(f"{path} has {bad.sum()} row(s) with NaN or inf states (first at row {rows[0]}); "
                        "remove or fix them")
    return states


def write_parquet(table: pa.Table, path: str | Path) -> None:
    """Write a table to a Parquet file atomically."""
    path = Path(path)
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="zstd")
    try:
        atomic_write_bytes(path, sink.getvalue().to_pybytes())
    except OSError as exc:
        raise DataError(f"cannot write {path}: {exc.strerror or exc}; choose a writable --out") from None


def check_writable(path: str | Path) -> None:
    """Fail early, before any work, if ``path`` cannot be created."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        probe = parent / f".{path.name}.probe"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise DataError(f"cannot write {path}: {exc.strerror or exc}; choose a writable --out") from None
