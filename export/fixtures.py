"""A small real bundle for tests and benches: an untrained (seeded random) reduced network on a body,
exported by the same :func:`closet.export.build.export_bundle` as a trained one."""

from __future__ import annotations

from pathlib import Path

import torch

from ..model.body import load_body_model
from ..model.network.closet import ClosetConfig, ClosetModel
from .build import export_bundle


def build_test_bundle(out_dir: str | Path, body: str = "anny-10pc", num_points: int = 2000, seed: int = 0,
                      outfit: str = "test", program: bool = False, torchscript: bool = False) -> Path:
    """A small real bundle from an untrained (seeded random) reduced network, for tests: seconds to build."""
    torch.manual_seed(seed)
    bm = load_body_model(body)
    # the default outfit's normal prior (the posed mesh's normals, computed in the graph), with small random
    # normal heads on top (not its zero start), so that the exported graphs carry every normal term
    model = ClosetModel(ClosetConfig.small(normal_prior=True, normal_prior_space="posed"), bm.rest_vertices, bm.faces)
    with torch.no_grad():
        for d in (model.garment_decoder, model.pose_decoder):
            d.out_n.weight.normal_(0.0, 0.02)
            d.out_n.bias.normal_(0.0, 0.05)
    model.eval()
    return export_bundle(model, bm, out_dir, outfit=outfit, num_points=num_points, seed=seed,
                         training={"note": "untrained test bundle (random weights)"}, program=program,
                         torchscript=torchscript)
