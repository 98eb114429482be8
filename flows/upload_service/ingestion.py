"""Ingestion of the service's uploads: one upload by its id (what completing it triggers,
and what the ingest flow maps over a Dask cluster), and the queue the scheduled ingest
catches up on.

Ingesting an upload is idempotent and survives a kill at any point: the lake commits it
exactly once (pipeline.lake, by its content hash), the service's record is finished
after the lake's commit, and the original leaves ``incoming/`` only after that. A rerun
after a kill between the lake's commit and the record finds the hash committed; the
upload that first completed with those bytes owns the lake's decision, any other is a
duplicate.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from flows.upload_service.incoming import Incoming
from flows.upload_service.registry import Registry, UploadRecord
from pipeline.settings import Settings

URL_KEY_CONTEXT = b"dvse upload part urls v1"


def url_key(settings: Settings) -> bytes:
    """The key that signs the local store's part URLs (derived from the platform secret)."""
    import hashlib
    import hmac

    return hmac.new(settings.secret_bytes(), URL_KEY_CONTEXT, hashlib.sha256).digest()


def open_incoming(settings: Settings) -> Incoming:
    u = settings.uploads
    public = u.public_url or "http://127.0.0.1:8000"
    return Incoming(settings.incoming_store(), url_key(settings), public, u.public_s3_url)


def open_registry(settings: Settings) -> Registry:
    if not settings.uploads.database_url:
        settings.workspace.root.mkdir(parents=True, exist_ok=True)
    return Registry(settings.resolved_uploads_db)


LEASE_S = 900.0  # an ingesting worker killed outright: its upload is queued again after this


def ingest_upload_id(upload_id: str, settings: Settings, lease_s: float = LEASE_S) -> dict:
    """Ingest one completed upload of the service; a finished one is reported again, one
    not completed, or that another worker is ingesting, is left alone (``pending``).
    Returns the row the ingest flow reports."""
    registry = open_registry(settings)
    rec = registry.upload(upload_id)
    if rec is None:
        return _row(upload_id, "unknown", reason_code="no_such_upload")
    if not registry.claim_ingestion(upload_id, lease_s):
        return _row(upload_id, rec.public_status, rec)
    try:
        return _ingest_claimed(registry, registry.upload(upload_id), settings)
    except BaseException:  # the next attempt (a retry, the scan) need not wait for the lease
        registry.release_ingestion(upload_id)
        raise


def _ingest_claimed(registry: Registry, rec: UploadRecord, settings: Settings) -> dict:
    from pipeline.ingest import Provenance, ingest_path, upload_hash

    upload_id = rec.upload_id
    device = registry.device(rec.device_id)
    incoming = open_incoming(settings)
    lake = settings.open_lake().init()
    provenance = Provenance(
        driver_pseudonym=device.driver_pseudonym, device_pseudonym=device.device_pseudonym
    )
    with tempfile.TemporaryDirectory(prefix="dvse-upload-") as tmp:
        path = Path(tmp) / f"{upload_id}{rec.suffix}"  # a name no reason could mistake
        incoming.fetch(upload_id, path)
        h = upload_hash(path)
        retried = not registry.set_hash(upload_id, h)  # an earlier attempt hashed it
        res = ingest_path(
            path,
            lake,
            settings.quarantine_store(),
            settings.secret_bytes(),
            settings.ingest,
            provenance=provenance,
        )
    if res.status in ("waiting", "failed"):  # a fetched copy never changes: not decided
        raise RuntimeError(f"upload {upload_id}: ingestion ended {res.status}: {res.reason}")
    status, code, n = res.status, res.reason_code, res.n_trajectories
    if status == "duplicate" and retried and registry.first_with_hash(h) == upload_id:
        # these bytes are this upload's: an earlier attempt of it committed them (killed
        # before the record was finished); the lake's manifest says how they ended
        row = lake.upload_row(h) or {}
        status = row.get("status") or status
        code, n = row.get("reason_code"), int(row.get("n_trajectories") or 0)
    registry.finish(upload_id, status, code, n)
    incoming.move_out(upload_id, keep=settings.uploads.keep_originals_hours != 0)
    return _row(upload_id, status, registry.upload(upload_id), fmt=res.source_format)


def _row(
    upload_id: str, status: str, rec: UploadRecord | None = None, reason_code=None, fmt=None
) -> dict:
    return {
        "upload": upload_id,
        "status": status,
        "format": fmt or "",
        "trajectories": (rec.n_trajectories or 0) if rec else 0,
        "reason_code": (rec.reason_code if rec else reason_code) or "",
    }


@dataclass(frozen=True)
class Scan:
    """What the scheduled ingest found: uploads to ingest (completed, or whole in
    ``incoming/`` whose complete call never recorded it), objects the service never
    handed out, and started uploads whose URLs expired long ago (dropped)."""

    queued: list[str]
    unknown: list[str]
    abandoned: int


def scan(settings: Settings, grace_s: float = 3600.0) -> Scan:
    """One listing of ``incoming/`` (keys, and the ETag recorded for an upload whose
    complete call was lost; no object read) against the service's records: what is new,
    without hashing anything."""
    registry = open_registry(settings)
    incoming = open_incoming(settings)
    objects = incoming.objects()
    records = registry.by_ids(list(objects))
    queued = [r.upload_id for r in registry.queued()]
    unknown = []
    for upload_id, etag in objects.items():
        rec = records.get(upload_id)
        if rec is None:
            unknown.append(upload_id)
        elif rec.open and registry.complete(upload_id, etag):
            queued.append(upload_id)  # whole on the store, its complete call lost
        elif rec.state == "finished":  # decided, killed before it moved out
            incoming.move_out(upload_id, keep=settings.uploads.keep_originals_hours != 0)
    abandoned = 0
    for rec in registry.stale(time.time() - grace_s):
        incoming.abort(rec)
        registry.reject(rec.upload_id, "abandoned")
        abandoned += 1
    if settings.uploads.keep_originals_hours:
        incoming.purge_kept(settings.uploads.keep_originals_hours)
    return Scan(sorted(set(queued)), unknown, abandoned)
