"""Import a finished ``closet animate`` run into Blender (``bpy``, Blender as a Python module) the way
docs/animation.md tells an animator to, and check what Blender shows against ``sequence.npz``.

    python -m venv /opt/bpy && /opt/bpy/bin/pip install bpy==4.5.18 numpy     # Python 3.11
    /opt/bpy/bin/python bench/blender_check.py runs/walk10 --rates 24 25 30 60 --json blender.json

It needs only numpy and bpy (not closet), so it runs in Blender's own Python too. For each scene frame
rate it opens an empty scene at that rate and imports

* ``sequence.glb`` (glTF importer, default options), once into the scene as it is and once after setting
  the scene's rate to the file's (``scenes[0].extras.closet_fps``, the documented setting);
* ``sequence_base.ply`` (PLY importer with the run's axes) with a Mesh Cache modifier reading
  ``sequence.pc2`` (time mode Frame, frame start 0, scale 1, no interpolation, default axes);
* ``sequence.usd`` (USD importer, default options).

At every scene frame of the imported range it reads the evaluated positions in world space, names the
sequence frame they are (the nearest ``sequence.npz`` frame, and the largest difference from it), and
reports per output and rate: frames shown once, shown more than once, never shown, the largest position
error, whether the body is upright (Blender's +Z is the tallest extent) and the first frame's lowest point
above Blender's ground plane (z = 0). Exits 1 when a documented import does not show every frame once
with positions within ``--tol`` metres.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np


def blender_axes(points: np.ndarray, up: str) -> np.ndarray:
    """Output-world coordinates in Blender's world (+Z up): Z-up outputs are Blender's axes already; Y-up
    ones are turned (x, y, z) -> (x, -z, y), as Blender's importers do (closet.model.ops.axes, y -> z)."""
    if up == "z":
        return points
    out = np.empty_like(points)
    out[..., 0], out[..., 1], out[..., 2] = points[..., 0], -points[..., 2], points[..., 1]
    return out


def _fresh_scene(fps: float):
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    sc.render.fps, sc.render.fps_base = int(round(fps)), 1.0
    return sc


def _positions(obj) -> np.ndarray:
    import bpy

    dg = bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(dg)
    data = ev.data
    attr = data.attributes["position"]
    co = np.empty(len(attr.data) * 3, np.float32)
    attr.data.foreach_get("vector", co)
    co = co.reshape(-1, 3).astype(np.float64)
    M = np.array(ev.matrix_world)
    return co @ M[:3, :3].T + M[:3, 3]


def _frames_shown(obj, ref: np.ndarray, first: int, last: int) -> dict:
    """Step the scene through frames ``first..last``; name the sequence frame each shows."""
    import bpy

    sc = bpy.context.scene
    probe = np.linspace(0, ref.shape[1] - 1, min(64, ref.shape[1])).astype(int)
    shown, errs = [], []
    for f in range(first, last + 1):
        sc.frame_set(f)
        p = _positions(obj)
        if p.shape[0] != ref.shape[1]:
            return {"error": f"frame {f}: {p.shape[0]} points, the run has {ref.shape[1]}"}
        d = np.abs(ref[:, probe] - p[probe][None]).max(axis=(1, 2))
        t = int(d.argmin())
        shown.append(t)
        errs.append(float(np.abs(ref[t] - p).max()))
    counts = np.bincount(shown, minlength=len(ref))
    sc.frame_set(first)
    p0 = _positions(obj)
    ext = p0.max(0) - p0.min(0)
    return {"scene_frames": [first, last], "shown_once": int((counts == 1).sum()), "shown_twice_or_more": int((counts > 1).sum()),
            "never_shown": int((counts == 0).sum()), "frames": len(ref), "max_position_error_m": max(errs),
            "in_order": bool(np.all(np.diff(shown) >= 0)), "upright": bool(ext[2] > max(ext[0], ext[1])),
            "height_m": round(float(ext[2]), 4), "lowest_z_first_frame_m": round(float(p0[:, 2].min()), 4),
            "every_frame_once": bool((counts == 1).all())}


def check_glb(run: Path, ref: np.ndarray, rate: float, file_rate: bool) -> dict:
    import bpy

    sc = _fresh_scene(rate)
    if file_rate:  # the documented setting: the scene's rate is the file's before importing
        blob = (run / "sequence.glb").read_bytes()
        jlen = int.from_bytes(blob[12:16], "little")
        fps = json.loads(blob[20 : 20 + jlen])["scenes"][0]["extras"]["closet_fps"]
        sc.render.fps, sc.render.fps_base = int(round(fps)), round(fps) / fps if fps else 1.0
    bpy.ops.import_scene.gltf(filepath=str(run / "sequence.glb"))
    objs = [o for o in bpy.context.scene.objects if o.type == "MESH"]
    if len(objs) != 1:
        return {"error": f"{len(objs)} mesh objects imported"}
    obj = objs[0]
    act = obj.data.shape_keys.animation_data.action if obj.data.shape_keys and obj.data.shape_keys.animation_data else None
    first, last = (0, 0) if act is None else (int(math.floor(act.frame_range[0])), int(math.ceil(act.frame_range[1])))
    sc.frame_start, sc.frame_end = first, last
    r = _frames_shown(obj, ref, first, last)
    r.update({"objects": 1, "scene_fps": sc.render.fps / sc.render.fps_base,
              "scene_props": {k: sc[k] for k in sc.keys() if str(k).startswith("closet")}})
    return r


