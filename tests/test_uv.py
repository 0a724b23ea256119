"""UV layouts: the frozen bodies' UVs and the UV ops (rasterisation, position maps, sampling), against
independent references."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from closet.model.body import load_body_model
from closet.model.body.frozen import default_asset
from closet.model.body.frozen_format import read_frozen, topology_sha256
from closet.model.ops.uv import pixel_centres, points_uv, position_map, rasterize_uv, sample_uv_map

#: unit square split along its diagonal (0,0)-(1,1); the triangles share the diagonal
SQUARE_UV = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
SQUARE_FACES = np.array([[0, 1, 2], [0, 2, 3]])


def _uv_areas(uv, uv_faces):
    t = uv[uv_faces]
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    return 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


# ---- the frozen files -------------------------------------------------------------------------------


@pytest.mark.parametrize("decimated", [False, True])
def test_frozen_files_hold_uvs(decimated):
    d = read_frozen(default_asset(decimated))
    uv, uvf, faces = d["uv"], d["uv_faces"], d["faces"]
    assert uv.dtype == np.float32 and uv.ndim == 2 and uv.shape[1] == 2
    assert uvf.dtype == np.int32 and uvf.shape == faces.shape
    assert uv.min() >= 0.0 and uv.max() <= 1.0
    assert uvf.min() >= 0 and uvf.max() < len(uv)
    assert len(np.unique(uvf)) == len(uv), "every stored UV is used"
    assert len(uv) >= d["rest_vertices"].shape[0], "at least one UV per vertex (more on seams)"
    area = _uv_areas(uv.astype(np.float64), uvf)
    # one orientation for (almost) all triangles, none folded onto a line
    assert (area > 0).mean() > 0.97
    assert (np.abs(area) > 0).mean() > 0.99
    # UVs are not part of the topology hash: the hash matches the one computed from faces alone
    assert d["meta"]["name"].startswith("anny-mixamo")
    assert topology_sha256(len(d["rest_vertices"]), faces, d["parents"]) == load_body_model(
        "anny-10pc" if decimated else "anny").topology_hash()


def test_full_body_uv_faces_match_faces():
    d = read_frozen(default_asset())
    assert d["uv_faces"].shape[0] == d["faces"].shape[0] == 27_420
    # a seam vertex has several UVs, a UV belongs to exactly one vertex
    pairs = np.unique(np.stack([d["uv_faces"].reshape(-1), d["faces"].reshape(-1)], 1), axis=0)
    assert len(pairs) == len(d["uv"]), "each UV index has one vertex"


@pytest.mark.parametrize("spec", ["anny", "anny-10pc"])
def test_body_model_exposes_uvs(spec):
    body = load_body_model(spec)
    assert body.uv.dtype == torch.float32 and body.uv.shape[1] == 2
    assert body.uv_faces.dtype == torch.long and body.uv_faces.shape == body.faces.shape
    assert "uv" not in body.state_dict() and "uv_faces" not in body.state_dict()
    assert body.double().uv.dtype == torch.float64


def test_file_without_uvs_loads(tmp_path):
    import closet.model.body.frozen as frozen

    with np.load(default_asset(True), allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k not in ("uv", "uv_faces")}
    p = tmp_path / "no_uv.npz"
    np.savez_compressed(p, **arrays)
    d = read_frozen(p)
    assert "uv" not in d and "uv_faces" not in d
    body = frozen.FrozenBody(p)
    assert body.uv is None and body.uv_faces is None
    assert body.topology_hash() == load_body_model("anny-10pc").topology_hash()


# ---- rasterize_uv -----------------------------------------------------------------------------------


def _brute_force_raster(uv, uv_faces, size):
    """Per pixel, per triangle, in plain Python: the first triangle containing the pixel centre."""
    out = {}
    for r in range(size):
        for c in range(size):
            p = np.array([(c + 0.5) / size, 1.0 - (r + 0.5) / size])
            for f, tri in enumerate(uv_faces):
                a, b, cc = uv[tri]
                m = np.array([b - a, cc - a]).T
                l1, l2 = np.linalg.solve(m, p - a)
                if min(1 - l1 - l2, l1, l2) >= -1e-9:
                    out[(r, c)] = (f, np.array([1 - l1 - l2, l1, l2]))
                    break
    return out


@pytest.mark.parametrize("size", [1, 4, 7, 16])
def test_rasterize_square(size):
    pixel, fidx, bary = rasterize_uv(SQUARE_UV, SQUARE_FACES, size)
    assert pixel.dtype == np.int64 and fidx.dtype == np.int64 and bary.dtype == np.float32
    assert len(pixel) == size * size, "the square covers every pixel centre once"
    lin = pixel[:, 0] * size + pixel[:, 1]
    assert np.array_equal(lin, np.arange(size * size))
    # a centre with u > v lies in triangle 0 (below the diagonal), u < v in 1, and on it the lower index
    cen = pixel_centres(pixel, size)
    np.testing.assert_allclose(cen[:, 0], (pixel[:, 1] + 0.5) / size)
    np.testing.assert_allclose(cen[:, 1], 1.0 - (pixel[:, 0] + 0.5) / size)
    u, v = cen[:, 0], cen[:, 1]
    expect = np.where(u - v >= -1e-12, 0, 1)
    assert np.array_equal(fidx, expect)
    # barycentrics reproduce the centres
    recon = (bary[:, :, None] * SQUARE_UV[SQUARE_FACES[fidx]]).sum(1)
    np.testing.assert_allclose(recon, cen, atol=1e-6)
    assert (bary >= 0).all()
    np.testing.assert_allclose(bary.sum(1), 1.0, atol=1e-6)


def test_rasterize_matches_brute_force():
    rng = np.random.default_rng(0)
    uv = rng.random((12, 2))
    faces = np.array([rng.permutation(12)[:3] for _ in range(8)])
    size = 12
    pixel, fidx, bary = rasterize_uv(uv, faces, size)
    ref = _brute_force_raster(uv, faces, size)
    assert len(pixel) == len(ref) > 0
    for (r, c), f, b in zip(pixel.tolist(), fidx, bary):
        rf, rb = ref[(r, c)]
        assert f == rf, "overlaps go to the lowest face index"
        np.testing.assert_allclose(b, rb, atol=1e-6)


def test_rasterize_partial_triangle_count():
    # the lower-left half of the square, pixel centres with u + v <= 1 on an 8x8 grid: 8 + 7 + ... (36)
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    pixel, fidx, bary = rasterize_uv(uv, np.array([[0, 1, 2]]), 8)
    cen = pixel_centres(pixel, 8)
    assert len(pixel) == 36 and (cen.sum(1) <= 1 + 1e-12).all()
    assert rasterize_uv(np.zeros((3, 2)), np.array([[0, 1, 2]]), 8)[0].shape == (0, 2), "degenerate: empty"


@pytest.mark.parametrize("spec", ["anny-10pc"])
def test_rasterize_body(spec):
    body = load_body_model(spec)
    pixel, fidx, bary = rasterize_uv(body.uv, body.uv_faces, 64)
    assert 0.2 * 64 * 64 < len(pixel) < 64 * 64
    assert len(np.unique(pixel[:, 0] * 64 + pixel[:, 1])) == len(pixel)
    # points_uv of a rasterised pixel's (face, bary) is that pixel's centre
    back = points_uv(body.uv.double().numpy(), body.uv_faces.numpy(), fidx, bary)
    np.testing.assert_allclose(back, pixel_centres(pixel, 64), atol=1e-6)


# ---- points_uv / position_map / sample_uv_map ---------------------------------------------------------


def test_points_uv_numpy_and_torch():
    rng = np.random.default_rng(1)
    fidx = rng.integers(0, 2, 20)
    b = rng.random((20, 3))
    b /= b.sum(1, keepdims=True)
    ref = np.array([sum(b[i, k] * SQUARE_UV[SQUARE_FACES[fidx[i], k]] for k in range(3)) for i in range(20)])
    np.testing.assert_allclose(points_uv(SQUARE_UV, SQUARE_FACES, fidx, b), ref, atol=1e-12)
    t = points_uv(torch.as_tensor(SQUARE_UV), torch.as_tensor(SQUARE_FACES), torch.as_tensor(fidx), torch.as_tensor(b))
    np.testing.assert_allclose(t.numpy(), ref, atol=1e-12)


def test_position_map_matches_loop():
    torch.manual_seed(0)
    size = 9
    pixel, fidx, bary = rasterize_uv(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), np.array([[0, 1, 2]]), size)
    verts = torch.randn(2, 5, 3, dtype=torch.float64, requires_grad=True)
    faces = torch.tensor([[3, 1, 4]])
    pm = position_map(verts, faces, torch.as_tensor(pixel), torch.as_tensor(fidx), torch.as_tensor(bary), size)
    assert pm.shape == (2, 3, size, size)
    covered = np.zeros((size, size), bool)
    covered[pixel[:, 0], pixel[:, 1]] = True
    assert (pm.detach()[:, :, ~covered] == 0).all(), "zeros outside the charts"
    for i in (0, 5, len(pixel) // 2, len(pixel) - 1):
        r, c = pixel[i]
        for bi in range(2):
            ref = sum(float(bary[i, k]) * verts[bi, faces[fidx[i], k]].detach() for k in range(3))
            torch.testing.assert_close(pm[bi, :, r, c].detach(), ref, atol=1e-6, rtol=0)
    pm.sum().backward()  # differentiable w.r.t. the vertices
    assert verts.grad[:, [1, 3, 4]].abs().sum() > 0 and (verts.grad[:, [0, 2]] == 0).all()


def test_position_map_exports():
    size = 8
    pixel, fidx, bary = (torch.as_tensor(a) for a in rasterize_uv(SQUARE_UV, SQUARE_FACES, size))
    faces = torch.as_tensor(SQUARE_FACES)

    class M(torch.nn.Module):
        def forward(self, v):
            return position_map(v, faces, pixel, fidx, bary, size)

    v = torch.randn(2, 4, 3)
    ep = torch.export.export(M(), (v,), dynamic_shapes=({0: torch.export.Dim("batch")},))
    v3 = torch.randn(3, 4, 3)
    torch.testing.assert_close(ep.module()(v3), M()(v3))


def test_sample_uv_map_pixel_centres_and_midpoints():
    torch.manual_seed(0)
    H, W = 5, 7
    fm = torch.randn(2, 4, H, W, dtype=torch.float64)
    rows, cols = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    rows, cols = rows.reshape(-1), cols.reshape(-1)
    uv = torch.stack([(cols.double() + 0.5) / W, 1.0 - (rows.double() + 0.5) / H], -1)
    out = sample_uv_map(fm, uv)
    assert out.shape == (2, H * W, 4)
    torch.testing.assert_close(out, fm[:, :, rows, cols].transpose(1, 2), atol=1e-12, rtol=0)
    # midpoint between pixel (1, 2) and (1, 3): the mean; centre of a 2x2 block: the mean of four
    mid = torch.tensor([[3.0 / W, 1.0 - 1.5 / H], [3.0 / W, 1.0 - 2.0 / H]], dtype=torch.float64)
    got = sample_uv_map(fm, mid[None].expand(2, -1, -1))
    torch.testing.assert_close(got[:, 0], (fm[:, :, 1, 2] + fm[:, :, 1, 3]) / 2, atol=1e-12, rtol=0)
    torch.testing.assert_close(got[:, 1], fm[:, :, 1:3, 2:4].mean((-1, -2)), atol=1e-12, rtol=0)


def test_sample_position_map_roundtrip():
    """A position map sampled at a rasterised point's UV gives back that surface point."""
    body = load_body_model("anny-10pc")
    size = 32
    pixel, fidx, bary = rasterize_uv(body.uv, body.uv_faces, size)
    v = body.rest_vertices[None].double()
    pm = position_map(v, body.faces, torch.as_tensor(pixel), torch.as_tensor(fidx), torch.as_tensor(bary), size)
    uv = torch.as_tensor(points_uv(body.uv.double().numpy(), body.uv_faces.numpy(), fidx, bary))
    got = sample_uv_map(pm, uv)[0]
    torch.testing.assert_close(got, pm[0, :, pixel[:, 0], pixel[:, 1]].T, atol=1e-5, rtol=0)  # float32 bary
