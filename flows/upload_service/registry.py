"""The upload service's own state: devices (their tokens, stored hashed) and uploads (where
each one stands), in one SQL database: SQLite in the workspace by default
(``<workdir>/uploads.db``), PostgreSQL in the compose stack (``uploads.database_url``).

The lake never sees this database; it holds no raw identifier either: a device is known
by a random id, its driver and device only by their pseudonyms (pipeline.anonymize), and
a token only by its SHA-256 (a token is 32 random bytes: a plain hash cannot be reversed,
as GitHub stores its tokens).
"""

from __future__ import annotations

import hashlib
import secrets
import time
from dataclasses import dataclass

import sqlalchemy as sa

from pipeline.errors import ConfigError

META = sa.MetaData()

DEVICES = sa.Table(
    "devices",
    META,
    sa.Column("device_id", sa.String(32), primary_key=True),
    sa.Column("token_sha256", sa.String(64), nullable=False, unique=True),
    sa.Column("driver_pseudonym", sa.String(64), nullable=False),
    sa.Column("device_pseudonym", sa.String(64), nullable=False),
    sa.Column("label", sa.String(200)),
    sa.Column("created_at", sa.Float, nullable=False),
    sa.Column("revoked_at", sa.Float),
    sa.Column("max_megabytes", sa.Float),  # NULL: the settings' uploads.max_megabytes
    sa.Column("uploads_per_hour", sa.Integer),  # NULL: the settings' uploads.uploads_per_hour
)

UPLOADS = sa.Table(
    "uploads",
    META,
    sa.Column("upload_id", sa.String(40), primary_key=True),
    sa.Column("device_id", sa.String(32), sa.ForeignKey("devices.device_id"), nullable=False),
    sa.Column("created_at", sa.Float, nullable=False),
    sa.Column("expires_at", sa.Float, nullable=False),
    sa.Column("size", sa.BigInteger, nullable=False),
    sa.Column("suffix", sa.String(8), nullable=False),
    sa.Column("part_size", sa.BigInteger, nullable=False),
    sa.Column("multipart_id", sa.String(400)),  # the S3 multipart upload; NULL on a folder
    # created (URLs handed out) -> completing (one complete call joining the parts) ->
    # completed (the object whole, queued) -> ingesting (one worker's, until lease_until)
    # -> finished (ingested, duplicate or quarantined: `status`); or rejected (never queued)
    sa.Column("state", sa.String(16), nullable=False),
    sa.Column("claimed_at", sa.Float),  # when a complete call began joining the parts
    sa.Column("completed_at", sa.Float),
    sa.Column("lease_until", sa.Float),  # an ingesting worker's claim runs out then
    sa.Column("etag", sa.String(100)),
    sa.Column("upload_hash", sa.String(64)),
    sa.Column("hash_claimed_at", sa.Float),  # the first attempt that hashed these bytes
    sa.Column("status", sa.String(16)),
    sa.Column("reason_code", sa.String(40)),
    sa.Column("n_trajectories", sa.Integer),
    sa.Column("finished_at", sa.Float),
    sa.Index("uploads_by_device", "device_id", "created_at"),
    sa.Index("uploads_by_state", "state"),
    sa.Index("uploads_by_hash", "upload_hash"),
)

TOKEN_PREFIX = "dvse_"
OPEN = ("created", "completing")  # an upload whose parts may still arrive


def _ingestable(now: float):
    """Completed, and no worker ingesting it (none, or one whose lease ran out)."""
    st = UPLOADS.c.state
    return (st == "completed") | ((st == "ingesting") & (UPLOADS.c.lease_until < now))


