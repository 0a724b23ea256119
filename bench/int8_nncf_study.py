"""NNCF post-training int8 of a bundle's decoder against onnxruntime fp32: accuracy on held-out poses and speed (issue 33).

    python bench/int8_nncf_study.py [--bundle export/default/skirt] [--configs NAME ...] [--rounds 9] [--no-time]

The decoder (``decode.onnx``, folded as :class:`~closet.export.runtime_openvino.OpenVINOSession` folds it) is
quantised by ``nncf.quantize`` for OpenVINO (per-channel symmetric weights, per-tensor activations) in each
configuration of :data:`CONFIGS`, calibrated on real decoder inputs: frames of the held-out DeepMimic test
clips encoded by the bundle (:func:`closet.export.calibrate.decoder_feeds`). The clips' frames alternate
between calibration and measurement, so that no measured pose was calibrated on. Each quantised decoder runs in
an ``OpenVINOSession`` as serving runs int8 (the per-point stage kept); a frame is the posed body to clothed
points (encode and decode). Deviation: the largest and mean point distance from onnxruntime fp32 over the
measured poses at the bundle's full point count. Speed: onnxruntime fp32, OpenVINO fp32, the manifest's bf16
and every configuration one frame each per round, interleaved over ``--rounds`` rounds (median and range), so
that a background load on shared cores falls on all of them alike. Nothing is written into the bundle.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from bench_precision import load_line  # noqa: E402
from machine import cpu_info  # noqa: E402

#: the decoder's parts that stay fp32 in the "hidden layers only" scopes: the position arithmetic around the MLP
#: (the root transform of points and normals, the output layers, the per-point input layers are in the kept stage)
HIDDEN = ("node_linear_10", "node_linear_11", "node_linear_12", "node_linear_13", "node_linear_17", "node_linear_18",
          "node_linear_14", "node_linear_15")


def configs() -> dict[str, dict]:
    """name -> keyword arguments of ``nncf.quantize`` (besides the model, the data and ``subset_size``), and
    ``only``: the MatMul layers quantised (every other node in the ignored scope), None for NNCF's choice."""
    import nncf
    from nncf.quantization.advanced_parameters import AdvancedQuantizationParameters as Adv
    from nncf.quantization.advanced_parameters import AdvancedSmoothQuantParameters, OverflowFix
    from nncf.quantization.range_estimator import RangeEstimatorParametersSet as R

    mixed, perf = nncf.QuantizationPreset.MIXED, nncf.QuantizationPreset.PERFORMANCE
    tr = nncf.ModelType.TRANSFORMER
    no_sq = AdvancedSmoothQuantParameters(matmul=-1)
    vnni = dict(overflow_fix=OverflowFix.DISABLE)  # full 8-bit weights (VNNI accumulates without saturation)
    out = {
        "mixed, MatMuls (transformer type), no SQ": dict(preset=mixed, model_type=tr,
                                                          advanced_parameters=Adv(smooth_quant_alphas=no_sq, **vnni)),
        "mixed, hidden layers": dict(preset=mixed, only=HIDDEN, advanced_parameters=Adv(**vnni)),
        "performance, hidden layers": dict(preset=perf, only=HIDDEN, advanced_parameters=Adv(**vnni)),
        "mixed, hidden layers, full bias correction": dict(preset=mixed, only=HIDDEN, fast_bias_correction=False,
                                                            advanced_parameters=Adv(**vnni)),
        "mixed, hidden layers, min-max ranges": dict(preset=mixed, only=HIDDEN, advanced_parameters=Adv(
            activations_range_estimator_params=R.MINMAX, **vnni)),
        "mixed, hidden layers, SmoothQuant 0.5": dict(preset=mixed, only=HIDDEN, model_type=tr, advanced_parameters=Adv(
            smooth_quant_alphas=AdvancedSmoothQuantParameters(matmul=0.5), **vnni)),
        "mixed, hidden layers, SmoothQuant 0.5, min-max ranges": dict(
            preset=mixed, only=HIDDEN, model_type=tr, advanced_parameters=Adv(
                smooth_quant_alphas=AdvancedSmoothQuantParameters(matmul=0.5),
                activations_range_estimator_params=R.MINMAX, **vnni)),
        "mixed, trunk only, SmoothQuant 0.5, min-max ranges": dict(
            preset=mixed, only=HIDDEN[:4], model_type=tr, advanced_parameters=Adv(
                smooth_quant_alphas=AdvancedSmoothQuantParameters(matmul=0.5),
                activations_range_estimator_params=R.MINMAX, **vnni)),
        "mixed, trunk and n-branch (r-branch fp32)": dict(preset=mixed, only=tuple(x for x in HIDDEN if x not in (
            "node_linear_14", "node_linear_15")), advanced_parameters=Adv(**vnni)),
        "mixed, trunk only": dict(preset=mixed, only=HIDDEN[:4], advanced_parameters=Adv(**vnni)),
        "mixed, hidden layers, histogram ranges": dict(preset=mixed, only=HIDDEN, advanced_parameters=Adv(
            activations_range_estimator_params=R.HISTOGRAM, **vnni)),
        "mixed, trunk only, min-max ranges": dict(preset=mixed, only=HIDDEN[:4], advanced_parameters=Adv(
            activations_range_estimator_params=R.MINMAX, **vnni)),
        "mixed, r-branch fp32, min-max ranges": dict(preset=mixed, only=HIDDEN[:6], advanced_parameters=Adv(
            activations_range_estimator_params=R.MINMAX, **vnni)),
        "accuracy control, hidden layers, min-max ranges, max within the bound": dict(
            preset=mixed, only=HIDDEN, accuracy_control=True, advanced_parameters=Adv(
                activations_range_estimator_params=R.MINMAX, **vnni)),
        "mixed, NNCF's scope": dict(preset=mixed, advanced_parameters=Adv(**vnni)),
    }
    return out


