"""``closet data``: generate synthetic packed datasets and look at packed folders."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from . import need_extra

app = typer.Typer(help="Synthetic clothed-body data in the POP/ReSynth packed format: generate, inspect, render.",
                  no_args_is_help=True, rich_markup_mode=None)

BODY_HELP = "Body model: 'anny' (default, 13,718 vertices) or 'anny-10pc' (1,229, for quick runs)."


@app.command()
def synth(
    outfit: str = typer.Option("skirt", help="Garment: skirt, tshirt or trousers; or 'all' for the three."),
    out: Path = typer.Option(Path("data/synth"), help="Dataset root: frames go to OUT/OUTFIT/{train,test}/."),
    body: str = typer.Option("anny", help=BODY_HELP),
    clips: str = typer.Option("all", help="'all' (every DeepMimic clip) or comma-separated names (walk,run,...) or AMASS .npz paths."),
    test_clips: str = typer.Option(None, help="Comma-separated held-out motions (default: motions.DEFAULT_TEST_CLIPS)."),
    fps: float = typer.Option(30.0, help="Resample the motions to this frame rate."),
    max_frames_per_clip: int = typer.Option(None, help="Keep at most this many frames of each clip."),
    points: int = typer.Option(40000, help="Points per scan."),
    garment_verts: int = typer.Option(6000, help="Target garment vertex count."),
    seed: int = typer.Option(0, help="Seed of the scan sampling."),
    workers: int = typer.Option(1, help="Worker processes (clips are spread over them; each uses one thread)."),
    compress: bool = typer.Option(False, help="np.savez_compressed instead of np.savez."),
    friction: float = typer.Option(None, min=0.0, help="Coulomb-like friction of cloth on skin (default: "
                                                         "ClothConfig's, 0.5; 0 gives the data of the committed "
                                                         "default bundles)."),
    friction_release: float = typer.Option(None, min=0.0, help="Edge stretch (x rest length) beyond which a "
                                                                 "vertex slides despite friction (default: the "
                                                                 "garment's, FRICTION_RELEASE: 1.5 for the T-shirt "
                                                                 "and trousers, 0 = never for the skirt)."),
    progress: bool = typer.Option(True, help="Show a progress bar."),
) -> None:
    """Generate (or resume) a synthetic dataset: motion clips -> quasi-static cloth -> scans -> packed .npz."""
    need_extra("train", "closet data synth")
    need_extra("synth", "closet data synth")
    from closet.model.data.garments import GARMENT_NAMES
    from closet.model.data.synth import SynthConfig, garment_cloth, run_synth

    outfits = list(GARMENT_NAMES) if outfit == "all" else [o.strip() for o in outfit.split(",")]
    for o in outfits:
        if o not in GARMENT_NAMES:
            raise typer.BadParameter(f"unknown outfit {o!r}; known: {', '.join(GARMENT_NAMES)}", param_hint="--outfit")
    if friction_release is not None and 0 < friction_release <= 1:
        raise typer.BadParameter(f"a release at {friction_release}x the rest length frees every vertex; give "
                                 "a stretch above 1, or 0 to never release", param_hint="--friction-release")
    given = {"friction": friction, "friction_release": friction_release}
    given = {k: v for k, v in given.items() if v is not None}
    for o in outfits:
        cfg = SynthConfig(outfit=o, out=str(out), body=body, clips=clips, test_clips=test_clips, fps=fps,
                          max_frames_per_clip=max_frames_per_clip, points=points, garment_verts=garment_verts, seed=seed,
                          workers=workers, compress=compress,
                          cloth=garment_cloth(o, **given))
        meta = run_synth(cfg, progress=progress)
        pd = meta["pose_dependence"]
        typer.echo(json.dumps({
            "outfit": o,
            "frames": meta["frames"],
            "written": meta["last_run"]["written"],
            "already_present": meta["last_run"]["already_present"],
            "seconds": round(meta["last_run"]["seconds"], 1),
            "dist_to_skinned_mean_m": round(pd.get("dist_mean", 0.0), 4),
            "dist_to_skinned_p95_m": round(pd.get("dist_p95", 0.0), 4),
            "stretch_mean": round(pd.get("stretch_mean", 0.0), 4),
            "inside_fraction": round(pd.get("inside", 0.0), 5),
            "meta": str(out / o / "meta.json"),
        }))


@app.command()
def info(root: Path = typer.Option(..., help="Dataset root (holding OUTFIT/{train,test}/ folders).")) -> None:
    """Frame counts per outfit and split, as JSON."""
    from closet.model.data.packed import dataset_info

    typer.echo(json.dumps(dataset_info(root), indent=2))


@app.command()
def check(
    root: Path = typer.Option(..., help="Dataset root (holding OUTFIT/{train,test}/ folders and OUTFIT/garment.npz)."),
    outfit: str = typer.Option("all", help="Outfit folder, comma-separated names, or 'all'."),
    body: str = typer.Option("anny", help=BODY_HELP),
    stride: int = typer.Option(1, min=1, help="Check every k-th frame of each split."),
    progress: bool = typer.Option(True, help="Show a progress bar."),
) -> None:
    """Ground-truth sanity: frames where a limb bone passes through the garment (a cloth-solve failure).

    Prints one row per clip (frames with a crossing; frames from the clip's first crossing on, whose cloth
    stays on the wrong side of the limb) and writes OUTFIT/stats/limbs_through_garment.json with the frames
    and bones."""
    need_extra("train", "closet data check")
    from closet.model.body import load_body_model
    from closet.model.data.check import check_outfit
    from closet.model.data.packed import list_outfits

    have = list_outfits(root)
    outfits = have if outfit == "all" else [o.strip() for o in outfit.split(",")]
    for o in outfits:
        if o not in have:
            raise typer.BadParameter(f"no outfit {o!r} under {root}; found: {', '.join(have) or 'none'}",
                                     param_hint="--outfit")
    bm = load_body_model(body)
    for o in outfits:
        try:
            res = check_outfit(root, o, bm, stride=stride, progress=progress)
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="--root") from exc
        out = root / o / "stats" / "limbs_through_garment.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=1))
        typer.echo(f"{o}: {res['pierced']} of {res['checked']} frames with a limb through the garment, "
                   f"{res['after_first']} from a clip's first one on ({out})")
        typer.echo(f"  {'clip':32s} {'pierced':>7s} {'from 1st':>8s} / frames")
        for clip, c in res["clips"].items():
            typer.echo(f"  {clip:32s} {c['pierced']:7d} {c['after_first']:8d} / {c['frames']:4d}")


def _label_colors(labels):
    import numpy as np

    from closet.model.viz.render import PALETTE

    cols = np.empty((len(labels), 3))
    cols[:] = PALETTE["skin"]
    garment_cols = [PALETTE["garment"], (0.75, 0.55, 0.25), (0.45, 0.65, 0.35)]
    for k in range(1, int(labels.max(initial=0)) + 1):
        cols[labels == k] = garment_cols[(k - 1) % len(garment_cols)]
    return cols


def _empty_split_message(root: Path, outfit: str, split: str) -> str:
    """Why ``render`` found nothing: a missing dataset or outfit is a ``--root``/``--outfit`` problem; an
    existing outfit whose split is empty is a ``--split`` one (e.g. a dataset synthesised from training
    clips only), and the message says which clips are test clips and which splits do have frames."""
    from closet.model.data.motions import DEFAULT_TEST_CLIPS
    from closet.model.data.packed import scan_names

    if not (root / outfit).is_dir():
        return f"no outfit folder {root / outfit} (check --root and --outfit)"
    have = {s: len(scan_names(root, outfit, s)) for s in ("train", "test", "val") if (root / outfit / s).is_dir()}
    found = ", ".join(f"{s}: {n} frames" for s, n in have.items() if n) or "no split has frames"
    msg = f"the {split!r} split of outfit {outfit!r} under {root} has no frames ({found})."
    if split == "test":
        msg += (f" Test frames come from the held-out clips {', '.join(DEFAULT_TEST_CLIPS)} (or `closet data synth "
                "--test-clips`); synthesise them, or pick another --split.")
    return msg


@app.command()
def render(
    root: Path = typer.Option(..., help="Dataset root."),
    outfit: str = typer.Option(..., help="Outfit folder."),
    split: str = typer.Option("test", help="train, test or val."),
    frames: int = typer.Option(4, help="Frames to show, spread evenly over the split."),
    view: str = typer.Option("front", help="front, side, back or an azimuth in degrees."),
    size: int = typer.Option(384, help="Image height per panel (pixels)."),
    out: Path = typer.Option(Path("preview.png"), help="Output PNG."),
) -> None:
    """A PNG of a few frames side by side: body + garment (meshes) and the scan (points by label)."""
    need_extra("train", "closet data render")
    import numpy as np

    from closet.model.data.garments import Garment
    from closet.model.data.packed import read_frame, scan_names
    from closet.model.viz.render import frame_bounds, mesh_samples, render_points, render_scene, save_png

    names = scan_names(root, outfit, split)
    if not names:
        raise typer.BadParameter(_empty_split_message(root, outfit, split), param_hint="--split")
    sel = np.unique(np.linspace(0, len(names) - 1, min(frames, len(names))).round().astype(int))
    gpath = root / outfit / "garment.npz"
    garment = Garment.load(gpath) if gpath.is_file() else None
    body_faces: dict = {}
    v = float(view) if view.lstrip("-").replace(".", "").isdigit() else view
    W, H = int(size * 0.75), int(size)
    images, titles = [], []
    for i in sel:
        fr = read_frame(root / outfit / split / f"{names[i]}.npz")
        bv = fr["body_verts"]
        spec = fr.get("body_model")
        faces = None
        if spec:
            if spec not in body_faces:
                try:
                    from closet.model.body import load_body_model

                    bm = load_body_model(spec)
                    body_faces[spec] = bm.faces.numpy() if bm.num_vertices == len(bv) else None
                except (FileNotFoundError, ValueError, KeyError):
                    body_faces[spec] = None
            faces = body_faces[spec]
        parts = []
        if faces is not None:
            p, n = mesh_samples(bv, faces, 120_000)
            parts.append((p, n, "skin"))
        else:
            parts.append((bv, None, "skin"))
        if garment is not None and "garment_verts" in fr and len(fr["garment_verts"]) == garment.num_vertices:
            p, n = mesh_samples(fr["garment_verts"], garment.faces, 80_000)
            parts.append((p, n, "garment"))
        if any(n is None for _, n, _ in parts):
            parts = [(p, None, c) for p, _, c in parts]
        bounds = frame_bounds(bv, fr["scan_pc"], view=v)
        images.append(render_scene(parts, view=v, size=(W, H), bounds=bounds))
        labels = fr.get("scan_labels", np.ones(len(fr["scan_pc"]), np.int16))
        images.append(render_points(fr["scan_pc"], _label_colors(np.asarray(labels)), fr["scan_n"], view=v, size=(W, H), bounds=bounds))
        titles += [f"{names[i]} mesh", f"{names[i]} scan ({len(fr['scan_pc'])} pts)"]
    path = save_png(images, out, titles=titles)
    typer.echo(str(path))


@app.command()
def motion(
    clip: str = typer.Argument(..., help="A DeepMimic clip name (walk, run, walker/0walk_forward, ...)."),
    out: Path = typer.Option(..., "--out", "-o", help="The AMASS-style .npz to write."),
    seconds: float = typer.Option(None, help="Loop the clip for this long, the root travelling on (looping clips)."),
    fps: float = typer.Option(30.0, help="Frame rate."),
    y_up: bool = typer.Option(False, "--y-up", help="Write in the body's Y-up world (default: AMASS's Z-up)."),
) -> None:
    """Write a motion as an AMASS-style SMPL-X .npz (poses (T,165), trans, mocap_framerate), e.g. a 10 s walk
    with root travel for `closet animate`: in AMASS's Z-up world with real root heights (the first frame's
    lowest body vertex on the floor, z = 0)."""
    need_extra("train", "closet data motion")
    need_extra("synth", "closet data motion")
    import numpy as np

    from closet.model.body.sequence import loop_motion, save_amass
    from closet.model.data.motions import DEEPMIMIC_CLIPS, SUPINE_CLIPS, load_deepmimic

    known = (*DEEPMIMIC_CLIPS, *SUPINE_CLIPS)
    if clip not in known:
        raise typer.BadParameter(f"unknown clip {clip!r}; known: {', '.join(known)}", param_hint="CLIP")
    m = load_deepmimic(clip, fps=fps)
    if seconds is not None:
        if not m.loop:
            raise typer.BadParameter(f"{clip} is not a looping clip; omit --seconds", param_hint="--seconds")
        m = loop_motion(m, seconds)
    from closet.model.body import load_body_model

    body = load_body_model("anny")
    # real root heights, as in AMASS: the DeepMimic retarget puts the standing root at height 0; lift the
    # clip so that the first frame's lowest body vertex stands on the floor (height 0 in either world)
    lowest = float(body.forward_pose(m.pose[0]).vertices[0, :, 1].min())
    m.pose.transl[:, 1] -= np.float32(lowest)
    pelvis = body.rest_joints[0].tolist()  # AMASS turns Z-up about the body's rest pelvis
    path = save_amass(m, out, z_up=not y_up, pelvis=pelvis)
    with np.load(path) as z:
        root_height = float(np.median(z["trans"][:, 1 if y_up else 2]))
    typer.echo(json.dumps({"out": str(path), "frames": m.num_frames, "fps": m.fps,
                           "root_travel_m": round(float(((m.pose.transl[-1] - m.pose.transl[0]) ** 2).sum() ** 0.5), 3),
                           "root_height_m": round(root_height, 3), "up": "y" if y_up else "z"}))
