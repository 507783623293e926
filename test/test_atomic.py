"""Outputs appear whole or not at all (rolls_core.atomic)."""
import pytest

from rolls_core.atomic import atomic_dir, atomic_file, atomic_path


def test_atomic_file_replaces_only_on_success(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_file(target, "w") as f:
            f.write("half")
            raise RuntimeError("crash mid-write")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]  # no temporary left behind
    with atomic_file(target, "w", fsync=True) as f:
        f.write("new")
    assert target.read_text() == "new"
    assert target.stat().st_mode & 0o777 != 0o600  # the usual mode, not mkstemp's


def test_atomic_path_keeps_the_suffix(tmp_path):
    target = tmp_path / "figure.png"
    with atomic_path(target) as tmp:
        assert tmp.suffix == ".png" and tmp.parent == tmp_path and tmp != target
        tmp.write_bytes(b"png")
    assert target.read_bytes() == b"png"
    with pytest.raises(ValueError):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half")
            raise ValueError
    assert target.read_bytes() == b"png" and len(list(tmp_path.iterdir())) == 1


def test_atomic_dir_replaces_an_earlier_folder(tmp_path):
    out = tmp_path / "report"
    with atomic_dir(out) as d:
        (d / "a.txt").write_text("1")
    with pytest.raises(KeyError):
        with atomic_dir(out) as d:
            (d / "b.txt").write_text("2")
            raise KeyError
    assert [p.name for p in out.iterdir()] == ["a.txt"]
    with atomic_dir(out) as d:
        (d / "b.txt").write_text("2")
    assert [p.name for p in out.iterdir()] == ["b.txt"]
    assert [p.name for p in tmp_path.iterdir()] == ["report"]
