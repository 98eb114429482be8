"""Where the lake and the quarantine live: a local folder or an S3-compatible bucket.

One URI names a place: a local path (the embedded default, ``<workdir>/lake``) or
``s3://bucket/prefix`` on any S3-compatible server (AWS, MinIO, SeaweedFS, Garage, Ceph
RGW), with the endpoint and credentials of :class:`S3Options`. A :class:`Store` hands the
same place to the two libraries that touch it: ``deltalake`` (storage options) for the
lake's tables, and ``pyarrow.fs`` for plain objects (the quarantine's original bytes).
This is the only module that turns settings into either.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass, field
from pathlib import Path

from pipeline import atomic
from pipeline.errors import ConfigError


@dataclass(frozen=True)
class S3Options:
    """How to reach an S3-compatible server; unset fields fall back to the standard
    ``AWS_*`` environment variables, as every S3 client does."""

    endpoint_url: str | None = None  # e.g. http://seaweedfs:8333; None: AWS itself
    region: str | None = None
    access_key_id: str | None = None
    secret_access_key: str | None = field(default=None, repr=False)
    allow_http: bool | None = None  # default: true for an http:// endpoint

    def resolved(self) -> S3Options:
        env = os.environ.get
        endpoint = self.endpoint_url or env("AWS_ENDPOINT_URL_S3") or env("AWS_ENDPOINT_URL")
        return S3Options(
            endpoint_url=endpoint,
            region=self.region or env("AWS_REGION") or env("AWS_DEFAULT_REGION") or "us-east-1",
            access_key_id=self.access_key_id or env("AWS_ACCESS_KEY_ID"),
            secret_access_key=self.secret_access_key or env("AWS_SECRET_ACCESS_KEY"),
            allow_http=self.allow_http
            if self.allow_http is not None
            else bool(endpoint and endpoint.startswith("http://")),
        )


def is_remote(uri: str | Path) -> bool:
    return str(uri).startswith("s3://")


@dataclass(frozen=True)
class Store:
    """A place (folder or bucket prefix), named by its URI."""

    uri: str
    s3: S3Options = field(default_factory=S3Options)

    def __post_init__(self) -> None:
        uri = str(self.uri)
        if "://" in uri and not is_remote(uri):
            scheme = uri.split("://", 1)[0]
            raise ConfigError(
                f"storage URI {uri!r}: scheme {scheme}:// is not supported "
                "(expected a local path or s3://bucket/prefix)"
            )
        if is_remote(uri):
            bucket = uri[len("s3://") :].split("/", 1)[0]
            if not bucket:
                raise ConfigError(f"storage URI {uri!r}: no bucket (expected s3://bucket/prefix)")
            object.__setattr__(self, "uri", uri.rstrip("/"))
        else:
            object.__setattr__(self, "uri", str(Path(uri).expanduser().absolute()))

    @classmethod
    def of(cls, place: str | Path | Store, s3: S3Options | None = None) -> Store:
        if isinstance(place, Store):
            return place
        return cls(str(place), s3 or S3Options())

    @property
    def remote(self) -> bool:
        return is_remote(self.uri)

    @property
    def local_path(self) -> Path | None:
        """The folder, for a local store (``None`` on object storage)."""
        return None if self.remote else Path(self.uri)

    def child(self, *parts: str) -> Store:
        return Store("/".join([self.uri, *parts]), self.s3)

    def sibling(self, name: str) -> Store:
        """The place beside this one (``<workdir>/lake`` -> ``<workdir>/quarantine``)."""
        head, _, tail = self.uri.rpartition("/")
        if not tail or (self.remote and head == "s3:/"):
            raise ConfigError(f"storage URI {self.uri!r}: has no parent to put {name!r} beside")
        return Store(f"{head}/{name}", self.s3)

    def __str__(self) -> str:
        return self.uri

    # ------------------------------------------------------------------ deltalake
    def delta_options(self) -> dict[str, str]:
        """``storage_options`` for deltalake (object_store's keys); empty for a folder.
        Commits on S3 use conditional puts (``If-None-Match``), so no lock service is
        needed."""
        if not self.remote:
            return {}
        o = self.s3.resolved()
        opts = {"AWS_REGION": o.region or "us-east-1"}
        if o.endpoint_url:
            opts["AWS_ENDPOINT_URL"] = o.endpoint_url
        if o.access_key_id:
            opts["AWS_ACCESS_KEY_ID"] = o.access_key_id
        if o.secret_access_key:
            opts["AWS_SECRET_ACCESS_KEY"] = o.secret_access_key
        if o.allow_http:
            opts["AWS_ALLOW_HTTP"] = "true"
        return opts

    # ------------------------------------------------------------------ pyarrow.fs
    def filesystem(self):
        """``(pyarrow filesystem, path of this place in it)``."""
        import pyarrow.fs as pafs

        if not self.remote:
            return pafs.LocalFileSystem(), self.uri
        o = self.s3.resolved()
        kwargs = {"region": o.region}
        if o.endpoint_url:
            scheme, _, host = o.endpoint_url.partition("://")
            kwargs |= {"endpoint_override": host.rstrip("/"), "scheme": scheme or "https"}
        if o.access_key_id and o.secret_access_key:
            kwargs |= {"access_key": o.access_key_id, "secret_key": o.secret_access_key}
        return pafs.S3FileSystem(**kwargs), self.uri[len("s3://") :]

    def exists(self, rel: str = "") -> bool:
        import pyarrow.fs as pafs

        fs, base = self.filesystem()
        path = f"{base}/{rel}" if rel else base
        return fs.get_file_info(path).type != pafs.FileType.NotFound

    def read_bytes(self, rel: str) -> bytes:
        fs, base = self.filesystem()
        with fs.open_input_stream(f"{base}/{rel}") as fh:
            return fh.read()

    def write_bytes(self, rel: str, data: bytes) -> None:
        """One object, whole or not at all: an atomic rename on disk, one PUT on S3."""
        if not self.remote:
            atomic.write_bytes(Path(self.uri) / rel, data)
            return
        fs, base = self.filesystem()
        with fs.open_output_stream(f"{base}/{rel}") as fh:
            fh.write(data)

    def put_file(self, rel: str, local: Path) -> None:
        """Upload a local file as one object (streamed: never read whole)."""
        fs, base = self.filesystem()
        with open(local, "rb") as src, fs.open_output_stream(f"{base}/{rel}") as dst:
            while chunk := src.read(8 << 20):
                dst.write(chunk)

    def delete(self, rel: str) -> None:
        fs, base = self.filesystem()
        with contextlib.suppress(FileNotFoundError, OSError):
            fs.delete_file(f"{base}/{rel}")
