"""Per-point labels, garment or body (numpy + trimesh, no torch): what a user tints or drops.

A bundle stores no labels, but its garment template (``template.ply``: the rest-space point of every baked
query point, in the order the points come out) and its rest body give them: a point is garment where its
template point lies farther than :data:`GARMENT_THRESHOLD_M` from the rest body's surface, and body (skin)
otherwise. The threshold was chosen by measurement against the rest garment scanned on the rest body
(``bench/label_threshold.py``; docs/animation.md, "Labels").
"""

from __future__ import annotations

import numpy as np

__all__ = ["BODY", "GARMENT", "LABEL_NAMES", "GARMENT_THRESHOLD_M", "surface_distance", "point_labels"]

BODY, GARMENT = 0, 1
#: what each label value means (sequence.json and the docs name them)
LABEL_NAMES = {BODY: "body", GARMENT: "garment"}
#: a template point farther than this (metres) from the rest body's surface is garment
#: (measured on the default bundles: docs/animation.md, "Labels")
GARMENT_THRESHOLD_M = 0.005


def surface_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The distance ``(N,)`` (float64, the points' units) from each point ``(N,3)`` to the closest point of the
    triangle mesh ``vertices (V,3)``, ``faces (F,3)`` (trimesh's closest-point query)."""
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=False)
    _, dist, _ = mesh.nearest.on_surface(np.asarray(points, np.float64).reshape(-1, 3))
    return np.asarray(dist, np.float64)


def point_labels(template_points: np.ndarray, rest_vertices: np.ndarray, faces: np.ndarray,
                 threshold: float = GARMENT_THRESHOLD_M) -> np.ndarray:
    """Labels ``(N,)`` uint8 of template points ``(N,3)`` in rest space: :data:`GARMENT` (1) where a point lies
    farther than ``threshold`` from the rest body surface (``rest_vertices``, ``faces``), else :data:`BODY` (0)."""
    return (surface_distance(template_points, rest_vertices, faces) > threshold).astype(np.uint8)
