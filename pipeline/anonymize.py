"""Pseudonyms and the secret behind them.

Driver and device ids become ``HMAC-SHA256(secret, kind:id)`` pseudonyms: stable for one
secret (so a driver's trajectories stay grouped), unlinkable without it. The embedded
default keeps a generated secret in the workspace; the production profile refuses to run
without ``DVSE_SECRET``.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
from pathlib import Path

from pipeline.errors import ConfigError

MIN_SECRET_BYTES = 16


def pseudonym(secret: bytes, kind: str, raw: str | None) -> str | None:
    """``kind`` is ``driver`` or ``device``; ``None`` stays ``None`` (unknown)."""
    if raw is None or str(raw).strip() == "":
        return None
    digest = hmac.new(secret, f"{kind}:{raw}".encode(), hashlib.sha256).hexdigest()
    return f"{kind[:3]}_{digest[:24]}"


def load_secret(explicit: str | None, profile: str, secret_file: Path) -> bytes:
    """The pseudonymisation key: explicit setting, else (embedded only) the workspace's."""
    if explicit:
        if len(explicit.encode()) < MIN_SECRET_BYTES:
            raise ConfigError(
                f"secret: {len(explicit.encode())} bytes, at least {MIN_SECRET_BYTES} expected"
            )
        return explicit.encode()
    if profile == "production":
        raise ConfigError(
            "secret: the production profile needs DVSE_SECRET (a random string "
            "of at least 16 bytes); it is never generated or stored for you"
        )
    if not secret_file.exists():
        secret_file.parent.mkdir(parents=True, exist_ok=True)
        try:  # O_EXCL: two processes starting at once agree on one secret
            fd = os.open(secret_file, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:
            pass
        else:
            with os.fdopen(fd, "w") as fh:
                fh.write(secrets.token_hex(32) + "\n")
    value = secret_file.read_text().strip()
    if len(value) < MIN_SECRET_BYTES:
        raise ConfigError(
            f"{secret_file}: secret too short or empty (delete it to regenerate "
            "only if the lake is new: pseudonyms would change)"
        )
    return value.encode()


def device_class(frame: str, rate_hz: float) -> str:
    """A coarse class that cannot name a phone: sensor frame and rate band."""
    bands = (25, 50, 100, 200, 400)
    band = min(bands, key=lambda b: abs(b - rate_hz))
    return f"{frame}-{band}hz" if rate_hz >= 20 else f"{frame}-{round(rate_hz)}hz"
