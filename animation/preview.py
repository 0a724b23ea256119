"""Previews of a finished run: ``.mp4`` (imageio-ffmpeg's bundled ffmpeg, the ``animate`` extra) or ``.gif``
(Pillow), rendered from its frame files."""

from __future__ import annotations

import os
from pathlib import Path

from ..model.extras import install_hint
from .files import frames_done, read_frame, read_state
from .motion import AnimationError


def render_preview(out: str | Path, path: str | Path, size: tuple[int, int] = (360, 480), view: str = "front",
                   max_points: int = 20_000) -> Path:
    """Render the finished run in ``out`` to ``.mp4`` or ``.gif``. The camera follows the body (each frame
    centred on its points) at one zoom for the whole sequence, so a walk that travels metres stays in the
    picture at a constant scale. Frame files are read one at a time (a first pass finds the zoom); an mp4 is
    encoded as frames are rendered, a GIF holds its rendered images until Pillow writes it."""
    from ..model.viz.render import frame_bounds, render_points

    out, path = Path(out), Path(path)
    st = read_state(out)
    if st is None or len(frames_done(out, st.frames)) < st.frames:
        raise AnimationError(f"{out}: the run is not finished; nothing to preview")
    if path.suffix.lower() not in (".mp4", ".gif"):
        raise AnimationError(f"preview must be .mp4 or .gif, got {path.name}", field="preview", code="invalid_option")
    T = st.frames

    def frame(t: int):
        f = read_frame(out, t, ("points", "normals"))
        step = max(1, f["points"].shape[0] // max_points)
        return f["points"][::step], f["normals"][::step]

    half = max(frame_bounds(frame(t)[0], view=view)[1] for t in range(T))

    def images():
        for t in range(T):
            p, n = frame(t)
            yield render_points(p, "garment", n, view=view, size=size, bounds=(frame_bounds(p, view=view)[0], half))

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    if path.suffix.lower() == ".gif":
        from PIL import Image

        ims = [Image.fromarray(f) for f in images()]
        ims[0].save(tmp, save_all=True, append_images=ims[1:], duration=int(round(1000 / st.fps)), loop=0)
    else:
        try:
            import imageio.v2 as imageio
        except ImportError as exc:
            raise AnimationError(f".mp4 previews need the animate extra ({install_hint('animate')}): {exc}",
                                 field="preview", code="missing_extra") from None
        w = imageio.get_writer(str(tmp), fps=st.fps, codec="libx264", quality=7, macro_block_size=8,
                               ffmpeg_log_level="error")
        try:
            for f in images():
                w.append_data(f)
        finally:
            w.close()
    os.replace(tmp, path)
    return path
