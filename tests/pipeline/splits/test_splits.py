"""Splits: leak-proof, proportioned, reproducible, and pinned by a golden file."""

import csv
from pathlib import Path

import pytest

from pipeline.splits import assign, write
from tests.pipeline.splits.conftest import make_lake

GOLDEN = Path(__file__).resolve().parents[2] / "golden"


def _by_split(split):
    rows = split.table.to_pylist()
    out = {}
    for r in rows:
        out.setdefault(r["split"], []).append((r["trajectory_id"], r["start_sec"]))
    return out


def test_windows_are_every_fully_labeled_span(tmp_path):
    lake = make_lake(tmp_path / "lake", n_traj=5, gap_every=25)
    split = assign(lake, "traditional", seed=1, window_s=10)
    con = lake.connect()
    n_sec = dict(con.sql("SELECT trajectory_id, n_seconds FROM trajectories").fetchall())
    starts = {}
    for tid, s in ((r["trajectory_id"], r["start_sec"]) for r in split.table.to_pylist()):
        starts.setdefault(tid, set()).add(s)
    for tid, n in n_sec.items():
        # labels missing at 25, 50, 75: a window [s, s + 10] must avoid them
        expected = {
            s for s in range(0, n - 10) if not any(s <= g <= s + 10 for g in range(25, n, 25))
        }
        assert starts.get(tid, set()) == expected


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_trajectory_split_puts_each_trajectory_in_one_split(synthetic_lake, seed):
    """Train, validation and test share no trajectory: validation cannot see a drive (and
    its phone pose) that training saw. Fails on the paper's 8:2 split by window (checked
    on the old SQL: all 48 non-test trajectories had windows in train and val)."""
    split = assign(synthetic_lake, "trajectory", seed=seed)
    parts = {k: {t for t, _ in v} for k, v in _by_split(split).items()}
    assert parts["test"] and parts["val"] and parts["train"]
    assert parts["test"].isdisjoint(parts["train"] | parts["val"])
    assert parts["val"].isdisjoint(parts["train"])
    assert len(parts["test"]) == round(0.2 * 60)  # 20 % of the trajectories
    assert len(parts["val"]) == round(0.2 * 48)  # 20 % of the others
    assert sum(len(v) for v in parts.values()) == 60


def test_the_pieces_of_one_drive_stay_in_one_split(tmp_path):
    """A drive cut into pieces (GNSS outages, handling) shares its phone, pose and road:
    its trajectories go to one split together."""
    lake = make_lake(tmp_path / "lake", n_traj=60, pieces=3)
    split = assign(lake, "trajectory", seed=2)
    drive_of = dict(
        lake.connect().sql("SELECT trajectory_id, upload_hash FROM trajectories").fetchall()
    )
    seen = {}
    for r in split.table.to_pylist():
        seen.setdefault(drive_of[r["trajectory_id"]], set()).add(r["split"])
    assert len(seen) == 20 and all(len(s) == 1 for s in seen.values())
    assert sorted(sum(s == {k} for s in seen.values()) for k in ("test", "val", "train")) == [
        3,  # val: 20 % of the 16 others
        4,  # test: 20 % of 20 drives
        13,
    ]


def test_a_tiny_lake_still_gets_train_val_and_test(tmp_path):
    split = assign(make_lake(tmp_path / "lake", n_traj=3), "trajectory", seed=0)
    parts = {k: {t for t, _ in v} for k, v in _by_split(split).items()}
    assert [len(parts[k]) for k in ("train", "val", "test")] == [1, 1, 1]


@pytest.mark.parametrize("kind", ["trajectory", "traditional", "device", "driver"])
def test_evaluation_only_trajectories_are_in_no_split(tmp_path, kind):
    held = frozenset(range(0, 30, 3))
    lake = make_lake(tmp_path / "lake", n_traj=30, evaluation_only=held)
    split = assign(lake, kind, seed=1)
    assigned = {r["trajectory_id"] for r in split.table.to_pylist()}
    assert assigned == {f"t{i:03d}" for i in range(30) if i not in held}
    windows = lake.connect().sql("SELECT count(*) FROM windows(10) WHERE evaluation_only")
    assert windows.fetchall()[0][0] > 0  # listed as windows, but never assigned


def test_real_and_simulated_drives_are_assigned_apart(tmp_path):
    """A few real drives among many simulated ones each get their 20/20/60 (at least one
    in validation and one in test: model selection and the real test block read them),
    and the simulated drives are assigned as in a lake of one origin. On the SQL before
    the origin partition (checked) the real drives' shares were left to chance: 2/2/1."""
    real = frozenset(range(0, 25, 5))
    mixed = _by_split(assign(make_lake(tmp_path / "a", n_traj=25, real=real), "trajectory", 2))
    parts = {k: {t for t, _ in v} for k, v in mixed.items()}
    real_ids = {f"t{i:03d}" for i in real}
    assert [len(parts[k] & real_ids) for k in ("train", "val", "test")] == [3, 1, 1]
    sim = frozenset(range(25)) - real
    alone = make_lake(tmp_path / "b", n_traj=25, evaluation_only=real, real=frozenset())
    by = _by_split(assign(alone, "trajectory", 2))
    assert {k: {t for t, _ in v} for k, v in by.items()} == {
        k: v - real_ids for k, v in parts.items()
    }
    assert len(sim) == 20 and len(parts["test"] - real_ids) == 4  # 20 % of the 20


