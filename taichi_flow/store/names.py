"""Free names for new run folders."""

from __future__ import annotations


def unique_name(name: str, taken) -> str:
    """``name``, or ``name-2``, ``name-3``... the first not in ``taken``."""
    if name not in taken:
        return name
    k = 2
    while f"{name}-{k}" in taken:
        k += 1
    return f"{name}-{k}"
