"""A virtual Kinect v1: ray-cast depth frames with the sensor's noise and missing returns, fused into fragments.

Camera frames follow the OpenCV / Kinect convention of the real frames: x
right, y down, z along the optical axis; a pixel (u, v) with depth z is the
point ((u - cx) z / fx, (v - cy) z / fy, z). Poses are camera-to-scene (4, 4).

Per ray, in this order:
1. cast from the camera centre; the direction has unit z in the camera, so the
   hit distance is the depth z;
2. outside [min_range, max_range]: no return;
3. incidence angle theta between ray and surface normal above
   max_incidence_deg: no return; from soft_incidence_deg a growing chance;
4. random drops growing with depth and per material (screens, dark fabric);
5. the projector, `projector_baseline` to the right of the camera, must see
   the point too (Kinect shadows);
6. the device's fixed depth distortion pattern (smooth over the image,
   growing with z^2), axial noise sigma(z, theta) of Nguyen et al. 2012,
   then disparity quantisation in 1/8 pixel.
A fragment fuses its frames in the frame of its first camera, through poses
with a small tracking drift, by TSDF fusion as the 3DMatch toolbox does
(or, with fusion="points", by plain accumulation, whose surfaces are as
thick as the noise), crops to the 3DMatch volume in front of the first
camera and keeps the barycentre of each 2.5 cm voxel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from amr.geometry import grid_subsample

from .config import FragmentConfig, SensorConfig
from .mesh import TriMesh


@dataclass
class Fragment:
    """points (N, 3) float32 in the fragment frame (its first camera); pose (4, 4) fragment-to-scene."""

    points: np.ndarray
    pose: np.ndarray
    frames: int
    returns: int  # fused returns before voxelisation
    rays: int


@dataclass
class Frames:
    """Depth frames (F, H, W) float32 metres along the optical axis, 0 = no return; pixel grids shifted by offsets (F, 2)."""

    depth: np.ndarray
    offsets: np.ndarray
    rays: int

    def points(self, k: int, cfg: SensorConfig) -> np.ndarray:
        """Returns of frame k as points (R, 3) float32 in its camera."""
        dirs = _frame_directions(cfg, self.offsets[k:k + 1])[0]
        z = self.depth[k].reshape(-1)
        valid = z > 0
        return dirs[valid] * z[valid, None]


def pixel_directions(cfg: SensorConfig, offset=(0.0, 0.0)) -> np.ndarray:
    """Camera-frame ray directions (H*W, 3) float64 with unit z, row-major pixels shifted by offset (2,) pixels."""
    u = np.arange(cfg.width, dtype=np.float64) + 0.5 + offset[0]
    v = np.arange(cfg.height, dtype=np.float64) + 0.5 + offset[1]
    uu, vv = np.meshgrid(u, v)
    dirs = np.stack([(uu - cfg.cx) / cfg.fx, (vv - cfg.cy) / cfg.fy, np.ones_like(uu)], axis=-1)
    return dirs.reshape(-1, 3)


def _frame_directions(cfg: SensorConfig, offsets: np.ndarray) -> np.ndarray:
    """(F, H*W, 3) float32 directions, frame f's pixel grid shifted by offsets[f] (2,) pixels."""
    base = pixel_directions(cfg).astype(np.float32)
    shift = np.zeros((len(offsets), 1, 3), dtype=np.float32)
    shift[:, 0, 0] = offsets[:, 0] / cfg.fx
    shift[:, 0, 1] = offsets[:, 1] / cfg.fy
    return base[None] + shift


@dataclass(frozen=True)
class DepthDistortion:
    """A device's fixed-pattern depth error: z -> z + z^2 D(x, y), D smooth over the normalised image.

    D is a sum of random plane waves (x = (u - cx) / fx, y = (v - cy) / fy) plus
    a radial term; rms is the RMS of D in metres per m^2 of depth (1 mm/m^2:
    about 4 mm at 2 m, 1 cm at 3 m), as the low-frequency bias of a Kinect v1
    that survives the averaging of a TSDF.
    """

    waves: np.ndarray  # (n, 4): amplitude, frequency x, frequency y, phase
    radial: float

    @staticmethod
    def draw(rng: np.random.Generator, rms: float, n: int = 5) -> DepthDistortion:
        waves = np.zeros((n, 4))
        waves[:, 0] = rng.normal(0.0, 1.0, n)
        waves[:, 1:3] = rng.uniform(-3.0, 3.0, (n, 2))
        waves[:, 3] = rng.uniform(0, 2 * np.pi, n)
        radial = float(rng.normal(0.0, 1.0))
        # normalise: cosines have RMS 1/sqrt(2), r^2 - mean about 0.1 over the image
        scale = rms / max(np.sqrt(0.5 * np.sum(waves[:, 0] ** 2) + (0.1 * radial) ** 2), 1e-9)
        waves[:, 0] *= scale
        return DepthDistortion(waves, radial * scale)

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        d = self.radial * (x**2 + y**2 - 0.15)
        for amp, fx, fy, ph in self.waves:
            d = d + amp * np.cos(2 * np.pi * (fx * x + fy * y) + ph)
        return d


