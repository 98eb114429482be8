"""Ingestion decisions changed after the fact: an upload listed, shown, re-flagged or
removed (``dvse uploads``), the quarantine re-read with today's readers (``dvse
quarantine retry``), a driver erased on request (``dvse drivers erase``).

Every removal goes through ``Lake.release_uploads``: the rows leave every table, the
manifest last, and the uploads' transactions are released, so the same bytes can be
ingested again (exactly once, as any upload). The dataset shards of the removed
trajectories and the quarantine's copy of the removed uploads go too.
"""

from __future__ import annotations

import datetime as dt
import json
import tempfile
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from pipeline.errors import BadValue

if TYPE_CHECKING:
    from flows.upload_service.registry import Registry
    from pipeline.ingest import IngestResult
    from pipeline.lake import Lake
    from pipeline.settings import Settings


def _registry(settings: Settings) -> Registry | None:
    """The upload service's registry, where there is one (never created here)."""
    from flows.upload_service.registry import Registry

    if not settings.uploads.database_url and not settings.workspace.uploads_db.exists():
        return None
    return Registry(settings.resolved_uploads_db)


def resolve_upload(lake: Lake, prefix: str) -> str:
    """The one upload whose hash starts with ``prefix`` (at least 6 hex digits)."""
    if len(prefix) < 6 or any(c not in "0123456789abcdef" for c in prefix.lower()):
        raise BadValue(f"upload {prefix!r}: expected its hash or a prefix of 6+ hex digits")
    found = lake.find_uploads(prefix)
    if len(found) != 1:
        what = "no upload" if not found else f"{len(found)} uploads"
        raise BadValue(f"upload {prefix!r}: {what} of the manifest match (`dvse uploads list`)")
    return found[0]


def list_uploads(settings: Settings, status: str | None = None) -> list[dict]:
    """Every upload of the manifest (sql/upload_list.sql), or those of one status."""
    from pipeline.queries import sql_text

    rows = settings.open_lake().init().connect().sql(sql_text("upload_list")).to_arrow_table()
    out = rows.to_pylist()
    return [r for r in out if status is None or r["status"] == status]


def show_upload(settings: Settings, prefix: str) -> dict:
    """An upload: its manifest row, its trajectories (flags, seconds, the latest split's
    windows of each), its quarantine reason, the sender where the service took it, and
    the rows each lake table holds of it."""
    import pyarrow.compute as pc

    from pipeline import quarantine

    lake = settings.open_lake().init()
    h = resolve_upload(lake, prefix)
    (manifest,) = lake.read("uploads", pc.field("upload_hash") == h).to_pylist()
    _, counts = lake.upload_rows([h])
    latest = lake.latest_split()
    trajectories = (
        lake.connect()
        .sql(
            "SELECT t.trajectory_id, t.segment_index, t.n_seconds, t.n_labeled, "
            "t.evaluation_only, t.training_only, t.simulated, "
            "count(s.split) FILTER (s.split = 'train') AS train_windows, "
            "count(s.split) FILTER (s.split = 'val') AS val_windows, "
            "count(s.split) FILTER (s.split = 'test') AS test_windows "
            "FROM trajectories t LEFT JOIN splits s ON s.trajectory_id = t.trajectory_id "
            "AND s.digest = $digest WHERE t.upload_hash = $h GROUP BY ALL ORDER BY 2",
            params={"h": h, "digest": latest["digest"] if latest else ""},
        )
        .to_arrow_table()
        .to_pylist()
    )
    store = settings.quarantine_store()
    registry = _registry(settings)
    sender = registry.sender(h) if registry is not None else None
    return {
        "upload": manifest,
        "trajectories": trajectories,
        "latest_split": latest["digest"] if latest else None,
        "quarantine": quarantine.reason(store, h)
        if store.exists(f"{h}/{quarantine.REASON}")
        else None,
        "device": sender.device_id if sender is not None else None,
        "rows": counts,
    }


def _assignment(table, skip: set[str]) -> dict[tuple[str, int], str]:
    """(trajectory, start) -> split of a split's windows, those of ``skip`` left out."""
    cols = (table.column(c).to_pylist() for c in ("trajectory_id", "start_sec", "split"))
    return {(t, s): sp for t, s, sp in zip(*cols, strict=True) if t not in skip}


