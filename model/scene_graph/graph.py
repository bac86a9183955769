"""The actor-only scene graph of one keyframe: ego and traffic participants, relations to the ego.

Nodes are the ego and the annotated traffic participants (vehicles, cyclists, pedestrians;
barriers and traffic cones when `SceneGraphConfig.include_static_objects` is set) within
`max_range_m`, the nearest `max_actors` of them, named class + index in nearest-first order
(car_0, car_1, pedestrian_0, ...). Every edge reads `actor RELATION ego`:

- proximity: the bin of the actor's distance (`proximity_bins_m` / `proximity_names`);
- direction: in_direct_front_of / in_side_front_of / at_side_rear_of / at_direct_rear_of by
  the bearing of the actor's centre from the ego footprint centre (up to `direction_range_m`);
- lateral: to_left_of / to_right_of by the bearing's sign (same range, `lateral_deadband_m`);
- heading: same_direction / oncoming / crossing by the yaw difference;
- visibility: the name of the nuScenes visibility level (fully_visible, ...).

Distances are, by default, the clearance between the actor's box and the ego footprint (the
collision metric's 4.084 m x 1.85 m rectangle), 0 when they overlap: a bus beside the ego is
close even though its centre is not. `distance_metric="centre"` measures centre to footprint
centre instead. Range, ordering and proximity all use the configured distance.

Motion state (moving / stopped / parked) is a node attribute, from the nuScenes attributes,
falling back to the annotated speed. Static objects get no heading and no motion state: a cone
has no meaningful heading and neither moves.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely

from model.data.records import Box
from model.errors import DataError, InputError
from model.scene_graph.config import (
    ACTOR_CLASSES,
    DIRECTION_RELATIONS,
    EGO,
    HEADING_RELATIONS,
    LATERAL_RELATIONS,
    MOTION_STATES,
    STATIC_CLASSES,
    SceneGraphConfig,
    validate_config,
)

# Relation kinds in the order every serialiser lists an actor's edges.
EDGE_KINDS: tuple[str, ...] = ("proximity", "direction", "lateral", "heading", "visibility")

# nuScenes attributes that state the motion directly. A cycle with its rider says nothing about
# motion (the speed decides); one without a rider stands parked.
_ATTRIBUTE_MOTION: dict[str, str] = {
    "vehicle.moving": "moving",
    "vehicle.stopped": "stopped",
    "vehicle.parked": "parked",
    "pedestrian.moving": "moving",
    "pedestrian.standing": "stopped",
    "pedestrian.sitting_lying_down": "stopped",
    "cycle.without_rider": "parked",
}


@dataclass(frozen=True)
class Node:
    """One graph node. Geometry is in the keyframe's ego frame (x forward, y left)."""

    name: str  # "ego", "car_0", ...
    kind: str  # "ego" or the detection class
    category: str = ""  # full nuScenes category ("" for the ego)
    instance_token: str = ""
    x_m: float = 0.0
    y_m: float = 0.0
    yaw_deg: float = 0.0  # relative to the ego's heading, in (-180, 180]
    distance_m: float = 0.0  # by SceneGraphConfig.distance_metric
    centre_distance_m: float = 0.0  # box centre to ego footprint centre
    bearing_deg: float = 0.0  # of the box centre from the footprint centre, left positive
    speed_mps: float | None = None  # None where the annotation has no velocity
    motion: str | None = None  # one of MOTION_STATES, None when unknown or static
    visibility: int = 0  # nuScenes level 1..4, 0 when unknown

    def to_dict(self) -> dict[str, Any]:
        # Rounded so that the JSON is identical across platforms' last-bit float differences.
        return {
            "name": self.name,
            "kind": self.kind,
            "category": self.category,
            "instance_token": self.instance_token,
            "x_m": _round(self.x_m),
            "y_m": _round(self.y_m),
            "yaw_deg": _round(self.yaw_deg),
            "distance_m": _round(self.distance_m),
            "centre_distance_m": _round(self.centre_distance_m),
            "bearing_deg": _round(self.bearing_deg),
            "speed_mps": None if self.speed_mps is None else _round(self.speed_mps),
            "motion": self.motion,
            "visibility": self.visibility,
        }


