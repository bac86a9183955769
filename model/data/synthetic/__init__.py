"""The built-in data: a procedural traffic world written as a nuScenes root.

A city grid of residential, collector and arterial streets with 4-way intersections,
crosswalks, sidewalks and lane markings; cars, trucks, buses, trailers, motorcycles,
cyclists, pedestrians, parked cars, barriers and cones; car following, yielding, stop bars,
crossings, cut-ins and work zones; an expert ego that follows its route and never collides;
six nuScenes-like cameras. `generate` writes it in the nuScenes v1.0 format, which the
official devkit opens; `simulate_scene` gives the generator's ground truth of one scene.
"""

import importlib
from typing import Any

# Resolved on first use: importing the package (for FORMAT_VERSION, or one submodule) must not
# load the renderer and the simulator.
_EXPORTS = {
    "FORMAT_VERSION": "model.data.synthetic.config",
    "SynthConfig": "model.data.synthetic.config",
    "GenerationSummary": "model.data.synthetic.generation",
    "generate": "model.data.synthetic.generation",
    "is_complete": "model.data.synthetic.generation",
    "SYNTHETIC_VERSION": "model.data.synthetic.nuscenes_writer",
    "SceneState": "model.data.synthetic.simulation",
    "Track": "model.data.synthetic.simulation",
    "simulate_scene": "model.data.synthetic.simulation",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
