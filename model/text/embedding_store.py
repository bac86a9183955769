"""On-disk cache of text embeddings: each distinct text is embedded once per encoder, ever.

Layout of `store_dir/<encoder.key>/`:

    store.json                  {"format", "key", "dim"}
    .lock                       file lock held by whoever reads or writes the folder
    shard-000001-<id>.npy       float32 [rows, dim]
    shard-000001-<id>.json      manifest: rows, dim, sha256 of each row's text, truncated
                                flags, sha256 of the .npy file

The store is append-only: a call that meets new texts embeds them and adds one shard. A
shard counts only once its manifest exists; both files are written to a temporary name, synced
and renamed, the .npy first, so a crash leaves at most an orphan .npy (removed on the next
call) and never a half-written shard that looks complete. Every shard is checked against its
manifest (parse, shape, dtype, checksum, finite values) whenever it is read; a shard that fails
is deleted and its texts are embedded again, so a damaged store repairs itself instead of
feeding wrong targets to training.

The whole lookup-embed-append runs under one file lock per encoder key: two processes that
prepare the same data at once embed each text once (the second waits, then finds it cached).
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import re
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from filelock import FileLock

from model.atomic_file import write_atomic
from model.errors import InputError
from model.progress import ProgressFn
from model.text.encoder import TextEncoder

STORE_FORMAT = 1

log = logging.getLogger(__name__)

_SHARD_RE = re.compile(r"^shard-(\d{6})-([0-9a-f]{12})$")


@dataclass(frozen=True)
class EmbeddingStats:
    n_texts: int  # texts asked for, duplicates included
    n_unique: int  # distinct texts among them
    n_new: int  # distinct texts embedded by this call (the rest came from the store)
    n_truncated: int  # texts asked for (duplicates included) that the encoder cut at max_tokens
    n_discarded: int = 0  # rows of damaged shards found and dropped by this call
    max_tokens: int = 0  # the encoder's limit, for the caller's message


def embed_texts_cached(
    encoder: TextEncoder,
    texts: Sequence[str],
    store_dir: Path,
    *,
    progress: bool = True,
    description: str = "",
    on_progress: ProgressFn | None = None,
) -> tuple[np.ndarray, EmbeddingStats]:
    """Embeddings of `texts` (float32 [n, encoder.dim], rows in input order) and what it took.

    Texts already in `store_dir/<encoder.key>/` are read back; the others are embedded with
    `encoder` (a rich progress bar named after `description`, e.g. the target type) and added;
    on_progress hears of them as stage "embeddings" (model.progress).
    """
    texts = list(texts)
    for i, t in enumerate(texts):
        if not isinstance(t, str):
            raise InputError(f"text {i}: expected a string, got {type(t).__name__}")
    hashes = [_text_hash(t) for t in texts]
    unique: dict[str, str] = {}
    for h, t in zip(hashes, texts):
        unique.setdefault(h, t)

    root = Path(store_dir) / encoder.key
    root.mkdir(parents=True, exist_ok=True)
    with FileLock(str(root / ".lock")):
        store = _Store(root, encoder.key, encoder.dim)
        missing = [h for h in unique if h not in store.rows]
        if missing:
            new_texts = [unique[h] for h in missing]
            truncated = encoder.truncated_mask(new_texts)
            vectors = encoder.encode(new_texts, progress=progress, description=description, on_progress=on_progress)
            store.append(missing, vectors, truncated)

    out = np.empty((len(texts), encoder.dim), dtype=np.float32)
    n_truncated = 0
    for i, h in enumerate(hashes):
        vector, was_truncated = store.rows[h]
        out[i] = vector
        n_truncated += was_truncated
    stats = EmbeddingStats(
        n_texts=len(texts),
        n_unique=len(unique),
        n_new=len(missing),
        n_truncated=n_truncated,
        n_discarded=store.n_discarded,
        max_tokens=encoder.max_tokens,
    )
    return out, stats


def _text_hash(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


class _Store:
    """One encoder's folder, read and verified; only used while its lock is held."""

    def __init__(self, root: Path, key: str, dim: int) -> None:
        self.root = root
        self.dim = dim
        self.rows: dict[str, tuple[np.ndarray, bool]] = {}
        self.n_discarded = 0
        self._next_seq = 1
        self._check_header(key)
        self._sweep_leftovers()
        for manifest in sorted(root.glob("shard-*.json")):
            self._load_shard(manifest)

    def _check_header(self, key: str) -> None:
        header = {"format": STORE_FORMAT, "key": key, "dim": self.dim}
        path = self.root / "store.json"
        try:
            found = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            found = None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            found = {}
        if found == header:
            return
        if found is not None:
            # A header that does not match means the folder cannot be trusted at all.
            log.warning("embedding store %s: bad store.json (%r); discarding its shards", self.root, found)
            for p in self.root.glob("shard-*"):
                if p.suffix == ".npy":
                    self.n_discarded += _rows_in_npy(p)
                p.unlink(missing_ok=True)
        write_atomic(path, json.dumps(header, sort_keys=True).encode())

    def _sweep_leftovers(self) -> None:
        # Under the lock no one else is writing, so temporaries are from a crashed writer and
        # a .npy without a manifest is a shard that was never committed.
        for p in self.root.glob("*.tmp"):
            p.unlink(missing_ok=True)
        for p in self.root.glob("shard-*.npy"):
            if not p.with_suffix(".json").exists():
                p.unlink(missing_ok=True)

    def _load_shard(self, manifest_path: Path) -> None:
        match = _SHARD_RE.match(manifest_path.stem)
        npy_path = manifest_path.with_suffix(".npy")
        if match is None:
            return  # not one of ours
        self._next_seq = max(self._next_seq, int(match.group(1)) + 1)
        try:
            hashes, truncated, vectors = self._read_verified(manifest_path, npy_path)
        except _Corrupt as exc:
            n = _rows_in_npy(npy_path)
            log.warning("embedding store %s: %s: %s; its %d rows will be embedded again", self.root, manifest_path.name, exc, n)
            self.n_discarded += n
            npy_path.unlink(missing_ok=True)
            manifest_path.unlink(missing_ok=True)
            return
        for h, t, v in zip(hashes, truncated, vectors):
            self.rows.setdefault(h, (v, t))

    def _read_verified(self, manifest_path: Path, npy_path: Path) -> tuple[list[str], list[bool], np.ndarray]:
        try:
            manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise _Corrupt(f"unreadable manifest ({exc})") from exc
        if not isinstance(manifest, dict) or manifest.get("format") != STORE_FORMAT:
            raise _Corrupt("manifest of an unknown format")
        rows, dim = manifest.get("rows"), manifest.get("dim")
        hashes, truncated = manifest.get("sha256"), manifest.get("truncated")
        if (
            not isinstance(rows, int)
            or dim != self.dim
            or not isinstance(hashes, list)
            or not isinstance(truncated, list)
            or len(hashes) != rows
            or len(truncated) != rows
            or not all(isinstance(h, str) and len(h) == 64 for h in hashes)
            or not all(isinstance(t, bool) for t in truncated)
        ):
            raise _Corrupt("inconsistent manifest")
        try:
            data = npy_path.read_bytes()
        except OSError as exc:
            raise _Corrupt(f"shard unreadable ({exc})") from exc
        if hashlib.sha256(data).hexdigest() != manifest.get("npy_sha256"):
            raise _Corrupt("shard checksum mismatch")
        try:
            vectors = np.load(io.BytesIO(data), allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise _Corrupt(f"shard not a valid .npy ({exc})") from exc
        if vectors.dtype != np.float32 or vectors.shape != (rows, self.dim) or not np.isfinite(vectors).all():
            raise _Corrupt(f"shard holds {vectors.dtype} {vectors.shape}, expected float32 {(rows, self.dim)}")
        return hashes, truncated, vectors

    def append(self, hashes: list[str], vectors: np.ndarray, truncated: np.ndarray) -> None:
        vectors = np.ascontiguousarray(vectors, dtype=np.float32)
        if vectors.shape != (len(hashes), self.dim) or len(truncated) != len(hashes):
            raise RuntimeError(f"embedding store {self.root}: {vectors.shape} vectors for {len(hashes)} texts")
        stem = f"shard-{self._next_seq:06d}-{uuid.uuid4().hex[:12]}"
        buf = io.BytesIO()
        np.save(buf, vectors, allow_pickle=False)
        data = buf.getvalue()
        write_atomic(self.root / f"{stem}.npy", data)
        manifest: dict[str, Any] = {
            "format": STORE_FORMAT,
            "rows": len(hashes),
            "dim": self.dim,
            "sha256": hashes,
            "truncated": [bool(t) for t in truncated],
            "npy_sha256": hashlib.sha256(data).hexdigest(),
        }
        # The manifest is the commit: until it is renamed into place the shard does not exist.
        write_atomic(self.root / f"{stem}.json", json.dumps(manifest).encode())
        self._next_seq += 1
        for h, t, v in zip(hashes, truncated, vectors):
            self.rows.setdefault(h, (v, bool(t)))


class _Corrupt(Exception):
    pass


def _rows_in_npy(path: Path) -> int:
    try:
        return int(np.load(path, mmap_mode="r", allow_pickle=False).shape[0])
    except (OSError, ValueError, IndexError):
        return 0
