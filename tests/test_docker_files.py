"""The container files (docker/) and what the images rely on, checked without a container engine:

* the serving path needs no scipy (the ``serve`` image has none): ``closet.model.body.sequence`` rotates with
  the numpy half of ``closet.model.ops.rotation`` (scipy's formulas), and its float32 results are
  bit-identical to scipy's;
* docker/Dockerfile has the two targets, ``FROM python:3.11-slim`` by default, and serve-mesh builds on serve;
* no package mirror or registry address is written anywhere in the repository (mirrors come from the
  building machine's configuration: docker/smoke.sh);
* docker/compose.yaml runs two replicas behind one port, and only one of them owns the job storage.
"""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from closet.model.body import sequence as S
from closet.model.body.pose import SMPLXPose
from closet.model.ops import rotation as rot
from closet.model.ops.axes import up_rotation

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"


# ---- numpy rotations == scipy's ----------------------------------------------------------------------------
def _rotvecs(rng: np.random.Generator, n: int) -> np.ndarray:
    """Random axis-angle vectors over every branch: zero, below and at the 1e-3 Taylor threshold, up to pi."""
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v *= rng.choice([0.0, 1e-8, 1e-4, 1e-3, 0.3, 1.0, 2.5, 3.1, np.pi], size=(n, 1)) * rng.uniform(0.5, 1.0, (n, 1))
    v[:4] = [[0, 0, 0], [1e-3, 0, 0], [np.pi, 0, 0], [0, -np.pi, 0]]
    return v


def _wxyz(q: np.ndarray) -> np.ndarray:
    """scipy's (x, y, z, w) quaternions in the project's (w, x, y, z) order."""
    return q[..., [3, 0, 1, 2]]


def test_numpy_rotations_equal_scipy():
    """Bit for bit where numpy and scipy evaluate the same functions (``from_rotvec``, ``from_matrix``); rotation
    vectors of quaternions within 4e-15 rad (a few ulp of pi): numpy's vectorised ``arctan2`` differs from the
    C library's ``atan2`` that scipy's Cython calls by an ulp on some machines (on the development machine), and
    scipy's product rounds in its own order; the float32 pose fields (the tests below) never see either."""
    Rotation = pytest.importorskip("scipy.spatial.transform").Rotation
    rng = np.random.default_rng(34)
    v = _rotvecs(rng, 50_000)
    assert np.array_equal(rot.axis_angle_to_quaternion_np(v), _wxyz(Rotation.from_rotvec(v).as_quat()))
    # unnormalised quaternions, including w == 0 (the sign rule of the first nonzero component)
    q = rng.normal(size=(50_000, 4)) * rng.uniform(0.1, 10, (50_000, 1))
    q[:200, 3] = 0
    q[:4] = [[-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -2, 0], [1e-300, 0, 0, 1]]
    got, ref = rot.quaternion_to_axis_angle_np(_wxyz(q)), Rotation.from_quat(q).as_rotvec()
    assert np.abs(got - ref).max() <= 4e-15
    assert np.array_equal(got[:4], ref[:4])  # the sign rule, exactly
    Rs = Rotation.random(2000, random_state=3).as_matrix()
    for R in (up_rotation("z", "y"), up_rotation("y", "z"), np.eye(3), *Rs[:3]):
        assert np.array_equal(rot.matrix_to_quaternion_np(R), _wxyz(Rotation.from_matrix(R).as_quat(canonical=False)))
        ref = (Rotation.from_matrix(R) * Rotation.from_rotvec(v)).as_rotvec()
        got = rot.quaternion_to_axis_angle_np(rot.quaternion_multiply_np(rot.matrix_to_quaternion_np(R),
                                                                         rot.axis_angle_to_quaternion_np(v)))
        assert np.abs(got - ref).max() <= 4e-15
    # batched matrices: the same as one at a time
    assert np.array_equal(rot.matrix_to_quaternion_np(Rs), np.stack([rot.matrix_to_quaternion_np(R) for R in Rs]))


