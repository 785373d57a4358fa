import pytest
from tsmap.core import OutputError
from tsmap.core.io import atomic_path, atomic_write, write_bytes, write_text


def test_write_then_replace(tmp_path):
    p = tmp_path / "sub" / "a.txt"
    write_text(p, "one")
    write_text(p, "two")
    assert p.read_text() == "two"
    write_bytes(p, b"\x00\x01")
    assert p.read_bytes() == b"\x00\x01"
    assert sorted(x.name for x in p.parent.iterdir()) == ["a.txt"]


def test_interrupted_write_keeps_the_old_file(tmp_path):
    p = tmp_path / "keep.bin"
    write_bytes(p, b"old")

    def boom(fh):
        fh.write(b"half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(p, boom)
    assert p.read_bytes() == b"old"
    assert [x.name for x in tmp_path.iterdir()] == ["keep.bin"]


def test_atomic_path_keeps_suffix_and_names_unwritable_destination(tmp_path):
    with atomic_path(tmp_path / "x.npz") as tmp:
        assert tmp.suffix == ".npz" and tmp.parent == tmp_path
        tmp.write_bytes(b"z")
    assert (tmp_path / "x.npz").read_bytes() == b"z"
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(OutputError, match="file/y.txt"):
        write_text(blocker / "y.txt", "no")
