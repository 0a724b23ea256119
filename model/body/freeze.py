"""Freeze an Anny phenotype into the project's own small file (the only module that imports ``anny``).

Needs ``pip install --no-deps anny==0.6.2 roma`` (plus ``warp-lang`` only for decimated topologies, whose
retopology uses it). The first construction on a machine takes minutes and writes ~800 MB to
``ANNY_CACHE_DIR``; the frozen file is ~0.5-2 MB and loads in milliseconds without ``anny``.

UV layout (optional ``uv``/``uv_faces`` arrays of the frozen format): the full ``anny`` topology carries
MakeHuman's own texture coordinates (``base.obj``'s ``vt``, CC0), split into triangles together with the
faces (:func:`anny_uv`). Decimated topologies have none; their vertices lie on the full body's surface
(same phenotype), so :func:`transfer_uv` projects them onto it and reads the UVs there, one UV chart per
triangle. :func:`add_uv` attaches UVs to an existing frozen file without touching its other arrays.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from .frozen_format import read_frozen, save_frozen

PHENOTYPES = ("gender", "age", "muscle", "weight", "height", "proportions")
#: SMPL-X (Y-up) from Anny (Z-up): smplx = C^T anny
C = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
LICENCE = ("Derived from Anny (NAVER LABS, https://github.com/naver/anny): code Apache-2.0, "
           "body assets CC0 1.0 (MakeHuman / MPFB2). Redistributable with this notice.")


def build_anny(topology: str = "anny"):
    """An ``anny.Anny`` with the mixamo rig and pure-torch LBS (float64).

    Its first construction on a machine parses MPFB2's ~1,100 blend-shape targets; it runs with
    :func:`read_target` in place of anny's own line-by-line reader (same result, bit for bit; ``bench/RESULTS.md``
    "Anny's first construction" has the times)."""
    try:
        import anny
        from anny.models import full_model
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise RuntimeError("freezing needs the 'anny' package: pip install --no-deps anny==0.6.2 roma") from exc
    original = full_model.load_blend_shape
    full_model.load_blend_shape = read_target
    try:
        return anny.Anny(rig="mixamo", topology=topology, skinning_method="lbs")
    finally:
        full_model.load_blend_shape = original


def read_target(filename, vertices_count: int, world_transformation, dtype):
    """One MakeHuman ``.target.gz`` blend shape as a ``(vertices_count, 3)`` tensor, in the frame of
    ``world_transformation`` (a ``roma`` transform; the files are in decimetres): anny 0.6.2's
    ``load_blend_shape``, vectorised. Each line is ``vertex_index dx dy dz``; unlisted vertices do not move.

    Raises ValueError for a line without four numbers or a vertex index that is not an integer in range or
    comes twice."""
    import torch

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # an empty target is a valid (zero) blend shape
        rows = np.loadtxt(filename, dtype=np.float64, ndmin=2)
    out = np.zeros((vertices_count, 3))
    if rows.size:
        if rows.shape[1] != 4:
            raise ValueError(f"{filename}: expected 'index dx dy dz' per line, got {rows.shape[1]} columns")
        ids = rows[:, 0].astype(np.int64)
        if (ids != rows[:, 0]).any() or ids.min() < 0 or ids.max() >= vertices_count or len(np.unique(ids)) < len(ids):
            raise ValueError(f"{filename}: vertex indices must be distinct integers in [0, {vertices_count})")
        out[ids] = rows[:, 1:]
    return world_transformation.apply(torch.as_tensor(out, dtype=dtype))


def anny_rest(model, phenotype: dict[str, float]):
    """Rest mesh and bone frames of a phenotype, in Anny's own (Z-up) frame, float64 numpy."""
    import torch

    J = len(model.bone_labels)
    dtype = model.template_vertices.dtype
    phen = {k: torch.tensor([float(v)], dtype=dtype) for k, v in phenotype.items()}
    with torch.no_grad():
        out = model(pose_parameters=torch.eye(4, dtype=dtype).repeat(1, J, 1, 1), phenotype_kwargs=phen)
    return {k: out[k][0].double().numpy() for k in ("rest_vertices", "rest_bone_heads", "rest_bone_poses")}


