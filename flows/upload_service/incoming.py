"""``incoming/``: where a phone's upload lands, part by part, before ingestion.

Every upload is a multipart upload: the phone PUTs each part (``uploads.part_megabytes``)
to a URL the service hands out, then calls complete. A dropped connection costs one part:
the phone asks which parts arrived and sends the rest (S3's own resumable upload, the
protocol every S3 client library speaks; no tus server to run beside the store).

- On S3 the URLs are presigned ``UploadPart`` URLs: the bytes go straight to the object
  store, never through the service; complete is ``CompleteMultipartUpload``.
- On a local folder (the embedded default) the service signs its own part URLs (HMAC of
  upload, part and expiry) and accepts the bytes itself, streamed to ``.parts/<id>/``;
  complete joins them into ``<id>`` by an atomic rename.

Either way the service checks every part at complete (present, of its declared length,
written before its URL expired) whether or not the server enforced it, and the whole
object appears under ``incoming/<id>`` at once, or not at all.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from pipeline import atomic
from pipeline.storage import Store

PARTS = ".parts"


class Refused(Exception):
    """An upload that cannot be completed: ``status`` is the HTTP status to answer."""

    def __init__(self, status: int, code: str, message: str):
        super().__init__(message)
        self.status, self.code = status, code


@dataclass(frozen=True)
class Part:
    number: int
    offset: int
    length: int
    url: str


def part_layout(size: int, part_size: int) -> list[tuple[int, int, int]]:
    """``(number, offset, length)`` of each part; an empty upload has one empty part."""
    n = max(1, -(-size // part_size))
    return [(i + 1, i * part_size, min(part_size, size - i * part_size)) for i in range(n)]


class PartWriter:
    """One part of a local upload, streamed to disk: refused (413) once it passes its
    length, and there whole (an atomic rename at :meth:`commit`) or not at all."""

    def __init__(self, folder: Path, number: int, length: int):
        folder.mkdir(parents=True, exist_ok=True)
        self.folder, self.number, self.length, self.got = folder, number, length, 0
        self.tmp = folder / f".{number}.{os.getpid()}.{time.monotonic_ns()}"
        self.fh = open(self.tmp, "wb")  # noqa: SIM115 (closed by commit or discard)

    def write(self, chunk: bytes) -> None:
        self.got += len(chunk)
        if self.got > self.length:
            self.discard()
            raise Refused(413, "too_large", f"part {self.number} is over its {self.length} bytes")
        self.fh.write(chunk)

    def commit(self) -> None:
        if self.got != self.length:
            self.discard()
            raise Refused(
                400, "short_part", f"part {self.number}: {self.got} bytes, expected {self.length}"
            )
        self.fh.flush()
        os.fsync(self.fh.fileno())
        self.fh.close()
        os.replace(self.tmp, self.folder / str(self.number))

    def discard(self) -> None:
        self.fh.close()
        self.tmp.unlink(missing_ok=True)


class Incoming:
    """The incoming area on a store; ``url_key`` signs the local store's part URLs."""

    def __init__(self, store: Store, url_key: bytes, public_url: str, public_s3: str | None):
        self.store = store
        self.url_key = url_key
        self.public_url = public_url.rstrip("/")
        self.public_s3 = public_s3

    # ----------------------------------------------------------------------- S3 side
    def _s3(self, public: bool = False):
        import boto3
        from botocore.config import Config

        o = self.store.s3.resolved()
        endpoint = (self.public_s3 or o.endpoint_url) if public else o.endpoint_url
        return boto3.client(
            "s3",
            endpoint_url=endpoint,
            region_name=o.region,
            aws_access_key_id=o.access_key_id,
            aws_secret_access_key=o.secret_access_key,
            config=Config(signature_version="s3v4", s3={"addressing_style": "path"}),
        )

    def _bucket_key(self, rel: str) -> tuple[str, str]:
        bucket, _, prefix = self.store.uri[len("s3://") :].partition("/")
        return bucket, f"{prefix}/{rel}" if prefix else rel

    # ------------------------------------------------------------------------- start
    def start(self, upload_id: str, size: int, part_size: int, expires_at: float):
        """Open the upload: ``(multipart id or None, its parts with their URLs)``."""
        layout = part_layout(size, part_size)
        expires_in = max(1, int(expires_at - time.time()))
        if self.store.remote:
            bucket, key = self._bucket_key(upload_id)
            mp = self._s3().create_multipart_upload(Bucket=bucket, Key=key)["UploadId"]
            signer = self._s3(public=True)
            parts = [
                Part(
                    n,
                    off,
                    ln,
                    signer.generate_presigned_url(
                        "upload_part",
                        Params={  # the length is signed: a server refuses other sizes
                            "Bucket": bucket,
                            "Key": key,
                            "UploadId": mp,
                            "PartNumber": n,
                            "ContentLength": ln,
                        },
                        ExpiresIn=expires_in,
                    ),
                )
                for n, off, ln in layout
            ]
            return mp, parts
        exp = int(expires_at)
        parts = [
            Part(
                n,
                off,
                ln,
                f"{self.public_url}/v1/uploads/{upload_id}/parts/{n}"
                f"?expires={exp}&signature={self.signature(upload_id, n, exp)}",
            )
            for n, off, ln in layout
        ]
        return None, parts

    def signature(self, upload_id: str, number: int, expires: int) -> str:
        msg = f"dvse part url v1\0{upload_id}\0{number}\0{expires}".encode()
        return hmac.new(self.url_key, msg, hashlib.sha256).hexdigest()

    def check_url(self, upload_id: str, number: int, expires: int, signature: str) -> None:
        """A local part URL: signed by this service and not expired (else 403)."""
        good = self.signature(upload_id, number, expires)
        if not hmac.compare_digest(good, signature):
            raise Refused(403, "bad_signature", "the part URL's signature does not match")
        if time.time() > expires:
            raise Refused(403, "expired", "the part URL has expired; start a new upload")

    # ---------------------------------------------------- the local store's part PUT
    def _parts_dir(self, upload_id: str) -> Path:
        return self.store.local_path / PARTS / upload_id

    def part_writer(self, upload_id: str, number: int, length: int) -> PartWriter:
        return PartWriter(self._parts_dir(upload_id), number, length)

    # ---------------------------------------------------------------------- received
    def received(self, upload_id: str, multipart_id: str | None) -> dict[int, tuple]:
        """``{part number: (size, last modified, ETag)}`` of the parts that arrived (no
        ETag on a local store)."""
        if self.store.remote:
            bucket, key = self._bucket_key(upload_id)
            s3, out, marker = self._s3(), {}, 0
            while True:
                page = s3.list_parts(
                    Bucket=bucket, Key=key, UploadId=multipart_id, PartNumberMarker=marker
                )
                for p in page.get("Parts", []):
                    out[p["PartNumber"]] = (p["Size"], p["LastModified"].timestamp(), p["ETag"])
                if not page.get("IsTruncated"):
                    return out
                marker = page["NextPartNumberMarker"]
        folder = self._parts_dir(upload_id)
        if not folder.is_dir():
            return {}
        out = {}
        for f in folder.iterdir():
            if f.name.isdigit():
                st = f.stat()
                out[int(f.name)] = (st.st_size, st.st_mtime, None)
        return out

    # ---------------------------------------------------------------------- complete
    def complete(self, rec) -> str:
        """Check every part and join them into ``incoming/<id>``; returns its ETag.
        Raises :class:`Refused` (and drops the parts) for a part that is missing (400:
        the phone may still send it), too large (413) or written after expiry (403)."""
        got = self.received(rec.upload_id, rec.multipart_id)
        for n, _, length in part_layout(rec.size, rec.part_size):
            if n not in got:
                raise Refused(400, "missing_part", f"part {n} has not arrived; send it first")
            size, modified, _ = got[n]
            if size > length:
                self.abort(rec)
                raise Refused(413, "too_large", f"part {n} is {size} bytes, over its {length}")
            if size != length:
                raise Refused(400, "short_part", f"part {n} is {size} bytes, expected {length}")
            if modified > rec.expires_at + 1:
                self.abort(rec)
                raise Refused(403, "expired", f"part {n} arrived after the upload's URLs expired")
        if self.store.remote:
            bucket, key = self._bucket_key(rec.upload_id)
            s3 = self._s3()
            parts = [  # exactly the parts checked above, by their ETags
                {"PartNumber": n, "ETag": got[n][2]}
                for n, _, _ in part_layout(rec.size, rec.part_size)
            ]
            out = s3.complete_multipart_upload(
                Bucket=bucket, Key=key, UploadId=rec.multipart_id, MultipartUpload={"Parts": parts}
            )
            return out["ETag"].strip('"')
        folder = self._parts_dir(rec.upload_id)
        target = self.store.local_path / rec.upload_id
        h = hashlib.md5(usedforsecurity=False)
        with atomic.file(target) as tmp, open(tmp, "wb") as dst:
            for n, _, _ in part_layout(rec.size, rec.part_size):
                with open(folder / str(n), "rb") as src:
                    while chunk := src.read(1 << 20):
                        h.update(chunk)
                        dst.write(chunk)
        shutil.rmtree(folder, ignore_errors=True)
        return h.hexdigest()

    def abort(self, rec) -> None:
        """Drop an upload's parts (a refused or abandoned one)."""
        if self.store.remote:
            import botocore.exceptions

            bucket, key = self._bucket_key(rec.upload_id)
            with contextlib.suppress(botocore.exceptions.ClientError):  # completed, aborted
                self._s3().abort_multipart_upload(Bucket=bucket, Key=key, UploadId=rec.multipart_id)
            return
        shutil.rmtree(self._parts_dir(rec.upload_id), ignore_errors=True)

    # --------------------------------------------------- what ingestion reads of it
    def objects(self) -> dict[str, str]:
        """``{upload id: ETag}`` of the whole uploads waiting here: one listing, no
        object read (what the scheduled ingest compares with the service's records)."""
        if self.store.remote:
            bucket, prefix = self._bucket_key("")
            out = {}
            for page in (
                self._s3().get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=prefix)
            ):
                for o in page.get("Contents", []):
                    name = o["Key"][len(prefix) :]
                    if name and "/" not in name:  # not a folder marker
                        out[name] = o["ETag"].strip('"')
            return out
        root = self.store.local_path
        if not root.is_dir():
            return {}
        return {
            p.name: f"{p.stat().st_size}-{p.stat().st_mtime_ns}"
            for p in root.iterdir()
            if p.is_file() and not p.name.startswith(".")
        }

    def fetch(self, upload_id: str, dest: Path) -> None:
        """Copy ``incoming/<id>`` to a local file (streamed)."""
        fs, base = self.store.filesystem()
        with fs.open_input_stream(f"{base}/{upload_id}") as src, open(dest, "wb") as dst:
            while chunk := src.read(8 << 20):
                dst.write(chunk)

    def move_out(self, upload_id: str, keep: bool) -> None:
        """Out of ``incoming/`` once the lake decided it: to ``ingested/<id>`` beside it
        (``keep``: the retention setting), else removed."""
        if keep:
            fs, base = self.store.filesystem()
            kept = self.store.sibling("ingested")
            kfs, kbase = kept.filesystem()
            kfs.create_dir(kbase, recursive=True)
            fs.copy_file(f"{base}/{upload_id}", f"{kbase}/{upload_id}")
        self.store.delete(upload_id)

    def purge_kept(self, older_than_hours: float) -> int:
        """Remove originals kept under ``ingested/`` for longer than the retention."""
        import pyarrow.fs as pafs

        kept = self.store.sibling("ingested")
        fs, base = kept.filesystem()
        try:
            selector = pafs.FileSelector(base, allow_not_found=True, recursive=True)
            infos = fs.get_file_info(selector)
        except OSError:
            return 0
        cutoff = time.time() - older_than_hours * 3600
        n = 0
        for info in infos:
            if info.type == pafs.FileType.File and info.mtime and info.mtime.timestamp() < cutoff:
                fs.delete_file(info.path)
                n += 1
        return n
