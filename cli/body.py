"""``closet body``: inspect, render and freeze body models."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from . import need_extra

app = typer.Typer(help="Body models: the embedded default (Anny) or your SMPL-X file.", no_args_is_help=True,
                  rich_markup_mode=None)

BODY_HELP = "Body model: 'anny' (default), 'anny-10pc', 'smplx' (CLOSET_SMPLX_MODEL), 'smplx:PATH' or a .npz path."


@app.command()
def info(body: str = typer.Option("anny", help=BODY_HELP)) -> None:
    """Print vertices, faces, joints, source and licence of a body model as JSON."""
    need_extra("train", "closet body info")
    from closet.model.body import load_body_model

    typer.echo(json.dumps(load_body_model(body).describe(), indent=2))


@app.command()
def render(
    pose: Path = typer.Option(None, help="SMPL-X pose parameters (.npz or .json); default: the built-in presets."),
    body: str = typer.Option("anny", help=BODY_HELP),
    out: Path = typer.Option(Path("body.png"), help="Output PNG."),
    view: str = typer.Option("front", help="front, side, back or an azimuth in degrees."),
    max_frames: int = typer.Option(6, help="At most this many frames of a batch, spread evenly."),
    size: int = typer.Option(512, help="Image height in pixels per frame."),
) -> None:
    """Render a posed body to PNG (frames side by side)."""
    need_extra("train", "closet body render")
    import numpy as np
    import torch

    from closet.model.body import load_body_model
    from closet.model.body.pose import PoseError, load_pose_file, parse_pose_batch, preset_poses
    from closet.model.viz.render import frame_bounds, render_mesh, save_png

    model = load_body_model(body)
    body_joints = 23 if getattr(model, "kind", "") == "smpl" else 21
    if pose is None:
        presets = preset_poses()
        titles = list(presets)
        batch = parse_pose_batch([p.as_dict() for p in presets.values()], body_joints=body_joints)
    else:
        try:
            batch = load_pose_file(str(pose), body_joints=body_joints)
        except (PoseError, OSError, ValueError) as exc:
            raise typer.BadParameter(str(exc), param_hint="--pose") from None
        titles = None
    B = batch.batch_size
    sel = np.unique(np.linspace(0, B - 1, min(B, max_frames)).round().astype(int))
    batch = type(batch)(**{k: v[sel] for k, v in batch.as_dict().items()})
    titles = [titles[i] for i in sel] if titles else [f"frame {i}" for i in sel]
    with torch.no_grad():
        verts = model.forward_pose(batch).vertices.numpy()
    v = float(view) if view.lstrip("-").replace(".", "").isdigit() else view
    bounds = frame_bounds(*verts, view=v)
    faces = model.faces.numpy()
    w = int(size * 0.75)
    images = [render_mesh(x, faces, view=v, size=(w, size), bounds=bounds) for x in verts]
    typer.echo(str(save_png(images, out, titles)))


@app.command()
def freeze(
    out: Path = typer.Option(..., help="Output .npz (frozen format)."),
    topology: str = typer.Option("anny", help="Anny topology: 'anny' (13,718 v) or 'notoes_collapse10pc' (1,229 v)."),
    phenotype: list[str] = typer.Option([], help="Phenotype slider, e.g. --phenotype gender=0.0 --phenotype weight=0.8."),
    name: str = typer.Option(None, help="Name stored in the file."),
) -> None:
    """Freeze an Anny phenotype (mixamo rig) into our own small file. Needs `pip install --no-deps anny==0.6.2 roma`."""
    need_extra("train", "closet body freeze")
    from closet.model.body.freeze import freeze_anny

    phen = {}
    for item in phenotype:
        if "=" not in item:
            raise typer.BadParameter(f"expected NAME=VALUE, got {item!r}", param_hint="--phenotype")
        k, v = item.split("=", 1)
        phen[k.strip()] = float(v)
    try:
        path = freeze_anny(out, topology=topology, phenotype=phen, name=name)
    except (ValueError, RuntimeError) as exc:
        raise typer.BadParameter(str(exc)) from None
    typer.echo(str(path))