def token_sha256(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


@dataclass(frozen=True)
class Device:
    device_id: str
    driver_pseudonym: str
    device_pseudonym: str
    label: str | None
    created_at: float
    revoked_at: float | None
    max_megabytes: float | None
    uploads_per_hour: int | None


@dataclass(frozen=True)
class UploadRecord:
    upload_id: str
    device_id: str
    created_at: float
    expires_at: float
    size: int
    suffix: str
    part_size: int
    multipart_id: str | None
    state: str
    claimed_at: float | None
    completed_at: float | None
    lease_until: float | None
    etag: str | None
    upload_hash: str | None
    hash_claimed_at: float | None
    status: str | None
    reason_code: str | None
    n_trajectories: int | None
    finished_at: float | None

    @property
    def public_status(self) -> str:
        """What ``GET /v1/uploads/{id}`` says: pending until ingestion decided it."""
        if self.state == "finished":
            return self.status or "pending"
        return "rejected" if self.state == "rejected" else "pending"

    @property
    def open(self) -> bool:
        """Its parts may still arrive (not completed, not rejected)."""
        return self.state in OPEN


class Registry:
    """Devices and uploads; every method is one short transaction (safe from the
    service's threads and from ingestion workers in other processes)."""

    def __init__(self, url: str):
        self.url = url
        kwargs: dict = {"future": True}
        if url.startswith("sqlite"):
            kwargs["connect_args"] = {"timeout": 30, "check_same_thread": False}
        try:
            self.engine = sa.create_engine(url, **kwargs)
        except Exception as exc:  # a malformed URL, a missing driver
            raise ConfigError(f"uploads.database_url {url!r}: {exc}") from None
        if url.startswith("sqlite"):
            sa.event.listen(self.engine, "connect", _sqlite_wal)
        META.create_all(self.engine)

    # ------------------------------------------------------------------------ devices
    def add_device(
        self,
        driver_pseudonym: str,
        device_pseudonym: str,
        device_id: str,
        label: str | None = None,
        max_megabytes: float | None = None,
        uploads_per_hour: int | None = None,
    ) -> str:
        """Register a device; returns its token (shown once, stored only hashed)."""
        token = f"{TOKEN_PREFIX}{secrets.token_urlsafe(32)}"
        with self.engine.begin() as c:
            c.execute(
                DEVICES.insert().values(
                    device_id=device_id,
                    token_sha256=token_sha256(token),
                    driver_pseudonym=driver_pseudonym,
                    device_pseudonym=device_pseudonym,
                    label=label,
                    created_at=time.time(),
                    max_megabytes=max_megabytes,
                    uploads_per_hour=uploads_per_hour,
                )
            )
        return token

    def revoke(self, device_id: str) -> bool:
        with self.engine.begin() as c:
            res = c.execute(
                DEVICES.update()
                .where(DEVICES.c.device_id == device_id, DEVICES.c.revoked_at.is_(None))
                .values(revoked_at=time.time())
            )
        return res.rowcount == 1

    def device_of_token(self, token: str) -> Device | None:
        """The device a token names, unless revoked (``None``: no such token)."""
        if not token.startswith(TOKEN_PREFIX):
            return None
        with self.engine.connect() as c:
            row = c.execute(
                DEVICES.select().where(
                    DEVICES.c.token_sha256 == token_sha256(token), DEVICES.c.revoked_at.is_(None)
                )
            ).first()
        return _device(row) if row else None

    def device(self, device_id: str) -> Device | None:
        with self.engine.connect() as c:
            row = c.execute(DEVICES.select().where(DEVICES.c.device_id == device_id)).first()
        return _device(row) if row else None

    def devices(self) -> list[dict]:
        """Every device with its upload counts (for the operator: ``dvse devices list``)."""
        n = sa.func.count(UPLOADS.c.upload_id)
        q = (
            sa.select(
                DEVICES.c.device_id,
                DEVICES.c.label,
                DEVICES.c.driver_pseudonym,
                DEVICES.c.created_at,
                DEVICES.c.revoked_at,
                n.label("uploads"),
            )
            .select_from(DEVICES.outerjoin(UPLOADS))
            .group_by(DEVICES.c.device_id)
            .order_by(DEVICES.c.created_at)
        )
        with self.engine.connect() as c:
            return [dict(r._mapping) for r in c.execute(q)]

    def uploads_since(self, device_id: str, since: float) -> list[float]:
        """Creation times of a device's uploads since ``since`` (its rate limit)."""
        with self.engine.connect() as c:
            rows = c.execute(
                sa.select(UPLOADS.c.created_at)
                .where(UPLOADS.c.device_id == device_id, UPLOADS.c.created_at >= since)
                .order_by(UPLOADS.c.created_at)
            )
            return [r[0] for r in rows]

    # ------------------------------------------------------------------------ uploads
    def add_upload(self, **values) -> None:
        with self.engine.begin() as c:
            c.execute(UPLOADS.insert().values(state="created", **values))

    def upload(self, upload_id: str) -> UploadRecord | None:
        with self.engine.connect() as c:
            row = c.execute(UPLOADS.select().where(UPLOADS.c.upload_id == upload_id)).first()
        return UploadRecord(**row._mapping) if row else None

    def _move(self, upload_id: str, when, **values) -> bool:
        """One upload from the states ``when`` selects to ``values``, atomically; False
        if it was not in them (another call moved it first)."""
        with self.engine.begin() as c:
            res = c.execute(
                UPLOADS.update().where(UPLOADS.c.upload_id == upload_id, when).values(**values)
            )
        return res.rowcount == 1

    def claim_completion(self, upload_id: str, stale_s: float = 300.0) -> bool:
        """``created`` -> ``completing``: this call joins the parts, no other at once (a
        claim older than ``stale_s``, of a call that died, may be taken over)."""
        now, st = time.time(), UPLOADS.c.state
        dead = (st == "completing") & (UPLOADS.c.claimed_at < now - stale_s)
        return self._move(upload_id, (st == "created") | dead, state="completing", claimed_at=now)

    def release_completion(self, upload_id: str) -> None:
        """A complete call that could not finish (a part missing): ``created`` again."""
        self._move(upload_id, UPLOADS.c.state == "completing", state="created")

    def complete(self, upload_id: str, etag: str) -> bool:
        """``created`` or ``completing`` -> ``completed``; False if done already."""
        return self._move(
            upload_id,
            UPLOADS.c.state.in_(OPEN),
            state="completed",
            completed_at=time.time(),
            etag=etag,
        )

    def claim_ingestion(self, upload_id: str, lease_s: float) -> bool:
        """``completed`` -> ``ingesting`` for ``lease_s`` (or an expired lease taken
        over): one worker ingests an upload at a time, whoever triggered it."""
        now = time.time()
        return self._move(upload_id, _ingestable(now), state="ingesting", lease_until=now + lease_s)

    def release_ingestion(self, upload_id: str) -> None:
        """An attempt that failed: ``completed`` again, for the next one at once."""
        self._move(upload_id, UPLOADS.c.state == "ingesting", state="completed", lease_until=None)

    def reject(self, upload_id: str, reason_code: str) -> None:
        self._move(
            upload_id,
            UPLOADS.c.state.in_(OPEN),
            state="rejected",
            reason_code=reason_code,
            finished_at=time.time(),
        )

    def set_hash(self, upload_id: str, upload_hash: str) -> bool:
        """Record the upload's bytes' hash, before the lake commits them; False if an
        earlier attempt of this upload recorded it already."""
        return self._move(
            upload_id,
            UPLOADS.c.upload_hash.is_(None),
            upload_hash=upload_hash,
            hash_claimed_at=time.time(),
        )

    def first_with_hash(self, upload_hash: str) -> str | None:
        """The upload whose attempt first hashed these bytes."""
        with self.engine.connect() as c:
            row = c.execute(
                sa.select(UPLOADS.c.upload_id)
                .where(UPLOADS.c.upload_hash == upload_hash)
                .order_by(UPLOADS.c.hash_claimed_at, UPLOADS.c.upload_id)
                .limit(1)
            ).first()
        return row[0] if row else None

    def sender(self, upload_hash: str) -> Device | None:
        """The device that sent these bytes first, if they came through the service."""
        upload_id = self.first_with_hash(upload_hash)
        record = self.upload(upload_id) if upload_id is not None else None
        return self.device(record.device_id) if record is not None else None

    def hashes_of_driver(self, driver_pseudonym: str) -> list[str]:
        """The bytes (upload hashes) the driver's devices sent, hashed by an ingestion."""
        with self.engine.connect() as c:
            rows = c.execute(
                sa.select(UPLOADS.c.upload_hash)
                .distinct()
                .join(DEVICES, DEVICES.c.device_id == UPLOADS.c.device_id)
                .where(DEVICES.c.driver_pseudonym == driver_pseudonym)
                .where(UPLOADS.c.upload_hash.is_not(None))
            ).all()
        return sorted(r[0] for r in rows)

    def finish(
        self,
        upload_id: str,
        status: str,
        reason_code: str | None,
        n_trajectories: int,
        was: str = "ingesting",
    ) -> None:
        """The upload's ingestion ended so (``was="finished"``: a quarantine retry's
        new outcome, which the phone's status poll then reads)."""
        self._move(
            upload_id,
            UPLOADS.c.state == was,
            state="finished",
            lease_until=None,
            status=status,
            reason_code=reason_code,
            n_trajectories=n_trajectories,
            finished_at=time.time(),
        )

    def queued(self) -> list[UploadRecord]:
        """Completed uploads no worker is ingesting (none, or its lease ran out: killed),
        oldest first."""
        now = time.time()
        with self.engine.connect() as c:
            rows = c.execute(
                UPLOADS.select().where(_ingestable(now)).order_by(UPLOADS.c.completed_at)
            )
            return [UploadRecord(**r._mapping) for r in rows]

    def by_ids(self, upload_ids: list[str]) -> dict[str, UploadRecord]:
        if not upload_ids:
            return {}
        with self.engine.connect() as c:
            rows = c.execute(UPLOADS.select().where(UPLOADS.c.upload_id.in_(upload_ids)))
            return {r.upload_id: UploadRecord(**r._mapping) for r in rows}

    def stale(self, before: float) -> list[UploadRecord]:
        """Uploads started and never completed whose URLs expired before ``before``."""
        with self.engine.connect() as c:
            rows = c.execute(
                UPLOADS.select().where(UPLOADS.c.state == "created", UPLOADS.c.expires_at < before)
            )
            return [UploadRecord(**r._mapping) for r in rows]


def _device(row) -> Device:
    m = dict(row._mapping)
    m.pop("token_sha256")
    return Device(**m)


def _sqlite_wal(dbapi_conn, _record) -> None:
    """WAL: the service's readers never wait on an ingestion worker's write."""
    cur = dbapi_conn.cursor()
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA busy_timeout=30000")
    cur.close()
