"""A small software renderer for looking at bodies, garments and point clouds: orthographic point
splatting with a z-buffer and Lambert shading, numpy + Pillow only (no GPU, no display).

Meshes are rendered by splatting dense surface samples, so one code path serves meshes and clouds.
All inputs are in SMPL-X axes (Y up, +Z front); ``view`` picks the camera.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

VIEWS = {"front": 0.0, "left": 90.0, "side": 90.0, "back": 180.0, "right": -90.0}
PALETTE = {
    "skin": (0.86, 0.72, 0.62),
    "garment": (0.30, 0.45, 0.75),
    "pred": (0.80, 0.35, 0.30),
    "gt": (0.35, 0.65, 0.40),
    "grey": (0.7, 0.7, 0.7),
}


def _view_matrix(view: str | float) -> np.ndarray:
    """Rotation taking world points into camera axes (x right, y up, z towards the viewer)."""
    az = np.deg2rad(VIEWS[view] if isinstance(view, str) else float(view))
    c, s = np.cos(az), np.sin(az)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def frame_bounds(*clouds: np.ndarray, view: str | float = "front", margin: float = 0.05) -> tuple[np.ndarray, float]:
    """A common (centre (2,), half-extent) for several clouds seen from ``view``, so renders line up."""
    R = _view_matrix(view)
    pts = np.concatenate([np.asarray(c, np.float64).reshape(-1, 3) for c in clouds]) @ R.T
    lo, hi = pts[:, :2].min(0), pts[:, :2].max(0)
    return (lo + hi) / 2, float((hi - lo).max() / 2 * (1 + margin))


def render_points(
    points: np.ndarray,
    colors=None,
    normals: np.ndarray | None = None,
    view: str | float = "front",
    size: tuple[int, int] = (384, 512),
    bounds: tuple[np.ndarray, float] | None = None,
    radius: int = 1,
    background: tuple[int, int, int] = (255, 255, 255),
) -> np.ndarray:
    """Splat ``points (N,3)`` into an ``(H,W,3)`` uint8 image.

    Args:
        colors: ``(N,3)`` floats in [0,1], one RGB triple, or a :data:`PALETTE` name.
        normals: ``(N,3)`` unit normals for Lambert shading (light from the camera), or None (flat).
        size: ``(W, H)`` pixels.
        bounds: from :func:`frame_bounds`; default frames these points.
        radius: splat half-size in pixels.
    """
    P = np.asarray(points, np.float64).reshape(-1, 3)
    W, H = size
    img = np.empty((H, W, 3), np.uint8)
    img[:] = background
    if len(P) == 0:
        return img
    if colors is None:
        colors = PALETTE["grey"]
    if isinstance(colors, str):
        colors = PALETTE[colors]
    col = np.broadcast_to(np.asarray(colors, np.float64), P.shape).copy()
    R = _view_matrix(view)
    cam = P @ R.T
    if normals is not None:
        n = np.asarray(normals, np.float64).reshape(-1, 3) @ R.T
        shade = 0.25 + 0.75 * np.clip(np.abs(n[:, 2]), 0.0, 1.0)
        col *= shade[:, None]
    centre, half = bounds if bounds is not None else frame_bounds(P, view=view)
    scale = min(W / (2.0 * half), H / (2.0 * half)) if half > 0 else 1.0
    px = np.round((cam[:, 0] - centre[0]) * scale + W / 2).astype(np.int64)
    py = np.round(H / 2 - (cam[:, 1] - centre[1]) * scale).astype(np.int64)
    depth = cam[:, 2]
    offs = [(dx, dy) for dx in range(-radius, radius + 1) for dy in range(-radius, radius + 1)]
    xs = np.concatenate([px + dx for dx, _ in offs])
    ys = np.concatenate([py + dy for _, dy in offs])
    ds = np.tile(depth, len(offs))
    cs = np.tile(np.arange(len(P)), len(offs))
    ok = (xs >= 0) & (xs < W) & (ys >= 0) & (ys < H)
    xs, ys, ds, cs = xs[ok], ys[ok], ds[ok], cs[ok]
    pix = ys * W + xs
    order = np.lexsort((-ds, pix))  # per pixel, nearest (largest z towards the viewer) first
    pix, cs = pix[order], cs[order]
    first = np.ones(len(pix), bool)
    first[1:] = pix[1:] != pix[:-1]
    flat = img.reshape(-1, 3)
    flat[pix[first]] = np.clip(col[cs[first]] * 255.0, 0, 255).astype(np.uint8)
    return img


def mesh_samples(vertices: np.ndarray, faces: np.ndarray, n: int = 150_000, seed: int = 0):
    """Dense area-uniform samples with smooth normals of a mesh, for splatting: ``(n,3)``, ``(n,3)``."""
    from ..ops.sampling import sample_surface_np

    return sample_surface_np(vertices, faces, n, seed)


def render_mesh(vertices, faces, color="skin", view="front", size=(384, 512), bounds=None, n: int = 150_000) -> np.ndarray:
    """Render a triangle mesh ``(V,3)``, ``(F,3)`` by splatting dense surface samples."""
    p, nn = mesh_samples(vertices, faces, n)
    return render_points(p, color, nn, view=view, size=size, bounds=bounds)


def render_scene(parts: list[tuple[np.ndarray, np.ndarray | None, object]], view="front", size=(384, 512), bounds=None) -> np.ndarray:
    """Several parts in one image with a shared z-buffer: each part is ``(points (N,3), normals or None, colour)``."""
    pts = np.concatenate([p for p, _, _ in parts])
    cols = np.concatenate([
        np.broadcast_to(np.asarray(PALETTE[c] if isinstance(c, str) else c, np.float64), p.shape) for p, _, c in parts
    ])
    if all(n is not None for _, n, _ in parts):
        nrm = np.concatenate([n for _, n, _ in parts])
    else:
        nrm = None
    return render_points(pts, cols, nrm, view=view, size=size, bounds=bounds)


def _row(images: list[np.ndarray], titles: list[str] | None) -> np.ndarray:
    from PIL import Image, ImageDraw

    h = max(im.shape[0] for im in images)
    padded = [np.pad(im, ((0, h - im.shape[0]), (0, 0), (0, 0)), constant_values=255) for im in images]
    canvas = Image.fromarray(np.concatenate(padded, axis=1))
    if titles:
        draw = ImageDraw.Draw(canvas)
        x = 0
        for im, t in zip(images, titles):
            draw.text((x + 6, 4), str(t), fill=(0, 0, 0))
            x += im.shape[1]
    return np.asarray(canvas)


def save_png(images: list, path: str | Path, titles: list | None = None) -> Path:
    """Write images side by side (with optional titles) as a PNG; a list of lists (and of title lists)
    makes a grid, one row per inner list."""
    from PIL import Image

    if images and isinstance(images[0], list):
        rows = [_row(r, titles[i] if titles else None) for i, r in enumerate(images)]
        w = max(r.shape[1] for r in rows)
        canvas = Image.fromarray(np.concatenate([np.pad(r, ((0, 0), (0, w - r.shape[1]), (0, 0)), constant_values=255)
                                                 for r in rows], axis=0))
    else:
        canvas = Image.fromarray(_row(images, titles))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    canvas.save(path)
    return path
