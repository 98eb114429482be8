import os
import stat

import pytest

from pipeline.anonymize import device_class, load_secret, pseudonym
from pipeline.errors import ConfigError
from pipeline.settings import load_settings


def test_pseudonyms_are_keyed_stable_and_typed():
    a = pseudonym(b"k" * 32, "driver", "drv-123")
    assert a == pseudonym(b"k" * 32, "driver", "drv-123") and a.startswith("dri_")
    assert a != pseudonym(b"j" * 32, "driver", "drv-123")  # another key, unlinkable
    assert a != pseudonym(b"k" * 32, "device", "drv-123")  # kinds never collide
    assert "123" not in a and pseudonym(b"k" * 32, "driver", None) is None


def test_embedded_default_generates_one_private_secret(tmp_path):
    f = tmp_path / "w" / "secret.key"
    s1 = load_secret(None, "embedded", f)
    assert f.exists() and stat.S_IMODE(os.stat(f).st_mode) == 0o600
    assert load_secret(None, "embedded", f) == s1 and len(s1) >= 32


def test_production_refuses_to_start_without_a_secret(tmp_path, monkeypatch):
    with pytest.raises(ConfigError, match="DVSE_SECRET"):
        load_secret(None, "production", tmp_path / "secret.key")
    assert not (tmp_path / "secret.key").exists()  # nothing generated behind your back
    monkeypatch.setenv("DVSE_PROFILE", "production")
    monkeypatch.setenv("DVSE_WORKDIR", str(tmp_path))
    with pytest.raises(ConfigError):
        load_settings().secret_bytes()
    monkeypatch.setenv("DVSE_SECRET", "a-long-enough-production-secret-4e1f")
    assert load_settings().secret_bytes() == b"a-long-enough-production-secret-4e1f"
    with pytest.raises(ConfigError, match="at least 32"):
        load_secret("short", "production", tmp_path / "x")
    with pytest.raises(ConfigError, match="one character repeated"):
        load_secret("x" * 40, "production", tmp_path / "x")


def test_a_key_file_others_can_read_is_refused(tmp_path):
    f = tmp_path / "secret.key"
    load_secret(None, "embedded", f)
    os.chmod(f, 0o644)
    with pytest.raises(ConfigError, match="chmod 600"):
        load_secret(None, "embedded", f)


def test_a_lake_refuses_a_second_key(tmp_path):
    from pipeline.anonymize import key_fingerprint
    from pipeline.lake import Lake

    lake = Lake(tmp_path / "lake").init()
    lake.check_key(key_fingerprint(b"k" * 16 + b"0123456789abcdef"))
    lake.check_key(key_fingerprint(b"k" * 16 + b"0123456789abcdef"))  # the same: fine
    with pytest.raises(ConfigError, match="another key"):
        lake.check_key(key_fingerprint(b"another-key-0123456789abcdef-0123"))
    for f in (tmp_path / "lake").rglob("*"):  # a fingerprint is kept, never the key
        assert not f.is_file() or b"0123456789abcdef" not in f.read_bytes()
    assert lake.table("uploads").metadata().configuration["dvse.key_fingerprint"]


def test_device_class_is_coarse():
    assert device_class("phone", 98.7) == "phone-100hz"
    assert device_class("phone", 59.4) == "phone-50hz"
    assert device_class("vehicle", 10.0) == "vehicle-10hz"


def test_processes_starting_at_once_agree_on_one_whole_secret(tmp_path):
    """Many processes create the workspace key at once: each reads the same full key,
    none an empty file (the flows' ingest tasks start together)."""
    import concurrent.futures as cf

    f = tmp_path / "w" / "secret.key"
    with cf.ProcessPoolExecutor(8) as pool:
        keys = list(pool.map(_load_key, [f] * 32))
    assert len(set(keys)) == 1 and len(keys[0]) == 64
    assert [p.name for p in f.parent.iterdir()] == ["secret.key"]  # no temporary left


def _load_key(f):
    return load_secret(None, "embedded", f)


def test_a_short_key_file_is_refused_with_how_to_mend_it(tmp_path):
    f = tmp_path / "secret.key"
    fd = os.open(f, os.O_WRONLY | os.O_CREAT, 0o600)
    os.write(fd, b"abc123\n")
    os.close(fd)
    with pytest.raises(ConfigError) as err:
        load_secret(None, "embedded", f)
    assert str(f) in str(err.value) and "6 bytes, at least 32 expected" in str(err.value)
    assert "regenerate only if the lake is new" in str(err.value)
    f.write_text("")
    with pytest.raises(ConfigError, match="0 bytes, at least 32"):
        load_secret(None, "embedded", f)


def test_a_lake_with_uploads_and_no_key_fingerprint_adopts_no_key(tmp_path):
    """A lake holding data whose key is not recorded (a lake migrated without its key
    file, say) must not adopt whichever key comes next: its drivers would get a second
    pseudonym."""
    from pipeline.anonymize import key_fingerprint
    from pipeline.ingest import commit, prepare
    from pipeline.lake import Lake
    from tests.pipeline.ingest.conftest import simulate

    inbox = simulate(tmp_path / "sim", "canonical", drivers=1, hours=0.05, seed=4)
    upload = next(p for p in inbox.iterdir() if p.is_dir())
    lake = Lake(tmp_path / "lake").init()
    secret = b"k" * 16 + b"0123456789abcdef"
    (res,) = commit(lake, [prepare(upload, lake, tmp_path / "q", secret)])  # no check_key
    assert res.status == "ingested"
    with pytest.raises(ConfigError, match="records no key fingerprint"):
        lake.check_key(key_fingerprint(secret))


def test_a_first_upload_through_ingest_path_records_the_key(tmp_path):
    """The upload service and the flow's tasks commit one upload at a time: the first
    commit records the key, so the lake never holds uploads without it."""
    from pipeline.anonymize import key_fingerprint
    from pipeline.ingest import ingest_path
    from pipeline.lake import Lake
    from tests.pipeline.ingest.conftest import simulate

    inbox = simulate(tmp_path / "sim", "canonical", drivers=1, hours=0.05, seed=4)
    upload = next(p for p in inbox.iterdir() if p.is_dir())
    lake = Lake(tmp_path / "lake").init()
    secret = b"k" * 16 + b"0123456789abcdef"
    assert ingest_path(upload, lake, tmp_path / "q", secret).status == "ingested"
    props = lake.table("uploads").metadata().configuration
    assert props["dvse.key_fingerprint"] == key_fingerprint(secret)
    lake.check_key(key_fingerprint(secret))  # and the next ingest goes on
