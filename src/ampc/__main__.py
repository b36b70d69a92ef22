"""``python -m ampc``: the command line, as ``ampc``."""

from ampc.cli import main

main()
