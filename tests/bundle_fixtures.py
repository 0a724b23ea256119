"""The test session's one exported bundle (imported by conftest.py and the service test modules).

ONNX export (``torch.export`` and the dynamo exporter) is the slowest step of the suite, so the tests that need
*a* bundle of the small body share one, built at most once per run (all pytest-xdist workers together) into
the run's temp folder:
the export parity tests (eager vs ONNX vs the ``.pt2`` and TorchScript twins), the canonical-frame tests
(which need a network whose output depends strongly on the pose, hence a few training steps) and the service
tests (HTTP, processes, jobs, animation). Tests copy it before changing it; nobody writes into it.

The network: the reduced configuration with the posed normal prior (the default outfit's), trained for 30
Adam steps towards pose-dependent targets; exported with every twin (``*.pt2`` and TorchScript ``*.pt``)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from closet.model.body.pose import SMPLXPose

#: fixed, so that runs are reproducible; set CLOSET_TEST_SEED to try others
SEED = int(os.environ.get("CLOSET_TEST_SEED", "20261216"))
OUTFIT = "test"
NUM_POINTS = 2000  #: the baked query count (the service tests ask for up to 2,000 points per pose)
QUERY_SEED = 1
TRAIN_STEPS = 30


def random_pose(rng: np.random.Generator, batch: int = 1) -> SMPLXPose:
    """A random pose: any root rotation, body and left hand bent, the root up to 2 m from the origin."""
    p = SMPLXPose.zeros(batch)
    p.global_orient[:] = Rotation.random(batch, random_state=rng).as_rotvec()
    p.body_pose[:] = rng.normal(size=p.body_pose.shape) * 0.3
    p.left_hand_pose[:] = rng.normal(size=p.left_hand_pose.shape) * 0.2
    p.transl[:] = rng.uniform(-2, 2, size=(batch, 3))
    return p


def train_pose_dependent(model, body, steps: int, rng: np.random.Generator):
    """A few Adam steps towards targets that depend strongly on the pose (the canonical body's own
    deformation, in local units), so that the network's outputs move by centimetres from pose to pose."""
    from closet.export.build import query_points
    from closet.model.ops.canonical import canonical_body

    fi, b = query_points(model.template, model.faces, 200, seed=2)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    model.train()
    for _ in range(steps):
        p = random_pose(rng, batch=4)
        out = body.forward_pose(p)
        v, A, _, _ = canonical_body(out.vertices, out.joint_transforms, body.rest_joints[0])
        o = model(v, body.vertex_frames(A), torch.zeros(4, dtype=torch.long), fi, b)
        target = (o["body_points"] - model.rest_points(fi, b)).detach() * 20
        loss = ((o["r_p"] - target) ** 2).mean() + ((o["n_local"] - target.roll(1, -1)) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.eval()


@dataclass
class SharedBundle:
    model: torch.nn.Module  #: the eager network (eval mode; do not train or change it)
    body: torch.nn.Module  #: the body it was trained and exported with
    path: Path  #: the bundle folder (read only)
    eager: torch.nn.Module  #: the eager ``ClotheGraph`` of the bundle's query points (world space in and out)


_BUILT: dict[str, SharedBundle] = {}


def _run_root(tmp_path_factory) -> Path:
    """The folder every process of this test run shares: the session's base temp folder, or under pytest-xdist
    (one process per worker, each with its own ``popen-gwN`` base temp) the run's folder above them."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


def rest_reference(body):
    """The rest skirt of the small body scanned with the exposed rest body (4,000 points, seeded): what the
    shared bundle's manifest scores its template against."""
    from closet.model.data.garments import build_garment
    from closet.model.data.scan import rest_scan

    g = build_garment("skirt", body, 500)
    sc = rest_scan(body, (g.vertices, g.faces, g.weights, g.cover_distance), 4000, 0)
    return sc.points, sc.labels


def shared_bundle(tmp_path_factory) -> SharedBundle:
    """The session's bundle (see the module docstring), exported on first use: once per run, by whichever
    worker process asks first; the others wait on a file lock and load its trained weights instead of training."""
    key = str(tmp_path_factory.getbasetemp())
    if key not in _BUILT:
        from filelock import FileLock

        from closet.export.build import export_bundle, query_points
        from closet.export.graphs import ClotheGraph
        from closet.model.body import load_body_model
        from closet.model.network.closet import ClosetConfig, ClosetModel

        body = load_body_model("anny-10pc")
        torch.manual_seed(SEED)
        model = ClosetModel(ClosetConfig.small(normal_prior=True, normal_prior_space="posed"), body.rest_vertices,
                            body.faces)
        root = _run_root(tmp_path_factory) / "shared-bundle"
        path, weights = root / OUTFIT, root / "weights.pt"
        root.mkdir(parents=True, exist_ok=True)
        with FileLock(str(root / ".lock")):
            if weights.is_file():  # another worker built it: the same network, its bundle already on disk
                model.load_state_dict(torch.load(weights, weights_only=True))
                model.eval()
            else:
                train_pose_dependent(model, body, TRAIN_STEPS, np.random.default_rng(SEED))
                export_bundle(model, body, path, outfit=OUTFIT, num_points=NUM_POINTS, seed=QUERY_SEED, program=True,
                              torchscript=True, rest_reference=rest_reference(body),
                              training={"note": "test bundle: the small network, 30 steps towards pose-dependent targets"})
                torch.save(model.state_dict(), weights)  # last: its presence means the bundle is complete
        fi, b = query_points(model.template, model.faces, NUM_POINTS, seed=QUERY_SEED)
        with torch.no_grad():
            baked = model.garment_branch(torch.tensor([0]), fi, b)
        eager = ClotheGraph(model, body.weights, body.rest_joints[0], fi, b, baked).eval()
        _BUILT[key] = SharedBundle(model, body, path, eager)
    return _BUILT[key]