@pytest.mark.parametrize("kind", ["trajectory", "traditional", "device", "driver"])
def test_training_only_trajectories_are_all_in_train_and_shift_no_other(tmp_path, kind):
    real = frozenset(range(1, 30, 4))
    lake = make_lake(tmp_path / "a", n_traj=30, training_only=real)
    without = make_lake(tmp_path / "b", n_traj=30, evaluation_only=real)  # the same, left out
    by = _by_split(assign(lake, kind, seed=2))
    real_ids = {f"t{i:03d}" for i in real}
    for split, windows in by.items():
        assert ({t for t, _ in windows} & real_ids) == (real_ids if split == "train" else set())
    n_real = lake.connect().sql("SELECT count(*) FROM windows(10) WHERE training_only")
    assert sum(t in real_ids for t, _ in by["train"]) == n_real.fetchall()[0][0] > 0
    others = {s: sorted(w for w in ws if w[0] not in real_ids) for s, ws in by.items()}
    assert others == {s: sorted(ws) for s, ws in _by_split(assign(without, kind, seed=2)).items()}


def test_traditional_split_is_7_1_2_by_window(synthetic_lake):
    c = assign(synthetic_lake, "traditional", seed=3).counts()
    n = sum(c.values())
    assert c["train"] == round(0.7 * n) and c["val"] == round(0.8 * n) - round(0.7 * n)
    assert c["test"] == n - round(0.8 * n)


@pytest.mark.parametrize(
    ("kind", "column"), [("device", "device_pseudonym"), ("driver", "driver_pseudonym")]
)
def test_grouped_split_keeps_each_group_in_one_split(synthetic_lake, kind, column):
    split = assign(synthetic_lake, kind, seed=5)
    con = synthetic_lake.connect()
    group = dict(con.sql(f"SELECT trajectory_id, {column} FROM trajectories").fetchall())
    seen = {}
    for r in split.table.to_pylist():
        seen.setdefault(group[r["trajectory_id"]], set()).add(r["split"])
    assert all(len(s) == 1 for s in seen.values())
    assert {next(iter(s)) for s in seen.values()} == {"train", "val", "test"}


def test_same_seed_same_digest_other_seed_other_assignment(synthetic_lake, tmp_path):
    a = assign(synthetic_lake, "trajectory", seed=11)
    b = assign(synthetic_lake, "trajectory", seed=11)
    c = assign(synthetic_lake, "trajectory", seed=12)
    assert a.digest == b.digest and a.table.equals(b.table)
    assert c.digest != a.digest
    assert _by_split(c)["test"] != _by_split(a)["test"]
    # a rebuilt lake with the same content gives the same digest
    again = make_lake(tmp_path / "again")
    assert assign(again, "trajectory", seed=11).digest == a.digest
    assert assign(synthetic_lake, "traditional", seed=11).digest != a.digest


def test_split_is_written_to_the_lake_once(synthetic_lake):
    split = assign(synthetic_lake, "device", seed=2)
    digest = write(synthetic_lake, split)
    write(synthetic_lake, split)
    con = synthetic_lake.connect()
    rows = con.sql(
        f"SELECT count(*), count(DISTINCT split) FROM splits WHERE digest = '{digest}'"
    ).fetchall()[0]
    assert rows == (split.table.num_rows, 3)


def test_golden_assignment(tmp_path):
    """A DuckDB upgrade (or a query edit) must not reshuffle the splits silently.

    Regenerate deliberately with: REGENERATE_GOLDEN=1 pytest -k golden
    """
    import os

    lake = make_lake(tmp_path / "lake", n_traj=15, n_devices=5, n_drivers=3, seed=9)
    rows = []
    for kind in ("trajectory", "traditional", "device"):
        split = assign(lake, kind, seed=7, window_s=10)
        rows += [
            (kind, r["trajectory_id"], r["start_sec"], r["split"]) for r in split.table.to_pylist()
        ]
    path = GOLDEN / "splits_seed7.csv"
    if os.environ.get("REGENERATE_GOLDEN"):
        with open(path, "w", newline="") as fh:
            csv.writer(fh).writerows([("kind", "trajectory_id", "start_sec", "split"), *rows])
    with open(path, newline="") as fh:
        golden = [(k, t, int(s), sp) for k, t, s, sp in list(csv.reader(fh))[1:]]
    assert rows == golden