def _smooth_unit_field(rng: np.random.Generator, shape: tuple[int, ...], sigma_px: float) -> np.ndarray:
    """Gaussian noise (..., H, W) float32 with unit variance, smoothed over sigma_px pixels."""
    from scipy.ndimage import gaussian_filter

    field = rng.standard_normal(shape, dtype=np.float32)
    if sigma_px < 0.3:
        return field
    sigmas = (0.0,) * (len(shape) - 2) + (sigma_px, sigma_px)
    field = gaussian_filter(field, sigmas, mode="wrap")
    return field / np.float32(1.0 / (2.0 * np.sqrt(np.pi) * sigma_px))  # the filter's std for white noise


def _noise_fields(rng: np.random.Generator, n_frames: int, cfg: SensorConfig) -> np.ndarray:
    """Per-frame unit noise (F, H, W): spatially smooth, partly the same in every frame of the fragment."""
    sigma_px = cfg.noise_correlation_px * cfg.width / 640.0
    frames = _smooth_unit_field(rng, (n_frames, cfg.height, cfg.width), sigma_px)
    rho = np.float32(cfg.noise_correlation)
    if rho <= 0:
        return frames
    fixed = _smooth_unit_field(rng, (cfg.height, cfg.width), sigma_px)
    return rho * fixed[None] + np.sqrt(np.float32(1.0) - rho * rho) * frames


def axial_sigma(z: np.ndarray, theta: np.ndarray, cfg: SensorConfig) -> np.ndarray:
    """Nguyen et al. (2012) Kinect axial noise, metres, for depth z (m) and incidence theta (rad)."""
    theta = np.minimum(theta, np.deg2rad(85.0))
    return cfg.noise_a + cfg.noise_b * (z - 0.4) ** 2 + cfg.noise_c / np.sqrt(z) * theta**2 / (
        np.pi / 2 - theta) ** 2


def _small_motion(rng: np.random.Generator, sigma_m: float, sigma_deg: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(0.0, np.deg2rad(sigma_deg), 3)).as_matrix()
    T[:3, 3] = rng.normal(0.0, sigma_m, 3)
    return T