def freeze_anny(out: str | Path, topology: str = "anny", phenotype: dict[str, float] | None = None,
                name: str | None = None, model=None, with_uv: bool = True, uv_reference=None) -> Path:
    """Write a frozen-format body for one Anny phenotype (defaults 0.5 for every slider).

    With ``with_uv`` the file gets a UV layout: Anny's own for the full topology, else transferred from
    ``uv_reference`` (an ``anny.Anny`` of topology ``anny``; built when None) by :func:`transfer_uv`."""
    import anny

    phen = {k: 0.5 for k in PHENOTYPES}
    for k, v in (phenotype or {}).items():
        if k not in PHENOTYPES:
            raise ValueError(f"unknown phenotype {k!r}; known: {', '.join(PHENOTYPES)}")
        if not 0.0 <= float(v) <= 1.0:
            raise ValueError(f"phenotype {k} must lie in [0, 1], got {v}")
        phen[k] = float(v)
    model = model or build_anny(topology)
    rest = anny_rest(model, phen)
    uv = uv_faces = None
    if with_uv:
        full = anny_uv(model)
        if full is not None:
            uv, uv_faces = full
        else:  # a retopologised body: transfer from the full topology at the same phenotype
            ref = uv_reference or build_anny("anny")
            ref_uv = anny_uv(ref)
            if ref_uv is None:
                raise RuntimeError("the reference Anny model has no texture coordinates")
            ref_rest = anny_rest(ref, phen)["rest_vertices"]
            uv, uv_faces, _ = transfer_uv(ref_rest, ref.faces.numpy(), *ref_uv, rest["rest_vertices"],
                                          model.faces.numpy())
    Ct = C.T
    verts = rest["rest_vertices"] @ Ct.T
    heads = rest["rest_bone_heads"] @ Ct.T
    frames = Ct @ rest["rest_bone_poses"][:, :3, :3]
    parents = list(model.bone_parents)
    parents[0] = -1
    if name is None:
        name = "anny-mixamo" + ("" if topology == "anny" else f"-{topology}")
    meta = {
        "name": name,
        "source": f"anny {getattr(anny, '__version__', '0.6.2')}, rig=mixamo, topology={topology}",
        "phenotype": phen,
        "frame": "SMPL-X axes: Y up, +Z front, +X body-left; metres; rest pose = Anny A-pose",
        "licence": LICENCE,
    }
    return save_frozen(
        out,
        rest_vertices=verts,
        faces=model.faces.numpy(),
        skin_indices=model.vertex_bone_indices.numpy(),
        skin_weights=model.vertex_bone_weights.double().numpy(),
        parents=parents,
        joint_names=list(model.bone_labels),
        rest_joints=heads,
        rest_joint_frames=frames,
        meta=meta,
        uv=uv,
        uv_faces=uv_faces,
    )


# ---- UV layouts -----------------------------------------------------------------------------------


def anny_uv(model) -> tuple[np.ndarray, np.ndarray] | None:
    """An ``anny.Anny``'s texture coordinates for its (triangulated) faces, or None where it has none.

    Anny triangulates each quad of ``base.obj`` and its ``vt`` index quad with the same split, so
    ``face_texture_coordinate_indices`` rows match ``model.faces`` rows corner for corner. The unused
    ``vt`` (eyes, tongue and the other helper geometry) are dropped; the kept ones keep their order.

    Returns ``uv (T,2) float32`` and ``uv_faces (F,3) int32``.
    """
    tc = getattr(model, "texture_coordinates", None)
    ft = getattr(model, "face_texture_coordinate_indices", None)
    if tc is None or ft is None:
        return None
    ft = ft.detach().cpu().numpy().astype(np.int64)
    if ft.shape != tuple(model.faces.shape):
        return None
    used, inv = np.unique(ft, return_inverse=True)
    return tc.detach().cpu().numpy()[used].astype(np.float32), inv.reshape(ft.shape).astype(np.int32)


