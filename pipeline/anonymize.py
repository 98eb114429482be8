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

MIN_SECRET_BYTES = 32


def key_fingerprint(secret: bytes) -> str:
    """Names the key without revealing it: the lake stores this, never the key."""
    return hmac.new(secret, b"dvse key fingerprint v1", hashlib.sha256).hexdigest()[:16]


def _check_strength(value: bytes, where: str, fix: str | None = None) -> None:
    """Long enough and not one repeated character; ``fix`` says how to mend a short one."""
    if len(value) < MIN_SECRET_BYTES:
        fix = fix or (
            "a random string, e.g. `python -c 'import secrets; print(secrets.token_hex(32))'`"
        )
        raise ConfigError(
            f"{where}: {len(value)} bytes, at least {MIN_SECRET_BYTES} expected ({fix})"
        )
    if len(set(value)) == 1:
        raise ConfigError(f"{where}: one character repeated; expected a random string")


def pseudonym(secret: bytes, kind: str, raw: str | None) -> str | None:
    """``kind`` is ``driver`` or ``device``; ``None`` stays ``None`` (unknown)."""
    if raw is None or str(raw).strip() == "":
        return None
    digest = hmac.new(secret, f"{kind}:{raw}".encode(), hashlib.sha256).hexdigest()
    return f"{kind[:3]}_{digest[:24]}"


def load_secret(explicit: str | None, profile: str, secret_file: Path) -> bytes:
    """The pseudonymisation key: explicit setting, else (embedded only) the workspace's."""
    if explicit:
        _check_strength(explicit.encode(), "secret (DVSE_SECRET)")
        return explicit.encode()
    if profile == "production":
        raise ConfigError(
            "secret: the production profile needs DVSE_SECRET (a random string "
            f"of at least {MIN_SECRET_BYTES} bytes); it is never generated or stored for you"
        )
    if not secret_file.exists():
        secret_file.parent.mkdir(parents=True, exist_ok=True)
        # written whole under a private name, then linked into place: two processes
        # starting at once agree on one secret, and none ever reads a half-written one
        tmp = secret_file.with_name(f".{secret_file.name}.{os.getpid()}.{secrets.token_hex(4)}")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as fh:
            fh.write(secrets.token_hex(32) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        try:
            os.link(tmp, secret_file)  # fails if another process won the race
        except FileExistsError:
            pass
        finally:
            tmp.unlink(missing_ok=True)
    mode = secret_file.stat().st_mode & 0o777
    if mode & 0o077:
        raise ConfigError(
            f"{secret_file}: readable by group or others (mode {mode:o}); the key must be "
            f"private: chmod 600 {secret_file}"
        )
    value = secret_file.read_text().strip().encode()
    _check_strength(
        value,
        str(secret_file),
        "delete it to regenerate only if the lake is new: pseudonyms would change",
    )
    return value


def device_class(frame: str, rate_hz: float) -> str:
    """A coarse class that cannot name a phone: sensor frame and rate band."""
    bands = (25, 50, 100, 200, 400)
    band = min(bands, key=lambda b: abs(b - rate_hz))
    return f"{frame}-{band}hz" if rate_hz >= 20 else f"{frame}-{round(rate_hz)}hz"
