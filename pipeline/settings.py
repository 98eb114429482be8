"""Typed settings and the workspace layout.

Resolution order (highest first): explicit overrides (CLI flags), environment
variables (``DVSE_*``; nested fields with ``__``, e.g. ``DVSE_SIMULATE__DRIVERS=8``),
the TOML file (``dvse --settings FILE``, ``DVSE_SETTINGS`` or ``./dvse.toml``), then
defaults.

The workspace is one folder holding all state; :class:`Workspace` is the only code
that knows its layout.
"""

from __future__ import annotations

import os
from contextvars import ContextVar
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field, SecretStr, field_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

from pipeline.constants import RATE, SIM_FORMATS
from pipeline.errors import ConfigError
from pipeline.segment import SegmentConfig
from pipeline.simulate.config import FleetConfig

DEFAULT_CONFIG_FILE = "dvse.toml"


class SimulateSettings(BaseModel):
    """Defaults for ``dvse simulate`` (flags override them)."""

    drivers: int = Field(4, ge=1, description="number of drivers in the fleet")
    hours: float = Field(0.25, gt=0, description="driving hours per driver")
    seed: int = Field(0, ge=0, description="seed of every random choice")
    format: Literal[SIM_FORMATS] = "canonical"
    jobs: int = Field(0, ge=0, description="worker processes (0: one per CPU core)")
    fleet: FleetConfig = Field(default_factory=FleetConfig)


class OrchestrationSettings(BaseModel):
    """How the Prefect flows run their tasks (flows/orchestration.py)."""

    task_runner: Literal["threads", "dask"] = Field(
        "threads", description="threads: one machine; dask: a Dask cluster (prefect-dask)"
    )
    max_workers: int = Field(
        4, ge=1, description="concurrent tasks (threads or local Dask workers)"
    )
    dask_address: str | None = Field(
        None, description="scheduler of an existing Dask cluster; default: a local cluster"
    )
    torch_threads: int | None = Field(
        None, ge=1, description="torch threads per Dask worker; default: cores / max_workers"
    )
    retries: int = Field(2, ge=0, description="retries of a failed ingestion task")
    retry_delay_s: float = Field(5.0, ge=0)
    nightly_metric: str = Field(
        "vel_mae_60s", description="champion/challenger: lower is better, against GNSS"
    )


class S3Settings(BaseModel):
    """An S3-compatible server for an ``s3://`` lake (pipeline.storage); unset fields fall
    back to the standard ``AWS_*`` environment variables."""

    endpoint_url: str | None = Field(
        None, description="e.g. http://seaweedfs:8333 (SeaweedFS, MinIO, Ceph RGW); unset: AWS"
    )
    region: str | None = Field(None, description="default: AWS_REGION, else us-east-1")
    access_key_id: str | None = Field(None, description="default: AWS_ACCESS_KEY_ID")
    secret_access_key: SecretStr | None = Field(None, description="default: AWS_SECRET_ACCESS_KEY")
    allow_http: bool | None = Field(None, description="default: true for an http:// endpoint")


class LakeSettings(BaseModel):
    """Where the lake's Delta tables and the quarantine live, and how ingestion commits."""

    uri: str | None = Field(
        None, description="a folder or s3://bucket/prefix; default: <workdir>/lake"
    )
    quarantine_uri: str | None = Field(
        None, description="rejected uploads' bytes; default: 'quarantine' beside the lake"
    )
    s3: S3Settings = Field(default_factory=S3Settings)
    commit_uploads: int = Field(
        16, ge=1, description="uploads per commit when ingesting a batch (docs/lake.md)"
    )
    commit_megabytes: float = Field(
        512.0, gt=0, description="fewer uploads per commit once their rows reach this size"
    )
    retention_hours: int = Field(
        168, ge=0, description="`dvse lake vacuum` keeps files of the last N hours: time travel"
    )


class UploadSettings(BaseModel):
    """The upload service (``dvse api``, flows/upload_service): where phones' uploads land
    before ingestion, the service's own database, and every device's limits."""

    incoming_uri: str | None = Field(
        None, description="a folder or s3://bucket/prefix; default: <workdir>/incoming"
    )
    s3: S3Settings = Field(
        default_factory=S3Settings, description="its S3 server and key; unset fields: lake.s3's"
    )
    database_url: str | None = Field(
        None, description="devices and uploads (SQLAlchemy URL); default: <workdir>/uploads.db"
    )
    public_url: str | None = Field(
        None,
        description="the service as phones reach it (a local store's part URLs); default: "
        "the address `dvse api` listens on",
    )
    public_s3_url: str | None = Field(
        None, description="the S3 endpoint as phones reach it (presigned URLs); default: s3's"
    )
    max_megabytes: float = Field(512.0, gt=0, description="largest upload a device may send")
    uploads_per_hour: int = Field(60, ge=1, description="uploads a device may start per hour")
    requests_per_minute: int = Field(300, ge=1, description="requests a device may make a minute")
    part_megabytes: float = Field(
        8.0, ge=5.0, description="part size of an upload: what a dropped connection re-sends"
    )
    url_expiry_s: int = Field(3600, ge=10, description="how long an upload's URLs are valid")
    trigger: Literal["inline", "deployment", "none"] = Field(
        "inline",
        description="on complete: ingest in the service (inline), run the Prefect deployment "
        "ingest/ingest for it, or wait for the scheduled ingest (none)",
    )
    keep_originals_hours: int | None = Field(
        None,
        ge=0,
        description="originals move to ingested/ after ingestion and stay this long (unset: "
        "for good, to read them again when a reader changes; 0: removed at once)",
    )


