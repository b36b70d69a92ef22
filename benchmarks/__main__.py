"""``python -m benchmarks [--quick]``: every benchmark, one after the other (also ``ampc bench``).

Each runs in its own process with its defaults (or its ``--quick`` smoke mode).  The end-to-end
benchmark runs ``ampc demo`` only: ``ampc reproduce --scale full`` takes ~20 minutes on two cores,
so it runs only when asked (``python -m benchmarks.end_to_end --reproduce-full``).
"""

from __future__ import annotations

import subprocess
import sys

SUITE = ("benchmarks.teacher", "benchmarks.policy", "benchmarks.scaling", "benchmarks.peer", "benchmarks.end_to_end")


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    code = 0
    for module in SUITE:
        print(f"== {module} {' '.join(args)}", flush=True)
        code |= subprocess.call([sys.executable, "-m", module, *args])
    return code


if __name__ == "__main__":
    sys.exit(main())
