"""Blender (bpy, Blender as a Python module) imports a run's GLB, PC2-on-its-base-PLY and USD as
docs/animation.md says, and shows every frame once with the positions of sequence.npz, upright and on the
floor (bench/blender_check.py). bpy is a large optional install: the test runs when the Python in
CLOSET_BLENDER_PYTHON, or this one, has it, and skips otherwise."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from test_animate import _amass
from test_service_http import service_bundle_dir

from closet.animation import AnimateOptions, animate, load_motion
from closet.export.bundle import load_bundle

REPO = Path(__file__).resolve().parents[1]


def _blender_python() -> str | None:
    env = os.environ.get("CLOSET_BLENDER_PYTHON")
    if env:
        return env
    return sys.executable if importlib.util.find_spec("bpy") is not None else None


@pytest.mark.parametrize("up", ["z", "y"])
def test_blender_imports_every_output_as_documented(tmp_path_factory, tmp_path, up):
    py = _blender_python()
    if py is None:
        pytest.skip("bpy (Blender as a Python module, pip install bpy==4.5.18) is not installed here; set "
                    "CLOSET_BLENDER_PYTHON to a Python that has it")
    pytest.importorskip("pxr")
    bundle = load_bundle(service_bundle_dir(tmp_path_factory))
    m = load_motion(_amass(tmp_path, T=7), bundle, fps=30)
    out = tmp_path / "run"
    animate(bundle, m, out, AnimateOptions(num_points=300, formats=("npz", "pc2", "glb", "usd"), up=up, floor=True))
    r = subprocess.run([py, str(REPO / "bench" / "blender_check.py"), str(out), "--rates", "24", "60", "--json",
                        str(tmp_path / "report.json")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    report = json.loads((tmp_path / "report.json").read_text())
    documented = [c for c in report["checks"] if c["import"] != "scene rate as is"]
    assert {c["format"] for c in documented} == {"glb", "pc2", "usd"} and len(documented) == 6
    for c in documented:
        assert c["every_frame_once"] and c["shown_once"] == 7 and c["max_position_error_m"] < 1e-5, c
        assert c["upright"] and abs(c["lowest_z_first_frame_m"]) < 0.05, c
