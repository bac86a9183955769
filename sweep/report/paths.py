"""Where a report goes: out_dir/<sweep>/, with names that cannot leave the report directory."""

from __future__ import annotations

import re
from pathlib import Path

from model.errors import InputError

_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]+")


def safe_name(name: str, *, what: str = "sweep name") -> str:
    """`name` as one folder or file name: InputError for anything that names a path
    ('..', separators, NUL), other unusual characters replaced by '_'."""
    if not name or not name.strip():
        raise InputError(f"the {what} is empty")
    if "\x00" in name or "/" in name or "\\" in name or name.strip() in (".", ".."):
        raise InputError(f"the {what} {name!r} is a path, not a name: a report folder cannot leave the report directory")
    safe = _UNSAFE.sub("_", name.strip()).lstrip(".")
    if not safe or safe.strip("_") == "":
        raise InputError(f"the {what} {name!r} has no character usable in a file name")
    return safe[:120]


def sweep_folder(out_dir: Path, sweep: str) -> Path:
    """out_dir/<safe sweep name>, checked to lie inside out_dir even through links."""
    root = Path(out_dir)
    folder = root / safe_name(sweep)
    real_root = root.resolve()
    real = folder.resolve()
    if real_root != real.parent and real_root not in real.parents:
        raise InputError(f"the report folder {folder} resolves to {real}, outside {real_root}")
    return folder
