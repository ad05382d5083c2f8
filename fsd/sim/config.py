"""Configuration of the synthetic LiDAR world: scene extent, sensor style, object counts, noise.

Every field is a distribution the simulator samples per frame under the frame's seed; a value that
should be fixed is given as a degenerate range ``(v, v)``. Presets (class methods) name the configs the
project uses: :meth:`SimConfig.training` (small, CPU-trainable frames), :meth:`SimConfig.native` (training
scenes at the sensors' native resolution and range) and :meth:`SimConfig.benchmark`
(200 m scenes of about 100k points).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

SensorStyle = Literal["random", "vlp32", "hdl64", "os128", "hdl32", "vlp32x2"]
Range = tuple[float, float]
IntRange = tuple[int, int]


#: SimConfig.twin_lidar's values: how the twin VLP-32C style mounts its second sensor.
TWIN_LIDAR_MOUNTS = ("stacked", "inverted")


@dataclass(frozen=True)
class SimConfig:
    """Distributions behind one simulated frame (units: metres, degrees where named ``_deg``)."""

    # Scene extent: objects and clutter are placed with their centres within this radius of the sensor.
    # The issue asks for 50-200 m; 75 m matches the KITTI / nuScenes evaluation ranges.
    scene_range_m: float = 75.0
    # Rays are cast up to this range; returns beyond it are dropped (ground may extend past the scene).
    max_range_m: float = 100.0
    # Returns closer than this are dropped (the ego vehicle's roof and body block them on real cars).
    min_range_m: float = 2.5

    # Sensor style: "random" draws one of the named styles per frame; the others force it.
    # vlp32: Velodyne VLP-32C-like non-uniform -25..+15 deg (Argoverse 2 style);
    # hdl64: HDL-64E-like -24.9..+2 deg (KITTI style); os128: 128 beams -25..+15 deg;
    # hdl32: HDL-32E-like -30.7..+10.7 deg, ~1084 azimuth steps (nuScenes style);
    # vlp32x2: two VLP-32C, 64 beams interleaved around the horizon (Argoverse 1 and 2 style; twin_lidar says
    # how the second one is mounted).
    sensor: SensorStyle = "random"
    # The vlp32x2 style's second sensor: "stacked" (upright, beams half a step above the first's: -25..+15 deg)
    # or "inverted" (upside down, as Argoverse 1 and 2 mount their lower VLP-32C: -15..+25 deg, so the rig sees
    # facades and crowns high above the road). Only the elevations differ; every random draw stays the same.
    twin_lidar: Literal["stacked", "inverted"] = "stacked"
    # Probabilities of vlp32, hdl64, os128, hdl32 (and vlp32x2, when a fifth value is given) when
    # sensor == "random".
    style_probs: tuple[float, ...] = (0.3, 0.3, 0.2, 0.2)
    # Sensor mounting height above the ground below it.
    mount_height_m: Range = (1.6, 2.0)
    # Azimuth steps per revolution; None uses the style's own range (vlp32 1024-2048, hdl64 1800-2100,
    # os128 1024-2048, hdl32 1000-1200).
    azimuth_steps: IntRange | None = None
    # Multiplier on the azimuth steps (density); 1.0 keeps the sensor's native resolution.
    density_scale: Range = (1.0, 1.0)
    # Upper bound on beams x azimuth steps; the azimuth steps shrink to fit (None: no cap).
    max_rays: int | None = None
    # Per-beam elevation calibration jitter (std, degrees).
    elevation_jitter_deg: float = 0.03

    # Range noise std (metres), drawn per frame.
    range_noise_m: Range = (0.01, 0.03)
    # Probability that a return is randomly lost, drawn per frame.
    dropout: Range = (0.0, 0.08)
    # Returns whose signal reflectivity * cos(incidence) * (50 m / range)^2 falls below this are lost
    # (grazing far ground, dark far cars). The threshold is scaled per frame by sensitivity.
    min_return_signal: float = 0.002
    sensitivity: Range = (0.5, 2.0)
    # Global intensity gain per frame (real sensors report differently scaled intensity).
    intensity_scale: Range = (0.6, 1.4)
    # Intensity noise std before clipping to [0, 1].
    intensity_noise: float = 0.02

    # Ground: plane tilt (|gradient| per axis) and the amplitude of a few long-wavelength sinusoids.
    ground_tilt: float = 0.008
    ground_amplitude_m: Range = (0.0, 0.3)
    ground_wavelength_m: Range = (60.0, 300.0)

    # Labelled objects per frame, as inclusive count ranges (placement may fall short when crowded).
    num_cars: IntRange = (8, 20)
    num_trucks: IntRange = (0, 3)
    num_buses: IntRange = (0, 2)
    num_pedestrians: IntRange = (3, 12)
    num_cyclists: IntRange = (1, 5)
    # Fraction of buses that are articulated (16-18 m, labelled bus).
    articulated_bus_prob: float = 0.3

    # Unlabelled clutter: trailers (box on wheels, no cab) are deliberately NOT labelled (hard negatives).
    num_trailers: IntRange = (0, 2)
    building_prob: float = 0.7  # probability that a side of the road is lined with buildings
    cross_road_prob: float = 0.4  # probability of a perpendicular cross road (intersection)
    road_aligned_prob: float = 0.85  # probability that the road runs along the ego heading (x)
    # Extra street clutter (hard negatives that real streets have and the base world lacks): porous hedges and
    # vegetation blobs, low walls, planters, bins, cabinets and pillars along the road edges, vegetation blobs
    # in open areas (no car-sized plain boxes: they taught real cars away). 0 turns it off and leaves every
    # frame of the base world bit-identical; 1 is the amount the fine-tunes used.
    street_clutter: float = 0.0
    # Structure detail (hard negatives near tall structure, and the look of real glass): facades with
    # recessed windows behind piers and floor bands, shop fronts and arcades on the ground floor, balconies;
    # window glass on buildings and vehicles that loses most returns; porous tree crowns (branches and leaf
    # clumps); mixed pixels, returns between a foreground edge and the background behind it. The value scales
    # how often shop fronts, balconies and mixed pixels occur. 0 turns it off and leaves every frame of the
    # base world bit-identical.
    structure_detail: float = 0.0
    # Street trees (tall structure over the street, which real streets have far more of: Argoverse frames have
    # 41-47% of their points more than 2 m up, the base world 14-20%): a row of trees along every sidewalk, buildings
    # behind it or not, porous crowns from 2.5-4.5 m up spreading over the sidewalk; the value scales how densely
    # they stand (1: one every 7-16 m per side). 0 turns them off and leaves every frame bit-identical.
    street_trees: float = 0.0
    # Pedestrian variety (real sidewalks hold children, people carrying things, groups walking side by side and
    # people standing against the walls; the base world draws lone adults in the open): children one in six,
    # backpacks, bags and raised arms on everyone, plus about 2 x the value groups of 2-4 people 0.6-1.4 m apart
    # and 2 x the value people at the sidewalk's outer edge, in front of the buildings. 0 turns it off and leaves every frame bit-identical.
    pedestrian_variety: float = 0.0
    # Vehicle variety (real streets hold medium trucks, vans and queues; the base world's trucks are all 8-12 m box
    # trucks, its cars at most 5.2 m, and its vehicles stand apart): half the trucks are 5.5-8 m medium trucks, one
    # car in six a van or large SUV (4.7-5.6 m, up to 2.4 m tall), and each vehicle in a lane, parked at the kerb or
    # on the cross road is followed, with probability 0.25 x the value (again for the follower, up to 4), by a car
    # 1-4 m behind it in the same lane (0.8-2 m when parked): queues at junctions and rows of parked cars, the far
    # ones hidden behind the near. 0 turns it off and leaves every frame bit-identical.
    vehicle_variety: float = 0.0
    # Buildings along the road: height above the ground and setback behind the sidewalk, uniform ranges.
    building_height_m: Range = (3.0, 25.0)
    building_setback_m: Range = (0.5, 6.0)

    @staticmethod
    def training() -> SimConfig:
        """Small frames for training on a 2-core CPU: 50 m scenes, ~20-40k points, random sensor."""
        return SimConfig(
            scene_range_m=50.0,
            max_range_m=60.0,
            max_rays=45_000,
            num_cars=(6, 14),
            num_trucks=(0, 2),
            num_buses=(0, 2),
            num_pedestrians=(3, 10),
            num_cyclists=(1, 4),
            num_trailers=(0, 1),
        )

    @staticmethod
    def native() -> SimConfig:
        """Training scenes as real sensors see them: each style's native resolution (no ray cap; an HDL-64
        style gives about 100-130k points), rays to 120 m, objects out to 80 m, street clutter on."""
        return replace(
            SimConfig.training(),
            scene_range_m=80.0,
            max_range_m=120.0,
            max_rays=None,
            num_cars=(10, 24),
            num_trucks=(0, 3),
            num_pedestrians=(4, 14),
            num_cyclists=(1, 5),
            street_clutter=1.0,
            style_probs=(0.2, 0.25, 0.15, 0.1, 0.3),
        )

    @staticmethod
    def benchmark() -> SimConfig:
        """The benchmark frame: 200 m scene, HDL-64E-like sensor, ~100k points."""
        return SimConfig(
            scene_range_m=200.0,
            max_range_m=220.0,
            sensor="hdl64",
            num_cars=(30, 60),
            num_trucks=(2, 6),
            num_buses=(1, 4),
            num_pedestrians=(10, 30),
            num_cyclists=(4, 12),
            num_trailers=(1, 3),
        )

    def with_sensor(self, sensor: SensorStyle) -> SimConfig:
        """The same config with the sensor style forced."""
        return replace(self, sensor=sensor)

    def noiseless(self) -> SimConfig:
        """The same config without range noise, random dropout or signal loss (for exact geometry tests)."""
        return replace(self, range_noise_m=(0.0, 0.0), dropout=(0.0, 0.0), min_return_signal=0.0)