@dataclass(frozen=True)
class Edge:
    """`subject relation object`, e.g. car_0 in_direct_front_of ego."""

    subject: str
    relation: str
    object: str
    kind: str  # one of EDGE_KINDS

    def to_dict(self) -> dict[str, str]:
        return {"subject": self.subject, "relation": self.relation, "object": self.object, "kind": self.kind}


@dataclass(frozen=True)
class SceneGraph:
    """Nodes (the ego first, then actors nearest first) and edges grouped by actor."""

    nodes: tuple[Node, ...]
    edges: tuple[Edge, ...]
    distance_metric: str = "clearance"

    @property
    def actors(self) -> tuple[Node, ...]:
        return tuple(n for n in self.nodes if n.kind != EGO)

    def edges_of(self, name: str) -> tuple[Edge, ...]:
        return tuple(e for e in self.edges if e.subject == name)

    def to_dict(self) -> dict[str, Any]:
        return {
            "distance_metric": self.distance_metric,
            "nodes": [n.to_dict() for n in self.nodes],
            "edges": [e.to_dict() for e in self.edges],
        }

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent, sort_keys=False, allow_nan=False)


def node_classes(cfg: SceneGraphConfig) -> tuple[str, ...]:
    return ACTOR_CLASSES + (STATIC_CLASSES if cfg.include_static_objects else ())


def build_scene_graph(boxes: list[Box], cfg: SceneGraphConfig) -> SceneGraph:
    """The actor-only graph of a keyframe from its annotations (ego frame).

    Boxes of other classes (see ACTOR_CLASSES / STATIC_CLASSES) are not nodes. The result does
    not depend on the order of `boxes`.
    """
    validate_config(cfg)
    classes = set(node_classes(cfg))
    candidates = [b for b in boxes if b.detection_class in classes]
    for b in candidates:
        _check_box(b)
    ego = Node(name=EGO, kind=EGO)
    if not candidates:
        return SceneGraph(nodes=(ego,), edges=(), distance_metric=cfg.distance_metric)

    cx, cy = cfg.ego_footprint_offset_x_m, 0.0
    xs = np.array([b.x for b in candidates], dtype=np.float64)
    ys = np.array([b.y for b in candidates], dtype=np.float64)
    centre_d = np.hypot(xs - cx, ys - cy)
    if cfg.distance_metric == "clearance":
        dist = _clearance_m(candidates, cfg)
    else:
        dist = centre_d

    order = sorted(
        (i for i in range(len(candidates)) if dist[i] <= cfg.max_range_m),
        key=lambda i: (
            float(dist[i]),
            float(centre_d[i]),
            candidates[i].detection_class,
            candidates[i].instance_token,
            candidates[i].x,
            candidates[i].y,
        ),
    )[: cfg.max_actors]

    counters: dict[str, int] = {}
    nodes: list[Node] = [ego]
    edges: list[Edge] = []
    for i in order:
        b = candidates[i]
        index = counters.get(b.detection_class, 0)
        counters[b.detection_class] = index + 1
        name = f"{b.detection_class}_{index}"
        static = b.detection_class in STATIC_CLASSES
        bearing = math.degrees(math.atan2(b.y - cy, b.x - cx))
        speed = math.hypot(b.vx, b.vy)
        node = Node(
            name=name,
            kind=b.detection_class,
            category=b.category,
            instance_token=b.instance_token,
            x_m=b.x,
            y_m=b.y,
            yaw_deg=_wrap_deg(math.degrees(b.yaw)),
            distance_m=float(dist[i]),
            centre_distance_m=float(centre_d[i]),
            bearing_deg=bearing,
            speed_mps=speed if math.isfinite(speed) else None,
            motion=None if static else motion_state(b, cfg),
            visibility=b.visibility if b.visibility in (1, 2, 3, 4) else 0,
        )
        nodes.append(node)
        edges.extend(_edges(node, static, cfg))
    return SceneGraph(nodes=tuple(nodes), edges=tuple(edges), distance_metric=cfg.distance_metric)


