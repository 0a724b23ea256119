"""``closet fit-eval`` at a tiny size: a network trained without an outfit, a code fitted to one scan of it, and
the comparison with the outfit-specific model."""

from __future__ import annotations

import json

import pytest
import torch

from closet.model.data.synth import offset_frames
from closet.model.train.fit import FitConfig
from closet.model.train.holdout import HoldoutConfig, run_holdout
from closet.model.train.trainer import TrainConfig

#: outfits as offset surfaces: the held-out one lies between the two the base network is trained on
OFFSETS = {"tight": 0.01, "mid": 0.025, "loose": 0.04}


def _source(body, calls: list | None = None):
    """In-memory frames with the signature of the dataset loader: ``(outfits, split, max_frames, stride)``;
    each call is recorded in ``calls``."""
    def source(outfits, split, max_frames, stride):
        if calls is not None:
            calls.append((tuple(outfits), split, max_frames, stride))
        parts = []
        for i, o in enumerate(outfits):
            n = 4 if split == "train" else 2
            seed = (0 if split == "train" else 50) + 10 * list(OFFSETS).index(o)
            f = offset_frames(body, n, seed=seed, offset=OFFSETS[o], points=1500)
            keep = list(range(0, n, stride))[: max_frames or n]
            parts.append({"verts": f["verts"][keep], "vtransf": f["vtransf"][keep], "scan": f["scan"][keep],
                          "scan_n": f["scan_n"][keep], "outfit": torch.full((len(keep),), i, dtype=torch.long),
                          "names": [f"{o}/{split}{k}" for k in keep]})
        return {k: (torch.cat([p[k] for p in parts]) if k != "names" else sum((p[k] for p in parts), []))
                for k in parts[0]}
    return source


def _config(tmp_path, **kw) -> HoldoutConfig:
    kw.setdefault("base_frame_stride", 2)
    t = TrainConfig(outfits=list(OFFSETS), network="small", epochs=6, batch_size=2, lr=3e-3, lr_codes=3e-3,
                    query_points=800, scan_points=1000, seed=0, body="anny-10pc", threads=1)  # as the suite (conftest.py)
    return HoldoutConfig(train=t, holdout="mid",
                         fit=FitConfig(steps=40, lr=3e-2, query_points=800, scan_points=1000, threads=1),
                         fit_frames=1, fit_stride=1, out_dir=str(tmp_path / "holdout"), eval_points=1200,
                         eval_stride=1, **kw)


def test_holdout_config_refuses_bad_studies():
    with pytest.raises(ValueError, match="not in train.outfits"):
        HoldoutConfig(train=TrainConfig(outfits=["skirt", "tshirt"]), holdout="trousers")
    with pytest.raises(ValueError, match="at least one other outfit"):
        HoldoutConfig(train=TrainConfig(outfits=["skirt"]), holdout="skirt")
    with pytest.raises(ValueError, match="unknown fit settings"):
        HoldoutConfig.from_dict({"train": {"outfits": ["a", "b"]}, "holdout": "a", "fit": {"step": 3}})
    cfg = HoldoutConfig.from_dict({"train": {"outfits": ["a", "b", "c"], "epochs": 3}, "holdout": "b",
                                   "fit": {"steps": 7}})
    assert cfg.run_config("base").outfits == ["a", "c"] and cfg.run_config("specific").outfits == ["b"]
    assert cfg.fit.steps == 7 and cfg.run_config("base").save_every == 1


def test_tiny_holdout_fits_the_unseen_outfit_and_reports(small_body, tmp_path):
    cfg = _config(tmp_path)
    calls = []
    res = run_holdout(cfg, body=small_body, frame_source=_source(small_body, calls), progress=False)
    # the base model's own stride, the specific model's, one fit scan, then every test frame
    assert calls == [(("tight", "loose"), "train", None, 2), (("mid",), "train", None, 1), (("mid",), "train", 1, 1),
                     (("mid",), "test", None, 1)]
    out = tmp_path / "holdout"
    assert res["base_outfits"] == ["tight", "loose"] and res["fit_scans"] == ["mid/train0"]
    base = torch.load(out / "base" / "last.pt", weights_only=True)
    assert list(base["outfits"]) == ["tight", "loose"]  # the base network never saw the held-out outfit
    assert set(res["methods"]) == {"specific", "fitted", "body"}
    m = {k: v["summary"]["mean"] for k, v in res["methods"].items()}
    # the body lies 2.5 cm inside the held-out outfit; a fitted code must bring the surface out to it
    assert m["fitted"]["chamfer"] < 0.8 * m["body"]["chamfer"]
    spec = torch.load(out / "specific" / "last.pt", weights_only=True)  # trained by the study, on its outfit alone
    assert list(spec["outfits"]) == ["mid"] and spec["epoch"] == base["epoch"] == 6
    table = (out / "holdout.md").read_text()
    rows = [line for line in table.splitlines() if line.startswith("| ")]
    assert len(rows) == 4 and "Fitted / specific" in table  # header + specific, fitted, body
    assert json.loads((out / "holdout.json").read_text())["methods"].keys() == res["methods"].keys()
    assert (out / "fit.png").is_file() and (out / "renders.png").is_file()
    # run again: nothing retrains and the fitted code is reused
    stamps = {p: p.stat().st_mtime_ns for p in (out / "base" / "last.pt", out / "specific" / "last.pt",
                                                 out / "fitted_code.pt")}
    again = run_holdout(cfg, body=small_body, frame_source=_source(small_body), progress=False)
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert again["methods"]["fitted"] == res["methods"]["fitted"]
    # a given outfit-specific model must match the study: this one is the base (two outfits)
    bad = _config(tmp_path, specific=str(out / "base" / "last.pt"))
    with pytest.raises(ValueError, match="trained on"):
        run_holdout(bad, body=small_body, frame_source=_source(small_body), progress=False)
    # ... and share its settings: the specific model with another learning rate on record is refused
    ck = torch.load(out / "specific" / "last.pt", weights_only=True)
    ck["train_config"]["lr"] = 1e-2
    torch.save(ck, tmp_path / "other_lr.pt")
    with pytest.raises(ValueError, match=r"differs in \['train.lr'\]"):
        run_holdout(_config(tmp_path, specific=str(tmp_path / "other_lr.pt")), body=small_body,
                    frame_source=_source(small_body), progress=False)
