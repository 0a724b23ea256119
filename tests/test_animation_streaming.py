"""Sequence outputs assembled frame by frame (issue 29 item 4): the same bytes as the whole-array writers
gave, frame files without the body, and assembly memory that does not grow with the frame count.

The expected digests are of the bytes the pre-streaming code (``assemble`` on stacked ``(T,M,3)`` arrays)
wrote for the same synthetic frame files; the fixture needs no bundle."""

from __future__ import annotations

import hashlib
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from closet.animation import AnimateOptions, MotionInput, Placement, assemble, encode_animated_glb, sequence_stats
from closet.animation.files import atomic_write, frame_path, read_frame
from closet.model.ops.axes import convert_up
from closet.service.codecs import encode_npz

#: (frames, points, up, offset, labels, formats, fps) -> {file: (bytes, sha256)} written by the old code
CASES = {
    "z_floor_labels_all": (5, 6, "z", (0.0, 0.0, 0.25), True, ("npz", "pc2", "glb", "usd", "ply"), 30.0, {
        "ply/000000.ply": (340, "00ea12d031aac78802393b5280ff171c2b9858629d8289bdaffbd004af8647f5"),
        "ply/000001.ply": (340, "11221b6f4f5c6099cd908b0961e443900778d5370f2aee232c0e4c283ae3b485"),
        "ply/000002.ply": (340, "01aaa903aea3a30a4b70d419661e0187de1c74777c9ab1411a693d41fff6ae6c"),
        "ply/000003.ply": (340, "c1a67675ee13159454af76cd9b7f09cd0c0804690a3c744f643ceb0fa1d4199b"),
        "ply/000004.ply": (340, "cd365032a3f9cffb926535a5298eac481d419a393c8c1d54e06df6f6784b3d0e"),
        "sequence.glb": (4032, "6dd3388e1d7ac3fa6356b89f9dda3dbb6d3a38323bd614eaf8d7a3f174a96988"),
        "sequence.json": (2066, "0aaf5355f9e29d03e7252e289ff81a819aef147ceaad1e213e5eb0f4737f98bc"),
        "sequence.npz": (2342, "b840de2a8cd8645cc6cff21a7502dec654a5a944836a3ade127a84df4ed14b22"),
        "sequence.pc2": (392, "6ef76d34c657d7a01c717c399e3b0911ab7095b6f197e67a48e58151c4f2bc4b"),
        "sequence.usd": (2362, "96d8f2b77e7246cf5dfc57f7a509647ef0d71d157f6773955f6786635f8999d0"),
        "sequence_base.ply": (313, "48d57bf2c31cc0d9a63f892b2bdf61c8b841c323ab7ce4e4a25fe220eb41d60f")}),
    "one_frame_y": (1, 4, "y", (0.0, 0.0, 0.0), False, ("npz", "pc2", "glb", "ply"), 24.0, {
        "ply/000000.ply": (265, "64da3a97d420533bde4981caeb28d3b99bea415ce5292e4f207c2fbe89108497"),
        "sequence.glb": (892, "acd059175119b1b38b3bc0efced871c00e27b8004b46d1fed960fb87ae8cd6a5"),
        "sequence.json": (1316, "588e6bd0310a4b69c5e6d8407de3cd083a8f5c5c6a74be7a076ea4932f65f525"),
        "sequence.npz": (1472, "46a076585065a3e59bf7f672a9dbc4c5ef01bfa4092b7dc55d3821dfb383317f"),
        "sequence.pc2": (80, "eaa85254353b0e080d2d88be3eaad96c31b6bc66a45a3d96e8c43199a24c847e"),
        "sequence_base.ply": (265, "64da3a97d420533bde4981caeb28d3b99bea415ce5292e4f207c2fbe89108497")}),
}


