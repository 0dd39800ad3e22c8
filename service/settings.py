"""Service settings: environment variables ``MVS2D_*`` (pydantic-settings), then flags."""

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from mvs2d_contract.runtime import PRECISIONS, PROVIDERS

PROVIDER_CHOICES = ("auto", *PROVIDERS)
PRECISION_CHOICES = ("auto", *PRECISIONS)


def _one_of(choices: tuple[str, ...]) -> str:
    return f"^({'|'.join(choices)})$"


BUNDLED_MODEL = Path(__file__).resolve().parent / "models" / "mvs2d_scannet_synthetic.onnx"


class Settings(BaseSettings):
    """Every knob of the server, documented in docs/service.md."""

    model_config = SettingsConfigDict(env_prefix="MVS2D_", allow_inf_nan=False)

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535, description="0: any free port")
    model: Path = Field(BUNDLED_MODEL, description="ONNX model file (default: the bundled one)")
    threads: int = Field(0, ge=0, description="onnxruntime intra-op threads; 0 = one per core")
    queue_size: int = Field(8, ge=1, description="requests waiting for inference before 503")
    max_batch: int = Field(1, ge=1, description="requests of one shape per session call (CPU: 1)")
    max_wait_ms: float = Field(5.0, ge=0, description="how long a batch waits to fill")
    request_timeout_s: float = Field(60.0, gt=0, description="a request waiting longer gets 503")
    max_body_bytes: int = Field(64 * 1024 * 1024, gt=0)
    max_pixels: int = Field(4096 * 4096, gt=0, description="per image, checked from the header")
    max_references: int = Field(16, ge=1)
    log_format: str = Field("json", pattern="^(json|text)$")
    provider: str = Field(
        "auto", pattern=_one_of(PROVIDER_CHOICES), description="execution provider (auto: fastest)"
    )
    precision: str = Field(
        "auto",
        pattern=_one_of(PRECISION_CHOICES),
        description="auto: the fastest precision validated for this model on this CPU",
    )
    cache_dir: Path | None = Field(None, description="OpenVINO compiled-model cache directory")
    reference_cache_mb: float = Field(
        256.0,
        ge=0,
        description="memory for reference images' keys reused across requests (0: none kept)",
    )
    drain_seconds: float = Field(30.0, ge=0, description="on SIGTERM, time for in-flight requests")
