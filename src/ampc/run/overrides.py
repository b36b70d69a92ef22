"""One ``--set key=value`` assignment, read without loading the config's dataclasses (the command
line checks it before any heavy import)."""

from __future__ import annotations

import tomllib
from typing import Any

from ampc.errors import AmpcError


def parse_assignment(item: str) -> tuple[str, Any]:
    """``(key, value)`` of ``section.key=value`` (or ``key=value``).  The value is TOML (``10``,
    ``1e-3``, ``true``, ``"ipopt"``, ``[256, 256]``); a bare word that is not TOML is a string."""
    key, sep, text = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise AmpcError(f"--set {item!r}: write it as section.key=value (e.g. --set dagger.iterations=3)")
    try:
        return key, tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return key, text.strip()
