"""Actor-only traffic scene graphs of keyframes and their two text serialisations.

`build_scene_graph` turns a keyframe's annotations into a graph (model/scene_graph/graph.py);
`serialize_structured` writes it as subject-relation-object statements (the alignment target)
and `serialize_caption` as caption-style prose with the same content (the unstructured-text
baseline). `python -m model.scene_graph` shows both for one keyframe.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from model.scene_graph.config import SceneGraphConfig, validate_config

if TYPE_CHECKING:
    from model.data.records import Box
    from model.scene_graph.graph import Edge, Node, SceneGraph, build_scene_graph
    from model.scene_graph.serialize import serialize_caption, serialize_structured

# The graph code (numpy, shapely) loads on first use, so that model.config, which needs only
# the configuration, imports none of it.
_LAZY = {"Edge": "graph", "Node": "graph", "SceneGraph": "graph", "build_scene_graph": "graph",
         "serialize_caption": "serialize", "serialize_structured": "serialize"}

__all__ = [
    "Edge",
    "Node",
    "SceneGraph",
    "SceneGraphConfig",
    "build_scene_graph",
    "frame_texts",
    "serialize_caption",
    "serialize_structured",
    "validate_config",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"model.scene_graph.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'model.scene_graph' has no attribute {name!r}")


def frame_texts(boxes: list[Box], cfg: SceneGraphConfig) -> dict[str, str]:
    """Both texts of one keyframe: {"scene_graph": structured statements, "caption": prose}."""
    from model.scene_graph.graph import build_scene_graph
    from model.scene_graph.serialize import serialize_caption, serialize_structured

    g = build_scene_graph(boxes, cfg)
    return {"scene_graph": serialize_structured(g), "caption": serialize_caption(g)}
