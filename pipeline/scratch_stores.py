"""Scratch places for benchmark lakes: a temporary folder and, when asked, a real S3 server
on 127.0.0.1 (moto's ``moto.server``, a dev dependency, in a process of its own), each
handing out new, empty lake and quarantine URIs. Used by benchmarks/performance/bench_lake.py
and bench_upload.py.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SECRET = b"bench-secret-0123456789abcdef-0123456789"  # the benchmarks' ingestion secret


class Stores:
    """The backends: a temporary folder, and (unless left out) an S3 server."""

    def __init__(self, backends: list[str]) -> None:
        self.base = Path(tempfile.mkdtemp(prefix="dvse-bench-lake-"))
        self.server = None
        if "s3" in backends:  # its own process: a server thread would share our GIL
            import socket
            import urllib.request

            with socket.socket() as sock:
                sock.bind(("127.0.0.1", 0))
                port = sock.getsockname()[1]
            self.endpoint = f"http://127.0.0.1:{port}"
            self.server = subprocess.Popen(
                [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            for _ in range(100):
                try:
                    urllib.request.urlopen(self.endpoint, timeout=1)
                    break
                except OSError:
                    time.sleep(0.1)
        self._n = 0

    def s3(self):
        from pipeline.storage import S3Options

        return S3Options(self.endpoint, "us-east-1", "bench", "bench-secret")

    def env(self) -> dict:
        if self.server is None:
            return {}
        return {
            "AWS_ENDPOINT_URL": self.endpoint,
            "AWS_ACCESS_KEY_ID": "bench",
            "AWS_SECRET_ACCESS_KEY": "bench-secret",
            "AWS_REGION": "us-east-1",
        }

    def new(self, backend: str) -> tuple[str, str]:
        """A new, empty place: (lake URI, quarantine URI)."""
        self._n += 1
        if backend == "local":
            d = self.base / f"w{self._n}"
            return str(d / "lake"), str(d / "quarantine")
        import boto3

        bucket = f"bench-{os.getpid()}-{self._n}"
        boto3.client(
            "s3",
            endpoint_url=self.endpoint,
            aws_access_key_id="bench",
            aws_secret_access_key="bench-secret",
            region_name="us-east-1",
        ).create_bucket(Bucket=bucket)
        return f"s3://{bucket}/lake", f"s3://{bucket}/quarantine"

    def upload(self, local: str, uri: str) -> None:
        """Copy a local folder (a lake) to an s3:// URI, file for file."""
        import pyarrow.fs as pafs

        from pipeline.storage import Store

        fs, base = Store(uri, self.s3()).filesystem()
        pafs.copy_files(local, base, pafs.LocalFileSystem(), fs)

    def lake(self, uri: str):
        from pipeline.lake import Lake

        return Lake(uri, self.s3() if uri.startswith("s3://") else None)

    def close(self) -> None:
        if self.server is not None:
            self.server.terminate()
            self.server.wait()
        shutil.rmtree(self.base, ignore_errors=True)
