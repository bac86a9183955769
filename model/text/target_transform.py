"""Targets that differ: centring or whitening the text embeddings, fitted on the train split.

Frozen sentence encoders put every frame of one world in a narrow cone (MiniLM on the
synthetic world: mean pairwise cosine ~0.93), so 1 - cos(P(V), z) can be made small by a
head that outputs the cone's axis and ignores the scene. `text.target_transform`:

- "none" (default, the paper): z as the encoder gives it.
- "center": z - mu, renormalised; mu is the mean train target.
- "whiten": PCA whitening, (z - mu) U diag(1 / sqrt(s + eps)), renormalised; U, s are the
  eigenvectors and eigenvalues of the train targets' covariance, eps = whiten_epsilon x the
  mean eigenvalue, so directions the train split barely varies in are not blown up into noise.

The statistics are fitted over the train frames (each frame's target once, so a common text
weighs as often as it is a target) and never see a val frame. The fitted transform is stored
beside the embeddings (`<cache>/embeddings/transforms/<digest>.npz`, atomic) and read back
when its inputs are the same; its setting is part of the run id through TextConfig.

Written with numpy rather than scikit-learn: PCA(whiten=True) has no epsilon, and the
transform is a mean and one eigendecomposition.
"""

from __future__ import annotations

import hashlib
import io
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.atomic_file import write_atomic
from model.errors import InputError

TRANSFORMS: tuple[str, ...] = ("none", "center", "whiten")
TRANSFORM_FORMAT = 1


@dataclass(frozen=True)
class TargetTransform:
    kind: str
    mean: np.ndarray | None = None  # [D] (center, whiten)
    projection: np.ndarray | None = None  # [D, D] (whiten): columns are scaled eigenvectors

    def __call__(self, z: np.ndarray) -> np.ndarray:
        """The transformed targets, unit rows, float32."""
        z = np.asarray(z, dtype=np.float64)
        if self.kind == "none":
            return z.astype(np.float32)
        out = z - self.mean
        if self.kind == "whiten":
            out = out @ self.projection
        norm = np.linalg.norm(out, axis=1, keepdims=True)
        # A target equal to the mean has no direction left; it stays the zero vector rather than NaN.
        return np.divide(out, norm, out=np.zeros_like(out), where=norm > 1e-12).astype(np.float32)


def fit_target_transform(kind: str, train_targets: np.ndarray, *, whiten_epsilon: float) -> TargetTransform:
    """Fit `kind` on the train split's targets [N, D]."""
    if kind not in TRANSFORMS:
        raise InputError(f"text.target_transform: {kind!r} is not one of {', '.join(TRANSFORMS)}")
    if kind == "none":
        return TargetTransform("none")
    z = np.asarray(train_targets, dtype=np.float64)
    if z.ndim != 2 or len(z) < 2:
        raise InputError(f"text.target_transform {kind!r}: needs at least 2 train targets, got shape {z.shape}")
    mean = z.mean(axis=0)
    if kind == "center":
        return TargetTransform("center", mean=mean)
    if not whiten_epsilon > 0:
        raise InputError(f"text.whiten_epsilon: must be > 0, got {whiten_epsilon}")
    centred = z - mean
    covariance = centred.T @ centred / (len(z) - 1)
    eigenvalues, eigenvectors = np.linalg.eigh(covariance)
    eigenvalues = np.clip(eigenvalues, 0.0, None)
    eps = whiten_epsilon * max(float(eigenvalues.mean()), 1e-300)
    return TargetTransform("whiten", mean=mean, projection=eigenvectors / np.sqrt(eigenvalues + eps))


def transform_digest(kind: str, whiten_epsilon: float, encoder_key: str, target: str, train_targets: np.ndarray) -> str:
    """Names a fitted transform by everything it depends on, the train targets' bytes included."""
    h = hashlib.sha256()
    h.update(f"{TRANSFORM_FORMAT}|{kind}|{whiten_epsilon!r}|{encoder_key}|{target}|".encode())
    z = np.ascontiguousarray(train_targets, dtype=np.float32)
    h.update(str(z.shape).encode())
    h.update(z.tobytes())
    return h.hexdigest()[:20]


def fitted_target_transform(kind: str, train_targets: np.ndarray, folder: Path, *, encoder_key: str, target: str,
                            whiten_epsilon: float) -> tuple[TargetTransform, Path | None]:
    """The transform fitted on `train_targets`, read from `folder` when stored, fitted and stored otherwise.

    Returns the transform and its file (None for "none", which stores nothing).
    """
    if kind == "none":
        return TargetTransform("none"), None
    path = Path(folder) / f"{kind}-{transform_digest(kind, whiten_epsilon, encoder_key, target, train_targets)}.npz"
    stored = _read(path, kind)
    if stored is not None:
        return stored, path
    transform = fit_target_transform(kind, train_targets, whiten_epsilon=whiten_epsilon)
    buf = io.BytesIO()
    arrays = {"format": np.array(TRANSFORM_FORMAT), "kind": np.array(kind), "mean": transform.mean}
    if transform.projection is not None:
        arrays["projection"] = transform.projection
    np.savez(buf, **arrays)
    # Equal inputs give equal files, so two processes that fit at once write the same bytes.
    write_atomic(path, buf.getvalue())
    return transform, path


def _read(path: Path, kind: str) -> TargetTransform | None:
    """A stored transform, or None when the file is missing or not a valid one (it is then refitted)."""
    try:
        with np.load(path, allow_pickle=False) as f:
            if int(f["format"]) != TRANSFORM_FORMAT or str(f["kind"]) != kind:
                return None
            mean = np.asarray(f["mean"], dtype=np.float64)
            projection = np.asarray(f["projection"], dtype=np.float64) if kind == "whiten" else None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None
    if not np.isfinite(mean).all() or (projection is not None and (
            projection.shape != (len(mean), len(mean)) or not np.isfinite(projection).all())):
        return None
    return TargetTransform(kind, mean=mean, projection=projection)
