"""The distribution's name and its optional extras: what each is for, and the one way to say how to install it.

Serving and animating need only the core dependencies (onnxruntime runs the bundles; no torch). Everything that
trains, evaluates or exports needs the ``train`` extra. A command that needs an extra calls :func:`require` before
it does any work, so that it refuses with the install line instead of failing halfway.
"""

from __future__ import annotations

import importlib.util

#: the PyPI distribution (the import package is ``closet``; the PyPI name ``closet`` belongs to another project)
DISTRIBUTION = "closet-cloth"

#: extra -> (what it is for, the modules that tell whether it is installed)
EXTRAS: dict[str, tuple[str, tuple[str, ...]]] = {
    "train": ("training, evaluation and export (torch 2.13.0, onnxscript, matplotlib)", ("torch", "onnxscript", "matplotlib")),
    "synth": ("synthetic data (the DeepMimic clips inside pybullet, embree ray casts)", ("pybullet",)),
    "mesh": ("Poisson meshes, output=mesh (open3d-cpu)", ("open3d",)),
    "animate": ("mp4/gif previews (imageio with its own ffmpeg)", ("imageio", "imageio_ffmpeg")),
    "ray": ("animation frames on a Ray cluster", ("ray",)),
    "usd": ("the USD animation output (usd-core)", ("pxr",)),
}


class MissingExtra(RuntimeError):
    """An optional extra this command needs is not installed. ``code`` is ``missing_extra``, ``field`` the extra."""

    code = "missing_extra"

    def __init__(self, extra: str, purpose: str, missing: list[str]):
        self.field = extra
        self.missing = missing
        super().__init__(f"{purpose} needs the {extra!r} extra ({EXTRAS[extra][0]}; missing: {', '.join(missing)}): "
                         f"{install_hint(extra)}")


def install_hint(extra: str) -> str:
    """How to install ``extra``, the way the README installs the package (an editable install of a clone)."""
    if extra not in EXTRAS:
        raise KeyError(f"unknown extra {extra!r}; extras: {', '.join(EXTRAS)}")
    return f"pip install -e '.[{extra}]'"


def missing_modules(extra: str) -> list[str]:
    """The modules of ``extra`` that cannot be imported here (none: the extra is installed)."""
    return [m for m in EXTRAS[extra][1] if importlib.util.find_spec(m) is None]


def require(extra: str, purpose: str) -> None:
    """Raise :class:`MissingExtra` unless every module of ``extra`` is importable (``purpose`` names the command)."""
    missing = missing_modules(extra)
    if missing:
        raise MissingExtra(extra, purpose, missing)