def quantize(model, feeds: list[dict], cfg: dict, validation: list[tuple[dict, np.ndarray]] | None = None):
    """``model`` (folded) quantised by NNCF on ``feeds`` in configuration ``cfg`` (a copy; ``model`` stays).
    ``accuracy_control``: ``nncf.quantize_with_accuracy_control`` on ``validation`` (a whole pose's decoder
    inputs and its onnxruntime fp32 points each), the metric the negated largest point deviation in mm, so
    that the layers it reverts to fp32 keep the bound's maximum."""
    import nncf

    from closet.export.runtime_openvino import ACCURACY_BOUND, layer_name

    kw = dict(cfg)
    only = kw.pop("only", None)
    control = kw.pop("accuracy_control", False)
    m = model.clone()
    if only is not None:
        keep = {n.get_friendly_name() for n in m.get_ordered_ops()
                if n.get_type_name() == "MatMul" and layer_name(n) in set(only)}
        names = [n.get_friendly_name() for n in m.get_ordered_ops() if n.get_friendly_name() not in keep]
        kw["ignored_scope"] = nncf.IgnoredScope(names=names, validate=False)
    if not control:
        return nncf.quantize(m, nncf.Dataset(feeds), subset_size=len(feeds), target_device=nncf.TargetDevice.CPU, **kw)

    def metric(compiled, items) -> float:
        worst = 0.0
        for feed, ref in items:
            got = compiled(feed)[compiled.output("points")]
            worst = max(worst, float(np.linalg.norm(got.astype(np.float64) - ref, axis=-1).max()) * 1e3)
        return -worst

    kw["advanced_quantization_parameters"] = kw.pop("advanced_parameters", None)
    return nncf.quantize_with_accuracy_control(
        m, nncf.Dataset(feeds), nncf.Dataset(validation, lambda item: item[0]), metric,
        max_drop=ACCURACY_BOUND["max_mm"], drop_type=nncf.DropType.ABSOLUTE, subset_size=len(feeds),
        target_device=nncf.TargetDevice.CPU, **kw)