def _resample_scipy(pose: SMPLXPose, src_fps: float, dst_fps: float) -> SMPLXPose:
    """sequence.resample as it was with scipy's Rotation (the reference)."""
    from scipy.spatial.transform import Rotation

    T = pose.batch_size
    i0, i1, w = S.resample_times(T, src_fps, dst_fps)
    n = len(i0)
    out = {}
    for k, v in pose.as_dict().items():
        if k in S.ROTATION_FIELDS and not v.any():
            out[k] = np.zeros((n,) + v.shape[1:], np.float32)
        elif k in S.ROTATION_FIELDS:
            q = Rotation.from_rotvec(v.astype(np.float64).reshape(-1, 3)).as_quat().reshape(T, -1, 4)
            qi = rot.quaternion_slerp_np(q[i0], q[i1], w[:, None, None])  # slerp does not depend on the order
            out[k] = Rotation.from_quat(qi.reshape(-1, 4)).as_rotvec().reshape((n,) + v.shape[1:]).astype(np.float32)
        else:
            out[k] = S.lerp_frames(v, i0, i1, w).astype(np.float32)
    return SMPLXPose(**out)


def _random_motion(rng: np.random.Generator, T: int) -> SMPLXPose:
    """Random rotations (the left hand and the face all zero: that branch too), translations and shape."""
    pose = SMPLXPose.zeros(T)
    pose.global_orient = _rotvecs(rng, T).astype(np.float32)
    pose.body_pose = _rotvecs(rng, T * 21).reshape(T, 21, 3).astype(np.float32)
    pose.right_hand_pose = _rotvecs(rng, T * 15).reshape(T, 15, 3).astype(np.float32)
    pose.transl = rng.normal(size=(T, 3)).astype(np.float32)
    pose.betas = np.repeat(rng.normal(size=(1, 10)), T, 0).astype(np.float32)
    return pose


@pytest.mark.parametrize("src,dst", [(120.0, 30.0), (24.0, 30.0), (30.0, 30.0), (59.94, 25.0)])
def test_resample_equals_the_scipy_version(src, dst):
    pytest.importorskip("scipy")
    pose = _random_motion(np.random.default_rng(int(src * dst)), 97)
    got, ref = S.resample(pose, src, dst).as_dict(), _resample_scipy(pose, src, dst).as_dict()
    assert got.keys() == ref.keys()
    for k in got:
        assert got[k].dtype == ref[k].dtype and np.array_equal(got[k], ref[k]), k


@pytest.mark.parametrize("src,dst", [("z", "y"), ("y", "z")])
def test_rotate_root_equals_the_scipy_version(src, dst):
    Rotation = pytest.importorskip("scipy.spatial.transform").Rotation
    rng = np.random.default_rng(7)
    pose, R = _random_motion(rng, 200), up_rotation(src, dst)
    ref = (Rotation.from_matrix(R) * Rotation.from_rotvec(pose.global_orient.astype(np.float64))).as_rotvec()
    got = S._rotate_root(SMPLXPose(**{k: v.copy() for k, v in pose.as_dict().items()}), R, rng.normal(size=3))
    assert np.array_equal(got.global_orient, ref.astype(np.float32))


