"""Choosing a bundle's query points by their outlier rate on training frames (closet.model.train.queries)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from closet.model.data.synth import offset_frames
from closet.model.network.closet import ClosetConfig, ClosetModel
from closet.model.ops.sampling import interpolate
from closet.model.train.queries import outlier_rates, reliable_queries


def _setup(small_body):
    """A network whose points are the posed body's surface points (zero decoders), and frames whose 'scans' are
    the body surface with the left half (x > 0 at rest) pushed out by 5 cm: points there are off the scan."""
    torch.manual_seed(0)
    model = ClosetModel(ClosetConfig.small(), small_body.rest_vertices, small_body.faces).zero_decoders_().eval()
    frames = offset_frames(small_body, n_frames=3, offset=0.0, points=6000)
    fi, b = model.sample_queries(6000, torch.Generator().manual_seed(5))
    scan_fi, scan_b = model.sample_queries(6000, torch.Generator().manual_seed(6))
    left = interpolate(small_body.rest_vertices, small_body.faces, scan_fi, scan_b)[:, 0] > 0
    scans = []
    for i in range(3):
        p = interpolate(frames["verts"][i], small_body.faces, scan_fi, scan_b)
        scans.append(p + left[:, None] * torch.tensor([0.05, 0.0, 0.0]))
    frames["scan"] = torch.stack(scans)
    frames["scan_n"] = torch.zeros_like(frames["scan"])
    return model, frames, fi, b


def test_outlier_rates_against_brute_force_distances(small_body):
    model, frames, fi, b = _setup(small_body)
    qfi, qb = fi[:400], b[:400]
    rate = outlier_rates(model, frames, qfi, qb)
    expected = np.zeros(400)
    for i in range(3):
        p = interpolate(frames["verts"][i], small_body.faces, qfi, qb).numpy()  # the zero-decoder network's points
        d = np.sqrt(((p[:, None, :] - frames["scan"][i].numpy()[None]) ** 2).sum(-1)).min(1)
        expected += d > 0.03
    np.testing.assert_array_equal(rate, expected / 3)
    assert 0.1 < rate.mean() < 0.9  # the fixture has points on and off the scans


def test_reliable_queries_keep_the_points_that_land_on_the_scans_in_order(small_body):
    model, frames, fi, b = _setup(small_body)
    cand = (fi[:500], b[:500])
    rate = outlier_rates(model, frames, *cand)
    kfi, kb, rec = reliable_queries(model, frames, cand, 300)
    keep = np.sort(np.argsort(rate, kind="stable")[:300])
    assert torch.equal(kfi, cand[0][keep]) and torch.equal(kb, cand[1][keep])
    assert rec["candidates"] == 500 and rec["kept"] == 300 and rec["frames"] == 3
    assert rec["rate_kept"] == pytest.approx(rate[keep].mean()) and rec["rate_kept"] < rec["rate_dropped"]
    with pytest.raises(ValueError, match="cannot keep"):
        reliable_queries(model, frames, cand, 501)
