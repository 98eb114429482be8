"""A phone's side of the upload protocol, in Python (the load test's phones, the tests,
and a script standing in for a phone: ``python -m flows.upload_service.client``).

Start, PUT every part that has not arrived (resuming an interrupted upload asks the
service which have), complete, then poll until ingestion decided it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import httpx


class UploadError(Exception):
    def __init__(self, response: httpx.Response):
        try:
            detail = response.json().get("detail")
        except ValueError:
            detail = response.text[:200]
        super().__init__(
            f"{response.request.method} {response.url.path}: {response.status_code} {detail}"
        )
        self.status = response.status_code


class Phone:
    """One device: its token, and an HTTP client to the service."""

    def __init__(self, base_url: str, token: str, timeout: float = 60.0):
        self.base = base_url.rstrip("/")
        self.http = httpx.Client(timeout=timeout, headers={"Authorization": f"Bearer {token}"})
        self.parts = httpx.Client(timeout=timeout)  # part URLs carry their own credential

    def close(self) -> None:
        self.http.close()
        self.parts.close()

    def _ok(self, r: httpx.Response) -> dict:
        if r.status_code >= 400:
            raise UploadError(r)
        return r.json()

    def start(self, path: Path) -> dict:
        body = {"size": path.stat().st_size, "filename": path.name}
        return self._ok(self.http.post(f"{self.base}/v1/uploads", json=body))

    def status(self, upload_id: str) -> dict:
        r = self.http.get(f"{self.base}/v1/uploads/{upload_id}")
        if r.status_code == 429:  # over the device's request rate: wait as told, once
            time.sleep(min(60.0, float(r.headers.get("retry-after", "1"))))
            r = self.http.get(f"{self.base}/v1/uploads/{upload_id}")
        return self._ok(r)

    def send_parts(self, path: Path, started: dict, only: set[int] | None = None) -> int:
        """PUT the parts (``only``: those numbers); returns the bytes sent."""
        sent = 0
        with open(path, "rb") as fh:
            for p in started["parts"]:
                if only is not None and p["part_number"] not in only:
                    continue
                fh.seek(p["offset"])
                data = fh.read(p["length"])
                r = self.parts.put(p["url"], content=data)
                if r.status_code >= 400:
                    raise UploadError(r)
                sent += len(data)
        return sent

    def resume(self, path: Path, started: dict) -> int:
        """Send the parts the service has not received (after a dropped connection)."""
        have = set(self.status(started["upload_id"]).get("parts_received") or [])
        todo = {p["part_number"] for p in started["parts"]} - have
        return self.send_parts(path, started, todo)

    def complete(self, upload_id: str) -> dict:
        return self._ok(self.http.post(f"{self.base}/v1/uploads/{upload_id}/complete"))

    def wait(
        self, upload_id: str, timeout: float = 300.0, every: float = 0.5, most: float = 5.0
    ) -> dict:
        """Poll until decided: every ``every`` s at first, backing off to ``most``."""
        deadline = time.monotonic() + timeout
        while True:
            st = self.status(upload_id)
            if st["status"] != "pending" or time.monotonic() > deadline:
                return st
            time.sleep(every)
            every = min(most, every * 1.5)

    def upload(self, path: Path) -> str:
        started = self.start(path)
        self.send_parts(path, started)
        self.complete(started["upload_id"])
        return started["upload_id"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description="Upload one drive (a zipped export or a GnssLogger .txt) to the DVSE "
        "upload service and wait until it is ingested; prints its status as JSON."
    )
    ap.add_argument("file", type=Path)
    ap.add_argument("--url", default=os.environ.get("DVSE_API_URL", "http://127.0.0.1:8000"))
    ap.add_argument(
        "--token",
        default=os.environ.get("DVSE_DEVICE_TOKEN"),
        help="the device token (dvse devices add) [env DVSE_DEVICE_TOKEN]",
    )
    ap.add_argument("--no-wait", action="store_true", help="do not wait for ingestion")
    args = ap.parse_args(argv)
    if not args.token:
        ap.error("--token (or DVSE_DEVICE_TOKEN) is needed")
    phone = Phone(args.url, args.token)
    try:
        upload_id = phone.upload(args.file)
        st = phone.status(upload_id) if args.no_wait else phone.wait(upload_id)
    except (UploadError, httpx.HTTPError, OSError) as exc:
        print(f"upload: error: {exc}", file=sys.stderr)
        return 1
    finally:
        phone.close()
    print(json.dumps(st))
    return 0


if __name__ == "__main__":
    sys.exit(main())
