"""``closet animate``: clothe a motion sequence with an outfit bundle (resumable, deterministic)."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def animate(
    motion: str = typer.Argument(..., help="AMASS-style SMPL-X .npz (poses/trans or named fields), a posed-vertex "
                                           "sequence (T,V,3) as .npy or .npz ('vertices'), or a DeepMimic clip name "
                                           "(walk, run, walker/turn_left0, ...)."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder; the same command resumes an interrupted run."),
    outfit: str = typer.Option(None, help="Outfit name among the committed default bundles (default: the first)."),
    bundle: Path = typer.Option(None, help="A bundle folder (instead of --outfit)."),
    fps: float = typer.Option(30.0, help="Frame rate of the output (the motion is resampled); 0 keeps the file's."),
    num_points: int = typer.Option(10_000, help="Points per frame (at most the bundle's maximum)."),
    format: list[str] = typer.Option(["npz"], "--format", "-f", help="Sequence outputs, repeatable: npz (T,M,3), pc2 "
                                                                    "(point cache + its base PLY), glb (animated glTF), "
                                                                    "usd (time-sampled UsdGeomPoints; the usd extra), "
                                                                    "ply (per frame)."),
    up: str = typer.Option(None, "--up", help="Up axis of the outputs, y or z (default: the input's own: z for AMASS "
                                              "files, y for --y-up files, vertex sequences and DeepMimic clips)."),
    floor: bool = typer.Option(False, "--floor", help="Move the outputs along the up axis so that the first frame's "
                                                      "lowest body vertex is on the ground plane (height 0)."),
    labels: bool = typer.Option(False, "--labels", help="Per-point labels, 0 body and 1 garment, in the npz, glb, "
                                                        "usd and ply outputs (docs/animation.md, Labels)."),
    mesh: bool = typer.Option(False, "--mesh", help="Also a Poisson mesh per frame (needs open3d)."),
    workers: int = typer.Option(1, help="Worker processes (each loads the bundle once)."),
    executor: str = typer.Option("local", help="local (processes on this machine) or ray."),
    address: str = typer.Option(None, help="Ray cluster address for --executor ray (default: a local Ray)."),
    preview: Path = typer.Option(None, help="Render the clothed sequence to this .mp4 or .gif."),
    preview_view: str = typer.Option("front", help="Camera of the preview: front, side, back, left or right "
                                                   "(it follows the body)."),
    y_up: bool = typer.Option(False, "--y-up", help="AMASS-style pose files are already Y-up (default: Z-up, as AMASS)."),
    max_frames: int = typer.Option(100_000, help="Refuse motions with more frames than this (after resampling)."),
    max_fit_residual_m: float = typer.Option(3e-3, help="Vertex sequences: refuse a frame whose joint-transform fit "
                                                        "leaves more than this RMS residual (metres)."),
    max_extent_m: float = typer.Option(10.0, help="Refuse a frame whose body spans more than this from its centre "
                                                  "(metres; catches unit errors)."),
    threads: int = typer.Option(0, help="onnxruntime threads per worker (0: all cores for one worker, shared "
                                        "evenly between several)."),
    runtime: str = typer.Option("onnxruntime", help="onnxruntime or openvino (the openvino extra)."),
    precision: str = typer.Option("fp32", help="fp32, bf16, int8 or auto: as closet serve --precision (refused unless "
                                               "the bundle's accuracy record is within 1 mm max / 0.1 mm mean)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar with frames/s and ETA."),
) -> None:
    """Clothe every frame of a motion and write the sequence: one file per frame while it runs (killed runs
    continue where they stopped), then the sequence outputs; a JSON summary is printed at the end."""
    import os

    from closet.animation import FORMATS, AnimateOptions, AnimationError, load_motion, render_preview
    from closet.animation import animate as run
    from closet.export.runtime_openvino import INSTALL_HINT, PRECISION_CHOICES, RUNTIMES, openvino_version

    if runtime.lower() not in RUNTIMES:
        raise typer.BadParameter(f"runtime must be one of {', '.join(RUNTIMES)}, got {runtime!r}", param_hint="--runtime")
    if precision.lower() not in PRECISION_CHOICES:
        raise typer.BadParameter(f"precision must be one of {', '.join(PRECISION_CHOICES)}, got {precision!r}",
                                 param_hint="--precision")
    if runtime.lower() == "openvino" and openvino_version() is None:  # before any work
        typer.echo(f"closet animate: --runtime openvino needs the openvino extra, which is not installed: {INSTALL_HINT}",
                   err=True)
        raise typer.Exit(2)
    # worker processes load the bundle again: they read the runtime and precision from the environment
    os.environ["CLOSET_RUNTIME"], os.environ["CLOSET_PRECISION"] = runtime.lower(), precision.lower()
    from closet.export.bundle import BundleError, load_bundle
    from closet.service.settings import resolve_bundle_dirs

    for f in format:
        if f not in FORMATS:
            raise typer.BadParameter(f"unknown format {f!r}; choose from {', '.join(FORMATS)}", param_hint="--format")
    if preview_view not in ("front", "side", "back", "left", "right"):
        raise typer.BadParameter(f"unknown view {preview_view!r}", param_hint="--preview-view")
    if up is not None and up.lower() not in ("y", "z"):
        raise typer.BadParameter(f"up must be y or z, got {up!r}", param_hint="--up")
    if executor not in ("local", "ray"):
        raise typer.BadParameter(f"executor must be local or ray, got {executor!r}", param_hint="--executor")
    try:
        if bundle is not None:
            b = load_bundle(bundle, threads=threads)
        else:
            bundles = [load_bundle(p, threads=threads) for p in resolve_bundle_dirs([])]
            names = [x.name for x in bundles]
            if outfit is not None and outfit not in names:
                raise typer.BadParameter(f"no default outfit {outfit!r}; have {names}", param_hint="--outfit")
            b = bundles[names.index(outfit)] if outfit else bundles[0]
    except (BundleError, FileNotFoundError) as exc:
        raise typer.BadParameter(str(exc), param_hint="--bundle") from None

    def fail(message: str):  # one line on stderr, exit status 2
        typer.echo(f"closet animate: {' '.join(str(message).split())}", err=True)
        return typer.Exit(2)

    try:
        m = load_motion(motion, b, fps=fps or None, z_up=not y_up, max_frames=max_frames,
                        max_abs_coordinate=max_extent_m)
    except (AnimationError, FileNotFoundError) as exc:
        raise fail(exc) from None
    except MemoryError:
        raise fail(f"{motion}: the motion does not fit in memory") from None
    opts = AnimateOptions(num_points=num_points, formats=tuple(dict.fromkeys(format)), mesh=mesh, workers=workers,
                          executor=executor, address=address, max_abs_coordinate=max_extent_m,
                          max_fit_residual_m=max_fit_residual_m, threads=threads,
                          up=up.lower() if up else None, floor=floor, labels=labels)
    bar = None
    if progress:  # tqdm only when a bar is shown (the serving image runs jobs without it)
        from tqdm.auto import tqdm

        bar = tqdm(total=m.num_frames, desc=f"animate {m.name} ({b.name})", unit="frame", dynamic_ncols=True)

    def on_progress(done: int, total: int) -> None:
        if bar is not None:
            bar.n = done
            bar.refresh()

    try:
        st = run(b, m, out, opts, progress=on_progress)
    except AnimationError as exc:
        if bar is not None:
            bar.close()
        raise fail(exc) from None
    except OSError as exc:  # an unwritable or full --out
        if bar is not None:
            bar.close()
        raise fail(f"cannot write {exc.filename or out}: {exc.strerror or exc}") from None
    if bar is not None:
        bar.close()
    summary = {"out": str(out), "frames": st.frames, "fps": st.fps, "outfit": b.name, "runtime": b.runtime,
               "precision": b.precision, "precision_reason": b.precision_reason, "outputs": st.outputs,
               "placement": st.placement, "stats": st.stats}
    if preview is not None:
        try:
            summary["preview"] = str(render_preview(out, preview, view=preview_view))
        except AnimationError as exc:
            raise fail(exc) from None
    typer.echo(json.dumps(summary, indent=1))


if __name__ == "__main__":  # pragma: no cover - `python -m closet.cli.animate`
    typer.run(animate)
