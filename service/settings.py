"""The one settings object of the service, the workers and the service commands.

Read from the environment (``FLIGHTMET_*``) and, when ``FLIGHTMET_SETTINGS_FILE`` names one,
a TOML file (environment wins). Every default suits one machine with no external services:
a SQLite catalog, local files and kombu's SQLAlchemy transport on SQLite as the broker, all
under ``data_dir``. Production sets ``catalog_url`` (PostgreSQL), ``broker_url`` (Redis or
RabbitMQ) and ``storage_url`` (``s3://bucket/prefix`` through fsspec); see docs/service.md.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import Field, model_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)


class Settings(BaseSettings):
    """Everything an operator may set; see docs/service.md for each field."""

    model_config = SettingsConfigDict(env_prefix="FLIGHTMET_", extra="ignore")

    settings_file: Path | None = None
    data_dir: Path = Path("flightmet-data")
    catalog_url: str | None = None
    broker_url: str | None = None
    storage_url: str | None = None
    queue: str = "flightmet"
    aircraft_file: Path | None = Field(None, description="default aircraft.toml for uploads")

    max_upload_bytes: int = 8 * 1024**3
    archive_max_members: int = 10_000
    archive_max_total_bytes: int = 16 * 1024**3
    archive_max_ratio: float = 200.0

    worker_concurrency: int = 2
    worker_max_tasks_per_child: int = 50
    worker_max_memory_per_child_kib: int = 3_000_000
    job_soft_time_limit_s: int = 3000
    job_time_limit_s: int = 3600
    broker_visibility_timeout_s: int = 4000
    max_attempts: int = 3
    retry_backoff_s: float = 5.0
    heartbeat_s: float = 5.0
    #: a job's worker on another host counts as lost after this long without a heartbeat
    #: (on the reaper's own host a dead worker process is seen at the next reaper run)
    stale_after_s: float = 20.0
    reaper_period_s: float = 5.0
    requeue_queued_after_s: float = 300.0
    job_pause_s: float = Field(0.0, description="pause after each stage (fault drills only)")

    nightly_hour_utc: int = Field(2, ge=0, le=23)
    nightly_check_period_s: float = 900.0
    keep_previous_days: float = 7.0

    diagnose: bool = Field(True, description="run the closed-loop diagnosis in every job")
    diagnosis_alpha: float = Field(0.01, gt=0.0, lt=1.0,
                                   description="false-alarm level of the diagnosis")
    diagnosis_workers: int = Field(1, ge=1, description="processes probing the diagnosis' "
                                   "candidates in parallel (1: serial; same diagnosis; "
                                   "forked with os.fork, so also in a Celery pool process)")
    sounding_match_hours: float = 12.0
    sounding_match_km: float = 300.0

    session_secret: str | None = Field(None, description="signs web sessions (default: "
                                       "<data>/session.key); the same on every API host")
    session_max_age_s: int = Field(8 * 3600, gt=0, description="web sign-in lifetime")

    node_name: str | None = Field(None, description="this host's name in job owners "
                                                    "(default: the host name)")
    host: str = "127.0.0.1"
    port: int = 8000
    log_level: str = "INFO"

    @classmethod
    def settings_customise_sources(cls, settings_cls: type[BaseSettings], init_settings,
                                   env_settings, dotenv_settings, file_secret_settings,
                                   ) -> tuple[PydanticBaseSettingsSource, ...]:
        """Init arguments, then the environment, then the TOML file named there."""
        probe = env_settings()
        path = probe.get("settings_file")
        sources = [init_settings, env_settings]
        if path:
            sources.append(TomlConfigSettingsSource(settings_cls, toml_file=Path(path)))
        return tuple(sources)

    @model_validator(mode="after")
    def _check(self) -> Settings:
        if self.broker_visibility_timeout_s <= self.job_time_limit_s:
            raise ValueError("broker_visibility_timeout_s must exceed job_time_limit_s, or a "
                             "Redis broker redelivers a task that is still running")
        if self.job_soft_time_limit_s >= self.job_time_limit_s:
            raise ValueError("job_soft_time_limit_s must be below job_time_limit_s")
        if self.stale_after_s <= 2 * self.heartbeat_s:
            raise ValueError("stale_after_s must be more than twice heartbeat_s")
        self.data_dir = self.data_dir.expanduser().resolve()
        return self

    @property
    def catalog(self) -> str:
        return self.catalog_url or f"sqlite:///{self.data_dir / 'catalog.sqlite'}"

    @property
    def broker(self) -> str:
        return self.broker_url or f"sqla+sqlite:///{self.data_dir / 'broker.sqlite'}"

    @property
    def storage(self) -> str:
        return self.storage_url or (self.data_dir / "store").as_uri()

    @property
    def work_dir(self) -> Path:
        """Local scratch space (uploads in flight, unpacking, processing before publish)."""
        return self.data_dir / "work"

    @property
    def node(self) -> str:
        """This host's name as job owners record it."""
        import socket

        return self.node_name or socket.gethostname()

    @property
    def tmp_dir(self) -> Path:
        """Where archives are unpacked and temporary files go: inside the data folder."""
        return self.work_dir / "tmp"

    def use_tmp_dir(self) -> None:
        """Make this process's temporary files (``tempfile``) go to ``tmp_dir``."""
        import tempfile

        self.tmp_dir.mkdir(parents=True, exist_ok=True)
        tempfile.tempdir = str(self.tmp_dir)

    def child_env(self) -> dict[str, str]:
        """These settings as environment variables, for processes this one starts."""
        out = {"TMPDIR": str(self.tmp_dir)}
        for name, value in self.model_dump(exclude_none=True).items():
            out[f"FLIGHTMET_{name.upper()}"] = str(value)
        return out


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process's settings (read once)."""
    return Settings()