def motion_state(box: Box, cfg: SceneGraphConfig) -> str | None:
    """moving / stopped / parked from the attributes, else from the speed; None if unknown."""
    # Fixed precedence so that contradictory attribute lists resolve the same way every time.
    for state in ("parked", "stopped", "moving"):
        if any(_ATTRIBUTE_MOTION.get(a) == state for a in box.attributes):
            return state
    speed = math.hypot(box.vx, box.vy)
    if not math.isfinite(speed):
        return None
    return "moving" if speed >= cfg.moving_speed_mps else "stopped"


def proximity_relation(distance_m: float, cfg: SceneGraphConfig) -> str | None:
    for edge_m, name in zip(cfg.proximity_bins_m, cfg.proximity_names):
        if distance_m < edge_m:
            return name
    return None


def direction_relation(bearing_deg: float, cfg: SceneGraphConfig) -> str:
    off = abs(bearing_deg)
    if off <= cfg.direction_front_deg:
        return "in_direct_front_of"
    if off <= cfg.direction_side_deg:
        return "in_side_front_of"
    if off <= cfg.direction_rear_deg:
        return "at_side_rear_of"
    return "at_direct_rear_of"


def heading_relation(yaw_deg: float, cfg: SceneGraphConfig) -> str:
    diff = abs(_wrap_deg(yaw_deg))
    if diff <= cfg.heading_same_deg:
        return "same_direction"
    if diff >= cfg.heading_oncoming_deg:
        return "oncoming"
    return "crossing"


def visibility_relation(level: int, cfg: SceneGraphConfig) -> str | None:
    if level not in (1, 2, 3, 4):
        return None
    return cfg.visibility_names[level - 1]


def _edges(node: Node, static: bool, cfg: SceneGraphConfig) -> list[Edge]:
    out: list[Edge] = []

    def add(relation: str | None, kind: str) -> None:
        if relation is not None:
            out.append(Edge(node.name, relation, EGO, kind))

    add(proximity_relation(node.distance_m, cfg), "proximity")
    if node.distance_m <= cfg.direction_range_m:
        add(direction_relation(node.bearing_deg, cfg), "direction")
        if abs(node.y_m) > cfg.lateral_deadband_m:
            add("to_left_of" if node.bearing_deg > 0 else "to_right_of", "lateral")
    if not static:
        add(heading_relation(node.yaw_deg, cfg), "heading")
    add(visibility_relation(node.visibility, cfg), "visibility")
    return out


def _clearance_m(boxes: list[Box], cfg: SceneGraphConfig) -> np.ndarray:
    """Gap between each box's footprint and the ego footprint, 0 where they overlap."""
    ego = shapely.box(
        cfg.ego_footprint_offset_x_m - cfg.ego_length_m / 2,
        -cfg.ego_width_m / 2,
        cfg.ego_footprint_offset_x_m + cfg.ego_length_m / 2,
        cfg.ego_width_m / 2,
    )
    corners = np.stack([_corners(b) for b in boxes])  # [n, 4, 2]
    return np.asarray(shapely.distance(shapely.polygons(corners), ego), dtype=np.float64)


def _corners(b: Box) -> np.ndarray:
    # A zero-size box would be a degenerate polygon, for which shapely warns; a millimetre is
    # far below any bin edge.
    length, width = max(b.length, 1e-3), max(b.width, 1e-3)
    half = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64) * [length / 2, width / 2]
    c, s = math.cos(b.yaw), math.sin(b.yaw)
    rot = np.array([[c, -s], [s, c]])
    return half @ rot.T + [b.x, b.y]


def _check_box(b: Box) -> None:
    values = {"x": b.x, "y": b.y, "yaw": b.yaw, "length": b.length, "width": b.width}
    bad = [k for k, v in values.items() if not math.isfinite(v)]
    if bad:
        raise DataError(f"box of instance {b.instance_token!r}: non-finite {', '.join(bad)}")
    if b.length < 0 or b.width < 0:
        raise DataError(f"box of instance {b.instance_token!r}: negative size {b.length} x {b.width}")


def _wrap_deg(angle_deg: float) -> float:
    """Into (-180, 180]."""
    wrapped = math.fmod(angle_deg + 180.0, 360.0)
    if wrapped <= 0:
        wrapped += 360.0
    return wrapped - 180.0


def _round(value: float) -> float:
    # Adding 0.0 turns -0.0 into 0.0, which would otherwise print differently in JSON.
    return round(value, 3) + 0.0
