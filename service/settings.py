"""All configuration, from the environment (prefix ``DBSTEREO_``). The README table is
generated from this class's fields: one source of truth."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from dbstereo.shapes import parse_hw

DEFAULT_STORE = Path(__file__).resolve().parent.parent / "model_store"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="DBSTEREO_", env_file=None, extra="ignore")

    model_store: Path = Field(DEFAULT_STORE, description="Folder of models: NAME/model.onnx + NAME/model.json")
    default_model: str = Field("dbstereo-tiny", description="Model used when a request names none")
    default_quality: Literal["fast", "balanced", "best"] = Field(
        "balanced", description="Quality profile used when a request names none (GET /v1/models lists each model's); "
        "a model that does not offer it runs balanced")
    providers: list[str] = Field(
        ["CPUExecutionProvider"],
        description="onnxruntime execution providers in order of preference (JSON list), e.g. "
        '["TensorrtExecutionProvider","CUDAExecutionProvider","CPUExecutionProvider"]',
    )
    tensorrt_cache_dir: Path = Field(Path("/tmp/dbstereo-trt-cache"), description="TensorRT engine cache")
    wide_range: bool = Field(
        True, description="Run each model's wide-range pass where its manifest has one (a second pass at half "
        "resolution that reaches twice the disparity range and fixes near surfaces; a third to two fifths more time on CPU). "
        "false: one pass, disparities capped at the model's max_disparity")
    intra_op_threads: int = Field(0, ge=0, description="onnxruntime intra-op threads; 0 = from CPU quota/affinity")
    host: str = Field("0.0.0.0", description="Bind address of `dbstereo serve`")
    port: int = Field(8000, ge=1, le=65535, description="Port of `dbstereo serve`")

    max_body_bytes: int = Field(64 * 1024 * 1024, gt=0, description="Request body cap, enforced while it streams in")
    max_pixels: int = Field(4096 * 3072, gt=0, description="Per-image pixel cap, read from the header before decoding")
    max_side_limit: int = Field(8192, gt=0, description="Largest accepted image side in pixels")
    max_jpeg_scans: int = Field(
        64, ge=1, description="Most scans in a (progressive) JPEG, counted before decoding: bounds decode time")
    max_work_pixels: int = Field(
        1280 * 960, gt=0, description="Pairs larger than this are downscaled for inference (as max_side does) and "
                                      "answered at their input size: bounded time and memory")
    max_queued_pixels: int = Field(
        16 * 640 * 480, gt=0, description="Admission budget per model: padded pixels queued or in flight; beyond it "
                                         "503 queue-full, decided from the image headers before decoding")
    max_upload_bytes: int = Field(
        256 * 1024 * 1024, gt=0, description="Request bodies buffered at once, all requests together; beyond it 503")
    body_timeout_s: float = Field(
        20.0, gt=0, description="Whole request body must arrive within this; else 408 and the connection closes")
    header_timeout_s: float = Field(
        10.0, gt=0, description="Request headers must arrive within this of the connection opening (or of the "
                                "first byte of a keep-alive request); else the connection closes")
    max_connections: int = Field(
        256, ge=1, description="Open HTTP connections at once; beyond it new ones get 503 and are closed")

    write_timeout_s: float = Field(
        30.0, gt=0, description="A connection whose client reads nothing of its answer for this long is closed")
    max_unsent_bytes: int = Field(
        256 * 1024 * 1024, gt=0, description="Bytes of answers waiting for their clients to read them, all connections "
                                             "together; the answer that would pass it closes its connection")
    max_oip_json_bytes: int = Field(
        4 * 1024 * 1024, gt=0, description="Largest JSON part of an Open Inference Protocol request (parsing it holds "
        "the interpreter: kept small enough to be instant); larger tensors go in the binary part")
    max_json_output_values: int = Field(
        4 * 1024 * 1024, gt=0, description="Most output values an Open Inference Protocol answer may carry as JSON "
        "text (about 10 bytes each); larger answers must ask for binary_data_output")
    max_batch: int | None = Field(
        None, ge=1, description="Most pairs in one inference batch; unset: 1 on the CPU provider (it runs each pair "
        "of a batch alone, so batching there only makes pairs wait for each other and costs throughput), 4 on GPU "
        "providers")
    max_batch_pixels: int = Field(4 * 640 * 480, gt=0, description="Most padded pixels in one batch")
    max_wait_ms: float = Field(
        2.0, ge=0, description="Longest a batch waits to fill while another batch is in flight (engine_slots > 1)")
    engine_slots: int = Field(1, ge=1, description="Batches in flight at once per model (1 on CPU)")
    queue_size: int = Field(32, ge=1, description="Queued pairs per model; beyond it: 503 queue-full")
    retry_after_s: int = Field(1, ge=1, description="Retry-After on 503 queue-full")
    request_timeout_ms: float = Field(30000, gt=0, description="Default deadline; X-Request-Timeout-Ms may shorten it")
    codec_threads: int = Field(2, ge=1, description="Threads decoding and encoding images beside inference")
    warmup_shapes: list[str] = Field(["480x640"], description="HxW shapes run once per model before ready (the "
                                                              "rigs' image sizes are warmed up too)")
    arena_adopt_after: int = Field(3, ge=0, description="A padded size larger than the warmed-up ones keeps its "
                                                        "memory once it came back this often in the last 64 runs "
                                                        "(0: never; other large runs give their memory back)")
    arena_adopt_max_shape: str = Field("800x1280", description="HxW: the largest size that may be adopted")

    max_streams: int = Field(16, ge=1, description="Open /v1/stream sessions at once; beyond it a new one is closed "
                                                   "with 1013 (try again later)")
    stream_idle_s: float = Field(30.0, gt=0, description="A stream that sends no frame (or no opening) for this long, "
                                                         "with none waiting or being answered, is closed (1000, idle)")

    api_keys_file: Path | None = Field(
        None, description="API keys (service/access.py: names, sha256 hashes, limits); unset: no keys, every route "
                          "open. Re-read when it changes or on SIGHUP")
    rigs_dir: Path | None = Field(
        None, description="Camera rigs loaded at startup: NAME.json, NAME.yaml/.xml (OpenCV M1, D1, M2, D2, R, T, "
                          "image_size) or NAME/left.yaml + NAME/right.yaml (ROS camera_info)")
    rectify_cache_bytes: int = Field(64 * 1024 * 1024, gt=0,
                                     description="Rectification maps kept, all calibrations together (LRU)")
    min_depth_disparity: float = Field(0.5, gt=0, description="Disparity (px) under which depth is invalid")
    keep_alive_s: int = Field(75, ge=1, description="HTTP keep-alive; keep it above the load balancer's idle timeout")
    drain_delay_s: float = Field(2.0, ge=0, description="After SIGTERM: readiness 503 this long before closing")
    graceful_timeout_s: int = Field(30, ge=1, description="After SIGTERM: most time to finish in-flight requests")

    @field_validator("warmup_shapes", "arena_adopt_max_shape")
    @classmethod
    def _shapes(cls, v: list[str] | str) -> list[str] | str:
        for s in [v] if isinstance(v, str) else v:
            parse_hw(s)
        return v


def settings_table() -> str:
    """The README's configuration table, generated from the fields above."""
    import json

    rows = ["| variable | default | meaning |", "| --- | --- | --- |"]
    for name, f in Settings.model_fields.items():
        default = f.default
        if isinstance(default, Path):
            shown = "`<repo>/model_store`" if default == DEFAULT_STORE else f"`{default}`"
        elif isinstance(default, list):
            shown = f"`{json.dumps(default)}`"
        else:
            shown = f"`{default}`"
        rows.append(f"| `DBSTEREO_{name.upper()}` | {shown} | {f.description} |")
    return "\n".join(rows)


if __name__ == "__main__":
    print(settings_table())
