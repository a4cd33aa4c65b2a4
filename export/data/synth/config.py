"""Configuration of the synthetic generator: one frozen dataclass per concern.

Units are metres, seconds and degrees. The defaults aim at 3DMatch fragments:
a hand-held Kinect v1 (structured light, 640x480, 57 x 45 deg field of view)
whose depth frames are fused 50 at a time into one fragment, voxelised at
2.5 cm.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

# Material ids of the scene triangles; the sensor drops returns per material
# (SensorConfig.material_dropout is indexed by these).
MATTE, DARK, SCREEN, SHINY = 0, 1, 2, 3


@dataclass(frozen=True)
class SensorConfig:
    """A Kinect-v1-like depth camera, rendered by ray casting.

    width/height: the rendered resolution. The real sensor is 640x480; a
        quarter of it per frame, with a random sub-pixel offset per frame, keeps
        ray casting cheap, and the 20-50 fused frames fill a 2.5 cm grid as
        densely as full frames do.
    focal_640: focal length in pixels at 640 px width (Kinect: 585, the value
        of the 7-Scenes / 3DMatch intrinsics); scaled to `width`.
    min_range/max_range: valid depth along the optical axis (hand-held Kinect,
        0.3-4 m as in the issue; the real device returns up to ~4.5 m).
    noise_*: axial noise of Nguyen et al. 2012 (Kinect v1):
        sigma(z, theta) = a + b (z - 0.4)^2 + c / sqrt(z) * theta^2 / (pi/2 - theta)^2,
        about 1.9 mm at 1 m, 6 mm at 2 m and 2.6 cm at 4 m at normal incidence.
    noise_correlation_px: the axial noise is smooth across the image over
        about this many pixels (at 640 px; a Kinect matches 9x9 windows of
        its speckle pattern, so neighbouring pixels err together and a
        single frame looks wavy rather than rough).
    noise_correlation: correlation of the axial noise of one pixel between
        the frames of a fragment. A Kinect matches a fixed speckle pattern, so
        with the camera nearly still its errors repeat from frame to frame
        and fusion averages them out much less than sqrt(frames).
    distortion_rms: RMS of the device's fixed-pattern depth error, metres per
        m^2 of depth (a smooth field over the image; one device per scene).
        Unlike the per-frame noise it survives the fusion of many frames and
        leaves the gentle waviness of real fused surfaces. 0 disables it.
    disparity_step: the Kinect quantises disparity in 1/8 pixel (at 640 px and
        a 7.5 cm baseline): depth steps of 2.8 mm at 1 m, 4.6 cm at 4 m, the
        "ridges" of far walls in real fragments. 0 disables quantisation.
    projector_baseline: distance between the IR projector and the IR camera
        along the camera x axis; points the projector does not light are missed
        (the shadow band beside foreground objects). 0 disables the test.
    max_incidence_deg: returns at grazing incidence (angle between ray and
        surface normal) above this are missing; from `soft_incidence_deg` the
        drop probability grows linearly to 1.
    dropout_near/dropout_far: random missing returns, probability growing
        quadratically with depth from `dropout_near` at 0 m to `dropout_far` at
        max_range.
    material_dropout: extra drop probability per material (matte, dark fabric /
        black plastic, screens, shiny metal or glass).
    tracking_noise_*: per-frame random-walk error of the camera poses used to
        fuse the frames (KinectFusion-like drift inside one fragment); the
        ground truth of the fragment stays the true pose of its first frame.
    """

    width: int = 160
    height: int = 120
    focal_640: float = 585.0
    min_range: float = 0.3
    max_range: float = 4.0
    noise_a: float = 0.0012
    noise_b: float = 0.0019
    noise_c: float = 0.0001
    noise_correlation_px: float = 5.0
    noise_correlation: float = 0.8
    distortion_rms: float = 0.001
    disparity_step: float = 0.125
    projector_baseline: float = 0.075
    max_incidence_deg: float = 78.0
    soft_incidence_deg: float = 65.0
    dropout_near: float = 0.02
    dropout_far: float = 0.30
    material_dropout: tuple[float, float, float, float] = (0.0, 0.25, 0.9, 0.5)
    tracking_noise_m: float = 0.001
    tracking_noise_deg: float = 0.05

    @property
    def fx(self) -> float:
        return self.focal_640 * self.width / 640.0

    @property
    def fy(self) -> float:
        return self.focal_640 * self.width / 640.0

    @property
    def cx(self) -> float:
        return self.width / 2.0

    @property
    def cy(self) -> float:
        return self.height / 2.0


@dataclass(frozen=True)
class SceneConfig:
    """Procedural indoor scenes: floor plans, openings, furniture.

    layout_weights: probabilities of the floor plans (one rectangular room, an
        L-shaped room, two rooms, three rooms) in that order.
    room_size: range of the outer extent of the floor plan per axis (a two or
        three room plan draws from the upper part).
    wall_height: floor to ceiling.
    wall_thickness: interior walls use the lower part of the range.
    furniture_density: scales how many pieces each room receives (1 = a
        lived-in room, 0 = empty rooms; the empty ones are ambiguous).
    clutter_density: scales the small objects put on tables, shelves, counters.
    cylinder_segments: facets of cylinders (lamps, pots, legs, cups).
    """

    layout_weights: tuple[float, float, float, float] = (0.3, 0.3, 0.25, 0.15)
    room_size: tuple[float, float] = (3.2, 8.5)
    wall_height: tuple[float, float] = (2.4, 3.0)
    wall_thickness: tuple[float, float] = (0.1, 0.25)
    furniture_density: float = 1.0
    clutter_density: float = 1.0
    cylinder_segments: int = 12


@dataclass(frozen=True)
class TrajectoryConfig:
    """Hand-held scanning walk through the scene, one per scene.

    walks: independent walks per scene (different starts, different routes);
        the scene's fragments are spread over them, so pairs come both from
        nearby moments of one walk and from revisits on another.
    duration: length of each walk in seconds; fragments are windows of it.
    camera_height: height of the camera above the floor (hand-held).
    walk_speed: speed between waypoints; `pause_probability` of a waypoint
        being a stand-and-pan stop (no walk, only looking around).
    leg_length: distance between waypoints.
    look_distance: preferred distance to the look-at target.
    pan_rate_deg: targets are preferably chosen so the gaze turns no faster.
    pitch_deg: allowed tilt of the optical axis (negative looks down).
    sway_deg/tremor_deg: amplitude of the slow scanning sway and of the fast
        hand tremor around the look-at direction.
    wall_clearance: minimum distance from walls and tall furniture.
    """

    walks: int = 2
    duration: float = 90.0
    camera_height: tuple[float, float] = (1.2, 1.75)
    walk_speed: tuple[float, float] = (0.1, 0.45)
    pause_probability: float = 0.3
    leg_length: tuple[float, float] = (0.6, 2.5)
    look_distance: tuple[float, float] = (1.0, 3.5)
    pan_rate_deg: float = 25.0
    pitch_deg: tuple[float, float] = (-55.0, 10.0)
    sway_deg: float = 8.0
    tremor_deg: float = 0.4
    wall_clearance: float = 0.4


@dataclass(frozen=True)
class FragmentConfig:
    """Fusion of depth frames into fragments, like 3DMatch.

    frames: rendered depth frames fused per fragment (3DMatch fuses 50 full
        frames; 20 quarter-resolution frames over the same 1.67 s suffice for
        a 2.5 cm output).
    window: seconds of the walk one fragment covers (3DMatch: 50 frames of a
        30 Hz Kinect, 1.67 s).
    fusion: "tsdf" (as the 3DMatch toolbox: surfaces are the zero crossing
        of the averaged truncated signed distance, thin and denoised) or
        "points" (all returns accumulated: surfaces as thick as the noise,
        unlike 3DMatch; faster).
    tsdf_voxel/tsdf_truncation: TSDF grid and truncation. 3DMatch: 6 mm and
        3 cm. 1 cm costs half as much and smooths a little more (planar share
        of the fragments ~0.66 against ~0.59 at 6 mm, see docs/DATA.md).
    tsdf_min_weight: surface voxels must have been seen this many times.
    crop: the fused volume in the first camera's frame, (xmin, xmax, ymin,
        ymax, zmin, zmax); 3DMatch fuses into a 3 m cube 0.5-3.5 m in front of
        the camera (500^3 voxels of 6 mm from (-1.5, -1.5, 0.5)). None keeps all.
    voxel_size: output grid (barycentre per voxel).
    min_observations: with fusion="points", voxels hit by fewer returns are
        dropped (isolated noisy returns).
    min_points: fragments with fewer points (looking at a bare wall close
        up, or out of a window) are rejected.
    per_scene: fragments drawn per scene (windows of the walk).
    """

    frames: int = 20
    window: float = 50.0 / 30.0
    fusion: str = "tsdf"
    tsdf_voxel: float = 0.01
    tsdf_truncation: float = 0.03
    tsdf_min_weight: float = 2.0
    crop: tuple[float, float, float, float, float, float] | None = (-1.5, 1.5, -1.5, 1.5, 0.5, 3.5)
    voxel_size: float = 0.025
    min_observations: int = 2
    min_points: int = 5000
    per_scene: int = 12


@dataclass(frozen=True)
class PairConfig:
    """Pair selection by overlap.

    overlap_radius: a source point overlaps if a target point lies within it
        under the ground truth (3DMatch / Predator: 3.75 cm at 2.5 cm voxels).
    bins: equal-width overlap bins between min and max overlap, filled
        equally so the overlap is uniform.
    max_per_scene_bin: pairs one scene may give to one bin, for variety.
    estimate_points: source points used to estimate a candidate's overlap
        before the exact figure is computed.
    max_scenes_factor: budget: at most max(8, factor * pairs) scenes are drawn.
    """

    overlap_radius: float = 0.0375
    bins: int = 8
    max_per_scene_bin: int = 2
    estimate_points: int = 1500
    max_scenes_factor: float = 1.0


@dataclass(frozen=True)
class SynthConfig:
    """Everything the generator reads; `to_dict` is stored with each output."""

    sensor: SensorConfig = field(default_factory=SensorConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    fragment: FragmentConfig = field(default_factory=FragmentConfig)
    pairs: PairConfig = field(default_factory=PairConfig)

    def to_dict(self) -> dict:
        return asdict(self)

    def with_(self, **sections) -> SynthConfig:
        """A copy with whole sections replaced, e.g. cfg.with_(fragment=FragmentConfig(frames=10))."""
        return replace(self, **sections)
