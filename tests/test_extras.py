"""Optional extras: the install line, the early refusal of commands that need one, and no torch on the serving path."""

from __future__ import annotations

import subprocess
import sys

import pytest
from typer.testing import CliRunner

from closet.model import extras


def test_require_names_the_extra_and_its_install_line(monkeypatch):
    real = extras.importlib.util.find_spec
    monkeypatch.setattr(extras.importlib.util, "find_spec", lambda m: None if m == "onnxscript" else real(m))
    assert extras.missing_modules("train") == ["onnxscript"]
    with pytest.raises(extras.MissingExtra) as ei:
        extras.require("train", "closet export")
    e = ei.value
    assert e.code == "missing_extra" and e.field == "train" and e.missing == ["onnxscript"]
    assert "closet export" in str(e) and "pip install -e '.[train]'" in str(e)
    with pytest.raises(KeyError):
        extras.install_hint("gpu")


@pytest.mark.parametrize("argv", [["train", "--config", "missing.json"], ["export", "--checkpoint", "x.pt", "--out", "b"],
                                  ["data", "synth", "--outfit", "skirt", "--out", "d"], ["body", "info"]])
def test_commands_that_need_training_refuse_before_any_work(monkeypatch, tmp_path, argv):
    """Without torch a training command exits with status 2 and the install line, before it reads any file."""
    from closet.cli.main import app

    real = extras.importlib.util.find_spec
    monkeypatch.setattr(extras.importlib.util, "find_spec", lambda m: None if m == "torch" else real(m))
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(app, argv)
    assert res.exit_code == 2, res.output
    assert "needs the 'train' extra" in res.output and "pip install -e '.[train]'" in res.output
    assert list(tmp_path.iterdir()) == []


def test_the_serving_and_animation_modules_import_no_torch():
    code = ("import sys; import closet.cli.main, closet.service.server, closet.service.app, closet.animation, "
            "closet.export.bundle; bad = [m for m in ('torch', 'onnxscript', 'matplotlib') if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)