def session_bundle(path: Path, threads: int, decode=None, precision: str = "fp32", runtime: str = "openvino"):
    """The bundle at ``path`` in ``runtime``/``precision`` (as its manifest records it), its decoder replaced by
    ``decode`` (an ``OpenVINOSession``) where given."""
    from closet.export.bundle import load_bundle

    b = load_bundle(path, verify=False, threads=threads, spinning=False, runtime=runtime, precision="fp32")
    b.run_as_recorded(precision)
    if decode is not None:
        b._sessions["decode"] = decode
    return b


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0], epilog=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, default=HERE.parent / "export" / "default" / "skirt")
    ap.add_argument("--configs", nargs="*", default=None, help="names of CONFIGS (default: all)")
    ap.add_argument("--frames-per-clip", type=int, default=7,
                    help="frames of each test clip; even ones calibrate, odd ones are measured")
    ap.add_argument("--points", type=int, default=50_000)
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-time", action="store_true", help="deviations only")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    a = ap.parse_args(argv)

    from closet.export.calibrate import calibration_poses, clothe_all, decoder_feeds, deviation
    from closet.export.runtime_openvino import OpenVINOSession, folded_model, openvino_version, require_openvino

    require_openvino("bench/int8_nncf_study.py")
    try:
        import nncf
    except ImportError:
        sys.exit("bench/int8_nncf_study.py needs NNCF, which is not installed: pip install nncf==3.4.0 "
                 "(it pulls no torch)")
    import onnxruntime

    start = load_line()
    ref = session_bundle(a.bundle, a.threads, runtime="onnxruntime")
    poses = calibration_poses(ref, a.frames_per_clip)
    per = a.frames_per_clip
    calib = [i for i in range(len(poses.bodies)) if i % per % 2 == 0]
    held = [i for i in range(len(poses.bodies)) if i % per % 2 == 1]
    cal_p = type(poses)(poses.source, [poses.names[i] for i in calib], [poses.bodies[i] for i in calib])
    held_p = type(poses)(poses.source, [poses.names[i] for i in held], [poses.bodies[i] for i in held])
    print(f"{len(calib)} calibration poses, {len(held)} measured ({poses.source})", file=sys.stderr)
    feeds = list(decoder_feeds(ref, cal_p))
    base = clothe_all(ref, held_p)
    model = folded_model(a.bundle / "decode.onnx")
    table = configs()
    names = a.configs or list(table)
    rows = {"onnxruntime fp32": {"bundle": ref, **deviation(base, base)}}
    for key, prec in (("OpenVINO fp32", "fp32"), ("OpenVINO bf16 (manifest record)", "bf16"),
                      ("OpenVINO int8 (manifest record: per-tensor ranges)", "int8")):
        b = session_bundle(a.bundle, a.threads, precision=prec)
        rows[key] = {"bundle": b, **deviation(base, clothe_all(b, held_p))}
        rows[key]["precisions"] = b.session("decode").runtime_precisions()
        print(f"{key}: {rows[key]['max_mm']:.3f} / {rows[key]['mean_mm']:.4f} mm", file=sys.stderr)
    validation = None
    if any(table[x].get("accuracy_control") for x in names):  # the calibration poses, whole, with their fp32 points
        validation = [({"vertex_features": f, "root": r, "point_index": ref.point_index(None)}, p[0])
                      for (f, r), (p, _) in zip((ref.encode(v, A) for v, A in cal_p.bodies), clothe_all(ref, cal_p))]
    for name in names:
        t = time.perf_counter()
        q = quantize(model, feeds, table[name], validation)
        s = OpenVINOSession(q, threads=a.threads)
        b = session_bundle(a.bundle, a.threads, decode=s, precision="int8")
        rows[name] = {"bundle": b, **deviation(base, clothe_all(b, held_p)), "precisions": s.runtime_precisions(),
                      "quantise_s": time.perf_counter() - t}
        print(f"{name}: {rows[name]['max_mm']:.3f} / {rows[name]['mean_mm']:.4f} mm, "
              f"{rows[name]['precisions']} ({rows[name]['quantise_s']:.0f} s)", file=sys.stderr)
    n = min(a.points, ref.max_points)
    if not a.no_time:
        for r in rows.values():
            r["times"] = []
        for k in range(a.rounds):
            v, A = held_p.bodies[k % len(held_p.bodies)]
            for r in rows.values():
                t = time.perf_counter()
                r["bundle"].clothe(v, A, n)
                r["times"].append(time.perf_counter() - t)
    model_name, flags = cpu_info()
    print(f"{time.strftime('%Y-%m-%d')}, {model_name}; ISA: {', '.join(flags) or 'none of the listed'}; {a.threads} "
          f"threads; onnxruntime {onnxruntime.__version__}, openvino {openvino_version()}, nncf {nncf.__version__}; "
          f"{n} points, {a.rounds} interleaved rounds; {len(calib)} calibration poses ({len(feeds)} decoder chunks), "
          f"{len(held)} measured; {start} at the start, {load_line()} at the end.\n")
    print(f"```bash\npython bench/int8_nncf_study.py {' '.join(argv if argv is not None else sys.argv[1:])}\n```\n")
    print("| configuration | ms per frame, median (range) | x onnxruntime fp32 | x OpenVINO fp32 | max / mean deviation (mm) "
          "| decoder layers by precision |")
    print("|---|---|---|---|---|---|")
    t0 = statistics.median(rows["onnxruntime fp32"]["times"]) if not a.no_time else None
    t1 = statistics.median(rows["OpenVINO fp32"]["times"]) if not a.no_time else None
    out = {}
    for name, r in rows.items():
        p = ", ".join(f"{k} {v}" for k, v in sorted((r.get("precisions") or {}).items()) if k in ("f32", "bf16", "u8", "i8"))
        if a.no_time:
            ts = " | | "
        else:
            m = statistics.median(r["times"])
            ts = (f"{m * 1e3:.1f} ({min(r['times']) * 1e3:.0f}-{max(r['times']) * 1e3:.0f}) | {m / t0:.2f} | "
                  f"{m / t1:.2f}")
        print(f"| {name} | {ts} | {r['max_mm']:.3f} / {r['mean_mm']:.4f} | {p} |")
        out[name] = {k: v for k, v in r.items() if k != "bundle"}
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
