"""``sequence.glb``: an animated glTF 2.0 point cloud whose size is linear in frames.

``points``/``normals (T,M,3)`` in glTF's axes (+Y up, metres). One node holds one ``POINTS`` mesh: frame 0
as its attributes and frame ``t`` as morph target ``t-1`` (``POSITION`` and ``NORMAL`` differences from
frame 0, named in ``mesh.extras.targetNames``). One animation steps through them: key ``t`` at ``t / fps``
seconds (``STEP``) sets weight 1 on target ``t-1`` and 0 on the others. The ``T x (T-1)`` weights are a
sparse accessor (zeros plus ``T-1`` ones), so nothing in the file grows faster than the frames. The frame
rate, frame count and axes are in ``scenes[0].extras`` (``closet_fps``, ``closet_frames``, ...), which
Blender's importer keeps as scene properties. ``labels (M,)`` (0 body, 1 garment) become the base
geometry's custom attribute ``_LABEL``: unsigned bytes, one per point, each in its own 4 bytes (glTF
aligns every vertex attribute element to 4 bytes), not morphed.

:class:`GlbWriter` appends each frame's buffer views to a scratch file as it arrives and keeps only frame 0
and each target's bounds (in a second scratch file); the JSON chunk, which precedes the buffer in a GLB, is
generated after the last frame, piece by piece, twice: once to size it, once to write it.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ...model.ops.axes import axes_description, convert_up
from ..files import AtomicFile, close_spool, copy_file, spool
from . import Sequence

ARRAY_BUFFER, FLOAT, UNSIGNED_BYTE, UNSIGNED_INT = 34962, 5126, 5121, 5125
#: elements of the generated key arrays (times, sparse indices and values) written at a time
CHUNK = 1 << 16
_SEP = (",", ":")


def _dumps(obj) -> str:
    return json.dumps(obj, separators=_SEP)


class GlbWriter:
    def __init__(self, out: Path, seq: Sequence, name: str = "clothed", extras: dict | None = None):
        self.seq, self.name = seq, name
        self.extras = extras if extras is not None else {"closet_up": "y", "closet_source_up": seq.up,
                                                         "closet_units": "metres"}
        self.file = AtomicFile(out / "sequence.glb")
        self.bin = spool(self.file.path, "bin")
        self.bounds = spool(self.file.path, "bounds")  # each target's POSITION min and max, 6 x <f4
        self.size = 0
        self.p0 = self.n0 = None
        self.base_bounds: list | None = None

    # ---- buffer ----------------------------------------------------------------------------------
    def _append(self, data: np.ndarray) -> None:
        pad = -self.size % 4
        self.bin.write(b"\x00" * pad)
        b = np.ascontiguousarray(data).tobytes()
        self.bin.write(b)
        self.size += pad + len(b)

    def add(self, t: int, points: np.ndarray, normals: np.ndarray) -> None:
        p = np.ascontiguousarray(convert_up(points, self.seq.up, "y"), "<f4")
        n = np.ascontiguousarray(convert_up(normals, self.seq.up, "y"), "<f4")
        if t == 0:
            self.p0, self.n0 = p, n
            self.base_bounds = [p.min(0).tolist(), p.max(0).tolist()]
            self._append(p)
            self._append(n)
            if self.seq.labels is not None:
                lab = np.zeros((len(p), 4), np.uint8)
                lab[:, 0] = np.asarray(self.seq.labels, np.uint8)
                self._append(lab)
            return
        d = p - self.p0
        self.bounds.write(np.concatenate([d.min(0), d.max(0)]).astype("<f4").tobytes())
        self._append(d)
        self._append(n - self.n0)

    def _keys(self) -> None:
        """The animation's key times, sparse weight indices and values (after the last target)."""
        T, fps = self.seq.frames, float(self.seq.fps)
        for a in range(0, T, CHUNK):
            self._append((np.arange(a, min(a + CHUNK, T), dtype=np.float64) / fps).astype("<f4"))
        for a in range(1, T, CHUNK):
            keys = np.arange(a, min(a + CHUNK, T), dtype=np.int64)
            self._append((keys * (T - 1) + keys - 1).astype("<u4"))  # key t: target t-1
        for a in range(1, T, CHUNK):
            self._append(np.ones(min(a + CHUNK, T) - a, "<f4"))

    # ---- JSON ------------------------------------------------------------------------------------
    def _layout(self) -> dict:
        """Byte offsets and lengths of the buffer views and the accessor numbering (every view's length
        is a multiple of 4, so no view is padded)."""
        T, M = self.seq.frames, self.seq.points
        lab = self.seq.labels is not None
        base = 24 * M + (4 * M if lab else 0)
        keys = base + (T - 1) * 24 * M
        return {"labels": lab, "first_target": 3 if lab else 2, "base_end": base, "keys": keys}

    def _accessors(self) -> Iterator[dict]:
        T, M, L = self.seq.frames, self.seq.points, self._layout()
        yield {"bufferView": 0, "componentType": FLOAT, "count": M, "type": "VEC3",
               "min": self.base_bounds[0], "max": self.base_bounds[1]}
        yield {"bufferView": 1, "componentType": FLOAT, "count": M, "type": "VEC3"}
        if L["labels"]:
            yield {"bufferView": 2, "componentType": UNSIGNED_BYTE, "count": M, "type": "SCALAR"}
        if T == 1:
            return
        i = L["first_target"]
        self.bounds.seek(0)
        for a in range(1, T, CHUNK):
            b = np.frombuffer(self.bounds.read(24 * (min(a + CHUNK, T) - a)), "<f4").reshape(-1, 6).tolist()
            for lo_hi in b:
                yield {"bufferView": i, "componentType": FLOAT, "count": M, "type": "VEC3", "min": lo_hi[:3],
                       "max": lo_hi[3:]}
                yield {"bufferView": i + 1, "componentType": FLOAT, "count": M, "type": "VEC3"}
                i += 2
        last = float(np.float32(np.float64(T - 1) / float(self.seq.fps)))
        yield {"bufferView": i, "componentType": FLOAT, "count": T, "type": "SCALAR", "min": [0.0], "max": [last]}
        yield {"componentType": FLOAT, "count": T * (T - 1), "type": "SCALAR",
               "sparse": {"count": T - 1, "indices": {"bufferView": i + 1, "componentType": UNSIGNED_INT},
                          "values": {"bufferView": i + 2}}}

    def _views(self) -> Iterator[dict]:
        T, M, L = self.seq.frames, self.seq.points, self._layout()
        yield {"buffer": 0, "byteOffset": 0, "byteLength": 12 * M, "target": ARRAY_BUFFER}
        yield {"buffer": 0, "byteOffset": 12 * M, "byteLength": 12 * M, "target": ARRAY_BUFFER}
        if L["labels"]:
            yield {"buffer": 0, "byteOffset": 24 * M, "byteLength": 4 * M, "target": ARRAY_BUFFER, "byteStride": 4}
        if T == 1:
            return
        for t in range(1, T):
            off = L["base_end"] + (t - 1) * 24 * M
            yield {"buffer": 0, "byteOffset": off, "byteLength": 12 * M, "target": ARRAY_BUFFER}
            yield {"buffer": 0, "byteOffset": off + 12 * M, "byteLength": 12 * M, "target": ARRAY_BUFFER}
        k = L["keys"]
        yield {"buffer": 0, "byteOffset": k, "byteLength": 4 * T}
        yield {"buffer": 0, "byteOffset": k + 4 * T, "byteLength": 4 * (T - 1)}
        yield {"buffer": 0, "byteOffset": k + 8 * T - 4, "byteLength": 4 * (T - 1)}

    def _json(self, buffer_length: int) -> Iterator[str]:
        """The JSON chunk's text in pieces: a skeleton whose frame-sized lists are markers, each replaced by
        its items as they are generated (the same text ``json.dumps`` gives for the whole document)."""
        T, L = self.seq.frames, self._layout()
        lists: dict[str, callable] = {}

        def marker(name: str, items) -> str:
            lists[f'"@closet:{name}@"'] = items
            return f"@closet:{name}@"

        attributes = {"POSITION": 0, "NORMAL": 1}
        if L["labels"]:
            attributes["_LABEL"] = 2
        prim: dict = {"attributes": attributes, "mode": 0}
        mesh: dict = {"name": self.name, "primitives": [prim]}
        gltf: dict = {"asset": {"version": "2.0", "generator": "closet"}, "scene": 0,
                      "scenes": [{"nodes": [0], "extras": {"closet_fps": float(self.seq.fps), "closet_frames": T,
                                                           **self.extras}}],
                      "nodes": [{"name": self.name, "mesh": 0}], "meshes": [mesh]}
        if T > 1:
            first = L["first_target"]
            prim["targets"] = marker("targets", lambda: ({"POSITION": first + 2 * k, "NORMAL": first + 2 * k + 1}
                                                         for k in range(T - 1)))
            mesh["weights"] = marker("weights", lambda: (0.0 for _ in range(T - 1)))
            mesh["extras"] = {"targetNames": marker("names", lambda: (f"frame{t:06d}" for t in range(1, T)))}
            n_acc = first + 2 * (T - 1) + 2
            gltf["animations"] = [{"name": self.name, "samplers": [{"input": n_acc - 2, "output": n_acc - 1,
                                                                    "interpolation": "STEP"}],
                                   "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}]}]
        gltf["accessors"] = marker("accessors", self._accessors)
        gltf["bufferViews"] = marker("views", self._views)
        gltf["buffers"] = [{"byteLength": buffer_length}]
        text = _dumps(gltf)
        while lists:
            at, key = min((text.index(k), k) for k in lists)
            yield text[:at]
            yield "["
            for i, item in enumerate(lists.pop(key)()):
                yield ("," if i else "") + _dumps(item)
            yield "]"
            text = text[at + len(key):]
        yield text

    def finish(self) -> tuple[str, dict]:
        if self.seq.frames > 1:
            self._keys()
        pad = -self.size % 4
        self.bin.write(b"\x00" * pad)
        blob = self.size + pad
        js = sum(len(piece) for piece in self._json(blob))
        js_pad = -js % 4
        fh = self.file.fh
        fh.write(struct.pack("<4sII", b"glTF", 2, 12 + 8 + js + js_pad + 8 + blob))
        fh.write(struct.pack("<I4s", js + js_pad, b"JSON"))
        for piece in self._json(blob):
            fh.write(piece.encode("ascii"))
        fh.write(b" " * js_pad)
        fh.write(struct.pack("<I4s", blob, b"BIN\x00"))
        self.bin.flush()
        copy_file(self.bin, fh, blob)
        close_spool(self.bin)
        close_spool(self.bounds)
        self.file.commit()
        entry = {"file": "sequence.glb", "axes": axes_description("y") + " (glTF's axes; a Z-up importer such as "
                 "Blender's turns them into the output world)", "fps": float(self.seq.fps),
                 "layout": "one node, one morph target per frame, stepped weights"}
        if self.seq.labels is not None:
            entry["labels"] = "_LABEL: unsigned byte per point (byte stride 4), base geometry"
        return "sequence.glb", entry

    def abort(self) -> None:
        close_spool(self.bin)
        close_spool(self.bounds)
        self.file.abort()


def encode_animated_glb(points: np.ndarray, normals: np.ndarray, fps: float, extras: dict | None = None,
                        name: str = "clothed", labels: np.ndarray | None = None) -> bytes:
    """The animated GLB of whole ``(T,M,3)`` arrays, already in glTF's axes (the bytes :class:`GlbWriter`
    writes frame by frame; for tests and small sequences)."""
    import tempfile

    p, n = np.asarray(points, np.float32), np.asarray(normals, np.float32)
    seq = Sequence(frames=len(p), points=p.shape[1], fps=float(fps), up="y", offset=(0.0, 0.0, 0.0), world={},
                   labels=None if labels is None else np.asarray(labels, np.uint8))
    with tempfile.TemporaryDirectory() as d:
        w = GlbWriter(Path(d), seq, name=name, extras=dict(extras or {}))
        for t in range(len(p)):
            w.add(t, p[t], n[t])
        w.finish()
        return (Path(d) / "sequence.glb").read_bytes()
