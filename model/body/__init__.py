"""Body models: the frozen free default (Anny) and the user's SMPL-family files, behind one loader.

Attributes are imported lazily so that numpy-only parts (``pose``, ``frozen_format``) can be used
without importing torch (the serving path).
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["BodyModel", "BodyOutput", "FrozenBody", "SMPLFamilyBody", "load_body_model", "BODY_SPECS"]

#: named specs accepted by :func:`load_body_model` (besides paths)
BODY_SPECS = {
    "anny": "the embedded default: Anny, mixamo rig, full mesh (13,718 vertices)",
    "anny-10pc": "the embedded decimated Anny (1,229 vertices), for tests and quick runs",
    "smplx": "the user's SMPL-X .npz, from CLOSET_SMPLX_MODEL (or smplx:/path/to/SMPLX_NEUTRAL.npz)",
}

_LAZY = {"BodyModel": "base", "BodyOutput": "base", "FrozenBody": "frozen", "SMPLFamilyBody": "smpl"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(name)


def load_body_model(spec: str | os.PathLike | None = None, **kwargs):
    """``None``/``"anny"`` -> default body; ``"anny-10pc"``; ``"smplx"`` (env ``CLOSET_SMPLX_MODEL``) or
    ``"smplx:PATH"``; or a path to a frozen-format ``.npz``, an SMPL-family ``.npz`` or a folder holding one."""
    from .frozen import FrozenBody, default_asset
    from .smpl import SMPLFamilyBody

    s = "anny" if spec is None else str(spec)
    if s == "anny":
        return FrozenBody(default_asset(), **kwargs)
    if s == "anny-10pc":
        return FrozenBody(default_asset(decimated=True), **kwargs)
    if s == "smplx" or s.startswith("smplx:"):
        return SMPLFamilyBody(s.split(":", 1)[1] if ":" in s else None, **kwargs)
    p = Path(s)
    if p.is_dir():
        return SMPLFamilyBody(p, **kwargs)
    if not p.is_file():
        raise FileNotFoundError(f"unknown body model {s!r}: not one of {', '.join(BODY_SPECS)} and not a file")
    import numpy as np

    with np.load(p, allow_pickle=False) as z:
        keys = set(z.files)
    if "format" in keys:
        return FrozenBody(p, **kwargs)
    return SMPLFamilyBody(p, **kwargs)
