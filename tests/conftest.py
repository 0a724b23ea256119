"""Shared fixtures: the decimated default body, a tiny synthetic SMPL-X file (random values, real keys) and the
session's one exported test bundle (``bundle_fixtures``)."""

from __future__ import annotations

import os
import tempfile

import numpy as np
import pytest
import torch

# servers started by tests keep their animation jobs in a throw-away cache, never the user's own
os.environ["XDG_CACHE_HOME"] = tempfile.mkdtemp(prefix="closet-test-cache-")
torch.set_num_threads(1)  # the CI box has 2 cores; KD-tree workers and BLAS would oversubscribe

#: SMPL-X kinematic tree, body + jaw + eyes (joints 0-24); hands 25-54 follow in smplx_parents()
SMPLX_BODY_PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15, 15]


def _hand_parents(start: int, wrist: int) -> list[int]:
    out = []
    for finger in range(5):
        base = start + 3 * finger
        out += [wrist, base, base + 1]
    return out


def smplx_parents() -> list[int]:
    return SMPLX_BODY_PARENTS + _hand_parents(25, 20) + _hand_parents(40, 21)


def make_smplx_npz(path, V: int = 200, n_shape: int = 400, seed: int = 0, joints: int = 55) -> str:
    """A synthetic SMPL-family file with the real keys and shapes (V small)."""
    rng = np.random.default_rng(seed)
    parents = smplx_parents() if joints == 55 else smplx_parents()[:22] + [20, 21]
    J = len(parents)
    v = rng.normal(size=(V, 3)) * np.array([0.3, 0.8, 0.15])
    f = rng.integers(0, V, size=(2 * V, 3)).astype(np.uint32)
    jreg = rng.random((J, V)) ** 8
    jreg /= jreg.sum(1, keepdims=True)
    w = rng.random((V, J)) ** 6
    w /= w.sum(1, keepdims=True)
    kin = np.stack([np.array(parents, np.int64), np.arange(J)]).astype(np.uint32)
    kin[0, 0] = 4294967295
    np.savez(
        path,
        v_template=v,
        f=f,
        shapedirs=rng.normal(size=(V, 3, n_shape)) * 0.01,
        posedirs=rng.normal(size=(V, 3, 9 * (J - 1))) * 0.01,
        J_regressor=jreg,
        weights=w,
        kintree_table=kin,
        hands_meanl=rng.normal(size=45) * 0.1,
        hands_meanr=rng.normal(size=45) * 0.1,
        hands_componentsl=rng.normal(size=(45, 45)),
        hands_componentsr=rng.normal(size=(45, 45)),
    )
    return str(path)


@pytest.fixture(scope="session")
def small_body():
    from closet.model.body import load_body_model

    return load_body_model("anny-10pc")


@pytest.fixture(scope="session")
def smplx_file(tmp_path_factory):
    return make_smplx_npz(tmp_path_factory.mktemp("smplx") / "SMPLX_NEUTRAL.npz")


@pytest.fixture(scope="session")
def shared_bundle(tmp_path_factory):
    """The session's one exported test bundle (``bundle_fixtures.SharedBundle``: model, body, path, eager)."""
    from bundle_fixtures import shared_bundle as build

    return build(tmp_path_factory)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Every test ends on one torch thread, as the suite starts: the trainer and the outfit fit set their own
    count process-wide (``threads``, 2 by default), and two OpenMP threads on a shared 2-core machine made a
    training step 10x slower (0.6 s -> 7 s) for every test after them. Tests that train pass ``threads=1``."""
    yield
    if torch.get_num_threads() != 1:
        torch.set_num_threads(1)


def gltf_validator() -> tuple[list[str], dict]:
    """The command (and its environment) that runs the Khronos glTF validator on a file appended to it
    (``bench/gltf_validate.js``), or a pytest skip where node or the npm package is not installed."""
    import shutil
    import subprocess
    from pathlib import Path

    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed (the Khronos validator is an npm package)")
    root = subprocess.run(["npm", "root", "-g"], capture_output=True, text=True).stdout.strip()
    if not (Path(root) / "gltf-validator").is_dir():
        pytest.skip("npm package gltf-validator is not installed (npm install -g gltf-validator@2.0.0-dev.3.10)")
    return [node, str(Path(__file__).resolve().parents[1] / "bench" / "gltf_validate.js")], {**os.environ, "NODE_PATH": root}
