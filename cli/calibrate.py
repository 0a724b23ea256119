"""``closet calibrate``: measure each runtime's and precision's accuracy on a bundle and record it in its manifest."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def calibrate(
    bundle: list[Path] = typer.Argument(None, help="Bundle folders, or folders of bundle folders (default: the "
                                                   "committed default bundles)."),
    study: bool = typer.Option(False, "--study", help="Also record where bf16 error comes from (per graph, per "
                                                      "decoder layer group and hidden layer; emulated)."),
    frames_per_clip: int = typer.Option(3, help="Calibration frames per held-out DeepMimic test clip."),
    threads: int = typer.Option(0, help="Threads (0: all cores)."),
    write: bool = typer.Option(True, "--write/--dry-run", help="Write the records into each manifest (default) or "
                                                             "only print them."),
) -> None:
    """Measure the point and normal deviation of every runtime and precision this machine can run (OpenVINO fp32,
    bf16, int8) from onnxruntime fp32 over real test poses, and write them into each bundle's manifest.json
    (the `accuracy` section; the ONNX files do not change). `closet serve --precision` refuses a precision
    whose record exceeds the bound (1 mm max, 0.1 mm mean); `--precision auto` picks from them. Needs the
    openvino extra."""
    from closet.export.runtime_openvino import INSTALL_HINT, openvino_version

    if openvino_version() is None:  # before any work
        typer.echo(f"error: closet calibrate needs the openvino extra (OpenVINO), which is not installed: {INSTALL_HINT}",
                   err=True)
        raise typer.Exit(2)
    from closet.export.bundle import BundleError
    from closet.export.calibrate import calibrate as run
    from closet.service.settings import resolve_bundle_dirs

    try:
        dirs = resolve_bundle_dirs(list(bundle or []))
    except FileNotFoundError as exc:
        raise typer.BadParameter(str(exc), param_hint="BUNDLE") from None
    summary = {}
    for d in dirs:
        try:
            acc = run(d, study=study, write=write, threads=threads, frames_per_clip=frames_per_clip,
                      log=lambda m: typer.echo(m, err=True))
        except BundleError as exc:
            typer.echo(f"closet calibrate: {exc}", err=True)
            raise typer.Exit(2) from None
        summary[str(d)] = {k: {m: v for m, v in r.items() if m not in ("activation_ranges", "layers")}
                           for k, r in acc["records"].items()}
    typer.echo(json.dumps(summary, indent=1))


if __name__ == "__main__":  # pragma: no cover
    typer.run(calibrate)
