"""Synthetic "scans": oriented point clouds sampled from the posed body and its garments.

Per frame, ``M`` points (default 40,000) are drawn area-uniformly over the exposed body skin and the
garments, with smooth unit normals (interpolated area-weighted vertex normals, through
:mod:`closet.model.ops.sampling`) and per-point labels (0 = skin, ``k`` = garment label). Skin that is
covered by cloth is dropped: a body sample casts one ray along its normal against each garment and
is removed when it hits that garment within the garment's ``cover_distance`` (8-35 cm; a skirt hangs
far from the thighs). Rays use Embree through ``embreex`` when it is installed (about 0.1 s for 40K
rays) and trimesh's own triangle intersector (needs ``rtree``) otherwise.

To return exactly ``M`` points the surfaces are over-sampled, the covered skin removed, and ``M`` of the
remaining samples kept uniformly at random, which keeps the density uniform over the visible surface.
Deterministic for a given seed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ..ops.mesh import face_areas
from ..ops.sampling import sample_surface_np

SKIN_LABEL = 0


@dataclass
class ScanPart:
    """One garment for :func:`make_scan`: posed vertices, faces, label (>= 1) and cover distance."""

    vertices: np.ndarray
    faces: np.ndarray
    label: int = 1
    cover_distance: float = 0.1


@dataclass
class Scan:
    """``points (M,3)``, ``normals (M,3)`` float32 (unit), ``labels (M,)`` int16, and counts in ``info``."""

    points: np.ndarray
    normals: np.ndarray
    labels: np.ndarray
    info: dict = field(default_factory=dict)


def ray_backend() -> str:
    """``"embree"`` when ``embreex`` is importable, else ``"triangle"`` (trimesh's, which needs ``rtree``)."""
    try:
        from trimesh.ray import has_embree

        if has_embree:
            return "embree"
    except ImportError:  # pragma: no cover
        pass
    return "triangle"


def _intersector(vertices: np.ndarray, faces: np.ndarray):
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=False)
    if ray_backend() == "embree":
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        return RayMeshIntersector(mesh)
    try:
        import rtree  # noqa: F401
    except ImportError as exc:
        raise RuntimeError(
            "covered-skin removal needs a ray caster: `pip install embreex` (fast, recommended) or `pip install rtree`"
        ) from exc
    from trimesh.ray.ray_triangle import RayMeshIntersector

    return RayMeshIntersector(mesh)


def first_hit_distance(origins: np.ndarray, directions: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Distance along each ray to its first hit on the mesh, ``inf`` where it misses."""
    out = np.full(len(origins), np.inf)
    if len(origins) == 0:
        return out
    ix = _intersector(vertices, faces)
    loc, ray, _ = ix.intersects_location(np.asarray(origins, np.float64), np.asarray(directions, np.float64), multiple_hits=False)
    if len(ray):
        d = np.linalg.norm(loc - origins[ray], axis=1)
        np.minimum.at(out, ray, d)
    return out


def covered(points: np.ndarray, normals: np.ndarray, parts: list[ScanPart], eps: float = 1e-4) -> np.ndarray:
    """Boolean mask of the body samples covered by any garment (normal ray hits it within its cover
    distance)."""
    mask = np.zeros(len(points), bool)
    origins = np.asarray(points, np.float64) + eps * np.asarray(normals, np.float64)
    for part in parts:
        d = first_hit_distance(origins, np.asarray(normals, np.float64), part.vertices, part.faces)
        mask |= d < part.cover_distance
    return mask


_sample = sample_surface_np


def _area(vertices: np.ndarray, faces: np.ndarray) -> float:
    return float(face_areas(torch.as_tensor(np.asarray(vertices, np.float64)), torch.as_tensor(np.asarray(faces, np.int64))).sum())


def make_scan(body_vertices: np.ndarray, body_faces: np.ndarray, parts: list[ScanPart], num_points: int = 40000,
              seed: int = 0, oversample: float = 1.6) -> Scan:
    """Sample a labelled oriented point cloud of exactly ``num_points`` points (see the module docstring).

    Args:
        body_vertices, body_faces: the posed body ``(V,3)``, ``(F,3)``.
        parts: the posed garments.
        num_points: ``M``.
        seed: RNG seed (sampling and the final subset).
        oversample: initial pool size as a multiple of ``M`` (grown automatically when too much skin is
            covered).
    """
    if num_points < 1:
        raise ValueError(f"num_points must be positive, got {num_points}")
    areas = [_area(body_vertices, body_faces)] + [_area(p.vertices, p.faces) for p in parts]
    total = sum(areas)
    factor = float(oversample)
    for attempt in range(6):
        pool = int(np.ceil(num_points * factor))
        counts = [int(round(pool * a / total)) for a in areas]
        sub = seed * 7919 + attempt * 104729
        bp, bn = _sample(body_vertices, body_faces, counts[0], sub)
        cov = covered(bp, bn, parts) if parts else np.zeros(len(bp), bool)
        P, N, L = [bp[~cov]], [bn[~cov]], [np.full(int((~cov).sum()), SKIN_LABEL, np.int16)]
        for k, part in enumerate(parts):
            gp, gn = _sample(part.vertices, part.faces, counts[k + 1], sub + 1 + k)
            P.append(gp)
            N.append(gn)
            L.append(np.full(len(gp), int(part.label), np.int16))
        P, N, L = np.concatenate(P), np.concatenate(N), np.concatenate(L)
        if len(P) >= num_points:
            break
        factor *= 1.15 * num_points / max(len(P), 1)
    else:  # pragma: no cover - would need almost all of the surface covered
        raise RuntimeError(f"could not sample {num_points} visible points")
    rng = np.random.default_rng(seed)
    keep = np.sort(rng.choice(len(P), size=num_points, replace=False))
    info = {
        "body_sampled": int(counts[0]),
        "body_covered": int(cov.sum()),
        "covered_fraction": float(cov.mean()) if len(cov) else 0.0,
        "skin_points": int((L[keep] == SKIN_LABEL).sum()),
        "garment_points": int((L[keep] != SKIN_LABEL).sum()),
        "ray_backend": ray_backend() if parts else "none",
    }
    nrm = N[keep].astype(np.float64)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    return Scan(points=P[keep].astype(np.float32), normals=nrm.astype(np.float32), labels=L[keep], info=info)


def rest_scan(body, garment, num_points: int = 50_000, seed: int = 0) -> Scan:
    """The rest garment on the rest body, scanned like a frame (exposed skin plus garment, labelled): the reference
    a learned garment template is scored against and, with ``TrainConfig.template_steps``, fitted to.

    ``garment`` is ``(rest vertices (G,3), faces, weights, cover_distance)``
    (:func:`closet.model.data.packed.load_garment`); ``body`` a body model, whose rest mesh (the network's
    template) wears it."""
    rest, faces, _, cover = garment
    return make_scan(body.rest_vertices.detach().numpy().astype(np.float32), body.faces.numpy(),
                     [ScanPart(np.asarray(rest, np.float32), np.asarray(faces), 1, float(cover))],
                     num_points=num_points, seed=seed)
