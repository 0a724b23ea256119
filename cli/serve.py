"""``closet serve``: the REST service under uvicorn (onnxruntime + numpy; no torch is imported)."""

from __future__ import annotations

from pathlib import Path

import typer


def serve(
    host: str = typer.Option(None, help="Bind address (default: 127.0.0.1; use 0.0.0.0 inside a container)."),
    port: int = typer.Option(None, help="Port (default: 8000)."),
    bundle: list[Path] = typer.Option(
        None, "--bundle", "-b", metavar="PATH",
        help="A bundle folder, or a folder of bundle folders; repeatable. Default: every bundle under "
             "closet/export/default (the committed default outfit)."),
    config: Path = typer.Option(None, "--config", "-c", exists=True, dir_okay=False,
                                help="Settings file (.json or .toml, field names as in closet.service.settings). "
                                     "Precedence: config < CLOSET_* environment < options."),
    workers_threads: int = typer.Option(None, help="Batches computed concurrently (threads) (default: 1)."),
    max_batch: int = typer.Option(None, help="Poses per onnxruntime call (micro-batching) (default: 8); 1 disables."),
    max_wait_ms: float = typer.Option(None, help="How long an idle worker waits to fill a batch (default: 5)."),
    max_batch_points: int = typer.Option(None, help="A batch stops growing at this many output points, poses x "
                                                    "points (default: 16384; 0: no cap)."),
    queue_size: int = typer.Option(None, help="Requests waiting for a worker; beyond it: 429 + Retry-After "
                                              "(default: 64)."),
    request_timeout_s: float = typer.Option(None, help="Deadline per request from arrival; beyond it: 504 "
                                                       "(default: 30)."),
    onnx_threads: int = typer.Option(None, help="onnxruntime intra-op threads (default: 0 = onnxruntime's choice)."),
    onnx_spinning: bool = typer.Option(None, "--onnx-spinning/--no-onnx-spinning",
                                       help="Let onnxruntime's idle threads spin: faster on a dedicated machine, "
                                            "much slower when other work shares the cores (default: off)."),
    runtime: str = typer.Option(None, help="onnxruntime or openvino (the openvino extra) (default: onnxruntime)."),
    precision: str = typer.Option(None, help="fp32, bf16, int8 or auto (default: fp32). bf16/int8 run on OpenVINO and are "
                                             "refused unless the bundle's accuracy record (closet calibrate) is within "
                                             "1 mm max / 0.1 mm mean; auto picks the fastest such precision the CPU "
                                             "has dot products for, and logs why."),
    blas_threads: int = typer.Option(None, help="numpy BLAS threads for the joint-transform recovery of vertex "
                                                "inputs (default: 1; 0 = leave as is)."),
    poisson_depth: int = typer.Option(None, help="Default Poisson depth for output=mesh, 6..10 (default: 8)."),
    max_fit_residual_m: float = typer.Option(None, help="Vertex inputs: refuse (422) a mesh whose joint-transform fit "
                                                        "leaves more than this RMS residual in metres (default: 0.003)."),
    api_key: list[str] = typer.Option(
        None, "--api-key", metavar="KEY[:SCOPES]",
        help="Require bearer API keys: KEY or KEY:scope+scope (scopes: infer, read, metrics, admin; default "
             "infer+read+metrics), or sha256:HEX[:scopes]; repeatable. Command lines are visible to other users: "
             "prefer CLOSET_API_KEYS or hashed keys in --config."),
    drain_delay_s: float = typer.Option(None, help="After SIGTERM stay up (not ready) this long before stopping "
                                                   "(default: 0)."),
    shutdown_timeout_s: float = typer.Option(None, help="Budget for finishing in-flight requests at shutdown "
                                                        "(default: 30)."),
    warmup: bool = typer.Option(None, "--warmup/--no-warmup", help="Run each outfit once before reporting ready "
                                                                  "(default: on)."),
    jobs: bool = typer.Option(None, "--jobs/--no-jobs", help="Serve the jobs API /v1/jobs (animating motion "
                                                             "sequences in child processes) (default: on)."),
    jobs_dir: Path = typer.Option(None, help="Folder the jobs live in, one server per folder (default: "
                                             "~/.cache/closet/jobs)."),
    jobs_workers: int = typer.Option(None, help="Jobs run at once, each a child process (default: 1)."),
    jobs_max_frames: int = typer.Option(None, help="Frames per job after resampling; beyond: 422 (default: 9000)."),
    jobs_max_queued: int = typer.Option(None, help="Jobs waiting to run; beyond: 429 (default: 16)."),
    jobs_executor: str = typer.Option(None, help="Where jobs compute their frames: local (the job's child process) or "
                                                 "ray (tasks on the Ray cluster --ray-address; the ray extra) "
                                                 "(default: local)."),
    ray_address: str = typer.Option(None, help="--jobs-executor ray: the cluster, host:port of its head (this machine "
                                               "a node of it), ray://host:port or auto."),
    jobs_ray_workers: int = typer.Option(None, help="--jobs-executor ray: frame tasks one job runs at once (default: "
                                                    "0, as many as the cluster's CPUs hold)."),
    jobs_ray_cpus: int = typer.Option(None, help="--jobs-executor ray: CPUs (and onnxruntime threads) per frame task "
                                                 "(default: 1)."),
    log_level: str = typer.Option(None, help="uvicorn/closet log level (default: info)."),
) -> None:
    """Serve the outfit bundles over HTTP: POST /v1/outfits/{name}/clothe, the KServe/Triton v2 subset under
    /v2, /healthz, /readyz, /metrics; OpenAPI docs at /docs."""
    from closet.service.server import run
    from closet.service.settings import load_settings, parse_api_key

    keys = [parse_api_key(k, i) for i, k in enumerate(api_key)] if api_key else None
    if runtime is not None and runtime.lower() == "openvino":  # before any work
        from closet.export.runtime_openvino import INSTALL_HINT, openvino_version

        if openvino_version() is None:
            typer.echo(f"closet serve: --runtime openvino needs the openvino extra, which is not installed: {INSTALL_HINT}",
                       err=True)
            raise typer.Exit(2)
    try:
        settings = load_settings(
            config, host=host, port=port, bundles=list(bundle) if bundle else None, workers_threads=workers_threads,
            max_batch=max_batch, max_wait_ms=max_wait_ms, max_batch_points=max_batch_points, queue_size=queue_size, request_timeout_s=request_timeout_s,
            onnx_threads=onnx_threads, onnx_spinning=onnx_spinning, blas_threads=blas_threads,
            runtime=runtime.lower() if runtime else None, precision=precision.lower() if precision else None,
            poisson_depth=poisson_depth, max_fit_residual_m=max_fit_residual_m, api_keys=keys, drain_delay_s=drain_delay_s,
            shutdown_timeout_s=shutdown_timeout_s, warmup=warmup, log_level=log_level, jobs_enabled=jobs,
            jobs_dir=jobs_dir, jobs_workers=jobs_workers, jobs_max_frames=jobs_max_frames,
            jobs_max_queued=jobs_max_queued, jobs_executor=jobs_executor.lower() if jobs_executor else None,
            jobs_ray_address=ray_address, jobs_ray_workers=jobs_ray_workers, jobs_ray_cpus=jobs_ray_cpus)
    except ValueError as exc:  # pydantic.ValidationError is a ValueError
        raise typer.BadParameter(str(exc)) from None
    if settings.jobs_enabled and settings.jobs_executor == "ray":  # before any work
        from closet.model.extras import MissingExtra, require

        try:
            require("ray", "closet serve --jobs-executor ray")
        except MissingExtra as exc:
            typer.echo(f"closet serve: {exc}", err=True)
            raise typer.Exit(2) from None
    import os

    # the jobs' child processes load their bundles at the same runtime and precision (Bundle.set_runtime)
    os.environ["CLOSET_RUNTIME"], os.environ["CLOSET_PRECISION"] = settings.runtime, settings.precision
    try:
        run(settings)
    except (FileNotFoundError, ValueError) as exc:  # missing bundles, corrupt bundle (BundleError)
        typer.echo(f"closet serve: {exc}", err=True)
        raise typer.Exit(2) from None


if __name__ == "__main__":  # pragma: no cover - `python -m closet.cli.serve`
    typer.run(serve)