def test_serving_path_runs_without_scipy_or_torch(tmp_path):
    """What the serve image imports and runs (an AMASS upload read, turned Z-up to Y-up and resampled) with
    scipy and torch made unimportable, as in the image."""
    motion = tmp_path / "m.npz"
    rng = np.random.default_rng(1)
    np.savez(motion, poses=rng.normal(scale=0.3, size=(40, 165)).astype(np.float32),
             trans=rng.normal(size=(40, 3)).astype(np.float32), mocap_framerate=np.float64(60.0))
    code = textwrap.dedent(f"""
        import sys
        class Block:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("scipy", "torch"):
                    raise ImportError("blocked: " + name)
        sys.meta_path.insert(0, Block())
        import closet.service.app, closet.service.jobs, closet.animation, closet.cli.main, onnxruntime
        from closet.model.body.sequence import load_amass
        m = load_amass({str(motion)!r}, fps=30)
        assert m.num_frames == 20, m.num_frames
        assert not [k for k in sys.modules if k.split(".")[0] in ("scipy", "torch")]
        print("ok")
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-3000:]


# ---- docker/Dockerfile ----------------------------------------------------------------------------------------
def _stages(text: str) -> dict[str, str]:
    """stage name -> what it is FROM."""
    return {name: src for src, name in re.findall(r"(?im)^FROM\s+(\S+)\s+AS\s+(\S+)\s*$", text)}


def test_dockerfile_targets_and_default_base():
    text = (DOCKER / "Dockerfile").read_text()
    stages = _stages(text)
    assert {"serve", "serve-mesh"} <= stages.keys()
    assert stages["serve-mesh"] == "serve"           # serve-mesh is serve's layers plus the mesh layer
    assert stages["serve"] == "${BASE}"
    assert re.search(r"(?m)^ARG BASE=python:3\.11-slim$", text)
    serve_reqs = [ln.split(">")[0].split("=")[0].strip().lower()
                  for ln in (DOCKER / "requirements-serve.txt").read_text().splitlines() if ln.strip() and ln[0] != "#"]
    assert "onnxruntime" in serve_reqs and not {"torch", "scipy", "open3d-cpu"} & set(serve_reqs)
    assert "open3d-cpu" in (DOCKER / "requirements-mesh.txt").read_text()
    smoke = (DOCKER / "smoke.sh").read_text()
    assert re.search(r'TARGETS=\$\{TARGETS:-serve serve-mesh\}', smoke) and '--target "$target"' in smoke
    r = subprocess.run(["bash", "-n", str(DOCKER / "smoke.sh")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


# ---- no mirror or registry address in the repository ----------------------------------------------------------
SKIP_DIRS = {".git", ".venv", "venv", "datasets", "runs", "__pycache__", ".pytest_cache", ".ruff_cache", "node_modules",
             ".anny_cache", "build", "dist", "out", "renders"}
#: what names a package mirror or a container registry: index options with an address, apt source lines,
#: well-known mirror and registry hosts, an image reference with a registry host
ADDRESS_PATTERNS = [
    r"(index-url|extra-index-url|find-links|trusted-host)[\s=:]+['\"]?(https?://|[a-z0-9-]+\.[a-z0-9.-]+)",
    r"PIP_(INDEX_URL|EXTRA_INDEX_URL|TRUSTED_HOST)=['\"]?(https?://|[a-z0-9-]+\.[a-z0-9.-]+)",
    r"(?m)^\s*deb(-src)?\s+(\[[^]]*\]\s+)?(https?|ftp)://",
    r"URIs:\s*(https?|ftp)://",
    r"\b(deb|security|ftp|archive|snapshot)\.(debian|ubuntu)\.(org|com)\b",
    r"\b(pypi\.org|files\.pythonhosted\.org|pypi\.python\.org|download\.pytorch\.org)\b",
    r"\b(registry-1\.docker\.io|index\.docker\.io|docker\.io|quay\.io|ghcr\.io|gcr\.io|registry\.k8s\.io|public\.ecr\.aws|mcr\.microsoft\.com)\b",
    r"\bmirrors?\.[a-z0-9-]+\.[a-z]{2,}",
    r"(?im)^\s*FROM\s+[a-z0-9-]+\.[a-z0-9.-]+(:\d+)?/",
]


def _text_files():
    for p in ROOT.rglob("*"):
        rel = p.relative_to(ROOT)
        if any(part in SKIP_DIRS or part.endswith(".egg-info") for part in rel.parts[:-1]) or not p.is_file():
            continue
        if p == Path(__file__).resolve() or p.stat().st_size > 2_000_000:
            continue
        try:
            yield rel, p.read_text()
        except (UnicodeDecodeError, OSError):
            continue


def test_no_hard_coded_mirror_or_registry_address():
    hits = [f"{rel}: {m.group(0)!r}" for rel, text in _text_files() for pat in ADDRESS_PATTERNS
            for m in re.finditer(pat, text)]
    assert not hits, "package mirror or registry addresses in the repository:\n" + "\n".join(hits)


def test_the_address_patterns_catch_what_they_are_for():
    for bad in ["pip install --index-url https://example.org/simple x", "ENV PIP_INDEX_URL=http://10.0.0.1/simple",
                "deb http://ftp.example.org/debian bookworm main", "URIs: http://example.org/debian",
                "debootstrap bookworm /tmp/r http://deb.debian.org/debian", "FROM registry.example.com:5000/python:3.11",
                "extra-index-url = mirror.example.com/simple"]:
        assert any(re.search(p, bad) for p in ADDRESS_PATTERNS), bad
    for ok in ["ARG BASE=python:3.11-slim", "FROM ${BASE} AS serve", "curl http://127.0.0.1:8000/readyz",
               "--build-arg PIP_INDEX_URL=$INDEX"]:
        assert not any(re.search(p, ok) for p in ADDRESS_PATTERNS), ok


def test_docker_files_name_no_address_but_localhost():
    for p in sorted(DOCKER.iterdir()):
        for url in re.findall(r"[a-z][a-z0-9+.-]*://[^\s'\"`;)]+", p.read_text()):
            # the loopback, or (nginx.conf) an upstream block's name
            assert re.match(r"https?://(127\.0\.0\.1|localhost)[:/]|http://closet(-jobs)?$", url), f"{p.name}: {url}"


# ---- docker/compose.yaml: two replicas behind one port ---------------------------------------------------------
def test_compose_two_replicas_behind_one_port():
    yaml = pytest.importorskip("yaml")
    services = yaml.safe_load((DOCKER / "compose.yaml").read_text())["services"]
    replicas = [n for n, s in services.items() if s.get("build", {}).get("target") in ("serve", "serve-mesh")]
    assert len(replicas) == 2
    published = [n for n, s in services.items() if s.get("ports")]
    assert published == ["lb"] and len(services["lb"]["ports"]) == 1   # one port, on the balancer only
    assert not any(services[n].get("ports") for n in replicas)
    conf = (DOCKER / "nginx.conf").read_text()
    pool = re.search(r"upstream closet \{(.*?)\}", conf, re.S)[1]
    assert all(f"server {n}:8000" in pool for n in replicas)
    # the job storage: one replica owns a volume, the other serves no jobs; no folder is shared
    owners = [n for n in replicas if services[n].get("environment", {}).get("CLOSET_JOBS_ENABLED") != "false"]
    assert len(owners) == 1
    mounts = [v.split(":")[0] for n in replicas for v in services[n].get("volumes", [])]
    assert len(mounts) == len(set(mounts))
    assert re.search(r"upstream closet-jobs \{\s*server " + owners[0] + r":8000;\s*\}", conf)


def test_the_image_copies_every_package_folder_the_distribution_maps():
    """Every folder of pyproject's ``package-dir`` (read with tomllib, not by the Dockerfile's own layout) is copied
    into the build stage before ``pip install .``, so a package moved to a new top-level folder cannot be left out."""
    import tomllib

    folders = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"].values())
    text = (DOCKER / "Dockerfile").read_text()
    copied = set(re.findall(r"^COPY (\S+) \1$", text, re.M))
    assert folders <= copied, f"not copied into the image: {sorted(folders - copied)}"
    install = text.index("pip install -q --no-deps .")
    assert all(text.index(f"COPY {f} {f}") < install for f in folders)