class Settings(BaseSettings):
    """Resolved platform settings."""

    model_config = SettingsConfigDict(
        env_prefix="DVSE_",
        env_nested_delimiter="__",
        extra="forbid",
        validate_default=True,
    )

    workdir: Path = Field(Path("dvse-work"), description="root folder of all state")
    profile: Literal["embedded", "production"] = Field(
        "embedded", description="embedded: local files, SQLite, ephemeral Prefect"
    )
    mlflow_tracking_uri: str | None = Field(
        None, description="default: sqlite:///<workdir>/mlflow.db"
    )
    prefect_api_url: str | None = Field(
        None, description="default: Prefect's ephemeral server with PREFECT_HOME in the workspace"
    )
    secret: SecretStr | None = Field(
        None, description="pseudonymisation key (embedded default: generated in the workspace)"
    )
    simulate: SimulateSettings = Field(default_factory=SimulateSettings)
    ingest: SegmentConfig = Field(default_factory=SegmentConfig)
    orchestration: OrchestrationSettings = Field(default_factory=OrchestrationSettings)
    lake: LakeSettings = Field(default_factory=LakeSettings)
    uploads: UploadSettings = Field(default_factory=UploadSettings)

    @field_validator("workdir")
    @classmethod
    def _expand(cls, v: Path) -> Path:
        return Path(os.path.expanduser(str(v)))

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        toml_file = config_file_path()
        sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
        if toml_file is not None:
            sources.append(TomlConfigSettingsSource(settings_cls, toml_file=toml_file))
        return tuple(sources)

    @property
    def workspace(self) -> Workspace:
        return Workspace(self.workdir)

    def secret_bytes(self) -> bytes:
        from pipeline.anonymize import load_secret

        raw = self.secret.get_secret_value() if self.secret else None
        return load_secret(raw, self.profile, self.workspace.secret_file)

    def s3_options(self, s3: S3Settings | None = None):
        from pipeline.storage import S3Options

        o = s3 or self.lake.s3
        secret = o.secret_access_key.get_secret_value() if o.secret_access_key else None
        return S3Options(o.endpoint_url, o.region, o.access_key_id, secret, o.allow_http)

    def lake_store(self):
        """The lake's storage (pipeline.storage.Store): ``lake.uri``, else the workspace's."""
        from pipeline.storage import Store

        return Store(self.lake.uri or str(self.workspace.lake), self.s3_options())

    def quarantine_store(self):
        """Where rejected uploads are kept: ``lake.quarantine_uri``, else beside the lake."""
        from pipeline.storage import Store

        if self.lake.quarantine_uri:
            return Store(self.lake.quarantine_uri, self.s3_options())
        if self.lake.uri is None:
            return Store(str(self.workspace.quarantine))
        return self.lake_store().sibling("quarantine")

    def open_lake(self):
        """The lake (pipeline.lake.Lake) these settings name."""
        from pipeline.lake import Lake

        return Lake(self.lake_store())

    def incoming_store(self):
        """Where uploads wait for ingestion: ``uploads.incoming_uri``, else the workspace's."""
        from pipeline.storage import Store

        own, lake = self.uploads.s3, self.lake.s3
        merged = S3Settings(  # a field the uploads' server leaves unset is the lake's
            **{k: v if v is not None else getattr(lake, k) for k, v in own}
        )
        uri = self.uploads.incoming_uri or str(self.workspace.incoming)
        return Store(uri, self.s3_options(merged))

    @property
    def resolved_uploads_db(self) -> str:
        return self.uploads.database_url or f"sqlite:///{self.workspace.uploads_db.resolve()}"

    def batching(self):
        from pipeline.ingest import Batching

        return Batching(self.lake.commit_uploads, self.lake.commit_megabytes)

    @property
    def resolved_mlflow_uri(self) -> str:
        return self.mlflow_tracking_uri or f"sqlite:///{self.workspace.mlflow_db.resolve()}"


_SETTINGS_FILE: ContextVar[Path | None] = ContextVar("settings_file", default=None)


def config_file_path(explicit: Path | None = None) -> Path | None:
    """The TOML file in force: ``explicit`` (``dvse --settings``), else
    ``$DVSE_SETTINGS`` (or its older name ``$DVSE_CONFIG``), each of which must exist,
    else ``./dvse.toml`` if present."""
    explicit = explicit or _SETTINGS_FILE.get()
    named = [("--settings", str(explicit))] if explicit else []
    named += [(k, os.environ[k]) for k in ("DVSE_SETTINGS", "DVSE_CONFIG") if os.environ.get(k)]
    if named:
        source, value = named[0]
        path = Path(value)
        if not path.is_file():
            raise ConfigError(f"{source}={value}: no such file (expected a TOML file)")
        return path
    default = Path(DEFAULT_CONFIG_FILE)
    return default if default.is_file() else None