def check_pc2(run: Path, ref: np.ndarray, rate: float, up: str) -> dict:
    import bpy

    sc = _fresh_scene(rate)
    # the PLY importer turns a Y-up file by the object's rotation (not its vertices), so the cache, read in
    # object space, keeps its default axes (+Y forward, +Z up: no conversion) for either up axis
    axes = {"z": ("Y", "Z", "POS_Y", "POS_Z"), "y": ("NEGATIVE_Z", "Y", "POS_Y", "POS_Z")}[up]
    bpy.ops.wm.ply_import(filepath=str(run / "sequence_base.ply"), forward_axis=axes[0], up_axis=axes[1])
    obj = bpy.context.scene.objects[0]
    mod = obj.modifiers.new("closet", "MESH_CACHE")
    mod.cache_format, mod.filepath = "PC2", str(run / "sequence.pc2")
    mod.time_mode, mod.play_mode, mod.frame_start, mod.frame_scale = "FRAME", "SCENE", 0.0, 1.0
    mod.interpolation, mod.forward_axis, mod.up_axis = "NONE", axes[2], axes[3]
    sc.frame_start, sc.frame_end = 0, len(ref) - 1
    r = _frames_shown(obj, ref, 0, len(ref) - 1)
    r["scene_fps"] = sc.render.fps
    return r


def check_usd(run: Path, ref: np.ndarray, rate: float) -> dict:
    import bpy

    sc = _fresh_scene(rate)
    bpy.ops.wm.usd_import(filepath=str(run / "sequence.usd"))
    objs = [o for o in bpy.context.scene.objects if o.type in ("MESH", "POINTCLOUD")]
    if len(objs) != 1:
        return {"error": f"{len(objs)} point objects imported ({[o.type for o in bpy.context.scene.objects]})"}
    r = _frames_shown(objs[0], ref, sc.frame_start, sc.frame_end)
    r.update({"object_type": objs[0].type, "scene_fps": sc.render.fps / sc.render.fps_base})
    return r


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="a finished closet animate folder (sequence.npz and the outputs to check)")
    ap.add_argument("--rates", type=float, nargs="+", default=[24, 25, 30, 60], help="scene frame rates")
    ap.add_argument("--tol", type=float, default=1e-5, help="position tolerance (metres)")
    ap.add_argument("--json", type=Path, help="also write the report here")
    a = ap.parse_args(argv)
    import bpy

    meta = json.loads((a.run / "sequence.json").read_text())
    with np.load(a.run / "sequence.npz") as z:
        ref = blender_axes(z["points"].astype(np.float64), str(z["up"]))
    report = {"blender": bpy.app.version_string, "run": str(a.run), "frames": len(ref), "fps": meta["fps"],
              "up": meta["up"], "floor": meta["floor"], "checks": []}
    ok = True
    for rate in a.rates:
        todo = []
        if (a.run / "sequence.glb").is_file():
            todo += [("glb", "scene rate as is", lambda r=rate: check_glb(a.run, ref, r, False)),
                     ("glb", "scene rate set to the file's", lambda r=rate: check_glb(a.run, ref, r, True))]
        if (a.run / "sequence.pc2").is_file():
            todo.append(("pc2", "documented", lambda r=rate: check_pc2(a.run, ref, r, meta["up"])))
        if (a.run / "sequence.usd").is_file():
            todo.append(("usd", "documented", lambda r=rate: check_usd(a.run, ref, r)))
        for fmt, how, fn in todo:
            try:
                res = fn()
            except Exception as exc:  # report, do not stop the other checks
                res = {"error": f"{type(exc).__name__}: {exc}"}
            res.update({"format": fmt, "import": how, "rate": rate})
            documented = how != "scene rate as is"
            if documented and not (res.get("every_frame_once") and res.get("max_position_error_m", 1) <= a.tol
                                   and res.get("upright")):
                ok = False
            report["checks"].append(res)
            print(json.dumps({k: v for k, v in res.items() if k != "scene_props"}), flush=True)
    report["ok"] = ok
    if a.json:
        a.json.write_text(json.dumps(report, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
