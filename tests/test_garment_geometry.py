"""Closest points (trimesh's kernel) against an independent brute force, and the garment builder against the
arrays it gave before the split of ``garments.py`` (``tests/data/garments_reference.npz``).

Regenerate the reference with ``CLOSET_REGENERATE_GOLDEN=1 pytest tests/test_garment_geometry.py`` (only when a
change of the garments is intended: the test exists to show that a refactor changes nothing).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from closet.model.body import load_body_model
from closet.model.body.freeze import _closest_on_mesh, _closest_on_triangles
from closet.model.data.garments import build_garment
from closet.model.data.proximity import MeshProximity, closest_point_on_triangles

REFERENCE = Path(__file__).parent / "data" / "garments_reference.npz"
REGENERATE = os.environ.get("CLOSET_REGENERATE_GOLDEN") == "1"
GARMENT_VERTICES = 120
FIELDS = ("vertices", "faces", "pin_indices", "pin_face", "pin_bary", "pin_offset", "weights")


def brute_closest(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Closest point of each ``p (n,3)`` on its triangle ``tri (n,3,3)``: the plane projection where it falls
    inside the triangle, else the nearest of the three edge-segment projections (no region logic)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    cands = []
    for s, e in ((a, b), (b, c), (c, a)):
        d = e - s
        dd = (d * d).sum(1)
        t = np.clip(((p - s) * d).sum(1) / np.where(dd > 0, dd, 1.0), 0, 1)
        cands.append(s + t[:, None] * d)
    u, v, w = b - a, c - a, p - a  # plane projection: solve the 2x2 normal equations
    uu, uv, vv, wu, wv = (u * u).sum(1), (u * v).sum(1), (v * v).sum(1), (w * u).sum(1), (w * v).sum(1)
    det = uu * vv - uv * uv
    ok = det > 1e-18 * np.maximum(uu * vv, 1e-300)
    det = np.where(ok, det, 1.0)
    s_, t_ = (vv * wu - uv * wv) / det, (uu * wv - uv * wu) / det
    inside = ok & (s_ >= 0) & (t_ >= 0) & (s_ + t_ <= 1)
    plane = a + s_[:, None] * u + t_[:, None] * v
    cands.append(np.where(inside[:, None], plane, a))
    cands = np.stack(cands, 1)  # (n,4,3)
    dist = np.linalg.norm(cands - p[:, None], axis=2)
    dist[~inside, 3] = np.inf
    return cands[np.arange(len(p)), dist.argmin(1)]


@pytest.fixture(scope="module")
def body():
    torch.set_num_threads(1)
    return load_body_model("anny-10pc")


def random_triangles(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    tri = rng.normal(size=(n, 3, 3))
    tri[: n // 10, 2] = tri[: n // 10, 0] + 1e-3 * rng.normal(size=(n // 10, 3))  # thin slivers
    p = rng.normal(size=(n, 3)) * 2
    return p, tri


def test_closest_point_on_triangles_matches_a_brute_force():
    p, tri = random_triangles(2000)
    q, bary = closest_point_on_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2])
    ref = brute_closest(p, tri)
    assert np.abs(np.linalg.norm(q - p, axis=1) - np.linalg.norm(ref - p, axis=1)).max() < 1e-9
    assert np.abs(q - ref).max() < 1e-6
    assert np.allclose(bary.sum(1), 1) and bary.min() >= 0
    assert np.abs(np.einsum("nk,nkd->nd", bary, tri) - q).max() < 1e-6
    # broadcast shapes (a point against several triangles) give the same answers
    q2, b2 = closest_point_on_triangles(p[:40, None], *(tri[:160, k].reshape(40, 4, 3) for k in range(3)))
    q1, b1 = closest_point_on_triangles(np.repeat(p[:40], 4, 0), tri[:160, 0], tri[:160, 1], tri[:160, 2])
    assert q2.shape == (40, 4, 3) and np.array_equal(q2.reshape(-1, 3), q1) and np.array_equal(b2.reshape(-1, 3), b1)
    # freeze.py's UV transfer uses the same kernel
    b3, d3 = _closest_on_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2])
    assert np.abs(d3 - np.linalg.norm(ref - p, axis=1)).max() < 1e-9 and np.array_equal(b3, bary)


def test_degenerate_triangles_give_finite_coordinates():
    a = np.zeros((3, 3))
    b = np.array([[1.0, 0, 0], [0, 0, 0], [1.0, 0, 0]])
    c = np.array([[2.0, 0, 0], [0, 0, 0], [1.0, 0, 0]])  # collinear, a point, a segment
    p = np.array([[0.5, 1.0, 0], [1.0, 1.0, 1.0], [0.5, -1, 0]])
    q, bary = closest_point_on_triangles(p, a, b, c)
    assert np.isfinite(bary).all() and np.allclose(bary.sum(1), 1)
    assert np.allclose(q, [[0.5, 0, 0], [0, 0, 0], [0.5, 0, 0]])


def test_mesh_proximity_matches_a_brute_force_over_every_face(body):
    V, F = body.rest_vertices.double().numpy(), body.faces.numpy().astype(np.int64)
    rng = np.random.default_rng(3)
    P = V[rng.integers(0, len(V), 60)] + rng.normal(size=(60, 3)) * 0.03
    f, b, q, s = MeshProximity(V, F).query(P)
    tri = V[F]
    best = np.array([np.linalg.norm(brute_closest(np.repeat(x[None], len(F), 0), tri) - x, axis=1).min() for x in P])
    assert np.abs(np.abs(s) - best).max() < 1e-9
    assert np.abs((b[:, :, None] * tri[f]).sum(1) - q).max() < 1e-9
    face, _, dist, _ = _closest_on_mesh(P, V, F, k=len(F))
    assert np.abs(dist - best).max() < 1e-9


def test_garments_are_the_arrays_built_before_the_split(body):
    """The garments built today against those the pre-split builder (its own closest-point kernel) gave.

    Everything is bit-identical except the skinning weights of the skirt and T-shirt (and the T-shirt's pin
    coordinates to 1e-15): a few of their vertices lie on the body's mirror plane, where two mirrored body faces
    are exactly equidistant and the kernel's last bit decides which one a vertex borrows its weights from (either
    answer is a closest point); the weight diffusion then spreads that difference over the garment."""
    built = {}
    for name in ("skirt", "tshirt", "trousers"):
        g = build_garment(name, body, GARMENT_VERTICES)
        built.update({f"{name}.{k}": getattr(g, k) for k in FIELDS})
    if REGENERATE:
        REFERENCE.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(REFERENCE, **built)
    with np.load(REFERENCE) as ref:
        assert sorted(ref.files) == sorted(built)
        for key, want in ref.items():
            got = built[key]
            assert got.dtype == want.dtype and got.shape == want.shape, key
            if key.endswith(".weights") and not key.startswith("trousers"):
                assert np.abs(got - want).max() < 2e-3, key
            elif key.endswith(".pin_bary") or key.endswith(".vertices"):
                assert np.abs(got - want).max() < 1e-12, key
            else:
                assert np.array_equal(got, want), key
