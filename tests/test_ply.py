"""PLY reading as scanners write it: ASCII, big-endian doubles, meshes without normals; PLY writing read back
by trimesh (an independent reader)."""

from __future__ import annotations

import io

import numpy as np
import pytest
import trimesh

from closet.model.data.ply import PlyError, read_ply_labels, read_ply_points, write_ply_points


def _cloud(n=7, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3)).astype(np.float32)
    nrm = rng.normal(size=(n, 3)).astype(np.float32)
    return p, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)


def test_ascii_ply_with_normals_and_extra_properties(tmp_path):
    p, n = _cloud()
    lines = ["ply", "format ascii 1.0", "comment a scanner's export", f"element vertex {len(p)}",
             "property float x", "property float y", "property float z", "property float nx", "property float ny",
             "property float nz", "property uchar red", "property uchar label", "end_header"]
    lines += [" ".join(f"{v:.9g}" for v in (*p[i], *n[i])) + f" 200 {i % 3}" for i in range(len(p))]
    (tmp_path / "a.ply").write_text("\n".join(lines) + "\n")
    pts, nrm = read_ply_points(tmp_path / "a.ply")
    np.testing.assert_allclose(pts, p, rtol=0, atol=1e-6)
    np.testing.assert_allclose(nrm, n, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(read_ply_labels(tmp_path / "a.ply"), np.arange(len(p)) % 3)


def test_big_endian_doubles(tmp_path):
    p, n = _cloud(5, seed=1)
    rec = np.empty(len(p), np.dtype([(c, ">f8") for c in ("x", "y", "z", "nx", "ny", "nz")]))
    for i, c in enumerate("xyz"):
        rec[c], rec["n" + c] = p[:, i], n[:, i]
    head = "ply\nformat binary_big_endian 1.0\nelement vertex 5\n" + "".join(
        f"property double {c}\n" for c in ("x", "y", "z", "nx", "ny", "nz")) + "end_header\n"
    (tmp_path / "b.ply").write_bytes(head.encode() + rec.tobytes())
    pts, nrm = read_ply_points(tmp_path / "b.ply")
    assert pts.dtype == np.float32 and nrm.dtype == np.float32
    np.testing.assert_allclose(pts, p, atol=1e-7)
    np.testing.assert_allclose(nrm, n, atol=1e-7)
    assert read_ply_labels(tmp_path / "b.ply") is None


def test_mesh_without_normals_gets_angle_weighted_vertex_normals(tmp_path):
    # a closed tetrahedron, outward-wound faces; vertex normals computed here: unit face normals weighted by
    # each face's corner angle at the vertex
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float64)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    head = "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
    head += "element face 4\nproperty list uchar int vertex_indices\nend_header\n"
    body = "".join(f"{a} {b} {c}\n" for a, b, c in v) + "".join(f"3 {a} {b} {c}\n" for a, b, c in f)
    (tmp_path / "m.ply").write_text(head + body)
    pts, nrm = read_ply_points(tmp_path / "m.ply")
    want = np.zeros((4, 3))
    for tri in f:
        cross = np.cross(v[tri[1]] - v[tri[0]], v[tri[2]] - v[tri[0]])
        for k in range(3):
            a, b = v[tri[(k + 1) % 3]] - v[tri[k]], v[tri[(k + 2) % 3]] - v[tri[k]]
            angle = np.arccos(a @ b / np.linalg.norm(a) / np.linalg.norm(b))
            want[tri[k]] += angle * cross / np.linalg.norm(cross)
    want /= np.linalg.norm(want, axis=1, keepdims=True)
    np.testing.assert_allclose(pts, v, atol=0)
    np.testing.assert_allclose(nrm, want, atol=1e-6)
    assert (np.einsum("ij,ij->i", nrm, v - v.mean(0)) > 0).all()  # outward


def test_point_cloud_without_normals_has_none(tmp_path):
    p, _ = _cloud(4, seed=2)
    write_ply_points(tmp_path / "c.ply", p)
    pts, nrm = read_ply_points(tmp_path / "c.ply")
    np.testing.assert_array_equal(pts, p)
    assert nrm is None


def test_written_ply_reads_back_in_trimesh():
    p, n = _cloud(6, seed=3)
    lab = np.array([0, 1, 2, 1, 0, 2])
    blob = write_ply_points(None, p, n, lab)
    geom = trimesh.load(io.BytesIO(blob), file_type="ply", process=False)
    raw = geom.metadata["_ply_raw"]["vertex"]["data"]
    np.testing.assert_array_equal(np.asarray(geom.vertices, np.float32), p)
    np.testing.assert_array_equal(np.stack([raw[c] for c in ("nx", "ny", "nz")], 1), n)
    np.testing.assert_array_equal(raw["label"], lab)


@pytest.mark.parametrize("content", [b"", b"not a ply at all", b"ply\nformat ascii 1.0\nelement vertex 3\n"
                                     b"property float x\nend_header\n1\n", b"ply\nformat binary_little_endian 1.0\n"
                                     b"element vertex 10\nproperty float x\nproperty float y\nproperty float z\n"
                                     b"end_header\n\x00\x00"])
def test_malformed_files_raise_ply_error(tmp_path, content):
    (tmp_path / "bad.ply").write_bytes(content)
    with pytest.raises(PlyError):
        read_ply_points(tmp_path / "bad.ply")