def _frames(out: Path, T: int, M: int, body: bool, seed: int | None = None) -> None:
    """Seeded frame files; ``body``: with the ``body_vertices`` member frame files of earlier runs carry."""
    rng = np.random.default_rng(T * 100 + M if seed is None else seed)
    for t in range(T):
        p = (rng.normal(size=(M, 3)) * 0.3 + [0, 1, 0.1 * t]).astype(np.float32)
        n = rng.normal(size=(M, 3)).astype(np.float32)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        arrays = {"points": p, "normals": n}
        b = rng.normal(size=(7, 3)).astype(np.float32)  # drawn either way: the same points and normals follow
        if body:
            arrays["body_vertices"] = b
        atomic_write(frame_path(out, t), encode_npz(arrays))


def _assemble(out: Path, T: int, M: int, up: str, offset, labels: bool, formats, fps: float) -> dict:
    m = MotionInput("clip", fps, vertices=np.zeros((T, 7, 3), np.float32))
    lab = (np.arange(M) % 2).astype(np.uint8) if labels else None
    return assemble(out, m, AnimateOptions(num_points=M, formats=formats, up=up),
                    place=Placement(up, offset, any(offset)), labels=lab)


@pytest.mark.parametrize("body", [True, False], ids=["old_frames_with_body", "frames_without_body"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_streamed_outputs_are_byte_identical_to_the_whole_array_writers(tmp_path, case, body):
    T, M, up, offset, labels, formats, fps, expected = CASES[case]
    if "usd" in formats:
        pytest.importorskip("pxr")
    _frames(tmp_path, T, M, body)
    outs = _assemble(tmp_path, T, M, up, offset, labels, formats, fps)
    assert list(outs) == [f for f in ("npz", "pc2", "glb", "usd", "ply") if f in formats]
    got = {str(p.relative_to(tmp_path)): (p.stat().st_size, hashlib.sha256(p.read_bytes()).hexdigest())
           for p in sorted(tmp_path.rglob("*")) if p.is_file() and "frames" not in p.parts}
    assert got == expected  # no scratch or temporary file is left either


def test_encode_animated_glb_of_whole_arrays_is_the_streamed_file(tmp_path):
    T, M, up, offset, labels, formats, fps, expected = CASES["z_floor_labels_all"]
    _frames(tmp_path, T, M, True)
    place = Placement(up, offset, True)
    f = [read_frame(tmp_path, t) for t in range(T)]
    p = convert_up(np.stack([place.points(x["points"]) for x in f]), up, "y")
    n = convert_up(np.stack([place.directions(x["normals"]) for x in f]), up, "y")
    glb = encode_animated_glb(p, n, fps, {"closet_up": "y", "closet_source_up": up, "closet_units": "metres"},
                              labels=(np.arange(M) % 2).astype(np.uint8))
    assert (len(glb), hashlib.sha256(glb).hexdigest()) == expected["sequence.glb"]


def _peak(tmp_path: Path, T: int, M: int) -> int:
    out = tmp_path / f"T{T}"
    _frames(out, T, M, False, seed=1)
    m = MotionInput("clip", 30.0, vertices=np.zeros((T, 7, 3), np.float32))
    body = np.zeros((50, 3), np.float32)
    tracemalloc.start()
    try:
        assemble(out, m, AnimateOptions(num_points=M, formats=("npz", "pc2", "glb", "ply"), up="z"),
                 place=Placement("z", (0.0, 0.0, 0.1), True), labels=np.ones(M, np.uint8))
        sequence_stats(out, T, 30.0, lambda t: body + t)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_assembly_memory_does_not_grow_with_the_frame_count(tmp_path):
    """Every output and the statistics hold a bounded number of frames: twice the frames take about the
    same peak, below one (2N,M,3) float32 array (the whole-array assembly held several)."""
    M, N = 4000, 48
    p1, p2 = _peak(tmp_path, N, M), _peak(tmp_path, 2 * N, M)
    one_array = 2 * N * M * 3 * 4
    assert p2 <= 1.1 * p1 + 64 * 1024, (p1, p2)
    assert p2 < one_array, (p2, one_array)
