"""What a run computes: :class:`AnimateOptions`."""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass
class AnimateOptions:
    """What a run computes (all of it enters the fingerprint except the executor settings)."""

    num_points: int = 10_000
    formats: tuple[str, ...] = ("npz",)
    mesh: bool = False
    mesh_depth: int = 8
    max_abs_coordinate: float = 10.0
    max_fit_residual_m: float = 3e-3
    workers: int = 1
    executor: str = "local"  #: "local" | "ray"
    address: str | None = None  #: Ray cluster address (None: start a local Ray)
    threads: int = 0  #: onnxruntime threads per worker (0: the cores shared evenly between the workers)
    up: str | None = None  #: the outputs' up axis, "y" or "z" (None: the input's own, ``MotionInput.up``)
    floor: bool = False  #: move the outputs so the first frame's lowest body vertex is on the ground plane
    labels: bool = False  #: per-point labels (0 body, 1 garment; ``Bundle.point_labels``) in the outputs

    def fingerprint_fields(self) -> dict:
        d = asdict(self)
        for k in ("workers", "executor", "address", "threads"):
            d.pop(k)
        if not d["labels"]:  # a run without labels keeps the fingerprint it had before labels existed
            d.pop("labels")
        d["formats"] = sorted(d["formats"])
        return d