def uv_face_adjacency(uv_faces):
    """``(F,F)`` sparse adjacency of triangles that share a UV edge (two UV indices): moving across it stays
    on one piece of the UV sheet; a seam (a mesh edge with two UV edges) is never crossed."""
    from scipy.sparse import coo_matrix

    f = np.asarray(uv_faces, np.int64)
    F = len(f)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1)
    fid = np.tile(np.arange(F), 3)
    _, key = np.unique(e, axis=0, return_inverse=True)
    key = key.reshape(-1)
    o = np.argsort(key, kind="stable")
    k, fo = key[o], fid[o]
    same = np.nonzero(k[1:] == k[:-1])[0]  # an edge shared by (at most) two triangles
    i, j = fo[same], fo[same + 1]
    return coo_matrix((np.ones(2 * len(i)), (np.concatenate([i, j]), np.concatenate([j, i]))), shape=(F, F)).tocsr()


def _closest_on_triangles(p, a, b, c):
    """Closest points on triangles ``(N,3)`` each (trimesh's kernel, through
    :func:`closet.model.data.proximity.closest_point_on_triangles`): barycentrics ``(N,3)`` and distances ``(N,)``."""
    from ..data.proximity import closest_point_on_triangles

    q, bary = closest_point_on_triangles(p, a, b, c)
    return bary, np.linalg.norm(p - q, axis=-1)


def _closest_on_mesh(points, vertices, faces, k: int = 64):
    """Per point, the closest of the ``k`` triangles with the nearest centroids: ``(face (N,), bary (N,3),
    dist (N,))`` plus every candidate's ``(face (N,k), dist (N,k), bary (N,k,3))``."""
    from scipy.spatial import cKDTree

    tri = vertices[faces]
    k = min(k, len(faces))
    _, cand = cKDTree(tri.mean(1)).query(points, k=k)
    cand = cand.reshape(len(points), k)
    f = cand.reshape(-1)
    bary, d = _closest_on_triangles(np.repeat(points, k, 0), tri[f, 0], tri[f, 1], tri[f, 2])
    d, bary = d.reshape(-1, k), bary.reshape(-1, k, 3)
    j = d.argmin(1)
    r = np.arange(len(points))
    return cand[r, j], bary[r, j], d[r, j], (cand, d, bary)


def _perimeter(t) -> np.ndarray:
    """``(..., 3, 2)`` triangles -> perimeters ``(...)``."""
    return sum(np.linalg.norm(t[..., i, :] - t[..., (i + 1) % 3, :], axis=-1) for i in range(3))


def _uv_jacobian(x, t) -> np.ndarray:
    """``(3,3)`` triangle corners, ``(3,2)`` their UVs -> the ``(2,3)`` linear map from 3D offsets (in the
    triangle's plane; zero along its normal) to UV offsets."""
    e1, e2 = x[1] - x[0], x[2] - x[0]
    n = np.cross(e1, e2)
    n = n / max(np.linalg.norm(n), 1e-30)
    return np.stack([t[1] - t[0], t[2] - t[0], np.zeros(2)], 1) @ np.linalg.inv(np.stack([e1, e2, n], 1))


