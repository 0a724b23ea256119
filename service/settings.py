"""Service settings: one pydantic model, filled from a config file, ``CLOSET_*`` environment variables and
command-line overrides (in that order, later wins).

Config files are JSON (``.json``) or TOML (``.toml``) with the same field names, e.g.::

    bundles = ["/srv/outfits"]
    max_batch = 8
    [[api_keys]]
    key_sha256 = "9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08"
    scopes = ["infer", "read"]

Environment: ``CLOSET_<FIELD>`` (upper case), e.g. ``CLOSET_MAX_BATCH=16``; list and dict fields take JSON
(``CLOSET_MAX_BODY_BYTES='{"clothe": 1048576}'``), ``CLOSET_BUNDLES`` also a ``:``-separated list and
``CLOSET_API_KEYS`` also ``KEY[:scope+scope],KEY2`` (see :func:`parse_api_key`).
"""

from __future__ import annotations

import hashlib
import json
import os
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, SecretStr, field_validator, model_validator

#: every scope a key can hold; ``admin`` implies all of them
SCOPES = ("infer", "read", "metrics", "admin")
ENV_PREFIX = "CLOSET_"
MIB = 1 << 20

DEFAULT_BODY_LIMITS = {
    "clothe": 32 * MIB,  # JSON vertices of the full 13,718-vertex body are ~0.8 MB per pose; binary 165 KB
    "v2_infer": 32 * MIB,
    "jobs": 256 * MIB,  # POST /v1/jobs: a motion file (AMASS poses ~0.7 KB per frame; vertex sequences far more)
    "default": 64 * 1024,  # any other route (none of them reads a body)
}


def default_bundle_root() -> Path:
    """``closet/export/default``: the committed default outfit bundle(s), one folder each."""
    from .. import export

    return Path(export.__file__).resolve().parent / "default"


class ApiKey(BaseModel):
    """One bearer API key. Give ``key`` (the secret itself) or ``key_sha256`` (hex sha256 of it, so that
    config files need not hold secrets). Keys are held hashed in memory and never logged."""

    model_config = ConfigDict(extra="forbid")
    name: str = "key"
    key: SecretStr | None = None
    key_sha256: str | None = Field(None, pattern=r"^[0-9a-fA-F]{64}$")
    scopes: list[str] = Field(default_factory=lambda: ["infer", "read", "metrics"])

    @field_validator("scopes")
    @classmethod
    def _known_scopes(cls, v: list[str]) -> list[str]:
        bad = sorted(set(v) - set(SCOPES))
        if bad:
            raise ValueError(f"unknown scope(s) {bad}; known: {list(SCOPES)}")
        return v

    @model_validator(mode="after")
    def _one_secret(self) -> ApiKey:
        if (self.key is None) == (self.key_sha256 is None):
            raise ValueError("give exactly one of 'key' and 'key_sha256'")
        if self.key is not None and len(self.key.get_secret_value()) < 8:
            raise ValueError("an API key must have at least 8 characters")
        return self

    def digest(self) -> bytes:
        if self.key is not None:
            return hashlib.sha256(self.key.get_secret_value().encode()).digest()
        return bytes.fromhex(self.key_sha256)