def _windows_by_split(table, tids: set[str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for tid, split in zip(
        table.column("trajectory_id").to_pylist(), table.column("split").to_pylist(), strict=True
    ):
        if tid in tids:
            out[split] = out.get(split, 0) + 1
    return out


def set_flags(settings: Settings, prefix: str, evaluation_only: bool, training_only: bool) -> dict:
    """Re-flag an ingested upload's trajectories (as ``dvse ingest --evaluation-only`` /
    ``--training-only`` would have, or neither) and say what that changes in a split
    made now (the latest split's kind and seed; the stored splits stay as they are, so
    runs trained on them stay reproducible)."""
    import pyarrow.compute as pc

    from pipeline import splits

    if evaluation_only and training_only:
        raise BadValue("an upload is evaluation-only or training-only, not both")
    lake = settings.open_lake().init()
    h = resolve_upload(lake, prefix)
    row = lake.upload_row(h)
    if row is None or row["status"] != "ingested":
        status = row["status"] if row else "not committed"
        raise BadValue(f"upload {h[:12]}: {status}, not ingested: it has no trajectory to flag")
    tids = set(
        lake.read("trajectories", pc.field("upload_hash") == h, ["trajectory_id"])
        .column(0)
        .to_pylist()
    )
    latest = lake.latest_split() or {"kind": "trajectory", "seed": 0}
    kind, seed = latest["kind"], int(latest["seed"])
    before = splits.assign(lake, kind, seed)
    changed = lake.set_flags(h, evaluation_only, training_only)
    after = splits.assign(lake, kind, seed)
    # the windows of other drives that move: a drive leaving or joining the seeded
    # assignment shifts it
    old, new = (_assignment(sp.table, tids) for sp in (before, after))
    others_moved = sum(old.get(k) != v for k, v in new.items()) + len(old.keys() - new)
    return {
        "upload_hash": h,
        "trajectories_changed": changed,
        "flags": {"evaluation_only": evaluation_only, "training_only": training_only},
        "split": {
            "kind": kind,
            "seed": seed,
            "upload_windows_before": _windows_by_split(before.table, tids),
            "upload_windows_after": _windows_by_split(after.table, tids),
            "other_windows_moved": others_moved,
            "digest_before": before.digest,
            "digest_after": after.digest,
        },
    }


def _remove(settings: Settings, hashes: list[str], op: str) -> dict:
    """Remove uploads (every row, shard and quarantined copy of them); returns the
    trajectories and the counts."""
    from model.shards import shard_dir
    from pipeline import atomic, quarantine

    lake = settings.open_lake().init()
    tids, removed = lake.release_uploads(hashes, op=op)
    shards = 0
    root = settings.workspace.shards
    for tid in tids:
        if shard_dir(root, tid).exists():
            atomic.remove_tree(shard_dir(root, tid))
            shards += 1
    store = settings.quarantine_store()
    kept = 0
    for h in hashes:
        if store.exists(f"{h}/{quarantine.REASON}"):
            quarantine.discard(store, h)
            kept += 1
    return {
        "trajectories": tids,
        "rows_removed": removed,
        "rows_left": lake.upload_rows(hashes)[1],
        "dataset_shards_removed": shards,
        "quarantined_copies_removed": kept,
    }


def _vacuum(settings: Settings, removed: dict[str, int]) -> dict[str, int]:
    changed = [t for t, n in removed.items() if n] or ["uploads"]
    deleted = settings.open_lake().vacuum(0, tables=changed)
    return {r["table"]: r["files_deleted"] for r in deleted}


def remove_upload(settings: Settings, prefix: str, vacuum: bool = False) -> dict:
    """``dvse uploads remove``: an upload out of the lake (any status), with its
    trajectories' split and window-error rows, its dataset shards and its quarantined
    copy; ``vacuum`` deletes the replaced files at once (else the next ``dvse lake
    vacuum`` does, and time travel reads them until then)."""
    lake = settings.open_lake().init()
    h = resolve_upload(lake, prefix)
    out = {"upload_hash": h, **_remove(settings, [h], "remove")}
    out["files_deleted"] = _vacuum(settings, out["rows_removed"]) if vacuum else {}
    out["trajectories"] = len(out["trajectories"])
    return out


def erase_driver(settings: Settings, pseudonym: str, vacuum: bool = True) -> dict:
    """A driver's erasure (GDPR Art. 17): every upload of the driver (those holding its
    trajectories, and those its devices sent through the upload service, quarantined
    ones included), with every row of them in every lake table (pipeline.lake.ERASED_BY),
    their dataset shards and quarantined copies, then (``vacuum``) the replaced Parquet
    files, so the bytes are gone and no time travel reads them. Writes an audit record
    to ``<workspace>/erasures/`` that names no one (an id, a time and counts). Returns
    the record."""
    from pipeline import atomic

    ws = settings.workspace.require()
    lake = settings.open_lake().init()
    hashes = set(lake.driver_uploads(pseudonym))
    registry = _registry(settings)
    if registry is not None:
        hashes |= set(registry.hashes_of_driver(pseudonym)) & set(_manifest_or_kept(settings))
    if not hashes:
        raise BadValue(
            f"driver {pseudonym!r}: the lake holds no upload of this pseudonym (as its "
            "trajectories and the upload service show it; or give the account id: --account)"
        )
    done = _remove(settings, sorted(hashes), "erase")
    record = {
        "erasure_id": uuid.uuid4().hex,
        "erased_at": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "uploads": len(hashes),
        "trajectories": len(done["trajectories"]),
        "rows_removed": done["rows_removed"],
        "rows_left": done["rows_left"],
        "dataset_shards_removed": done["dataset_shards_removed"],
        "quarantined_copies_removed": done["quarantined_copies_removed"],
        "files_deleted": _vacuum(settings, done["rows_removed"]) if vacuum else {},
        "vacuumed": vacuum,
    }
    out = ws.root / "erasures" / f"{record['erasure_id']}.json"
    out.parent.mkdir(exist_ok=True)
    atomic.write_bytes(out, json.dumps(record, indent=2).encode())
    return record


def _manifest_or_kept(settings: Settings) -> set[str]:
    from pipeline import quarantine

    held = {r["upload_hash"] for r in list_uploads(settings)}
    return held | set(quarantine.kept(settings.quarantine_store()))


@dataclass(frozen=True)
class Retried:
    upload_hash: str
    was: str  # the reason code it was quarantined for
    result: IngestResult | None  # None: it could not be re-read (``why``)
    why: str | None = None


def quarantined(settings: Settings, reason: str | None = None) -> list[tuple[str, str]]:
    """The quarantine's uploads as ``(hash, reason code)``: those the manifest says are
    quarantined, and those a retry killed midway released (their copy is kept, the
    manifest holds no row of them), of one reason code or all."""
    from pipeline import quarantine

    lake = settings.open_lake().init()
    store = settings.quarantine_store()
    rows = lake.connect().sql("SELECT upload_hash, reason_code FROM quarantine").fetchall()
    found = dict(rows)
    for h in quarantine.kept(store):
        if h not in found and not lake.committed(h):
            found[h] = quarantine.reason(store, h)["reason_code"]
    return sorted((h, c) for h, c in found.items() if reason is None or c == reason)


def retry_quarantine(
    settings: Settings,
    reason: str | None = None,
    evaluation_only: bool = False,
    training_only: bool = False,
    published: bool = False,
    on_result=None,
) -> list[Retried]:
    """Re-read quarantined uploads with today's readers (``dvse quarantine retry``): each
    is restored from its kept copy, released from the lake and ingested again, with the
    sender the upload service knew and the flags given here (a quarantine keeps none).
    One that lands leaves the quarantine; one refused again stays, with its new reason."""
    from pipeline import quarantine
    from pipeline.ingest import Provenance, ingest_path, upload_hash

    lake = settings.open_lake().init()
    store = settings.quarantine_store()
    registry = _registry(settings)
    out = []
    for h, code in quarantined(settings, reason):
        with tempfile.TemporaryDirectory(prefix="dvse-retry-") as d:
            try:
                path = quarantine.restore(store, h, Path(d))
            except (OSError, KeyError, ValueError) as exc:
                out.append(Retried(h, code, None, f"its copy cannot be restored ({exc})"))
                continue
            if upload_hash(path) != h:  # e.g. unreadable: no bytes were kept
                out.append(Retried(h, code, None, "its copy is not the upload's bytes"))
                continue
            sender = registry.sender(h) if registry is not None else None
            provenance = Provenance(
                evaluation_only=evaluation_only,
                training_only=training_only,
                published=published,
                driver_pseudonym=sender.driver_pseudonym if sender else None,
                device_pseudonym=sender.device_pseudonym if sender else None,
            )
            lake.release_uploads([h], op="retry")  # the copy stays until it lands
            res = ingest_path(
                path,
                lake,
                store,
                settings.secret_bytes(),
                settings.ingest,
                provenance=provenance,
            )
        if res.status == "quarantined":
            quarantine.rewrite_reason(store, h, res.reason_code, res.reason, res.source_format)
        elif res.status in ("ingested", "duplicate"):
            quarantine.discard(store, h)
        if registry is not None and sender is not None:
            upload_id = registry.first_with_hash(h)
            registry.finish(
                upload_id, res.status, res.reason_code, res.n_trajectories, was="finished"
            )
        out.append(Retried(h, code, res))
        if on_result is not None:
            on_result(out[-1])
    return out