def render_frames(raycaster, mesh: TriMesh, poses: np.ndarray, rng: np.random.Generator,
                  cfg: SensorConfig, threads: int = 1, distortion: DepthDistortion | None = None) -> Frames:
    """Simulated depth frames at camera-to-scene poses (F, 4, 4)."""
    import open3d as o3d

    f32 = np.float32
    n_frames = len(poses)
    n_pix = cfg.width * cfg.height
    # a random sub-pixel shift per frame samples the surfaces as a finer sensor would
    offsets = rng.uniform(-0.5, 0.5, (n_frames, 2))
    dirs_cam = _frame_directions(cfg, offsets)
    rot = poses[:, :3, :3].astype(f32)
    origins = poses[:, :3, 3].astype(f32)
    rays = np.empty((n_frames, n_pix, 6), dtype=f32)
    rays[..., :3] = origins[:, None, :]
    np.matmul(dirs_cam, rot.transpose(0, 2, 1), out=rays[..., 3:])
    rays = rays.reshape(-1, 6)
    hit = raycaster.cast_rays(o3d.core.Tensor(rays), nthreads=threads)
    z = hit["t_hit"].numpy()
    idx = np.flatnonzero((z >= cfg.min_range) & (z <= cfg.max_range))  # inf (no hit) fails both
    z = z[idx]
    d = rays[idx, 3:]
    normals = hit["primitive_normals"].numpy()[idx]
    inv_len = 1.0 / np.sqrt(1.0 + dirs_cam[..., 0] ** 2 + dirs_cam[..., 1] ** 2).reshape(-1)
    cos_inc = np.abs(normals[:, 0] * d[:, 0] + normals[:, 1] * d[:, 1] + normals[:, 2] * d[:, 2]) * inv_len[idx]
    theta = np.arccos(np.minimum(cos_inc, f32(1.0)))
    max_inc, soft = np.deg2rad(cfg.max_incidence_deg), np.deg2rad(cfg.soft_incidence_deg)
    p_keep = 1.0 - np.clip((theta - f32(soft)) / f32(max(max_inc - soft, 1e-6)), f32(0.0), f32(1.0))
    p_keep *= f32(1.0 - cfg.dropout_near) - f32(cfg.dropout_far - cfg.dropout_near) * (z / f32(cfg.max_range)) ** 2
    material_keep = (1.0 - np.asarray(cfg.material_dropout, dtype=f32))
    p_keep *= material_keep[mesh.materials[hit["primitive_ids"].numpy()[idx]]]
    keep = (theta < f32(max_inc)) & (rng.random(len(idx), dtype=f32) < p_keep)
    idx, z, theta = idx[keep], z[keep], theta[keep]
    frame = idx // n_pix
    if cfg.projector_baseline > 0 and len(idx):
        o = origins[frame]
        points = o + z[:, None] * rays[idx, 3:]
        projector = o + f32(cfg.projector_baseline) * rot[frame, :, 0]
        to_point = points - projector
        length = np.sqrt(np.einsum("ni,ni->n", to_point, to_point))
        to_point *= (1.0 - 0.01 / np.maximum(length, f32(0.02)))[:, None]
        occluded = raycaster.test_occlusions(o3d.core.Tensor(np.concatenate([projector, to_point], axis=1)),
                                             tnear=1e-3, tfar=1.0, nthreads=threads).numpy()
        lit = ~occluded
        idx, z, theta, frame = idx[lit], z[lit], theta[lit], frame[lit]
    if distortion is not None:  # evaluated on the unshifted pixel grid (the shift is below a pixel)
        base = dirs_cam[0]
        pattern = distortion(base[:, 0], base[:, 1]).astype(f32)
        z = z + z * z * pattern[idx % n_pix]
    noise = _noise_fields(rng, n_frames, cfg).reshape(-1)[idx]
    z = z + axial_sigma(z, theta, cfg).astype(f32) * noise
    if cfg.disparity_step > 0:
        fb = f32(cfg.focal_640 * 0.075)  # disparity (pixels at 640 px) times depth
        steps = np.maximum(np.round(fb / np.maximum(z, f32(1e-3)) / f32(cfg.disparity_step)), f32(1.0))
        z = fb / (steps * f32(cfg.disparity_step))
    inside = (z >= cfg.min_range) & (z <= cfg.max_range)
    depth = np.zeros(n_frames * n_pix, dtype=f32)
    depth[idx[inside]] = z[inside]
    return Frames(depth.reshape(n_frames, cfg.height, cfg.width), offsets, len(rays))


def fusion_poses(poses: np.ndarray, rng: np.random.Generator, cfg: SensorConfig) -> np.ndarray:
    """Camera-to-first-camera poses (F, 4, 4) as a tracker would estimate them: the truth with a small drift."""
    drift = np.eye(4)
    world_to_first = np.linalg.inv(poses[0])
    fuse = np.empty_like(poses)
    for k in range(len(poses)):
        if k > 0 and (cfg.tracking_noise_m > 0 or cfg.tracking_noise_deg > 0):
            drift = drift @ _small_motion(rng, cfg.tracking_noise_m, cfg.tracking_noise_deg)
        fuse[k] = world_to_first @ poses[k] @ drift
    return fuse


def fuse_points(frames: Frames, fuse: np.ndarray, sensor: SensorConfig, fragment: FragmentConfig) -> np.ndarray:
    """Accumulates the returns of all frames (R, 3) float32 in the first camera's frame, no averaging."""
    clouds = []
    for k in range(len(fuse)):
        pts = frames.points(k, sensor)
        clouds.append(pts @ fuse[k, :3, :3].T.astype(np.float32) + fuse[k, :3, 3].astype(np.float32))
    return np.concatenate(clouds) if clouds else np.zeros((0, 3), np.float32)


def _mask_outside(depth: np.ndarray, offset: np.ndarray, fuse: np.ndarray, cfg: SensorConfig,
                  box: tuple, margin: float) -> np.ndarray:
    """depth (H, W) with the returns outside box (grown by margin, first camera frame) set to 0."""
    dirs = _frame_directions(cfg, offset[None])[0].reshape(depth.shape + (3,))
    pts = dirs * depth[..., None]
    pts = pts @ fuse[:3, :3].T.astype(np.float32) + fuse[:3, 3].astype(np.float32)
    lo, hi = np.array(box[0::2]) - margin, np.array(box[1::2]) + margin
    inside = np.all((pts >= lo) & (pts <= hi), axis=-1)
    return np.where(inside, depth, np.float32(0.0))