class Settings(BaseModel):
    """Everything the service can be told. Defaults suit one CPU host."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    bundles: list[Path] = Field(default_factory=list, description="bundle folders, or folders of bundle folders; "
                                "empty: every bundle under closet/export/default")
    host: str = Field("127.0.0.1", description="bind address (0.0.0.0 only inside a container)")
    port: int = Field(8000, ge=0, le=65535)
    # micro-batching and back-pressure
    max_batch: int = Field(8, ge=1, le=256, description="poses run together in one onnxruntime call")
    max_wait_ms: float = Field(5.0, ge=0, le=1000, description="how long an idle worker waits to fill a batch")
    max_batch_points: int = Field(16384, ge=0, le=100_000_000, description="a batch stops growing at this many "
                                  "output points (poses x points; 0: no cap): on a CPU batching pays for small "
                                  "requests only, and large ones would just wait for each other. A larger request "
                                  "runs in chunks of this size (at least one pose), queued one after the other, so "
                                  "small requests keep flowing and no model call is larger")
    max_request_points: int = Field(400_000, ge=0, le=1_000_000_000, description="work one request may ask for, "
                                    "in output points: poses x points, plus vertex_pose_points per pose whose joint "
                                    "transforms are recovered; beyond: 422 request_too_large (0: no cap)")
    vertex_pose_points: int = Field(2_500, ge=0, le=10_000_000, description="the work of recovering one pose's "
                                    "joint transforms from its vertices, counted in output points (for "
                                    "max_request_points and max_batch_points)")
    queue_size: int = Field(64, ge=1, le=100_000, description="requests waiting for a worker; beyond: 429")
    workers_threads: int = Field(1, ge=1, le=64, description="batches run concurrently (threads)")
    request_timeout_s: float = Field(30.0, gt=0, le=3600, description="deadline from arrival; beyond: 504")
    max_request_batch: int = Field(32, ge=1, le=1024, description="poses in one request")
    onnx_threads: int = Field(0, ge=0, le=256, description="onnxruntime intra-op threads (0: its default)")
    onnx_spinning: bool = Field(False, description="let onnxruntime's idle threads spin (fast on a dedicated "
                                "machine, costly when other work shares the cores)")
    runtime: Literal["onnxruntime", "openvino"] = Field("onnxruntime", description="what runs the bundles' graphs: "
                                                        "onnxruntime, or OpenVINO (the openvino extra)")
    precision: Literal["fp32", "bf16", "int8", "auto"] = Field("fp32", description="fp32; bf16 or int8 (OpenVINO, "
                                                              "the decoder's hidden layers; refused unless the bundle's "
                                                              "accuracy record is within 1 mm max / 0.1 mm mean); auto: "
                                                              "the fastest allowed on this CPU (docs/api.md, Runtime options)")
    blas_threads: int = Field(1, ge=0, le=256, description="numpy BLAS threads (joint-transform recovery is many "
                              "small solves; 0: leave as is)")
    # inputs and outputs
    max_body_bytes: dict[str, int] = Field(default_factory=lambda: dict(DEFAULT_BODY_LIMITS),
                                           description="request body limit per route: clothe, v2_infer, jobs, default")
    max_abs_coordinate: float = Field(10.0, gt=0, description="posed bodies (sent as vertices, or posed from pose "
                                      "parameters) beyond this many metres: 422")
    max_fit_residual_m: float = Field(0.003, gt=0, description="vertex inputs: refuse (422) when the joint "
                                      "transforms (recovered, or given) reproduce the vertices by linear blend "
                                      "skinning of the outfit's body only to worse than this RMS, in metres "
                                      "(another body shape, vertex order or a non-LBS mesh; see docs/api.md)")
    json_max_points: int = Field(5000, ge=1, description="application/json only up to this many output points")
    json_max_body_vertices: int = Field(65_536, ge=0, description="application/json with include_body: at most "
                                        "this many body vertices (poses x vertices; counted apart from the points)")
    # meshing (optional extra)
    poisson_depth: int = Field(8, ge=6, le=10, description="default Poisson octree depth")
    poisson_max_depth: int = Field(10, ge=6, le=10, description="largest depth a request may ask for")
    mesh_queue_size: int = Field(2, ge=1, le=64, description="mesh reconstructions waiting or running; beyond: 429")
    # pose streaming (WS /v1/outfits/{name}/stream, closet.service.routes_stream) and the viewer (GET /viewer)
    stream_max_connections: int = Field(16, ge=0, le=10_000, description="open stream sockets; beyond: refused "
                                        "(close code 4429; 0: streaming off)")
    stream_default_points: int = Field(10_000, ge=1, le=100_000_000, description="points per streamed frame when a "
                                       "pose message gives no num_points (at most the outfit's max_points)")
    stream_max_message_bytes: int = Field(65_536, ge=256, le=16 * MIB, description="largest pose message; beyond: "
                                          "an error message on the socket (the socket stays open)")
    stream_max_messages_per_s: float = Field(240.0, gt=0, le=100_000, description="pose messages one socket may "
                                             "send per second; the excess is dropped unread (counted)")
    stream_idle_timeout_s: float = Field(300.0, gt=0, le=86_400, description="a socket with no message for this "
                                         "long is closed (close code 1000)")
    stream_send_timeout_s: float = Field(10.0, gt=0, le=3600, description="a frame the client does not read within "
                                         "this long closes its socket (close code 1008): a stalled client holds "
                                         "at most one frame and one pose")
    # auth
    api_keys: list[ApiKey] = Field(default_factory=list, description="empty: no authentication")
    public_metrics: bool = Field(True, description="/metrics without a key even when keys are configured")
    # lifecycle
    warmup: bool = True
    drain_delay_s: float = Field(0.0, ge=0, le=600, description="after SIGTERM: stay up, not ready, this long")
    shutdown_timeout_s: float = Field(30.0, gt=0, le=3600, description="graceful-shutdown budget for in-flight work")
    log_level: str = "info"
    # animation jobs (/v1/jobs, closet.service.jobs)
    jobs_enabled: bool = Field(True, description="serve the jobs API (/v1/jobs): motion sequences clothed in the "
                               "background by child processes")
    jobs_dir: Path = Field(default_factory=lambda: Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
                           / "closet" / "jobs", description="where jobs live, one folder each (created on demand); "
                           "one server process per folder")
    jobs_workers: int = Field(1, ge=1, le=64, description="jobs run at once (child processes), in arrival order")
    jobs_max_frames: int = Field(9000, ge=1, le=10_000_000, description="frames per job, after resampling; beyond: 422")
    jobs_max_queued: int = Field(16, ge=1, le=100_000, description="jobs waiting to run; beyond: 429")
    jobs_poll_s: float = Field(0.25, gt=0, le=10, description="how often running jobs' progress (frame files) is read")
    jobs_keepalive_s: float = Field(5.0, gt=0, le=300, description="job event streams: a keep-alive comment after "
                                    "this long without an event")
    jobs_kill_after_s: float = Field(5.0, ge=0, le=300, description="shutdown: SIGKILL a job's child this long after "
                                     "its SIGTERM (the job resumes at the next start)")
    jobs_max_points: int = Field(30_000_000, ge=0, le=10**12, description="work one job may ask for: frames (after "
                                 "resampling) x points per frame; beyond: 422 job_too_large (0: no cap)")
    jobs_max_queued_per_key: int = Field(8, ge=1, le=100_000, description="queued or running jobs (and uploads in "
                                         "progress) one API key may have; beyond: 429 quota_exceeded. Without keys "
                                         "every client is the same owner")
    jobs_max_bytes_per_key: int = Field(16 << 30, ge=0, description="bytes on disk one API key's jobs may take "
                                        "(unfinished jobs counted at their expected size); beyond: 429 "
                                        "quota_exceeded (0: no cap)")
    jobs_expire_s: float = Field(7 * 86400.0, ge=0, description="finished, failed and cancelled jobs are deleted, "
                                 "files and all, this long after they finished (0: kept until DELETE)")
    jobs_upload_timeout_s: float = Field(30.0, gt=0, le=3600, description="job uploads: 408 when no byte arrives "
                                         "for this long; also the grace before jobs_upload_min_rate applies")
    jobs_upload_min_rate: float = Field(65536.0, ge=0, description="job uploads: 408 when the average rate falls "
                                        "below this many bytes/s after jobs_upload_timeout_s (0: no minimum)")
    jobs_executor: Literal["local", "ray"] = Field("local", description="where a job's frames are computed: local "
                                                   "(in the job's child process) or ray (one task per frame on the Ray "
                                                   "cluster at jobs_ray_address, the frames written back here by the "
                                                   "child; the ray extra; docs/deploy.md)")
    jobs_ray_address: str | None = Field(None, max_length=500, description="jobs_executor ray: the cluster, as "
                                         "host:port of its head (what `ray start --address` takes; this machine must "
                                         "be a node of it), ray://host:port (Ray Client, the ray[client] package) or "
                                         "auto (the cluster this machine is a node of)")
    jobs_ray_workers: int = Field(0, ge=0, le=100_000, description="jobs_executor ray: frame tasks one job runs at "
                                  "once (0: as many as the cluster's CPUs hold when the job starts)")
    jobs_ray_cpus: int = Field(1, ge=1, le=256, description="jobs_executor ray: CPUs each frame task takes on its "
                               "node, and its onnxruntime threads")

    @field_validator("max_body_bytes")
    @classmethod
    def _limits(cls, v: dict[str, int]) -> dict[str, int]:
        bad = sorted(set(v) - set(DEFAULT_BODY_LIMITS))
        if bad:
            raise ValueError(f"unknown route(s) {bad}; known: {list(DEFAULT_BODY_LIMITS)}")
        if any(int(x) < 1 for x in v.values()):
            raise ValueError("body limits must be positive")
        return {**DEFAULT_BODY_LIMITS, **{k: int(x) for k, x in v.items()}}

    @model_validator(mode="after")
    def _depths(self) -> Settings:
        if self.poisson_depth > self.poisson_max_depth:
            raise ValueError("poisson_depth must not exceed poisson_max_depth")
        return self

    @model_validator(mode="after")
    def _ray_address(self) -> Settings:
        if self.jobs_executor == "ray" and not (self.jobs_ray_address or "").strip():
            raise ValueError("jobs_executor ray needs jobs_ray_address (host:port of the cluster's head, "
                             "ray://host:port or auto)")
        return self

    def body_limit(self, route: str) -> int:
        return self.max_body_bytes.get(route, self.max_body_bytes["default"])


def parse_api_key(spec: str, index: int = 0) -> dict:
    """``KEY`` or ``KEY:scope+scope`` (``sha256:HEX[:scopes]`` for a hashed key) -> an :class:`ApiKey` dict."""
    spec = spec.strip()
    out: dict[str, Any] = {"name": f"key{index}"}
    if spec.startswith("sha256:"):
        rest = spec[len("sha256:"):]
        digest, _, scopes = rest.partition(":")
        out["key_sha256"] = digest
    else:
        key, _, scopes = spec.partition(":")
        out["key"] = key
    if scopes:
        out["scopes"] = [s for s in scopes.replace(",", "+").split("+") if s]
    return out


def _env_value(field: str, raw: str):
    if field == "bundles":
        raw = raw.strip()
        return json.loads(raw) if raw.startswith("[") else [p for p in raw.split(os.pathsep) if p]
    if field == "api_keys":
        raw = raw.strip()
        if raw.startswith("["):
            return json.loads(raw)
        return [parse_api_key(s, i) for i, s in enumerate(raw.split(",")) if s.strip()]
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw


def read_config_file(path: str | os.PathLike) -> dict:
    p = Path(path)
    text = p.read_text()
    if p.suffix == ".toml":
        return tomllib.loads(text)
    return json.loads(text)


def load_settings(config: str | os.PathLike | None = None, env: Mapping[str, str] | None = None,
                  **overrides) -> Settings:
    """Config file, then ``CLOSET_*`` environment, then keyword overrides (``None`` values are ignored)."""
    data: dict[str, Any] = {}
    if config is not None:
        data.update(read_config_file(config))
    env = os.environ if env is None else env
    for name in Settings.model_fields:
        key = ENV_PREFIX + name.upper()
        if key in env:
            data[name] = _env_value(name, env[key])
    data.update({k: v for k, v in overrides.items() if v is not None})
    return Settings.model_validate(data)


def resolve_bundle_dirs(entries: list[Path]) -> list[Path]:
    """Bundle folders (holding ``manifest.json``) named directly or found one level below a named folder."""
    roots = list(entries) or [default_bundle_root()]
    out: list[Path] = []
    for root in roots:
        root = Path(root)
        if (root / "manifest.json").is_file():
            out.append(root)
            continue
        if not root.is_dir():
            raise FileNotFoundError(f"bundle path {root} does not exist")
        found = sorted(p for p in root.iterdir() if (p / "manifest.json").is_file())
        if not found:
            raise FileNotFoundError(f"{root} holds no bundle (no manifest.json in it or in its sub-folders)")
        out.extend(found)
    return out
