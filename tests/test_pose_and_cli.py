"""Pose parsing (the wire contract) and the body CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from closet.cli.main import app
from closet.model.body.pose import PoseError, load_pose_file, parse_pose, parse_pose_batch


def test_parse_fills_zeros_and_reshapes():
    p = parse_pose({"body_pose": np.ones((21, 3)).tolist(), "transl": [0, 1, 2]})
    assert p.batch_size == 1 and p.body_pose.shape == (1, 21, 3) and p.left_hand_pose.shape == (1, 15, 3)
    assert p.global_orient.dtype == np.float32 and not p.global_orient.any()
    flat = parse_pose({"body_pose": list(range(63))})
    assert flat.body_pose[0, 1].tolist() == [3, 4, 5]
    b = parse_pose({"global_orient": np.zeros((4, 3)), "transl": [1, 2, 3]})
    assert b.batch_size == 4 and (b.transl[:, 1] == 2).all()


@pytest.mark.parametrize(
    "params, match",
    [
        ({"body_pose": [0.0] * 60}, "body_pose: expected"),
        ({"global_orient": [float("nan"), 0, 0]}, "NaN or infinite"),
        ({"global_orient": [1e300, 0, 0]}, "NaN or infinite"),  # finite float64, inf after the float32 cast
        ({"transl": [10**400, 0, 0]}, "NaN or infinite"),  # a Python int beyond float64: no OverflowError escapes
        ({"global_orient": ["a", 0, 0]}, "not an array of numbers"),
        ({"body_pose": [[0, 0, 0], [0, 0]]}, "ragged|not an array"),
        ({"left_hand": [0] * 45}, "unknown pose field"),
        ({"global_orient": np.zeros((2, 3)), "transl": np.zeros((3, 3))}, "disagree on the batch size"),
        ({"poses": np.zeros((2, 100))}, "poses: expected"),
        ({"transl": [0, 0, 0], "trans": [0, 0, 0]}, "not both"),
    ],
)
def test_bad_poses_are_named(params, match):
    with pytest.raises(PoseError, match=match):
        parse_pose(params)


def test_amass_layout_and_batches(tmp_path):
    poses = np.random.default_rng(0).normal(size=(5, 165)).astype(np.float32)
    p = parse_pose({"poses": poses, "trans": np.zeros((5, 3))})
    assert np.array_equal(p.body_pose.reshape(5, 63), poses[:, 3:66])
    assert np.array_equal(p.right_hand_pose.reshape(5, 45), poses[:, 120:165])
    np.savez(tmp_path / "m.npz", poses=poses, trans=np.ones((5, 3)), mocap_framerate=np.array(30.0))
    q = load_pose_file(str(tmp_path / "m.npz"))
    assert q.batch_size == 5 and (q.transl == 1).all()
    batch = parse_pose_batch([{"betas": [0.1, 0.2]}, {"transl": [0, 0, 1]}])
    assert batch.betas.shape == (2, 2) and batch.betas[1].tolist() == [0, 0]
    with pytest.raises(PoseError, match=r"poses\[1\]"):
        parse_pose_batch([{}, {"transl": [0, 0]}])
    (tmp_path / "p.json").write_text(json.dumps({"poses": [{"transl": [0, 0, 0]}, {}]}))
    assert load_pose_file(str(tmp_path / "p.json")).batch_size == 2


def test_cli_body_info_and_render(tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["body", "info", "--body", "anny-10pc"])
    assert res.exit_code == 0, res.output
    info = json.loads(res.output)
    assert info["vertices"] == 1229 and info["joints"] == 52 and "CC0" in info["licence"]
    pose = tmp_path / "pose.json"
    pose.write_text(json.dumps({"pose": {"body_pose": np.zeros(63).tolist()}}))
    out = tmp_path / "r.png"
    res = runner.invoke(app, ["body", "render", "--body", "anny-10pc", "--pose", str(pose), "--out", str(out), "--size", "128"])
    assert res.exit_code == 0, res.output
    from PIL import Image

    img = np.asarray(Image.open(out))
    assert img.shape == (128, 96, 3) and (img < 250).any(), "something was drawn"
    pose.write_text(json.dumps({"pose": {"body_pose": [1, 2]}}))
    res = runner.invoke(app, ["body", "render", "--body", "anny-10pc", "--pose", str(pose), "--out", str(out)])
    assert res.exit_code != 0 and "body_pose" in res.output
    for cmd in (["--help"], ["body", "--help"], ["body", "render", "--help"], ["body", "freeze", "--help"]):
        assert runner.invoke(app, cmd).exit_code == 0


def test_every_command_has_plain_help():
    """Every command answers --help with its options described: no empty help, no ``<bool>`` metavar on flags."""
    import re

    from closet.cli.main import app

    runner = CliRunner()
    cmds = [[], ["serve"], ["animate"], ["train"], ["eval"], ["export"], ["body", "info"],
            ["body", "render"], ["data", "synth"], ["data", "motion"], ["data", "render"], ["data", "info"]]
    for cmd in cmds:
        res = runner.invoke(app, cmd + ["--help"], env={"COLUMNS": "160"})
        assert res.exit_code == 0, (cmd, res.output)
        assert "<bool>" not in res.output, cmd
        opts = re.findall(r"^\s+(-[-\w]+)", res.output, re.M)
        assert "--help" in opts and (len(opts) > 1 or not cmd), (cmd, res.output)


def test_pose_errors_carry_their_field_and_item():
    """Callers read PoseError's field and index, never its wording (the service's 422 field comes from them)."""
    from closet.model.body.pose import PoseError, parse_pose, parse_pose_batch
    from closet.service.validation import _pose_field

    with pytest.raises(PoseError) as ei:
        parse_pose({"body_pose": [1.0, 2.0]})
    assert ei.value.field == "body_pose" and ei.value.index is None and ei.value.code == "invalid_pose"
    assert _pose_field("pose", ei.value) == "pose.body_pose"
    with pytest.raises(PoseError) as ei:
        parse_pose_batch([{}, {"betas": "not numbers"}])
    assert ei.value.field == "betas" and ei.value.index == 1
    assert _pose_field("poses", ei.value) == "poses.1.betas"
    with pytest.raises(PoseError) as ei:
        parse_pose({"wings": [0.0]})
    assert ei.value.field is None and _pose_field("pose", ei.value) == "pose"