def load_settings(settings_file: Path | None = None, **overrides: Any) -> Settings:
    """Resolve settings (``settings_file``: the TOML file, else as
    :func:`config_file_path` finds one); overrides with value ``None`` are ignored.

    Raises :class:`ConfigError` with one readable line per invalid field.
    """
    from pydantic import ValidationError

    given = {k: v for k, v in overrides.items() if v is not None}
    token = _SETTINGS_FILE.set(settings_file)  # read by settings_customise_sources
    try:
        return Settings(**given)
    except ValidationError as exc:
        src = config_file_path()
        where = f" (from environment, {src} or flags)" if src else " (from environment or flags)"
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()
        )
        raise ConfigError(f"invalid settings{where}: {problems}") from None
    except ConfigError:
        raise
    except Exception as exc:  # malformed TOML, unreadable file
        raise ConfigError(f"cannot read settings: {exc}") from None
    finally:
        _SETTINGS_FILE.reset(token)


WORKSPACE_MARKER = "dvse-workspace.json"  # what makes a folder a workspace (as dbt_project.yml)
# what a workspace made before the marker (2026-12-18) holds: adopted, marker written
_BEFORE_MARKER = ("lake", "runs", "mlflow.db", "secret.key", "uploads.db")


class NotAWorkspace(ConfigError):
    """A command that reads a workspace was pointed at a folder that is not one."""


@dataclass(frozen=True)
class Workspace:
    """The on-disk layout of one workspace; every path of platform state comes from here.
    A workspace is a folder with ``dvse-workspace.json``: only the commands that make one
    on purpose (``dvse init``, ``simulate``, ``ingest``, ``demo``, ``api``) call
    :meth:`ensure`; every other one calls :meth:`require`, which refuses any other
    folder and creates nothing there."""

    root: Path

    @property
    def marker(self) -> Path:
        return self.root / WORKSPACE_MARKER

    @property
    def inbox(self) -> Path:
        return self.root / "inbox"

    @property
    def lake(self) -> Path:
        return self.root / "lake"

    @property
    def quarantine(self) -> Path:
        return self.root / "quarantine"

    @property
    def incoming(self) -> Path:
        """Uploads through the service (``dvse api``) before ingestion."""
        return self.root / "incoming"

    @property
    def uploads_db(self) -> Path:
        return self.root / "uploads.db"

    @property
    def runs(self) -> Path:
        return self.root / "runs"

    @property
    def datasets(self) -> Path:
        return self.root / "datasets"

    @property
    def shards(self) -> Path:
        """The per-second dataset the models read (``dvse dataset build``), at ``RATE``."""
        return self.datasets / f"rate{RATE}"

    @property
    def benchmarks(self) -> Path:
        return self.root / "benchmarks"

    @property
    def mlflow_db(self) -> Path:
        return self.root / "mlflow.db"

    @property
    def mlartifacts(self) -> Path:
        return self.root / "mlartifacts"

    @property
    def secret_file(self) -> Path:
        return self.root / "secret.key"

    @property
    def prefect_home(self) -> Path:
        return self.root / "prefect"

    def folders(self) -> dict[str, Path]:
        return {
            "inbox": self.inbox,
            "lake": self.lake,
            "quarantine": self.quarantine,
            "datasets": self.datasets,
            "runs": self.runs,
            "benchmarks": self.benchmarks,
            "mlartifacts": self.mlartifacts,
            "prefect": self.prefect_home,
        }

    def ensure(self) -> Workspace:
        """Create the workspace: its folders and its marker (idempotent)."""
        import json

        from pipeline import atomic

        try:
            for path in self.folders().values():
                path.mkdir(parents=True, exist_ok=True)
            if not self.marker.is_file():
                atomic.write_bytes(self.marker, json.dumps({"dvse_workspace": 1}).encode())
        except OSError as exc:
            raise ConfigError(f"cannot create workspace {self.root}: {exc.strerror}") from None
        return self

    def exists(self) -> bool:
        """A workspace: its marker, or what one made before the marker holds."""
        return self.marker.is_file() or any((self.root / n).exists() for n in _BEFORE_MARKER)

    def require(self) -> Workspace:
        """The workspace, which must exist already (its folders completed: a copy may
        lack the empty ones); a :class:`NotAWorkspace` (exit 2) for any other folder,
        where nothing is created."""
        if not self.exists():
            what = "does not exist" if not self.root.exists() else "is not a DVSE workspace"
            raise NotAWorkspace(
                f"{self.root} {what} (no {WORKSPACE_MARKER}): `dvse --workdir {self.root} "
                "init` makes one (simulate, ingest and demo make one too), or give the "
                "workspace's own --workdir / DVSE_WORKDIR"
            )
        return self.ensure()
