"""Export a saved policy for deployment: ONNX, or dependency-free C99 (``ampc export``).

``export_policy(policy_dir, out_dir, format="onnx"|"c")`` reads a policy folder written by
:func:`ampc.policy.save_policy` (its weights' sha256 checked against the sidecar) and writes:

* ``onnx`` -- ``policy.onnx`` (input ``state`` [batch, nx] float32, output ``control``
  [batch, nu] float32, normalisation and saturation inside) and its ``policy.json`` sidecar; the
  folder loads with ``ampc.runtime.load(out_dir, "onnx")``;
* ``c`` -- ``ampc_policy.h`` / ``ampc_policy.c`` (one entry point
  ``void ampc_policy(const float state[AMPC_NX], float control[AMPC_NU])``, see
  :mod:`ampc.export.c`), an example ``main.c`` (stdin states -> controls, ``--bench N``) and a
  ``Makefile`` (``make``, ``make bench``, ``make shared``, ``make clean``).
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from ampc.data.dataset import atomic_write_bytes, atomic_write_text
from ampc.errors import AmpcError, DataError
from ampc.export.c import CExport, c_export
from ampc.export.templates import MAIN_C, MAKEFILE
from ampc.plants import Plant, load_plant
from ampc.policy import export_onnx, load_policy, read_sidecar, sha256_file
from ampc.policy.io import ONNX_FILE, SIDECAR_FILE

#: The formats :func:`export_policy` writes.
FORMATS: tuple[str, ...] = ("onnx", "c")
#: Permissions of the written files (the atomic writer's temporary files are private).
_FILE_MODE = 0o644
#: The files of a C export, in the order they are written.
C_FILES: tuple[str, ...] = ("ampc_policy.h", "ampc_policy.c", "main.c", "Makefile")


def resolve_policy_dir(path: str | Path) -> Path:
    """The policy folder of ``path``: a run directory's ``policy/``, or ``path`` itself.

    The same rule as ``ampc evaluate --policy``: a folder that has ``policy/policy.json`` is a
    run directory, anything else must be a policy folder.

    :param path: a run directory or a policy folder.
    :raises AmpcError: when neither holds a ``policy.json``.
    """
    path = Path(path)
    if (path / "policy" / SIDECAR_FILE).is_file():
        return path / "policy"
    if (path / SIDECAR_FILE).is_file():
        return path
    raise AmpcError(f"no policy at {path}: pass a run directory (with policy/policy.json) or a policy folder "
                    f"(with {SIDECAR_FILE})")


def export_policy(policy_dir: str | Path, out_dir: str | Path, *, format: str,
                  plant: Plant | None = None) -> list[Path]:
    """Write a deployable copy of a saved policy into ``out_dir`` (created if needed).

    :param policy_dir: a policy folder or a run directory (see :func:`resolve_policy_dir`).
    :param out_dir: the folder to write; files of the same names there are replaced.
    :param format: ``"onnx"`` or ``"c"`` (see the module docstring for what each writes).
    :param plant: the plant, for the state and control units in the C header; ``None`` looks the
        spec's plant name up among the built-in plants (units are written as ``?`` if it is not one).
    :returns: the paths written, in order.
    :raises AmpcError: on an unknown format, a missing or inconsistent policy, or an ``out_dir``
        that cannot be written.
    """
    if format not in FORMATS:
        raise AmpcError(f"unknown export format {format!r}: use one of {', '.join(FORMATS)}")
    source = resolve_policy_dir(policy_dir)
    policy = load_policy(source)  # checks the weights against the sidecar
    out = Path(out_dir)
    if out.resolve() == source.resolve():
        raise AmpcError(f"--out {out} is the policy folder itself: choose another folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = tempfile.NamedTemporaryFile(dir=out, prefix=".ampc-export-")
        probe.close()
    except OSError as exc:
        raise AmpcError(f"cannot write to {out}: {exc.strerror or exc}; choose a writable folder") from None
    if format == "onnx":
        return _write_onnx(policy, source, out)
    sidecar = read_sidecar(source)
    training = (sidecar.get("training_data") or {}).get("content_hash")
    files = c_export(policy, units=_units(policy.spec, plant), weights_sha256=sidecar["weights"]["sha256"],
                     training_data=training)
    return write_c(files, out)


def write_c(files: CExport, out_dir: str | Path) -> list[Path]:
    """Write a generated C policy with its example program and Makefile into ``out_dir``.

    :param files: the output of :func:`ampc.export.c.c_export`.
    :param out_dir: an existing, writable folder.
    :returns: the paths of ``ampc_policy.h``, ``ampc_policy.c``, ``main.c`` and ``Makefile``.
    """
    out = Path(out_dir)
    texts = (files.header, files.source, MAIN_C, MAKEFILE.format(ldlibs="-lm" if files.needs_libm else ""))
    paths = [out / name for name in C_FILES]
    for path, text in zip(paths, texts):
        atomic_write_text(path, text)
    return _public(paths)


def _write_onnx(policy, source: Path, out: Path) -> list[Path]:
    """Copy ``policy.onnx`` and ``policy.json``; re-export the ONNX from the weights if it is missing."""
    sidecar = read_sidecar(source)
    onnx_path, recorded = source / ONNX_FILE, (sidecar.get("onnx") or {}).get("sha256")
    target = out / ONNX_FILE
    if onnx_path.is_file():
        actual = sha256_file(onnx_path)
        if actual != recorded:
            raise DataError(f"{onnx_path} does not match its sidecar (sha256 {actual[:12]}..., sidecar says "
                            f"{str(recorded)[:12]}...): delete it to re-export the ONNX from the weights")
        atomic_write_bytes(target, onnx_path.read_bytes())
        atomic_write_bytes(out / SIDECAR_FILE, (source / SIDECAR_FILE).read_bytes())
        return _public([target, out / SIDECAR_FILE])
    fd, tmp = tempfile.mkstemp(prefix=f".{ONNX_FILE}.", suffix=".tmp", dir=out)
    os.close(fd)
    try:
        export_onnx(policy, Path(tmp))
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    sidecar["onnx"] = {**(sidecar.get("onnx") or {}), "file": ONNX_FILE, "sha256": sha256_file(target),
                       "input": "state", "output": "control"}
    atomic_write_text(out / SIDECAR_FILE, json.dumps(sidecar, indent=2) + "\n")
    return _public([target, out / SIDECAR_FILE])


def _public(paths: list[Path]) -> list[Path]:
    """Make written files readable by everyone (as a plain write would), and return them."""
    for path in paths:
        os.chmod(path, _FILE_MODE)
    return paths


def _units(spec, plant: Plant | None) -> tuple[tuple[str, ...], tuple[str, ...]] | None:
    """The plant's (state units, control units), or ``None`` when the plant is not known."""
    if plant is None:
        try:
            plant = load_plant(spec.plant)
        except AmpcError:
            return None
    elif (tuple(plant.state_names), tuple(plant.control_names)) != (spec.state_names, spec.control_names):
        raise AmpcError(f"plant {plant.name!r} has states {plant.state_names} and controls {plant.control_names}, "
                        f"the policy {spec.state_names} and {spec.control_names}")
    if (tuple(plant.state_names), tuple(plant.control_names)) != (spec.state_names, spec.control_names):
        return None
    return tuple(plant.state_units), tuple(plant.control_units)


__all__ = ["C_FILES", "FORMATS", "CExport", "c_export", "export_policy", "resolve_policy_dir", "write_c"]