def transfer_uv(src_vertices, src_faces, src_uv, src_uv_faces, dst_vertices, dst_faces, tol: float = 1e-5,
                max_dist: float = 1e-4, frac: float = 0.25):
    """UVs for a mesh whose vertices lie on a UV-mapped mesh (a decimation of it: same shape and frame).

    Per destination triangle: the source triangles meeting the ball about its centroid that holds its
    corners are split into UV sheets, pieces connected across shared UV edges (never across a seam).
    Candidate sheets are those holding the projections of its corners and centroid; the sheet closest to
    all three corners wins (ties, e.g. corners on a seam: the smallest UV perimeter). A corner takes the UV
    of its projection onto that sheet when it lies on the sheet and within ``frac`` of the UV perimeter of
    where the sheet's first-order map at the centroid, ``uv(c) + J_c (x - c)``, predicts it. Otherwise the
    triangle straddles a seam (a chart border, or the cut of a chart wrapped round a limb) and the corner
    takes the prediction (from its closest sheet point ``q`` where it is off the sheet, which is more
    accurate: ``uv(q) + J_q (x - q)``), slightly past the chart's border, so that the UV triangle keeps its
    shape and orientation; unless one of the corner's own UVs lies within the same tolerance of it.

    Args:
        src_vertices ``(Vs,3)``, src_faces ``(Fs,3)``, src_uv ``(Ts,2)``, src_uv_faces ``(Fs,3)``;
        dst_vertices ``(V,3)``, dst_faces ``(F,3)``; tol: distance under which a point is on a sheet;
        max_dist: largest allowed distance of a destination vertex from the source surface (``ValueError``);
        frac: tolerance of the prediction, relative to the predicted UV triangle's perimeter.
    Returns:
        ``uv (T,2) float32`` (clipped to [0, 1]; one per distinct (vertex, UV), ordered by vertex),
        ``uv_faces (F,3) int32`` and counts: ``straddling`` triangles, ``extended_corners`` (UVs predicted,
        not read off the source), ``max_dist``, ``uv`` (T).
    """
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    sv = np.asarray(src_vertices, np.float64)
    sf = np.asarray(src_faces, np.int64)
    suv = np.asarray(src_uv, np.float64)
    suf = np.asarray(src_uv_faces, np.int64)
    dv = np.asarray(dst_vertices, np.float64)
    df = np.asarray(dst_faces, np.int64)
    adj = uv_face_adjacency(suf)
    stri = sv[sf]
    scen = stri.mean(1)
    srad = np.linalg.norm(stri - scen[:, None], axis=2).max(1)
    tree = cKDTree(scen)
    _, _, dmin, (cand, d, cbary) = _closest_on_mesh(dv, sv, sf)
    if dmin.max() > max_dist:
        raise ValueError(f"destination vertices lie up to {dmin.max():.3g} from the source surface")
    on = d <= dmin[:, None] + tol
    near = [cand[i][on[i]] for i in range(len(dv))]  # the source triangles at each vertex
    near_uv = [np.einsum("nk,nkd->nd", cbary[i][on[i]], suv[suf[near[i]]]) for i in range(len(dv))]  # its UVs
    centre_face = _closest_on_mesh(dv[df].mean(1), sv, sf, k=16)[0]
    corner_uv = np.zeros((len(df), 3, 2))
    straddling = extended = 0
    for t, corners in enumerate(df):
        x = dv[corners]
        c = x.mean(0)
        reach = np.linalg.norm(x - c, axis=1).max()
        local = np.asarray(tree.query_ball_point(c, reach + srad.max()), np.int64)
        local = local[np.linalg.norm(scen[local] - c, axis=1) <= reach + srad[local]]  # triangles meeting the ball
        local = np.union1d(local, np.concatenate([near[v] for v in corners] + [centre_face[t:t + 1]]))
        _, lab = connected_components(adj[local][:, local], directed=False)
        starts = np.concatenate([near[v] for v in corners] + [centre_face[t:t + 1]])
        sheets = np.unique(lab[np.searchsorted(local, starts)])
        # the corners and the centroid against every local triangle, then the nearest triangle per sheet
        L = len(local)
        pts = np.concatenate([x, c[None]])
        b, dist = _closest_on_triangles(np.repeat(pts, L, 0), *(np.tile(stri[local, k], (4, 1)) for k in range(3)))
        b, dist = b.reshape(4, L, 3), dist.reshape(4, L)
        best = []
        for s in sheets:
            m = np.nonzero(lab == s)[0]
            j = m[dist[:, m].argmin(1)]  # (4,) local triangle per point
            uvs = np.einsum("kc,kcd->kd", b[np.arange(4), j], suv[suf[local[j]]])
            dk = dist[np.arange(4), j]
            best.append((dk[:3].sum(), _perimeter(uvs[:3]), j, uvs, dk))
        lowest = min(e[0] for e in best)
        _, _, j, uvs, dk = min((e for e in best if e[0] <= lowest + 3 * tol), key=lambda e: e[1])
        # first-order prediction of each corner's UV from the centroid's point on the sheet
        fc = local[j[3]]
        pc = b[3, j[3]] @ stri[fc]
        pred = uvs[3] + (dv[corners] - pc) @ _uv_jacobian(stri[fc], suv[suf[fc]]).T
        thr = frac * _perimeter(pred)
        uvs = uvs[:3]
        n_ext = 0
        for k in range(3):
            if dk[k] <= tol and np.linalg.norm(uvs[k] - pred[k]) <= thr:
                continue  # on the sheet, where the sheet's local map puts it
            if dk[k] > tol:  # off the sheet: extend from its closest sheet point q (the near side of the seam)
                f = local[j[k]]
                ext = uvs[k] + _uv_jacobian(stri[f], suv[suf[f]]) @ (x[k] - b[k, j[k]] @ stri[f])
            else:  # on the sheet but round the far side of a cut (a chart wrapped round a limb)
                ext = pred[k]
            own = near_uv[corners[k]]
            e = np.linalg.norm(own - ext, axis=1)
            if e.min() <= thr:  # the corner's own UV after all (the sheet reaches it outside the ball)
                uvs[k] = own[e.argmin()]
            else:
                uvs[k] = ext
                n_ext += 1
        straddling += bool(n_ext)
        extended += n_ext
        corner_uv[t] = uvs
    corner_uv = np.clip(corner_uv, 0.0, 1.0).astype(np.float32)
    keys = np.concatenate([df.reshape(-1, 1).astype(np.float64), corner_uv.reshape(-1, 2).astype(np.float64)], 1)
    uniq, inv = np.unique(keys, axis=0, return_inverse=True)  # sorted by vertex, then u, v
    info = {"straddling": straddling, "extended_corners": extended, "max_dist": float(dmin.max()), "uv": len(uniq)}
    return uniq[:, 1:].astype(np.float32), inv.reshape(df.shape).astype(np.int32), info


