"""``sequence.usd``: one time-sampled ``UsdGeomPoints`` (points, normals, widths, ids), with the stage's up
axis, metres per unit and time codes per second (needs ``usd-core``, the ``usd`` extra).

The points and normals of frame ``t`` are authored at time code ``t`` as the frame arrives, so no
``(T,M,3)`` array is built; usd-core keeps the authored samples in its layer until the stage is saved.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import Sequence


def point_width(points: np.ndarray) -> float:
    """A point diameter (metres) that closes the gaps of a point cloud ``(M,3)``: twice the median distance
    to the nearest other point, rounded to 0.1 mm (1 cm for fewer than 2 points)."""
    if len(points) < 2:
        return 0.01
    from scipy.spatial import cKDTree

    d, _ = cKDTree(np.asarray(points, np.float64)).query(points, k=2)
    return max(1e-4, round(2.0 * float(np.median(d[:, 1])), 4))


class UsdWriter:
    """A USD stage at ``sequence.usd``: one ``UsdGeomPoints`` at ``/<name>`` with ``points`` and ``normals``
    sampled at time codes ``0 .. T-1`` and their extents, constant ``widths`` (:func:`point_width` of frame
    0) and ``ids`` (point ``i`` is the same surface sample in every frame), optionally ``primvars:label``
    (an int per point, vertex interpolation, not time-sampled); the stage's ``upAxis``, ``metersPerUnit``
    (1), ``timeCodesPerSecond`` and ``framesPerSecond``, and its start and end time codes. Saved to a
    temporary file and renamed (readers see all or nothing); ``.usd``, binary crate."""

    def __init__(self, out: Path, seq: Sequence, name: str = "clothed"):
        import os

        from pxr import Sdf, Usd, UsdGeom

        self.seq, self.name = seq, name
        self.path = out / "sequence.usd"
        self.tmp = self.path.with_name(f".{self.path.stem}.{os.getpid()}.tmp{self.path.suffix}")
        stage = Usd.Stage.CreateNew(str(self.tmp))
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if seq.up == "z" else UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        stage.SetTimeCodesPerSecond(float(seq.fps))
        stage.SetFramesPerSecond(float(seq.fps))
        stage.SetStartTimeCode(0.0)
        stage.SetEndTimeCode(float(seq.frames - 1))
        geom = UsdGeom.Points.Define(stage, Sdf.Path(f"/{name}"))
        stage.SetDefaultPrim(geom.GetPrim())
        self.pa, self.na = geom.CreatePointsAttr(), geom.CreateNormalsAttr()
        geom.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
        self.ext = geom.CreateExtentAttr()
        self.stage, self.geom, self.width = stage, geom, None

    def add(self, t: int, points: np.ndarray, normals: np.ndarray) -> None:
        from pxr import Gf, Vt

        if self.width is None:
            self.width = point_width(points)
        w = self.width
        self.pa.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(points, np.float32)), float(t))
        self.na.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(normals, np.float32)), float(t))
        lo, hi = points.min(0) - w / 2, points.max(0) + w / 2
        self.ext.Set(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]), float(t))

    def finish(self) -> tuple[str, dict]:
        import os

        from pxr import Sdf, UsdGeom, Vt

        s, geom = self.seq, self.geom
        geom.CreateWidthsAttr(Vt.FloatArray.FromNumpy(np.full(s.points, self.width, np.float32)))
        geom.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
        geom.CreateIdsAttr(Vt.Int64Array.FromNumpy(np.arange(s.points, dtype=np.int64)))
        if s.labels is not None:
            pv = UsdGeom.PrimvarsAPI(geom).CreatePrimvar("label", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.vertex)
            pv.Set(Vt.IntArray.FromNumpy(np.asarray(s.labels, np.int32)))
        self.stage.GetRootLayer().Save()
        self.stage = self.geom = self.pa = self.na = self.ext = None
        os.replace(self.tmp, self.path)
        entry = {"file": "sequence.usd", "prim": f"/{self.name}", "axes": s.world["axes"],
                 "time_codes_per_second": float(s.fps), "start_time_code": 0, "end_time_code": s.frames - 1,
                 "width_m": self.width}
        if s.labels is not None:
            entry["labels"] = "primvars:label: int[], vertex interpolation, not time-sampled"
        return "sequence.usd", entry

    def abort(self) -> None:
        self.stage = self.geom = self.pa = self.na = self.ext = None
        self.tmp.unlink(missing_ok=True)
