"""Every knob of the synthetic traffic world, with its default and the reason for it.

The generator is a pure function of (SynthConfig, seed, scene index): two runs with the same
values write byte-identical tables and images.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

# The version of what the generator writes for a given SynthConfig and seed. Bump it with any
# change to the generated world: roots, caches and run ids all carry it.
FORMAT_VERSION = 1


@dataclass(frozen=True)
class SynthConfig:
    # --- time -------------------------------------------------------------------------------
    sim_dt_s: float = 0.1  # behaviour step; keyframes are every 5th step
    keyframe_interval_s: float = 0.5  # nuScenes samples at 2 Hz
    keyframes_per_scene: int = 40  # 20 s scenes, as nuScenes
    warmup_s: float = 4.0  # simulated before the first keyframe so traffic is in a natural state

    # --- city -------------------------------------------------------------------------------
    grid_nodes: int = 11  # an 11 x 11 grid of 4-way intersections; the ego's route stays inside
    route_margin_nodes: int = 2  # route nodes keep this many rings away from the grid border
    block_length_m: tuple[float, float] = (56.0, 90.0)  # distance between neighbouring intersections
    node_jitter_m: float = 4.0  # random shift of each intersection: roads between them curve
    node_rotation_deg: float = 14.0  # random rotation of each intersection: curved roads
    # Street classes (residential / collector / arterial) are drawn per grid line with these weights.
    road_class_weights: tuple[float, float, float] = (0.35, 0.35, 0.3)
    crosswalk_width_m: float = 3.0
    corner_radius_m: float = 2.5  # rounded curbs at intersection corners

    # --- the ego's route --------------------------------------------------------------------
    # Turn probabilities at each intersection (left, right, straight): turns are frequent
    # so that all three driving commands are well represented.
    route_turn_weights: tuple[float, float, float] = (0.42, 0.42, 0.16)
    route_length_m: float = 420.0  # enough for warm-up + 20 s at arterial speed

    # --- traffic ----------------------------------------------------------------------------
    populate_radius_m: float = 95.0  # actors are placed within this distance of the route
    traffic_radius_m: float = 150.0  # moving vehicles farther out, so that traffic keeps flowing in
    # Actors farther than this from the ego are not seen: they move on at constant speed
    # without interacting (cheap), and join in when they come closer.
    active_radius_m: float = 90.0
    # Moving vehicles per metre of lane (residential, collector, arterial), times a per-scene
    # factor drawn from traffic_density_factor: light to moderate flows (about 100 / 250 / 500
    # vehicles per hour and lane at the streets' speeds), which intersections without
    # signals can still serve, so that waits stay short.
    traffic_density_per_m: tuple[float, float, float] = (1 / 300, 1 / 150, 1 / 90)
    traffic_density_factor: tuple[float, float] = (0.4, 1.2)
    # Traffic comes in platoons (as downstream of signals): vehicles close together, then a
    # long empty stretch, so that side streets get gaps to cross and the ego gets leaders.
    platoon_follow_prob: float = 0.6  # the next vehicle belongs to the same platoon
    platoon_gap_m: tuple[float, float] = (8.0, 28.0)  # bumper gap inside a platoon
    parked_fill: float = 0.45  # fraction of residential curb length with parked cars
    pedestrians_per_100m: float = 2.0  # sidewalk walkers per 100 m of sidewalk
    standing_pedestrian_fraction: float = 0.35
    crossing_pedestrian_prob: float = 0.3  # per crosswalk on the route: pedestrians waiting there
    cyclist_fraction: float = 0.06
    motorcycle_fraction: float = 0.04
    truck_fraction: float = 0.10
    bus_fraction: float = 0.05  # on collector and arterial streets only
    trailer_fraction: float = 0.04  # truck + trailer combinations, arterial streets only
    work_zone_prob: float = 0.4  # per scene: a work zone or double-parked truck on the route
    pull_out_prob: float = 0.6  # per scene: a car at a residential curb pulls out ahead of the ego
    cut_in_prob: float = 0.8  # per scene starting on a multi-lane street: a vehicle beside the ego
    cut_in_rate_per_s: float = 0.4  # while an adjacent-lane vehicle is in a cut-in position
    pedestrian_gap_s: float = 4.5  # pedestrians only step onto a crosswalk with this much time gap

    # --- annotation -------------------------------------------------------------------------
    annotation_range_m: float = 60.0  # objects farther from the ego are not annotated

    # --- rendering --------------------------------------------------------------------------
    raster_resolution_m: float = 0.1  # BEV map of the road surface; also the devkit's map scale
    render_distance_m: float = 95.0  # the ground beyond this is the fog colour
    actor_render_distance_m: float = 80.0  # actors beyond this are a few pixels in the haze: not drawn
    fog_distance_m: float = 70.0  # e-folding distance of the haze
    jpeg_quality: int = 90

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def steps_per_keyframe(self) -> int:
        return round(self.keyframe_interval_s / self.sim_dt_s)

    @property
    def warmup_steps(self) -> int:
        return round(self.warmup_s / self.sim_dt_s)

    @property
    def scene_steps(self) -> int:
        """Simulation steps from the first to the last keyframe, both included."""
        return (self.keyframes_per_scene - 1) * self.steps_per_keyframe + 1
