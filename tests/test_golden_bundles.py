"""Golden tests of the three committed bundles (``export/default/{skirt,tshirt,trousers}``).

* Served as ``closet serve`` serves them with no ``--bundle`` (every bundle under ``closet/export/default``, loaded
  and verified by the service itself), each outfit clothes three fixed poses at a small point count over HTTP,
  and the points must lie within :data:`POINT_TOL` of the reference points stored in
  ``tests/data/golden_bundles.npz``.
* Each manifest's metrics must equal the README's results table, to the digits the table shows.

Regenerate the reference points (only after an intended change of a committed bundle or of the serving path's
numbers) with::

    CLOSET_REGENERATE_GOLDEN=1 pytest tests/test_golden_bundles.py -n0

which rewrites ``tests/data/golden_bundles.npz`` from what the server answers now, then runs the comparisons.
"""

from __future__ import annotations

import io
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

from closet.service.settings import Settings, default_bundle_root

REPO = Path(__file__).resolve().parents[1]
REFERENCE = Path(__file__).parent / "data" / "golden_bundles.npz"
REGENERATE = os.environ.get("CLOSET_REGENERATE_GOLDEN") == "1"
OUTFITS = ("skirt", "tshirt", "trousers")
README_NAMES = {"skirt": "skirt", "tshirt": "T-shirt", "trousers": "trousers"}
NUM_POINTS = 48
POINT_TOL = 1e-4  # metres


def golden_poses() -> list[dict]:
    """Three fixed SMPL-X poses: the rest pose; a step with the arms lowered; a bent, turned, travelled body."""
    step = np.zeros((21, 3))
    step[0, 0], step[1, 0], step[3, 0], step[4, 0] = -0.5, 0.3, 0.4, 0.2  # hips forward/back, knees bent
    step[15, 2], step[16, 2] = -1.0, 1.0  # shoulders: arms down
    bent = np.zeros((21, 3))
    bent[2, 0], bent[5, 0], bent[8, 1] = 0.3, 0.2, -0.2  # spine forward, twisted
    bent[0, 2], bent[1, 2] = 0.25, -0.25  # legs apart
    return [
        {},
        {"body_pose": step.reshape(-1).tolist()},
        {"body_pose": bent.reshape(-1).tolist(), "global_orient": [0.0, 0.9, 0.0], "transl": [0.4, 0.05, -1.2]},
    ]


@pytest.fixture(scope="module")
def served():
    """The service with its default bundles, as ``closet serve`` starts it without ``--bundle``."""
    from test_service_http import LiveServer

    settings = Settings(warmup=False, max_wait_ms=0, max_request_batch=4)
    with LiveServer(settings) as s:
        yield s


@pytest.fixture(scope="module")
def answers(served):
    out = {}
    with served.client() as c:
        names = {o["name"] for o in c.get("/v1/outfits").json()["outfits"]}
        assert names >= set(OUTFITS), names
        for name in OUTFITS:
            r = c.post(f"/v1/outfits/{name}/clothe", params={"num_points": NUM_POINTS, "format": "npz"},
                       json={"poses": golden_poses()})
            assert r.status_code == 200, r.text
            with np.load(io.BytesIO(r.content)) as z:
                out[name] = {"points": z["points"], "normals": z["normals"]}
    if REGENERATE:
        REFERENCE.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(REFERENCE, **{f"{n}.{k}": v for n, a in out.items() for k, v in a.items()})
    return out


@pytest.mark.parametrize("name", OUTFITS)
def test_committed_bundles_answer_the_stored_points(answers, name):
    got = answers[name]
    with np.load(REFERENCE) as ref:
        want_pts, want_nrm = ref[f"{name}.points"], ref[f"{name}.normals"]
    assert got["points"].shape == want_pts.shape == (3, NUM_POINTS, 3)
    err = np.abs(got["points"].astype(np.float64) - want_pts).max()
    assert err <= POINT_TOL, f"{name}: points {err:.3g} m from the stored reference"
    assert np.abs(got["normals"].astype(np.float64) - want_nrm).max() <= 1e-3
    # the poses differ, so the answers do: the reference is not three copies of one pose
    assert np.abs(want_pts[0] - want_pts[1]).max() > 0.01 and np.abs(want_pts[0] - want_pts[2]).max() > 0.5


@pytest.mark.parametrize("name", OUTFITS)
def test_served_points_are_the_bundles_own_answer(answers, name):
    """The HTTP answer is the bundle's own (``load_bundle`` + ``pose_to_body`` + ``clothe``, no service code)."""
    from closet.export.bundle import load_bundle
    from closet.model.body.pose import SMPLXPose

    b = load_bundle(default_bundle_root() / name)
    pose = SMPLXPose.zeros(3, b.body.body_joints)
    for i, p in enumerate(golden_poses()):
        for key, value in p.items():
            getattr(pose, key)[i] = np.asarray(value, np.float32).reshape(getattr(pose, key)[i].shape)
    pts, _ = b.clothe(*b.pose_to_body(pose), NUM_POINTS)
    assert np.abs(pts - answers[name]["points"]).max() <= 1e-5


# ---- manifest metrics against the README's results table -----------------------------------------------------
def readme_table() -> dict[str, dict[str, str]]:
    """The README's results table: outfit (README name) -> column -> the cell's number as printed."""
    text = (REPO / "README.md").read_text()
    rows = [ln for ln in text.splitlines() if ln.startswith("| ") and "Chamfer (x skinned template)" not in ln]
    out = {}
    for ln in rows:
        cells = [c.strip() for c in ln.strip().strip("|").split("|")]
        if len(cells) != 5 or cells[0] not in README_NAMES.values():
            continue
        cham = re.fullmatch(r"([\d.]+) \(([\d.]+)x\)", cells[1])
        nrm = re.fullmatch(r"([\d.]+) \(([\d.]+)x\)", cells[2])
        assert cham and nrm, ln
        out[cells[0]] = {"chamfer": cham[1], "chamfer_x_skinned": cham[2], "normals": nrm[1],
                         "normals_x_body": nrm[2], "outliers_pct": cells[3]}
    return out


def manifest_value(name: str, column: str) -> float:
    m = json.loads((default_bundle_root() / name / "manifest.json").read_text())["metrics"]
    closet, body, skinned = (m[k]["mean"] for k in ("closet", "body", "skinned_template"))
    return {"chamfer": closet["chamfer"], "chamfer_x_skinned": closet["chamfer"] / skinned["chamfer"],
            "normals": closet["normal_l1"], "normals_x_body": closet["normal_l1"] / body["normal_l1"],
            "outliers_pct": 100 * closet["outliers"]}[column]


COLUMNS = ("chamfer", "chamfer_x_skinned", "normals", "normals_x_body", "outliers_pct")

@pytest.mark.parametrize("name", OUTFITS)
@pytest.mark.parametrize("column", COLUMNS)
def test_manifest_metrics_equal_the_readme_table(name, column):
    table = readme_table()
    assert set(table) == set(README_NAMES.values()), table
    cell = table[README_NAMES[name]][column]
    decimals = len(cell.split(".")[1]) if "." in cell else 0
    value = manifest_value(name, column)
    assert f"{value:.{decimals}f}" == cell, f"{name} {column}: manifest {value:.4f}, README {cell}"
