"""The bare-metal Cortex-M builds of a C export, and the M4 build run on QEMU's mps2-an386 board.

Needs Debian's gcc-arm-none-eabi, libnewlib-arm-none-eabi and qemu-system-arm (scripts/setup.sh
installs them where it can); skips with the reason elsewhere.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess

import pytest

from ampc.export import export_policy
from ampc.policy import Policy, save_policy

TOOLS = {name: shutil.which(name) for name in ("make", "arm-none-eabi-gcc", "arm-none-eabi-size", "qemu-system-arm")}
MISSING = [name for name, path in TOOLS.items() if path is None]
pytestmark = pytest.mark.skipif(bool(MISSING), reason=f"{', '.join(MISSING)} not found: install gcc-arm-none-eabi, "
                                "libnewlib-arm-none-eabi and qemu-system-arm (scripts/setup.sh does)")
ENV = {k: v for k, v in os.environ.items() if k not in ("CC", "CFLAGS", "MAKEFLAGS", "ARM_CFLAGS")}


def _make(folder, *targets, timeout=600):
    return subprocess.run([TOOLS["make"], "-C", str(folder), *targets], capture_output=True, text=True, env=ENV,
                          timeout=timeout)


@pytest.mark.parametrize("precision", ["int8", "float32"])
def test_m4_build_passes_its_test_vectors_on_qemu(tmp_path, bicycle, precision):
    save_policy(Policy.from_plant(bicycle, hidden=(64, 64), seed=1), tmp_path / "policy")
    folder = tmp_path / "c"
    export_policy(tmp_path / "policy", folder, format="c", precision=precision)
    build = _make(folder, "m4", "m0plus")
    assert build.returncode == 0, build.stderr
    assert "-mcpu=cortex-m4 -mthumb -mfpu=fpv4-sp-d16 -mfloat-abi=hard" in build.stdout
    assert "-mcpu=cortex-m0plus -mthumb -mfloat-abi=soft" in build.stdout
    for target in ("m4", "m0plus"):
        assert (folder / "build" / target / "ampc_policy.elf").is_file()
    for target in ("qemu", "qemu-m0plus"):
        run = _make(folder, target, "QEMU_CALLS=3", timeout=300)
        assert run.returncode == 0, run.stdout + run.stderr
        assert f"ampc test vectors: 32 of 32 pass ({precision})" in run.stdout
        match = re.search(r"ampc_policy: (\d+) instructions per call", run.stdout)
        assert match and 64 * 64 / 2 < int(match.group(1)) < 300 * (4 * 64 + 64 * 64 + 64 * 2), run.stdout
    # a wrong expected value: the emulated program refuses (non-zero exit, FAIL line)
    header = folder / "test_vectors.h"
    text = header.read_text()
    first = text.index("{", text.index("{", text.index("ampc_test_controls")) + 1) + 1
    end = text.index(",", first)
    header.write_text(text[:first] + f"{float(text[first:end].rstrip('f')) + 0.01:.9g}f" + text[end:])
    bad = _make(folder, "qemu", "QEMU_CALLS=0", timeout=300)
    assert bad.returncode != 0 and f"ampc test vectors: FAIL ({precision})" in bad.stdout, bad.stdout
    assert "1 of 32 test vectors do not match" in bad.stderr
    clean = _make(folder, "clean")
    assert clean.returncode == 0 and not (folder / "build").exists()
