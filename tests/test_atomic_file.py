import os
import stat
from pathlib import Path

import pytest

from model import atomic_file
from model.atomic_file import atomic_open, write_atomic


def test_atomic_open_replaces_the_file_on_success(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "out.txt"
    write_atomic(path, "old")
    with atomic_open(path, "w") as f:
        f.write("new")
        assert path.read_text() == "old"  # nothing visible until the rename
    assert path.read_text() == "new"
    assert sorted(p.name for p in path.parent.iterdir()) == ["out.txt"]


def test_an_error_leaves_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / "out.bin"
    write_atomic(path, b"\x00old")
    with pytest.raises(KeyboardInterrupt):
        with atomic_open(path, "wb") as f:
            f.write(b"half")
            raise KeyboardInterrupt
    assert path.read_bytes() == b"\x00old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.bin"]


def test_the_file_gets_the_permissions_of_a_plain_open(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(atomic_file, "_UMASK", 0o027)
    path = write_atomic(tmp_path / "report.md", "# table")
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o640  # not mkstemp's 0o600
    monkeypatch.setattr(atomic_file, "_UMASK", 0o022)
    write_atomic(path, "# table 2")
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o644


def test_a_full_disk_names_the_file_and_leaves_the_old_one(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import errno

    path = write_atomic(tmp_path / "epoch-0002.pt", b"old")

    def full(fd: int) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(atomic_file.os, "fsync", full)  # where a full disk shows at the latest
    with pytest.raises(OSError) as err:
        write_atomic(path, b"new and longer")
    assert err.value.errno == errno.ENOSPC and err.value.filename == str(path)
    assert str(path) in str(err.value) and "No space left on device" in str(err.value)
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["epoch-0002.pt"]
