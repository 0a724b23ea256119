"""World axes: which way is up, and the one conversion between a Y-up and a Z-up world (numpy, no torch).

The body models live in a Y-up world (SMPL-X and Anny: +Y up, +Z front, metres; ``canonical.WORLD_UP``).
AMASS files and Blender, 3ds Max and Houdini's USD defaults use Z-up; glTF is always Y-up. Both are
right-handed, so the conversion is the quarter turn about +X: Y-up to Z-up maps ``(x, y, z)`` to
``(x, -z, y)`` (the body's +Y up becomes +Z, its +Z front becomes -Y) and Z-up to Y-up the inverse,
``(x, y, z)`` to ``(x, z, -y)``. It only permutes and negates components, so it is exact in float32 and a
round trip returns the same bits.
"""

from __future__ import annotations

import numpy as np

__all__ = ["UP_AXES", "UP_INDEX", "FRONT", "check_up", "up_rotation", "convert_up", "axes_description"]

#: the world up axes the project reads and writes
UP_AXES: tuple[str, ...] = ("y", "z")
#: the coordinate index of each up axis
UP_INDEX = {"y": 1, "z": 2}
#: where a body with a zero root rotation faces, in each world (the body model's +Z front, turned)
FRONT = {"y": "+Z", "z": "-Y"}

_ROT = {("y", "z"): np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),   # +90 degrees about X
        ("z", "y"): np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])}   # -90 degrees about X


def check_up(up: str) -> str:
    """``up`` lower-cased if it is one of :data:`UP_AXES`; ValueError naming the choices otherwise."""
    u = str(up).strip().lower()
    if u not in UP_AXES:
        raise ValueError(f"up axis must be one of {', '.join(UP_AXES)}, got {up!r}")
    return u


def up_rotation(src: str, dst: str) -> np.ndarray:
    """The rotation ``(3,3)`` float64 that takes ``src``-up world coordinates to ``dst``-up ones."""
    s, d = check_up(src), check_up(dst)
    return np.eye(3) if s == d else _ROT[(s, d)].copy()


def convert_up(x: np.ndarray, src: str, dst: str) -> np.ndarray:
    """Points or directions ``(..., 3)`` from a ``src``-up world to a ``dst``-up world (the dtype kept; exact:
    components are only permuted and negated). Returns a new array."""
    s, d = check_up(src), check_up(dst)
    a = np.asarray(x)
    if a.shape[-1:] != (3,):
        raise ValueError(f"coordinates must be (..., 3), got {list(a.shape)}")
    if s == d:
        return a.copy()
    out = np.empty_like(a)
    out[..., 0] = a[..., 0]
    if (s, d) == ("y", "z"):
        out[..., 1], out[..., 2] = -a[..., 2], a[..., 1]
    else:
        out[..., 1], out[..., 2] = a[..., 2], -a[..., 1]
    return out


def axes_description(up: str) -> str:
    """A one-line statement of a world's axes, as written into output metadata."""
    u = check_up(up)
    return f"right-handed, +{u.upper()} up, metres; a body with zero root rotation faces {FRONT[u]}"
