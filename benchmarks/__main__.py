"""``python -m benchmarks [--quick]``: every benchmark, one after the other (also ``ampc bench``)."""

from __future__ import annotations

import subprocess
import sys

SUITE = ("benchmarks.teacher", "benchmarks.policy")


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    code = 0
    for module in SUITE:
        print(f"== {module} {' '.join(args)}", flush=True)
        code |= subprocess.call([sys.executable, "-m", module, *args])
    return code


if __name__ == "__main__":
    sys.exit(main())
