"""Service settings (pydantic-settings, env prefix S2DHAND_), read once by the app factory:
one `Settings` with two nested parts, `Settings.jobs` (JobSettings: re-adaptation) and
`Settings.alarm` (AlarmConfig: the layout-change alarm).

Every limit the service enforces lives here, so a deployment changes them without code:
`S2DHAND_PORT=9000 S2DHAND_MAX_BATCH=8 python -m service`. Each part reads its own flat names
(S2DHAND_MIN_PAIRS, S2DHAND_ALARM_WINDOW; docs/service.md lists them all), so a name means
the same whichever part holds it.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

REPO_ROOT = Path(__file__).resolve().parent.parent
# The shipped bundles (models/bundles/<bundle_id>/), copied into a fresh data dir.
SHIPPED_BUNDLES_DIR = REPO_ROOT / "models" / "bundles"
MiB = 1024 * 1024


class JobSettings(BaseSettings):
    """Re-adaptation jobs (service/adaptation.py); env names S2DHAND_<FIELD>, e.g. S2DHAND_MIN_PAIRS."""

    model_config = SettingsConfigDict(env_prefix="S2DHAND_", frozen=True, extra="ignore")

    runner: str = Field("local", description="local (worker subprocess), queue (separate workers) or ray")
    ray_address: str | None = Field(None,
                                    description="Ray dashboard address for runner=ray, e.g. http://127.0.0.1:8265")
    cancel_deadline_s: float = Field(10.0, gt=0, description="SIGTERM, then SIGKILL after this many seconds")
    resume_interrupted: bool = Field(True, description="on start, re-queue jobs a dead worker left interrupted "
                                                       "(else fail them)")
    min_pairs: int = Field(16, ge=2, description="fewest usable pairs a job accepts")
    max_pairs_bytes: int = Field(512 * MiB, ge=1, description="largest pairs archive, packed and unpacked")
    max_pairs_members: int = Field(20000, ge=2, description="most entries in a pairs archive")
    keep_recent: int = Field(0, ge=0, description="keep the last N request pairs for source=recent (0: off)")
    keep_recent_bytes: int = Field(256 * MiB, ge=1, description="bytes the kept request pairs may use")
    poll_s: float = Field(1.0, gt=0, description="how often finished jobs are looked for")


class AlarmConfig(BaseSettings):
    """The layout-change alarm (service/alarm.py); env names S2DHAND_ALARM_<FIELD>, e.g.
    S2DHAND_ALARM_WINDOW. The 3D route compares the mean rotation of the last `window`
    confident requests with the reference window's; its threshold is at least `noise_z`
    standard errors of the difference of two window means, from the reference window's own
    spread (per-frame rotations 40-80° off make a fixed threshold fire on noise). The 2D
    route (intrinsics known) compares median epipolar errors."""

    model_config = SettingsConfigDict(env_prefix="S2DHAND_ALARM_", frozen=True, extra="ignore")

    window: int = Field(40, ge=5, description="confident requests per alarm statistic")
    readapt: bool = Field(False, description="start a job on the recent pairs when the alarm fires")
    min_confidence: float = Field(0.05, ge=0, description="mean joint confidence (both views) for a request to count")
    threshold_deg: float = Field(8.0, gt=0, description="3D route: least shift of the windows' mean rotation, degrees")
    epipolar_ratio: float = Field(1.6, gt=0,
                                  description="2D route: the recent median error must exceed "
                                              "ratio x reference + margin")
    epipolar_margin_px: float = Field(2.0, ge=0, description="2D route: the margin of that test, px")
    confirm: int = Field(5, ge=1,
                         description="consecutive confident requests over a threshold before the alarm is raised")
    noise_z: float = Field(4.5, ge=0, description="3D route: the threshold in standard errors of the window mean")
    stride_3d: int = Field(4, ge=1,
                           description="the robust window mean (~10 ms) is recomputed every this many requests")
    min_joint_confidence: float = Field(0.0, ge=0,
                                        description="2D route: joints used need this confidence in both views")


class Settings(BaseSettings):
    """Settings of one service process (one camera pair, one active bundle)."""

    model_config = SettingsConfigDict(env_prefix="S2DHAND_", frozen=True, extra="ignore")

    host: str = Field("127.0.0.1", description="address uvicorn binds")
    port: int = Field(8000, ge=0, le=65535, description="port uvicorn binds (0: any free one)")
    data_dir: Path = Field(Path("data/service"),
                           description="bundle store and pointer files; a fresh one starts with the shipped bundle")
    shipped_bundles_dir: Path = Field(SHIPPED_BUNDLES_DIR, description="where a fresh data dir's bundles come from")
    admin_token: SecretStr | None = Field(None, description="bearer token of every change route and of the jobs' "
                                                            "routes; unset: those routes answer 403 admin_disabled")
    log_level: str = "info"

    # Micro-batching (service/batching.py).
    max_batch: int = Field(16, ge=1, description="most pairs in one engine call")
    max_wait_ms: float = Field(4.0, ge=0.0, description="longest a pair waits for others to join its batch")
    adaptive_batching: bool = Field(True, description="wait only while other requests are being decoded "
                                                      "(a lone request is never delayed)")
    max_queue: int = Field(64, ge=1, description="pairs waiting beyond this are refused with 503 and Retry-After")
    retry_after_s: int = Field(1, ge=1, description="Retry-After of a 503 answer")

    # Input limits.
    max_image_bytes: int = Field(8 * MiB, ge=1, description="largest encoded image")
    max_image_pixels: int = Field(4096 * 4096, ge=1, description="largest decoded image (width x height)")
    max_request_bytes: int = Field(40 * MiB, ge=1, description="largest pose request body (batch and base64 included)")
    max_batch_pairs: int = Field(16, ge=1, description="most pairs in one /v1/pose/batch call")

    # Bundle store (service/registry.py).
    max_bundle_bytes: int = Field(256 * MiB, ge=1, description="largest uploaded bundle archive")
    max_unpacked_bytes: int = Field(1024 * MiB, ge=1, description="largest unpacked bundle")
    max_archive_members: int = Field(64, ge=1, description="most files in an uploaded archive")
    keep_bundles: int = Field(5, ge=2, description="retention: bundles kept (the active and previous ones always are)")

    # Streams: the next request's boxes from this one's 2D joints.
    stream_margin: float = Field(1.5, gt=1.0, description="box side = margin x the 2D joints' larger extent")
    stream_ttl_s: float = Field(10.0, gt=0.0, description="a stream unseen for this long is forgotten")
    max_streams: int = Field(1024, ge=1, description="most streams remembered (least recent dropped)")

    # Engine (ONNX Runtime) and shutdown.
    intra_op_threads: int | None = Field(None, ge=1, description="ORT intra-op threads (unset: the engine's default)")
    graceful_timeout_s: float = Field(30.0, gt=0.0, description="on SIGTERM, longest wait for requests in flight")

    # The nested parts: each reads its own S2DHAND_* names when the service's settings are read.
    jobs: JobSettings = Field(default_factory=JobSettings, description="re-adaptation jobs")
    alarm: AlarmConfig = Field(default_factory=AlarmConfig, description="the layout-change alarm")

    @property
    def bundles_dir(self) -> Path:
        return self.data_dir / "bundles"
