"""``closet eval-compare``: evaluations side by side on the frames all of them scored; the ratios match a
direct computation, a run may be spread over several results, and bad input is refused."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from closet.model.train.compare import compare, markdown, per_frame

SEED = 0
KEYS = ("chamfer", "normal_l1", "outliers")


def result(names: list[str], rng: np.random.Generator, baselines: bool = True) -> dict:
    """An eval.json-shaped result with random per-frame metrics (raw units) for the methods ``closet eval`` scores."""
    methods = ("closet", "body", "skinned_template") if baselines else ("closet", "body")
    return {"frames": names, "methods": {m: {"per_frame": [
        {"chamfer": float(rng.uniform(1e-5, 1e-3)), "normal_l1": float(rng.uniform(0.05, 0.2)),
         "outliers": float(rng.uniform(0, 0.1))} for _ in names]} for m in methods}}


NAMES = ["skirt/dance_b_0000", "skirt/dance_b_0004", "skirt/getup_faceup_0008", "tshirt/dance_b_0000"]


def test_ratios_on_the_shared_frames_match_a_direct_computation():
    rng = np.random.default_rng(SEED)
    a, b = result(NAMES, rng), result(NAMES[1:], rng)  # b misses the first frame
    cmp = compare({"a": [a], "b": [b]})
    assert cmp["frames"] == sorted(NAMES[1:])
    rows = [i for i, n in enumerate(a["frames"]) if n.startswith("skirt/") and n in b["frames"]]
    pf = a["methods"]
    mean = lambda m, k: np.mean([pf[m]["per_frame"][i][k] for i in rows])
    got = cmp["outfits"]["skirt"]["a"]
    assert got["frames"] == 2
    assert got["chamfer_ratio"] == pytest.approx(mean("closet", "chamfer") / mean("skinned_template", "chamfer"))
    assert got["normal_ratio"] == pytest.approx(mean("closet", "normal_l1") / mean("body", "normal_l1"))
    assert got["outliers"] == pytest.approx(mean("closet", "outliers"))
    assert got["chamfer"] == pytest.approx(1e4 * mean("closet", "chamfer"))  # the paper's 1e-4 m^2
    assert set(cmp["motions"]) == {"skirt/dance_b", "skirt/getup_faceup", "tshirt/dance_b"}
    assert cmp["motions"]["skirt/getup_faceup"]["b"]["frames"] == 1
    md = markdown(cmp)
    assert f"| skirt | a | 2 | {got['chamfer']:.3f} | {got['chamfer_ratio']:.3f}x |" in md


def test_a_run_spread_over_results_is_one_run():
    rng = np.random.default_rng(SEED)
    whole = result(NAMES, rng)
    split = [{"frames": NAMES[:2], "methods": {m: {"per_frame": v["per_frame"][:2]} for m, v in whole["methods"].items()}},
             {"frames": NAMES[2:], "methods": {m: {"per_frame": v["per_frame"][2:]} for m, v in whole["methods"].items()}}]
    assert per_frame(split) == per_frame([whole])
    one, two = compare({"r": [whole]}), compare({"r": split})
    assert one == two
    with pytest.raises(ValueError, match="more than one result"):
        per_frame([whole, whole])


def test_without_the_template_baseline_the_chamfer_ratio_is_nan():
    cmp = compare({"a": [result(NAMES, np.random.default_rng(SEED), baselines=False)]})
    assert np.isnan(cmp["outfits"]["skirt"]["a"]["chamfer_ratio"])
    assert np.isfinite(cmp["outfits"]["skirt"]["a"]["normal_ratio"])


def test_runs_without_shared_frames_are_refused():
    rng = np.random.default_rng(SEED)
    with pytest.raises(ValueError, match="share no frame"):
        compare({"a": [result(NAMES[:2], rng)], "b": [result(NAMES[2:], rng)]})


def test_results_of_one_split_only():
    rng = np.random.default_rng(SEED)
    train = {**result(NAMES, rng), "split": "train"}
    cmp = compare({"a": [train], "b": [{**result(NAMES, rng), "split": "train"}]})
    assert cmp["split"] == "train" and markdown(cmp).startswith("4 training-motion frames scored by every run")
    with pytest.raises(ValueError, match="different splits"):
        compare({"a": [train], "b": [result(NAMES, rng)]})  # a result without "split" is of the test split


def test_cli_writes_the_table_and_plot_and_refuses_bad_runs(tmp_path):
    from closet.cli.main import app

    rng = np.random.default_rng(SEED)
    for name, names in (("e1", NAMES), ("e2", NAMES), ("s", NAMES[:3]), ("t", NAMES[3:])):
        (tmp_path / f"{name}.json").write_text(json.dumps(result(names, rng)))
    p = lambda n: str(tmp_path / f"{n}.json")
    out = tmp_path / "cmp"
    r = CliRunner().invoke(app, ["eval-compare", "--run", f"e1={p('e1')}", "--run", f"e2={p('e2')}",
                                 "--run", f"bundles={p('s')},{p('t')}", "--out", str(out)])
    assert r.exit_code == 0, r.output
    md = (out / "compare.md").read_text()
    assert md.startswith("4 unseen-motion frames scored by every run") and "| tshirt | bundles | 1 |" in md
    assert (out / "compare.png").stat().st_size > 10_000
    for bad, why in (([f"{p('e1')}"], "expected LABEL=EVAL.json"), ([f"a={p('e1')}", f"a={p('e2')}"], "given twice"),
                     ([f"a={tmp_path / 'missing.json'}"], "No such file"),
                     ([f"a={p('s')}", f"b={p('t')}"], "share no frame")):
        args = [x for spec in bad for x in ("--run", spec)]
        r = CliRunner().invoke(app, ["eval-compare", *args, "--out", str(tmp_path / "bad")])
        assert r.exit_code == 2 and why in r.output, r.output
    assert not (tmp_path / "bad").exists()
