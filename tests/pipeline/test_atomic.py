import pytest

from pipeline import atomic


def test_directory_appears_whole_or_not_at_all(tmp_path):
    target = tmp_path / "upload"
    with pytest.raises(RuntimeError), atomic.directory(target) as tmp:
        (tmp / "a.csv").write_text("1")
        assert not target.exists()
        raise RuntimeError("crash mid-write")
    assert not target.exists() and list(tmp_path.iterdir()) == []
    with atomic.directory(target) as tmp:
        (tmp / "a.csv").write_text("1")
    assert (target / "a.csv").read_text() == "1"
    with pytest.raises(FileExistsError), atomic.directory(target):
        pass


def test_file_replaces_only_on_success(tmp_path):
    target = tmp_path / "x.json"
    atomic.write_bytes(target, b"old")
    with pytest.raises(ValueError), atomic.file(target) as tmp:
        tmp.write_bytes(b"half")
        raise ValueError
    assert target.read_bytes() == b"old"
    with atomic.file(target) as tmp:
        tmp.write_bytes(b"new")
    assert target.read_bytes() == b"new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.json"]


def test_directory_replace_swaps_only_a_complete_folder(tmp_path):
    target = tmp_path / "shard"
    with atomic.directory(target) as tmp:
        (tmp / "v").write_text("1")
    with pytest.raises(RuntimeError), atomic.directory(target, replace=True) as tmp:
        (tmp / "v").write_text("half")
        raise RuntimeError("crash mid-write")
    assert (target / "v").read_text() == "1"  # the old one stays whole
    with atomic.directory(target, replace=True) as tmp:
        (tmp / "v").write_text("2")
    assert (target / "v").read_text() == "2"
    assert [p.name for p in tmp_path.iterdir()] == ["shard"]  # nothing left aside
