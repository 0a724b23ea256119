"""Typed configuration files: the one check that a JSON dict names only fields of its dataclass."""

from __future__ import annotations

import dataclasses


def check_fields(cls, d: dict, what: str) -> None:
    """Raise ``ValueError`` naming every key of ``d`` that is not a field of the dataclass ``cls``
    (``what``: how the message calls them, e.g. ``"training settings"``)."""
    unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ValueError(f"unknown {what}: {', '.join(sorted(unknown))}")
