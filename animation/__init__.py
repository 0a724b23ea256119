"""Animation: clothing a moving person, a motion sequence in and a clothed sequence out.

* :mod:`~closet.animation.motion`: motion inputs (AMASS-style SMPL-X ``.npz``, posed-vertex sequences,
  DeepMimic clips) resampled to the requested frame rate, and :class:`AnimationError` (a code and a field);
* :mod:`~closet.animation.run`: the engine: one frame at a time (:func:`clothe_frame`), resumable,
  deterministic runs over local or Ray workers (:func:`animate`);
* :mod:`~closet.animation.files`: the run's folder (atomic writes, frame files, ``state.json``);
* :mod:`~closet.animation.placement`: the output world (up axis, floor);
* :mod:`~closet.animation.assemble`: the sequence outputs and temporal statistics of a finished run, frame
  by frame;
* :mod:`~closet.animation.formats`: one module per output format (``npz``, ``pc2``, ``glb``, ``usd``,
  ``ply``), each written as frames arrive;
* :mod:`~closet.animation.preview`: ``.mp4``/``.gif`` previews.

The names below are the package's interface; docs/animation.md describes the outputs.
"""

from __future__ import annotations

from .assemble import assemble, sequence_stats
from .files import MANIFEST_FILE, STATE_FILE, RunState, atomic_write, frames_done, read_state
from .formats import FORMATS, OUTPUT_FILES
from .formats.glb import encode_animated_glb
from .formats.pc2 import decode_pc2, encode_pc2
from .motion import MAX_FPS, MIN_FPS, RATE_KEYS, AnimationError, MotionInput, check_rate, load_motion, motion_digest
from .options import AnimateOptions
from .placement import Placement, body_vertices, placement
from .preview import render_preview
from .run import animate, clothe_frame, compute_frames, run_fingerprint, run_labels

__all__ = [
    "FORMATS", "MANIFEST_FILE", "MAX_FPS", "MIN_FPS", "OUTPUT_FILES", "RATE_KEYS", "STATE_FILE", "AnimateOptions",
    "AnimationError", "MotionInput", "Placement", "RunState", "animate", "assemble", "atomic_write", "body_vertices",
    "check_rate", "clothe_frame", "compute_frames", "decode_pc2", "encode_animated_glb", "encode_pc2", "frames_done",
    "load_motion", "motion_digest", "placement", "read_state", "render_preview", "run_fingerprint", "run_labels",
    "sequence_stats",
]
