"""Ingestion: uploads in, lake rows or quarantine out, exactly once per upload content.

``ingest_path`` handles one upload end to end: hash its bytes (its identity), skip it if
the lake already committed that hash, else detect the format, parse, validate, cut out
the privacy zones, segment, pseudonymise and commit; anything that cannot land is copied
byte for byte to ``quarantine/<hash>/`` with its reason, and committed as quarantined.
Nothing an upload contains can crash a run: unexpected errors quarantine it too.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import hashlib
import json
import os
import traceback
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import atomic
from pipeline.anonymize import device_class, key_fingerprint, pseudonym
from pipeline.errors import DvseError, Rejected, printable
from pipeline.files import copy_as_is, file_kind, hash_file, tree_size
from pipeline.formats import ADAPTERS, READER_VERSIONS, StaleReader, detect, stale_readers
from pipeline.formats.source import Upload, is_side_file, side_file, stem
from pipeline.lake import SCHEMA_VERSION, Lake, sql_text
from pipeline.recording import Recording, Stream
from pipeline.segment import SegmentConfig, bins, labels, segment
from pipeline.validate import Limits, validate


@dataclass(frozen=True)
class Provenance:
    """What the person ingesting a batch says about its uploads (``dvse ingest`` flags)."""

    evaluation_only: bool = False  # no split ever puts these trajectories in train or val
    training_only: bool = False  # every split puts these in train (real labelled drives)
    published: bool = False  # a published data set: no privacy zones (they eat short drives)

    def __post_init__(self) -> None:
        if self.evaluation_only and self.training_only:
            raise ValueError("an upload is evaluation-only or training-only, not both")


@dataclass
class IngestResult:
    path: Path
    upload_hash: str
    status: str  # ingested | duplicate | quarantined | waiting (still being written) | failed
    source_format: str | None = None
    n_trajectories: int = 0
    n_seconds: int = 0
    reason_code: str | None = None
    reason: str | None = None
    dropped: Counter = field(default_factory=Counter)


def upload_hash(path: Path) -> str:
    """SHA-256 identity of an upload's bytes, readable or not."""
    try:
        up = Upload.open(path)
    except Rejected:
        return _raw_hash(path)
    try:
        return up.content_hash()
    finally:
        up.close()