def add_uv(path: str | Path, out: str | Path | None = None, model=None, reference: str | Path | None = None) -> dict:
    """Attach a UV layout to an existing frozen Anny file (written in place unless ``out``); every other array
    is kept as it is.

    Args:
        path: a frozen file of Anny's full topology (then ``model``, an ``anny.Anny`` of topology ``anny``,
            built when None, gives the UVs) or of a decimated one (then ``reference``, a frozen full-topology
            file of the same phenotype that holds UVs, gives them by :func:`transfer_uv`).
    Returns:
        counts: ``uv`` (T) and, for a transfer, those of :func:`transfer_uv`.
    """
    path = Path(path)
    d = read_frozen(path)
    if reference is None:
        model = model or build_anny("anny")
        got = anny_uv(model)
        if got is None or not np.array_equal(model.faces.numpy(), d["faces"]):
            raise ValueError(f"{path}: faces differ from Anny's full topology; pass reference= to transfer UVs")
        uv, uv_faces = got
        info = {"uv": len(uv)}
    else:
        r = read_frozen(reference)
        if "uv" not in r:
            raise ValueError(f"{reference}: has no UVs")
        if r["meta"].get("phenotype") != d["meta"].get("phenotype"):
            raise ValueError(f"{reference}: another phenotype than {path}")
        uv, uv_faces, info = transfer_uv(r["rest_vertices"], r["faces"], r["uv"], r["uv_faces"],
                                         d["rest_vertices"], d["faces"])
    save_frozen(out or path, **{k: d[k] for k in ("rest_vertices", "faces", "skin_indices", "skin_weights", "parents",
                                                 "joint_names", "rest_joints", "rest_joint_frames", "meta")},
                uv=uv, uv_faces=uv_faces)
    return info
