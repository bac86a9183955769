"""The inference model: LAW alone, saved as a plain state_dict and loaded with weights_only=True.

The alignment head, the scene graphs and the text encoder are training-only (the paper's
"discarded at inference"): `export_inference_model` writes `model.law`'s weights and nothing
else, so the file cannot hold them and the planner it loads is LAW's.
"""

from __future__ import annotations

from pathlib import Path

import torch

from model.atomic_file import atomic_open
from model.errors import InputError
from model.law import LAW, GroundedLAW
from model.presets import LawArchitecture

EXPORT_FORMAT = "sgsweep-law-inference-v1"


def inference_state(model: GroundedLAW | LAW) -> dict:
    law = model.law if isinstance(model, GroundedLAW) else model
    return {
        "format": EXPORT_FORMAT,
        "architecture": law.arch.to_dict(),
        "image_height": law.image_height,
        "image_width": law.image_width,
        "content_height": law.vision_encoder.content_height,
        "state_dict": {k: v.detach().cpu().clone() for k, v in law.state_dict().items()},
    }


def export_inference_model(model: GroundedLAW | LAW, path: Path) -> Path:
    """Write LAW's weights to `path` atomically (temp file in the same folder, then rename)."""
    path = Path(path)
    with atomic_open(path, "wb") as f:
        torch.save(inference_state(model), f)
    return path


def load_inference_model(path: Path, map_location: str | torch.device = "cpu") -> LAW:
    """LAW from an exported file, in eval mode. InputError for a missing or foreign file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no exported model there")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # a truncated or foreign file
        raise InputError(f"{path}: not a readable exported model ({exc})") from exc
    if not isinstance(state, dict) or state.get("format") != EXPORT_FORMAT:
        raise InputError(f"{path}: not an exported LAW model (format {EXPORT_FORMAT!r} expected)")
    law = LAW(LawArchitecture.from_dict(state["architecture"]), state["image_height"], state["image_width"],
              state.get("content_height"))
    law.load_state_dict(state["state_dict"], strict=True)
    return law.eval()