def content_id(rec: Recording) -> str:
    """The recording's identity apart from its bytes: device, start and every cleaned
    sample and fix. Two copies of one recording (CRLF line ends, a trailing newline, a
    ``.DS_Store``, zipped again) parse to the same samples and so the same id."""
    h = hashlib.sha256(b"dvse content v1\0")
    h.update(f"{rec.device_id}\0{rec.start_utc_ms}\0".encode())
    for s in (rec.acc, rec.gyro):
        h.update(np.ascontiguousarray(s.t_ns).tobytes())
        h.update(np.ascontiguousarray(s.xyz, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(rec.gnss.t_ns).tobytes())
    h.update(np.ascontiguousarray(rec.gnss.speed).tobytes())
    return h.hexdigest()


def _snapshot(path: Path) -> tuple:
    """(name, size, mtime) of every entry of an upload, links not followed: what changes
    while an app or a copy is still writing it."""
    if file_kind(path) != "dir":
        with contextlib.suppress(OSError):
            st = path.lstat()
            return ((path.name, st.st_size, st.st_mtime_ns),)
        return ()
    out = []
    for root, _, files in os.walk(path, followlinks=False):
        for f in sorted(files):
            with contextlib.suppress(OSError):
                st = Path(root, f).lstat()
                out.append((os.path.join(root, f), st.st_size, st.st_mtime_ns))
    return tuple(sorted(out))


def _raw_hash(path: Path) -> str:
    """The identity of an upload that cannot be opened: its regular files' bytes and
    every entry's name and kind (links by their target, nothing else read); a 0-byte file
    or a link by its name too, so that two of them are not one duplicate."""
    h = hashlib.sha256()
    kind = file_kind(path)
    h.update(kind.encode() + b"\0")
    if kind == "file":
        hash_file(h, path)
        if path.stat().st_size == 0:
            h.update(os.fsencode(path.name))
    elif kind == "symlink":
        h.update(os.fsencode(path.name) + b"\0" + os.fsencode(os.readlink(path)))
    elif kind == "dir":
        h.update(os.fsencode(path.name) + b"\0")
        for root, dirs, files in sorted(os.walk(path, followlinks=False)):
            for entry in sorted([*dirs, *files]):
                p = Path(root) / entry
                k = file_kind(p)
                h.update(os.fsencode(p.relative_to(path)) + b"\0" + k.encode() + b"\0")
                if k == "file":
                    hash_file(h, p)
    else:
        h.update(os.fsencode(path.name))
    return h.hexdigest()


def discover(paths: Iterable[Path]) -> list[Path]:
    """Uploads named by ``paths``: an upload itself, or a folder of uploads (an inbox)."""
    found: list[Path] = []
    for p in paths:
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such file or folder")
        if p.is_dir() and not _is_upload_dir(p):
            found += sorted(
                c for c in p.iterdir() if not c.name.startswith(".") and not is_side_file(c)
            )
        else:
            found.append(p)
    return found


def _is_upload_dir(p: Path) -> bool:
    try:
        up = Upload.open(p)
    except Rejected:
        return False
    return any(a.sniff(up) for a in ADAPTERS if a.NAME != "gnsslogger")


def _day(rec: Recording) -> str:
    if rec.start_utc_ms is None:
        return "unknown"
    return dt.datetime.fromtimestamp(rec.start_utc_ms / 1000, tz=dt.UTC).strftime("%Y-%m-%d")


def _truth_sidecar(path: Path) -> tuple[Stream, Stream] | None:
    """The simulator's evaluation-only truth: forward speed and phone pose (vector part of
    the unit quaternion ``R_v_p`` with ``w >= 0``)."""
    sidecar = side_file(path, ".truth.parquet")
    if not sidecar.is_file():
        return None
    t = pq.read_table(sidecar, columns=["t_ns", "speed_mps", "q_w", "q_x", "q_y", "q_z"])
    t_ns = t.column("t_ns").to_numpy()
    speed = t.column("speed_mps").to_numpy().astype(np.float64)
    z = np.zeros_like(speed)
    q = np.stack([t.column(c).to_numpy().astype(np.float64) for c in ("q_x", "q_y", "q_z")], -1)
    q *= np.where(t.column("q_w").to_numpy() < 0, -1.0, 1.0)[:, None]
    return Stream(t_ns, np.stack([speed, z, z], axis=-1)), Stream(t_ns, q)


SENSORS = ("acc", "gyro", "mag")


def _coded(codes: np.ndarray, values: list[str]) -> pa.DictionaryArray:
    """A repetitive string column as codes into its few values (written as such to Parquet)."""
    return pa.DictionaryArray.from_arrays(
        pa.array(codes, pa.int32()), pa.array(values, pa.string())
    )


def _tables(
    rec: Recording, h: str, day: str, secret: bytes, cfg: SegmentConfig, provenance: Provenance
):
    pieces = segment(rec, cfg)
    rate = rec.acc.rate_hz()
    driver = pseudonym(secret, "driver", rec.driver_id)
    device = pseudonym(secret, "device", rec.device_id)
    dclass = device_class(rec.frame, rate)
    traj = {
        k: []
        for k in (
            "trajectory_id",
            "upload_hash",
            "day",
            "segment_index",
            "driver_pseudonym",
            "device_pseudonym",
            "device_class",
            "source_format",
            "frame",
            "imu_rate_hz",
            "n_seconds",
            "n_labeled",
            "has_truth",
            "cut_before",
            "cut_after",
            "evaluation_only",
            "training_only",
        )
    }
    imu_parts, gnss_parts, tids = [], [], []
    for pos, piece in enumerate(pieces):
        tid = hashlib.sha256(f"{h}:{piece.index}".encode()).hexdigest()[:20]
        tids.append(tid)
        lab = labels(rec, piece)
        for key, value in (
            ("trajectory_id", tid),
            ("upload_hash", h),
            ("day", day),
            ("segment_index", piece.index),
            ("driver_pseudonym", driver),
            ("device_pseudonym", device),
            ("device_class", dclass),
            ("source_format", rec.source_format),
            ("frame", rec.frame),
            ("imu_rate_hz", rate),
            ("n_seconds", piece.n_seconds),
            ("n_labeled", int(lab["labeled"].sum())),
            ("has_truth", bool(np.isfinite(lab["truth_speed_mps"]).any())),
            ("cut_before", piece.cut_before),
            ("cut_after", piece.cut_after),
            ("evaluation_only", provenance.evaluation_only),
            ("training_only", provenance.training_only),
        ):
            traj[key].append(value)
        for sensor, stream in rec.streams().items():
            idx, rel, sec = bins(stream, piece)
            imu_parts.append(
                {
                    "trajectory_id": np.full(idx.size, pos, dtype=np.int32),
                    "sensor": np.full(idx.size, SENSORS.index(sensor), dtype=np.int32),
                    "t_ns": rel,
                    "sec": sec,
                    "x": stream.xyz[idx, 0].astype(np.float32),
                    "y": stream.xyz[idx, 1].astype(np.float32),
                    "z": stream.xyz[idx, 2].astype(np.float32),
                }
            )
        lab["trajectory_id"] = np.full(piece.n_seconds, pos, dtype=np.int32)
        gnss_parts.append(lab)

    def concat(parts: list[dict], keys: list[str]) -> dict:
        out = {  # each column's parts freed as it is joined: one copy of the table
            k: np.concatenate([p.pop(k) for p in parts]) if parts else np.zeros(0, np.int32)
            for k in keys
        }
        out["trajectory_id"] = _coded(out["trajectory_id"], tids)
        if "sensor" in out:
            out["sensor"] = _coded(out["sensor"], list(SENSORS))
        out["day"] = _coded(np.zeros(len(out["trajectory_id"]), dtype=np.int32), [day])
        return out

    imu = concat(imu_parts, ["trajectory_id", "sensor", "t_ns", "sec", "x", "y", "z"])
    gnss = concat(
        gnss_parts,
        [
            "trajectory_id",
            "sec",
            "labeled",
            "speed_mps",
            "speed_accuracy_mps",
            "horizontal_accuracy_m",
            "fix_offset_ms",
            "truth_speed_mps",
            "truth_qx",
            "truth_qy",
            "truth_qz",
        ],
    )
    for k in (
        "speed_mps",
        "speed_accuracy_mps",
        "horizontal_accuracy_m",
        "truth_speed_mps",
        "truth_qx",
        "truth_qy",
        "truth_qz",
    ):
        gnss[k] = np.asarray(gnss[k], dtype=np.float32)
    return {"trajectories": traj, "imu": imu, "gnss": gnss}, pieces


def _manifest(
    h: str,
    day: str,
    status: str,
    fmt: str | None,
    rec: Recording | None,
    n_traj: int,
    n_sec: int,
    dropped: Counter,
    code=None,
    reason=None,
    content: str | None = None,
) -> dict:
    return {
        "upload_hash": h,
        "day": day,
        "status": status,
        "source_format": fmt,
        "n_acc": len(rec.acc) if rec else 0,
        "n_gyro": len(rec.gyro) if rec else 0,
        "n_mag": len(rec.mag) if rec and rec.mag is not None else 0,
        "n_fixes": len(rec.gnss) if rec else 0,
        "n_trajectories": n_traj,
        "n_seconds": n_sec,
        "n_dropped": int(sum(dropped.values())),
        "dropped": json.dumps(dict(sorted(dropped.items()))),
        "reason_code": code,
        "reason": reason,
        "schema_version": SCHEMA_VERSION,
        "content_id": content,
        "reader_version": READER_VERSIONS.get(fmt) if rec is not None else None,
    }


def anonymous_reason(reason: str, path: Path) -> str:
    """The reason as the lake keeps it: upload names may hold personal data, so they are
    replaced by ``<upload>`` (``quarantine/<hash>/reason.json`` keeps the original)."""
    for name in sorted({path.name, stem(path)}, key=len, reverse=True):
        reason = reason.replace(name, "<upload>")
    return printable(reason)


def _quarantine(
    path: Path, h: str, quarantine_dir: Path, lake: Lake, code: str, reason: str, fmt: str | None
) -> None:
    target = quarantine_dir / h
    if not target.exists():
        with atomic.directory(target) as tmp:
            originals = tmp / "original"
            originals.mkdir()
            not_copied = []
            for p in [path, side_file(path, ".upload.json"), side_file(path, ".truth.parquet")]:
                if file_kind(p) != "missing":
                    left = copy_as_is(p, originals / p.name)
                    not_copied += [f"{p.name}/{x}" if x != "." else p.name for x in left]
            (tmp / "reason.json").write_text(
                json.dumps(
                    {
                        "upload_hash": h,
                        "reason_code": code,
                        "reason": reason,
                        "format": fmt,
                        "original": path.name,
                        "not_copied": not_copied,  # FIFOs, sockets, devices: no bytes
                    },
                    indent=2,
                )
                + "\n"
            )
    kind = {"dir": "dir", "symlink": "symlink"}.get(file_kind(path), "file")
    size = tree_size(path)
    reason = anonymous_reason(reason, path)
    lake.commit(
        h,
        "unknown",
        _manifest(h, "unknown", "quarantined", fmt, None, 0, 0, Counter(), code, reason),
        {
            "quarantine": {
                "upload_hash": [h],
                "day": ["unknown"],
                "reason_code": [code],
                "reason": [reason],
                "original_kind": [kind],
                "original_bytes": [size],
            }
        },
    )


def ingest_path(
    path: Path,
    lake: Lake,
    quarantine_dir: Path,
    secret: bytes,
    cfg: SegmentConfig | None = None,
    limits: Limits | None = None,
    provenance: Provenance | None = None,
) -> IngestResult:
    cfg = cfg or SegmentConfig()
    provenance = provenance or Provenance()
    before = _snapshot(path)
    try:
        h = upload_hash(path)
    except OSError as exc:  # unreadable (permissions, vanished): named by its path
        h = hashlib.sha256(b"unreadable\0" + os.fsencode(path.resolve())).hexdigest()
        reason = f"{path.name}: cannot be read ({type(exc).__name__}: {exc.strerror})"
        _quarantine(path, h, quarantine_dir, lake, "unreadable", reason, None)
        return IngestResult(path, h, "quarantined", reason_code="unreadable", reason=reason)
    if lake.status(h):
        return IngestResult(path, h, "duplicate")
    with lake.lock(h):
        if lake.status(h):  # another process committed it while we waited
            return IngestResult(path, h, "duplicate")
        fmt = None
        try:
            up = Upload.open(path)
            try:
                up.refuse_oversize()
                adapter = detect(up)
                fmt = adapter.NAME
                rec = adapter.read(up)
            finally:
                up.close()
            if rec.truth_speed is None:
                truth = _truth_sidecar(path)
                if truth is not None:
                    rec.truth_speed, rec.truth_pose = truth
            rec = validate(rec, limits)
            if provenance.published:  # after validation: only the privacy zones change
                rec.public_benchmark = True
            day = _day(rec)
            tables, pieces = _tables(rec, h, day, secret, cfg, provenance)
        except Rejected as exc:
            _quarantine(path, h, quarantine_dir, lake, exc.code, str(exc), fmt)
            return IngestResult(path, h, "quarantined", fmt, reason_code=exc.code, reason=str(exc))
        except Exception as exc:  # a bug must not lose the upload or stop the run
            reason = f"internal error: {type(exc).__name__}: {exc}"
            _quarantine(path, h, quarantine_dir, lake, "internal_error", reason, fmt)
            return IngestResult(
                path,
                h,
                "quarantined",
                fmt,
                reason_code="internal_error",
                reason=reason + "\n" + traceback.format_exc(limit=3),
            )
        if _snapshot(path) != before:  # a file still being written: the next run takes it
            return IngestResult(
                path,
                h,
                "waiting",
                fmt,
                reason="it changed while it was read (still being written?); the next run takes it",
            )
        n_sec = sum(p.n_seconds for p in pieces)
        cid = content_id(rec)
        with lake.lock(f"content-{cid}"):  # after the upload's lock, always: no deadlock
            owner = lake.content_owner(cid)
            if owner is not None and owner != h:  # the same recording in other bytes
                reason = (
                    f"the same recording as upload {owner[:12]} (another copy of it: line "
                    "ends, zipping or extra files differ)"
                )
                manifest = _manifest(
                    h, day, "duplicate", fmt, rec, 0, 0, Counter(), None, reason, content=cid
                )
                lake.commit(h, day, manifest, {})
                return IngestResult(path, h, "duplicate", fmt, reason=reason, dropped=rec.dropped)
            lake.claim_content(cid, h)
            manifest = _manifest(
                h, day, "ingested", fmt, rec, len(pieces), n_sec, rec.dropped, content=cid
            )
            lake.commit(h, day, manifest, tables)
        return IngestResult(path, h, "ingested", fmt, len(pieces), n_sec, dropped=rec.dropped)


def stale_uploads(lake: Lake) -> list[StaleReader]:
    """The lake's ingested uploads that an older version of their format's reader read
    (pipeline.formats): data the current reader would read differently."""
    lake.init()
    return stale_readers(lake.connect().sql(sql_text("reader_versions")).fetchall())


def ingest_uploads(
    uploads: Iterable[Path],
    lake: Lake,
    quarantine_dir: Path,
    secret: bytes,
    cfg: SegmentConfig | None = None,
    on_upload: Callable[[Path], None] | None = None,
    on_result: Callable[[IngestResult], None] | None = None,
    provenance: Provenance | None = None,
) -> list[IngestResult]:
    """Ingest each of ``uploads`` (as :func:`discover` lists them), in order; whatever
    one upload does, the others are ingested."""
    uploads = list(uploads)
    _refuse_nested(uploads, lake, quarantine_dir)
    lake.init()
    lake.check_key(key_fingerprint(secret))
    lake.sweep()
    atomic.sweep(quarantine_dir)
    results = []
    for path in uploads:
        if on_upload:
            on_upload(path)
        try:
            res = ingest_path(path, lake, quarantine_dir, secret, cfg, provenance=provenance)
        except Exception as exc:  # even quarantining failed (disk full, permissions)
            res = IngestResult(
                path,
                "",
                "failed",
                reason_code="quarantine_failed",
                reason=anonymous_reason(
                    f"{path.name}: could not be quarantined ({type(exc).__name__}: {exc}); "
                    "it stays in the inbox and the next run tries again",
                    path,
                ),
            )
        results.append(res)
        if on_result:
            on_result(res)
    return results


def _refuse_nested(uploads: list[Path], lake: Lake, quarantine_dir: Path) -> None:
    """A workspace inside an upload would quarantine itself, recursively: refuse."""
    ours = [lake.root.resolve(), quarantine_dir.resolve()]
    for up in uploads:
        top = up.resolve() if file_kind(up) != "symlink" else None
        for p in ours:
            if top is not None and (p == top or top in p.parents):
                raise DvseError(
                    f"{up}: holds this workspace's {p.name} folder ({p}); put the workdir "
                    "outside the inbox (or ingest the uploads one by one)"
                )