def fuse_tsdf(frames: Frames, fuse: np.ndarray, sensor: SensorConfig, fragment: FragmentConfig) -> np.ndarray:
    """TSDF fusion of the frames (open3d VoxelBlockGrid), surface points (R, 3) in the first camera's frame.

    As the 3DMatch toolbox builds its fragments (projective TSDF, 6 mm voxels,
    3 cm truncation, surface where observed more than once), at a coarser
    voxel that still resolves the 2.5 cm output.
    """
    import open3d as o3d
    import open3d.core as o3c

    voxel = fragment.tsdf_voxel
    trunc_mult = fragment.tsdf_truncation / voxel
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32), attr_channels=((1), (1)),
        voxel_size=voxel, block_resolution=8, block_count=4000, device=o3c.Device("CPU:0"))
    integrated = 0
    for k in range(len(fuse)):
        if not np.any(frames.depth[k] > 0):  # open3d refuses a frame that touches no block
            continue
        integrated += 1
        depth = frames.depth[k]
        if fragment.crop is not None:  # integrate only what lands in the fused volume (3DMatch's cube)
            depth = _mask_outside(depth, frames.offsets[k], fuse[k], sensor, fragment.crop, fragment.tsdf_truncation)
            if not np.any(depth > 0):
                integrated -= 1
                continue
        ox, oy = frames.offsets[k]
        # pixel i is the ray through u = i + 0.5 + ox; open3d reads pixel floor(fx x / z + cx')
        # (checked: noise-free frames fuse onto the mesh within 2 mm with this, 1.2 cm at 80 px with cx - 0.5)
        K = np.array([[sensor.fx, 0.0, sensor.cx - ox], [0.0, sensor.fy, sensor.cy - oy], [0.0, 0.0, 1.0]])
        intrinsic = o3c.Tensor(K, o3c.float64)
        extrinsic = o3c.Tensor(np.linalg.inv(fuse[k]), o3c.float64)
        image = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth)))
        depth_max = sensor.max_range + 0.01
        try:
            blocks = grid.compute_unique_block_coordinates(image, intrinsic, extrinsic, 1.0, depth_max, trunc_mult)
        except RuntimeError:  # "no block is touched": a frame with a handful of returns
            integrated -= 1
            continue
        grid.integrate(blocks, image, intrinsic, extrinsic, 1.0, depth_max, trunc_mult)
    if integrated == 0:
        return np.zeros((0, 3), np.float32)
    try:
        cloud = grid.extract_point_cloud(weight_threshold=float(fragment.tsdf_min_weight))
    except RuntimeError:  # no voxel seen often enough: open3d fails on the empty result
        return np.zeros((0, 3), np.float32)
    if "positions" not in cloud.point:
        return np.zeros((0, 3), np.float32)
    return cloud.point.positions.numpy().astype(np.float32)


def crop_box(points: np.ndarray, box: tuple[float, float, float, float, float, float] | None) -> np.ndarray:
    """Points inside (xmin, xmax, ymin, ymax, zmin, zmax) of the first camera's frame; all if box is None."""
    if box is None or len(points) == 0:
        return points
    lo, hi = np.array(box[0::2]), np.array(box[1::2])
    return points[np.all((points >= lo) & (points <= hi), axis=1)]


def render_fragment(raycaster, mesh: TriMesh, poses: np.ndarray, rng: np.random.Generator,
                    sensor: SensorConfig, fragment: FragmentConfig, threads: int = 1,
                    distortion: DepthDistortion | None = None) -> Fragment:
    """Fuses depth frames at camera-to-scene poses (F, 4, 4) into one fragment in the first camera's frame.

    distortion: the device's fixed depth pattern (one per scene in the generator); None for none.
    """
    poses = np.asarray(poses, dtype=np.float64)
    frames = render_frames(raycaster, mesh, poses, rng, sensor, threads, distortion)
    fuse = fusion_poses(poses, rng, sensor)
    returns = int(np.count_nonzero(frames.depth))
    if fragment.fusion == "tsdf":
        pts = fuse_tsdf(frames, fuse, sensor, fragment)
        min_obs = 1
    elif fragment.fusion == "points":
        pts = fuse_points(frames, fuse, sensor, fragment)
        min_obs = fragment.min_observations
    else:
        raise ValueError(f"fusion must be 'tsdf' or 'points', got {fragment.fusion!r}")
    pts = crop_box(pts, fragment.crop)
    if len(pts) == 0:
        return Fragment(np.zeros((0, 3), np.float32), poses[0].copy(), len(poses), returns, frames.rays)
    centres, inverse = grid_subsample(pts, fragment.voxel_size, return_inverse=True)
    if min_obs > 1:
        centres = centres[np.bincount(inverse, minlength=len(centres)) >= min_obs]
    return Fragment(centres.astype(np.float32), poses[0].copy(), len(poses), returns, frames.rays)
