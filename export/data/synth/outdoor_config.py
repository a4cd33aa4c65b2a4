"""Configuration of the outdoor generator (`amr synth --domain outdoor`): sensor, streets, drive.

Units are metres and degrees. The defaults aim at KITTI odometry: a Velodyne
HDL-64E on a car roof, 1.73 m above the road, sweeps at 10 Hz while the car
drives through a town at 36-72 km/h (a frame every 1-2 m). The indoor
configuration (config.py) is separate and unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .config import SynthConfig

# Material ids of the outdoor scene triangles (LidarConfig.material_* are indexed by them).
ROAD, SIDEWALK, GRASS, FACADE, GLASS, CAR_BODY, CAR_GLASS, METAL, SIGN, TRUNK, FOLIAGE = range(11)
MATERIAL_NAMES = ("road", "sidewalk", "grass", "facade", "glass", "car body", "car glass", "metal", "sign",
                  "trunk", "foliage")


@dataclass(frozen=True)
class LidarConfig:
    """A spinning 64-beam LiDAR like KITTI's Velodyne HDL-64E, rendered by ray casting.

    upper_block/lower_block: elevations (deg) of the first and last laser of
        the two blocks of 32 (HDL-64E: +2 to -8.33 in steps of about 1/3 deg,
        -8.83 to -24.8 in steps of about 1/2 deg); evenly spaced inside a block.
    horizontal_resolution_deg: azimuth step of one revolution (HDL-64E at
        10 Hz: about 0.17; 0.2 gives 1800 columns, coarser is faster).
    range_noise_m: Gaussian noise along the ray (HDL-64E spec: < 2 cm, 1 sigma).
    max_range/min_range: returns beyond max_range are lost (80-120 m is the
        HDL-64E's range on cars and pavement); returns closer than min_range
        are dropped as KITTI's ring of missing points around the car.
    height: sensor above the road under the car (KITTI: 1.73 m).
    ego_boxes: the own car in the sensor frame (x forward, y left, z up),
        boxes (xmin, xmax, ymin, ymax, zmin, zmax): the cabin under the roof
        rack and the body from bonnet to boot; rays that reach them before
        the scene return nothing (self-occlusion: the car's own points are
        removed, as they are within min_range anyway).
    dropout: random missing returns at any range; dropout_far: extra drop
        probability growing quadratically with range up to max_range (weak
        returns far away).
    max_incidence_deg: returns at grazing incidence above this are lost; from
        soft_incidence_deg the drop probability grows linearly to 1 (the far
        ground rings thin out: about 20 % lost at 50 m, 85 % at 100 m).
    material_reflectance: KITTI-like reflectance (0-1) per material at normal
        incidence, lowered by the incidence and jittered per return.
    material_dropout: extra drop probability per material (glass lets most
        rays through, car windows too).
    material_depth_m: one-sided extra range (half-normal, this sigma) per
        material: rays enter foliage before they return.
    """

    beams: int = 64
    upper_block: tuple[float, float] = (2.0, -8.33)
    lower_block: tuple[float, float] = (-8.83, -24.8)
    horizontal_resolution_deg: float = 0.2
    range_noise_m: float = 0.02
    max_range: float = 100.0
    min_range: float = 2.7
    height: float = 1.73
    ego_boxes: tuple[tuple[float, float, float, float, float, float], ...] = (
        (-0.9, 0.7, -0.62, 0.62, -1.2, -0.30), (-2.5, 1.9, -0.9, 0.9, -1.5, -0.85))
    dropout: float = 0.02
    dropout_far: float = 0.15
    max_incidence_deg: float = 89.5
    soft_incidence_deg: float = 86.0
    material_reflectance: tuple[float, ...] = (0.22, 0.28, 0.35, 0.30, 0.10, 0.25, 0.08, 0.40, 0.90, 0.30, 0.45)
    material_dropout: tuple[float, ...] = (0.0, 0.0, 0.03, 0.0, 0.75, 0.02, 0.6, 0.0, 0.0, 0.0, 0.15)
    material_depth_m: tuple[float, ...] = (0.0, 0.0, 0.02, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.15)

    @property
    def columns(self) -> int:
        """Azimuth steps per revolution."""
        return max(1, round(360.0 / self.horizontal_resolution_deg))


@dataclass(frozen=True)
class StreetConfig:
    """Procedural towns: a grid of streets, blocks of buildings or a campus, street furniture, trees.

    campus_probability: share of scenes laid out as a campus (buildings set
        back on lawns, more trees, fewer parked cars) instead of city streets.
    streets: range of the number of street lines per axis.
    block_length: distance between neighbouring parallel streets (centre lines).
    margin: blocks beyond the outermost streets, up to the scene border.
    lane_width/parking_width: a street has two lanes and, per side, a parking
        lane with probability parking_probability; sidewalk_width per street.
    curb_height: blocks stand this much above the road (a vertical curb).
    grade: largest overall slope of the ground (rise over run), per axis.
    bumps: range of the number of smooth hills/dips; bump_height their
        amplitude, bump_radius their size.
    ground_cell: side of the ground mesh cells.
    building_height/building_width/building_depth: building boxes; setback
        (street layout) from the sidewalk edge; campus_setback for campuses.
    relief_probability: share of facades with pilasters and floor bands
        (window recesses between them); upper_setback_probability: share of
        buildings with a smaller storey set back on top.
    car_gap: gaps between parked cars; pole_spacing: street lights along a
        sidewalk; tree_spacing: street trees; sign_probability: a sign per pole gap.
    crown_blobs: small primitives jittered into one tree crown.
    """

    campus_probability: float = 0.35
    streets: tuple[int, int] = (3, 5)
    block_length: tuple[float, float] = (55.0, 120.0)
    margin: tuple[float, float] = (35.0, 60.0)
    lane_width: float = 3.5
    parking_width: float = 2.3
    parking_probability: float = 0.7
    sidewalk_width: tuple[float, float] = (2.5, 5.0)
    curb_height: float = 0.15
    grade: float = 0.04
    bumps: tuple[int, int] = (3, 9)
    bump_height: tuple[float, float] = (0.2, 1.5)
    bump_radius: tuple[float, float] = (15.0, 60.0)
    ground_cell: float = 2.0
    building_height: tuple[float, float] = (5.0, 28.0)
    building_width: tuple[float, float] = (10.0, 35.0)
    building_depth: tuple[float, float] = (10.0, 22.0)
    setback: tuple[float, float] = (0.0, 2.5)
    campus_setback: tuple[float, float] = (8.0, 25.0)
    relief_probability: float = 0.6
    upper_setback_probability: float = 0.35
    car_gap: tuple[float, float] = (0.8, 14.0)
    pole_spacing: tuple[float, float] = (22.0, 40.0)
    tree_spacing: tuple[float, float] = (7.0, 16.0)
    sign_probability: float = 0.3
    crown_blobs: tuple[int, int] = (10, 24)
    cylinder_segments: int = 10


@dataclass(frozen=True)
class DriveConfig:
    """A car driving along the streets, one drive (one KITTI sequence) per scene.

    length: metres driven per sequence (the last sequence of a set is cut
        short once the requested pairs are reached).
    step: distance between consecutive frames (10 Hz at 36-72 km/h); the car
        drives slower in turns.
    turn_probability: at an intersection, the chance of turning left or right
        rather than going straight (never back).
    turn_radius: corners are arcs of this radius (drawn per corner).
    wander_m: slow sideways wander inside the lane.
    suspension_deg: small roll and pitch of the body over the road's own tilt.
    """

    length: float = 450.0
    step: tuple[float, float] = (1.0, 2.0)
    turn_probability: float = 0.45
    turn_radius: tuple[float, float] = (6.0, 11.0)
    wander_m: float = 0.3
    suspension_deg: float = 0.3


@dataclass(frozen=True)
class OutdoorConfig:
    """Everything the outdoor generator reads; `to_dict` is stored with each output."""

    lidar: LidarConfig = field(default_factory=LidarConfig)
    street: StreetConfig = field(default_factory=StreetConfig)
    drive: DriveConfig = field(default_factory=DriveConfig)

    # the indoor SynthConfig's: asdict(self), and a copy with whole sections replaced,
    # e.g. cfg.with_(lidar=LidarConfig(horizontal_resolution_deg=0.4))
    to_dict = SynthConfig.to_dict
    with_ = SynthConfig.with_
