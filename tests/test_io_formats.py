"""The formats of issue 18: LAS/LAZ, E57, depth PNG, KITTI .bin and PCD LZF, each read from a file
its own library wrote, with the typed errors that reach the CLI (exit 2) and HTTP (4xx)."""

import importlib
import io
import json
import sys

import numpy as np
import pytest
from conftest import SHARED_DATA, requires_shared

from amr.api.errors import status_of
from amr.cli import main
from amr.io import (
    DepthCamera,
    DepthCameraError,
    FormatLibraryMissingError,
    InvalidPointCloudError,
    MissingIntrinsicsError,
    PointCloudDecodeError,
    UnsupportedFormatError,
    camera_from_argument,
    camera_from_text,
    decode_point_cloud,
    read_point_cloud,
)

Image = pytest.importorskip("PIL.Image")  # a core dependency


def optional_module(name: str):
    try:
        return importlib.import_module(name)
    except ImportError:
        return None


# The optional libraries of the `formats` extra (make test installs it).
laspy, pye57, lzf = optional_module("laspy"), optional_module("pye57"), optional_module("lzf")
needs_laspy = pytest.mark.skipif(laspy is None, reason="laspy/lazrs not installed (the las or formats extra)")
needs_pye57 = pytest.mark.skipif(pye57 is None, reason="pye57 not installed (the e57 or formats extra)")
needs_lzf = pytest.mark.skipif(lzf is None, reason="python-lzf not installed (the formats extra)")

# A georeferenced origin (UTM-like eastings and northings, metres): float32 would keep 0.5 m of it.
GEO_OFFSET = np.array([512_345.0, 5_402_187.0, 231.0])
KINECT = DepthCamera(585.0, 585.0, 320.0, 240.0, 1000.0)
KINECT_FOLDER = SHARED_DATA / "7scenes_redkitchen_kinect_frames"


@pytest.fixture
def local_points(rng) -> np.ndarray:
    """(500, 3) float64 metres in a 20 m box: a site's points before georeferencing."""
    return rng.uniform(0.0, 20.0, (500, 3))


def las_bytes(points: np.ndarray, compress: bool, scale: float = 0.001, offset=None) -> bytes:
    """A LAS (or LAZ) file written by laspy with the given header scale and offset (default: the
    points' floored minimum, as writers of georeferenced tiles do)."""
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = np.full(3, scale)
    header.offsets = np.floor(points.min(axis=0)) if offset is None else np.asarray(offset, dtype=np.float64)
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    las.intensity = np.arange(len(points)) % 65536  # another dimension, skipped by the reader
    buffer = io.BytesIO()
    las.write(buffer, do_compress=compress, laz_backend=laspy.LazBackend.Lazrs if compress else None)
    return buffer.getvalue()


def stored_las_coordinates(data: bytes) -> np.ndarray:
    """What the file's records hold, by the LAS definition: X * scale + offset, in float64."""
    las = laspy.read(io.BytesIO(data))
    integers = np.stack([las.X, las.Y, las.Z], axis=1).astype(np.float64)
    return integers * las.header.scales + las.header.offsets


# --- LAS / LAZ ---------------------------------------------------------------------------------


@needs_laspy
@pytest.mark.parametrize("suffix", ["las", "laz"])
def test_las_and_laz_written_by_laspy_keep_scale_offset_and_float64(tmp_path, local_points, suffix):
    data = las_bytes(local_points + GEO_OFFSET, compress=suffix == "laz")
    path = tmp_path / f"site.{suffix}"
    path.write_bytes(data)
    points = read_point_cloud(path)
    assert points.dtype == np.float64 and points.shape == local_points.shape
    # exactly the records' coordinates: no shift, no float32 on the way (0.5 m at 5e6)
    np.testing.assert_array_equal(points, stored_las_coordinates(data))
    np.testing.assert_allclose(points, local_points + GEO_OFFSET, rtol=0, atol=0.0005 + 1e-9)


@needs_laspy
def test_las_scale_other_than_millimetres(local_points):
    data = las_bytes(local_points, compress=False, scale=0.01, offset=[100.0, -50.0, 3.0])
    points = decode_point_cloud(data, "las")
    np.testing.assert_allclose(points, local_points, rtol=0, atol=0.005 + 1e-9)
    assert len(np.unique(np.round(points[:, 0] * 100) % 1)) == 1  # on the 1 cm grid of the scale


@needs_laspy
def test_las_point_count_refused_before_reading(local_points):
    data = las_bytes(local_points, compress=True)
    with pytest.raises(InvalidPointCloudError, match="500 points exceed the limit of 100"):
        decode_point_cloud(data, "laz", max_points=100)


@needs_laspy
@pytest.mark.parametrize("damage", ["truncated", "garbage", "bad_signature"])
def test_corrupt_las_is_a_decode_error(local_points, damage):
    data = las_bytes(local_points, compress=True)
    corrupt = {"truncated": data[: len(data) // 2], "garbage": b"\x00" * 400,
               "bad_signature": b"LASX" + data[4:]}[damage]
    with pytest.raises(PointCloudDecodeError):
        decode_point_cloud(corrupt, "laz")


def test_missing_laspy_names_the_extra(monkeypatch, local_points):
    monkeypatch.setitem(sys.modules, "laspy", None)  # import laspy now raises ImportError
    with pytest.raises(FormatLibraryMissingError, match=r"amr-registration\[las\]") as caught:
        decode_point_cloud(b"LASF", "las")
    assert caught.value.code == "format_library_missing" and status_of(caught.value) == 415


# --- E57 ---------------------------------------------------------------------------------------


def write_e57(path, scans) -> None:
    """An E57 file written by pye57: scans are (local points (N, 3), translation, invalid mask)."""
    e57 = pye57.E57(str(path), mode="w")
    for index, (points, translation, invalid) in enumerate(scans):
        fields = {"cartesianX": points[:, 0], "cartesianY": points[:, 1], "cartesianZ": points[:, 2]}
        if invalid is not None:
            fields["cartesianInvalidState"] = np.where(invalid, 2, 0).astype(np.int8)
        # rotation (w, x, y, z): 90 degrees about z for the second scan
        rotation = np.array([1.0, 0, 0, 0]) if index == 0 else np.array([np.sqrt(0.5), 0, 0, np.sqrt(0.5)])
        e57.write_scan_raw(fields, name=f"scan{index}", rotation=rotation, translation=np.asarray(translation))
    e57.close()


@needs_pye57
def test_e57_written_by_pye57_poses_applied_invalid_dropped(tmp_path, local_points):
    first, second = local_points[:200], local_points[200:]
    invalid = np.zeros(len(second), dtype=bool)
    invalid[:10] = True
    path = tmp_path / "site.e57"
    write_e57(path, [(first, GEO_OFFSET, None), (second, GEO_OFFSET + [5.0, 0, 0], invalid)])
    points = read_point_cloud(path)
    # pye57 stores single precision coordinates; the pose is applied in float64 on reading
    stored_first, stored_second = first.astype(np.float32), second[~invalid].astype(np.float32)
    turn = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    expected = np.concatenate([stored_first + GEO_OFFSET, stored_second @ turn.T + GEO_OFFSET + [5.0, 0, 0]])
    assert points.dtype == np.float64 and points.shape == (490, 3)
    np.testing.assert_allclose(points, expected, rtol=0, atol=1e-9)
    # the same through bytes (an upload goes through a temporary file)
    np.testing.assert_array_equal(decode_point_cloud(path.read_bytes(), "e57"), points)


@needs_pye57
def test_e57_point_count_refused_and_corrupt_file(tmp_path, local_points):
    path = tmp_path / "site.e57"
    write_e57(path, [(local_points, np.zeros(3), None)])
    with pytest.raises(InvalidPointCloudError, match="500 points exceed the limit of 100"):
        read_point_cloud(path, max_points=100)
    data = path.read_bytes()
    for corrupt in (data[: len(data) // 2], b"ASTM-E57" + b"\x00" * 2000, b""):
        with pytest.raises(PointCloudDecodeError):
            decode_point_cloud(corrupt, "e57")


def test_missing_pye57_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pye57", None)
    with pytest.raises(FormatLibraryMissingError, match=r"amr-registration\[e57\]"):
        decode_point_cloud(b"ASTM-E57", "e57")


# --- depth PNG ---------------------------------------------------------------------------------


def png_bytes(array: np.ndarray) -> bytes:
    """A PNG written by Pillow (16-bit greyscale for uint16 arrays)."""
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG")
    return buffer.getvalue()


@pytest.fixture
def depth_image(rng) -> np.ndarray:
    """(48, 64) uint16 millimetres, 0.5 to 4 m, with holes (0) and 7-Scenes' invalid 65535."""
    depth = rng.integers(500, 4000, (48, 64)).astype(np.uint16)
    depth[rng.random(depth.shape) < 0.2] = 0
    depth[0, :5] = 65535
    return depth


def test_depth_png_written_by_pillow_back_projects_in_metres(depth_image):
    camera = DepthCamera(fx=60.0, fy=58.0, cx=31.5, cy=23.5, depth_scale=1000.0)
    points = decode_point_cloud(png_bytes(depth_image), "png", camera=camera)
    rows, columns = np.nonzero((depth_image != 0) & (depth_image != 65535))
    z = depth_image[rows, columns] / 1000.0
    expected = np.stack([(columns - 31.5) * z / 60.0, (rows - 23.5) * z / 58.0, z], axis=1)
    np.testing.assert_allclose(points, expected, rtol=1e-12)
    # TUM's 5000 per metre: the same image is 5 times nearer
    tum = decode_point_cloud(png_bytes(depth_image), "png", camera=camera_from_text("60,58,31.5,23.5", "tum"))
    np.testing.assert_allclose(tum, expected / 5, rtol=1e-12)


def test_depth_png_needs_intrinsics_and_16_bits(depth_image):
    with pytest.raises(MissingIntrinsicsError, match="intrinsics") as caught:
        decode_point_cloud(png_bytes(depth_image), "png")
    assert status_of(caught.value) == 422
    with pytest.raises(UnsupportedFormatError, match="16-bit"):
        decode_point_cloud(png_bytes((depth_image // 256).astype(np.uint8)), "png", camera=KINECT)
    with pytest.raises(UnsupportedFormatError, match="16-bit"):
        decode_point_cloud(png_bytes(np.zeros((4, 4, 3), np.uint8)), "png", camera=KINECT)
    with pytest.raises(PointCloudDecodeError):
        decode_point_cloud(png_bytes(depth_image)[:200], "png", camera=KINECT)
    with pytest.raises(PointCloudDecodeError, match="not a readable PNG"):
        decode_point_cloud(b"\x89PNG garbage", "png", camera=KINECT)


def test_depth_png_size_refused_before_decoding(depth_image, monkeypatch):
    from PIL import ImageFile

    def no_decoding(*args, **kwargs):
        raise AssertionError("the pixels were decoded")

    monkeypatch.setattr(ImageFile.ImageFile, "load", no_decoding)
    with pytest.raises(InvalidPointCloudError, match="64x48 depth image has more pixels"):
        decode_point_cloud(png_bytes(depth_image), "png", camera=KINECT, max_points=1000)


def test_intrinsics_from_numbers_and_files(tmp_path):
    assert camera_from_text("585,585,320,240", None) == KINECT
    assert camera_from_text("585 0 320\n0 585 240\n0 0 1", "3dmatch") == KINECT
    assert camera_from_argument("585,585,320,240", "7scenes") == KINECT
    matrix_file = tmp_path / "camera-intrinsics.txt"  # as 7-Scenes writes it: tabs, exponents
    matrix_file.write_text(" 5.85e+02\t 0.0e+00\t 3.2e+02\t\n 0.0e+00\t 5.85e+02\t 2.4e+02\t\n"
                           " 0.0e+00\t 0.0e+00\t 1.0e+00\t\n")
    assert camera_from_argument(str(matrix_file), "1000") == KINECT
    assert camera_from_argument(str(matrix_file), "tum").depth_scale == 5000.0
    assert camera_from_text(None, "tum") is None


@pytest.mark.parametrize("intrinsics, depth_scale, message", [
    ("585,585,320", None, "expected 4 numbers"),
    ("585,585,320,abc", None, "expected numbers"),
    ("-585,585,320,240", None, "focal lengths must be positive"),
    ("585,585,nan,240", None, "finite"),
    ("585 1 320 0 585 240 0 0 1", None, "camera matrix must be"),
    ("585,585,320,240", "fathoms", "depth scale"),
    ("585,585,320,240", "-1000", "positive"),
])
def test_bad_intrinsics_are_typed_errors(intrinsics, depth_scale, message):
    with pytest.raises(DepthCameraError, match=message) as caught:
        camera_from_text(intrinsics, depth_scale)
    assert status_of(caught.value) == 422


def test_intrinsics_argument_that_is_neither_file_nor_numbers(tmp_path):
    with pytest.raises(DepthCameraError, match="no such file"):
        camera_from_argument(str(tmp_path / "missing-intrinsics.txt"), None)


@requires_shared
def test_kinect_depth_frame_matches_the_prepared_cloud():
    # npy/frame-000008.npy was back-projected from the same PNG when the data was gathered
    camera = camera_from_argument(str(KINECT_FOLDER / "camera-intrinsics.txt"), "7scenes")
    points = read_point_cloud(KINECT_FOLDER / "rgbd-frames" / "frame-000008.depth.png", camera=camera)
    prepared = np.load(KINECT_FOLDER / "npy" / "frame-000008.npy")
    assert points.shape == prepared.shape
    np.testing.assert_allclose(points, prepared, rtol=0, atol=1e-6)


# --- PCD LZF, KITTI .bin -------------------------------------------------------------------------


def compressed_pcd(points: np.ndarray, declared_points: int | None = None) -> bytes:
    """A binary_compressed PCD whose field-major body python-lzf compressed."""
    count = len(points) if declared_points is None else declared_points
    raw = b"".join(points[:, k].astype("<f4").tobytes() for k in range(3))
    compressed = lzf.compress(raw)
    header = ("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
              f"WIDTH {count}\nHEIGHT 1\nPOINTS {count}\nDATA binary_compressed\n").encode()
    raw_size = count * 12
    return header + np.array([len(compressed), raw_size], dtype="<u4").tobytes() + compressed


@needs_lzf
def test_pcd_lzf_body_compressed_by_python_lzf():
    grid = np.stack(np.meshgrid(np.arange(20), np.arange(15), np.arange(4)), axis=-1).reshape(-1, 3) * 0.05
    data = compressed_pcd(grid)
    assert len(data) < grid.size * 4  # repeated grid values: real back references
    np.testing.assert_array_equal(decode_point_cloud(data, "pcd"), grid.astype(np.float32).astype(np.float64))


@needs_lzf
def test_pcd_lzf_bomb_refused_before_decompressing(monkeypatch):
    def no_decompression(*args):
        raise AssertionError("decompressed before the size checks")

    monkeypatch.setattr(lzf, "decompress", no_decompression)
    small = np.zeros((10, 3))
    small[:, 0] = np.arange(10)
    # the header declares 100 million points for a few hundred bytes
    with pytest.raises(InvalidPointCloudError, match="exceed the limit"):
        decode_point_cloud(compressed_pcd(small, declared_points=100_000_000), "pcd", max_points=2_000_000)
    with pytest.raises(PointCloudDecodeError, match="raw bytes"):
        data = compressed_pcd(small)
        header_end = data.index(b"binary_compressed\n") + len(b"binary_compressed\n")
        lying = data[:header_end] + np.array([len(data) - header_end - 8, 10**9], "<u4").tobytes() + data[header_end + 8:]
        decode_point_cloud(lying, "pcd")


@needs_lzf
def test_corrupt_lzf_stream_is_a_decode_error():
    data = bytearray(compressed_pcd(np.arange(300, dtype=np.float64).reshape(100, 3)))
    data[-40:] = b"\xff" * 40
    with pytest.raises(PointCloudDecodeError, match="LZF"):
        decode_point_cloud(bytes(data), "pcd")


@needs_lzf
def test_pcd_lzf_without_python_lzf_falls_back_to_the_pure_python_decoder(monkeypatch):
    grid = np.stack(np.meshgrid(np.arange(10), np.arange(6), np.arange(3)), axis=-1).reshape(-1, 3) * 0.1
    data = compressed_pcd(grid)
    monkeypatch.setitem(sys.modules, "lzf", None)  # import lzf now raises ImportError
    np.testing.assert_array_equal(decode_point_cloud(data, "pcd"), grid.astype(np.float32).astype(np.float64))


def test_kitti_bin_through_the_common_reader(tmp_path, local_points):
    scan = np.c_[local_points, np.zeros(len(local_points))].astype("<f4")
    path = tmp_path / "000000.bin"
    path.write_bytes(scan.tobytes())
    np.testing.assert_array_equal(read_point_cloud(path), scan[:, :3].astype(np.float64))
    with pytest.raises(PointCloudDecodeError, match="multiple of 16"):
        decode_point_cloud(scan.tobytes()[:-4], "bin")


# --- the CLI and the batch ---------------------------------------------------------------------


@needs_laspy
def test_cli_register_exit_code_2_for_format_errors(tmp_path, depth_image, local_points, capsys):
    png = tmp_path / "a.png"
    png.write_bytes(png_bytes(depth_image))
    corrupt = tmp_path / "broken.laz"
    corrupt.write_bytes(las_bytes(local_points, compress=True)[:300])
    cases = [([str(png), str(png)], "intrinsics"),
             ([str(png), str(png), "--intrinsics", "1,2,3"], "expected 4 numbers"),
             ([str(png), str(png), "--intrinsics", "585,585,320,240", "--depth-scale", "x"], "depth scale"),
             ([str(corrupt), str(corrupt)], "LAS")]
    for arguments, message in cases:
        assert main(["register", *arguments]) == 2
        assert message in capsys.readouterr().err


@needs_laspy
def test_cli_register_las_and_kitti_bin(tmp_path, shared_tiny_bundle, scene, capsys):
    from amr.geometry import apply, random_transform

    rng = np.random.default_rng(3)
    moved = apply(random_transform(rng, 20, 0.2), scene)
    (tmp_path / "a.laz").write_bytes(las_bytes(scene + GEO_OFFSET, compress=True))
    (tmp_path / "b.bin").write_bytes(np.c_[moved, np.zeros(len(moved))].astype("<f4").tobytes())
    out = tmp_path / "result.json"
    assert main(["register", str(tmp_path / "b.bin"), str(tmp_path / "b.bin"), "--bundle", str(shared_tiny_bundle.dir),
                 "--steps", "1", "--hypotheses", "1", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["num_points"]["source"] == len(scene)
    assert main(["register", str(tmp_path / "a.laz"), str(tmp_path / "a.laz"), "--bundle",
                 str(shared_tiny_bundle.dir), "--steps", "1", "--hypotheses", "1", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["num_points"]["target"] == len(scene)


@needs_laspy
def test_georeferenced_pair_gives_the_local_transform_moved_to_its_frame(shared_tiny_bundle, scene):
    """The frame convention: a pair read in its CRS (coordinates of 5e6) registers to the transform
    of the same pair near the origin, conjugated by the offset (p_geo -> T_local (p_geo - o) + o):
    each cloud is centred in float64 inside the runtime, so no offset has to be undone by the caller."""
    from amr.geometry import apply, random_transform
    from amr.runtime.runtime import RegistrationOptions, Runtime

    rng = np.random.default_rng(5)
    source = apply(random_transform(rng, 25, 0.3), scene)
    geo_source = decode_point_cloud(las_bytes(source + GEO_OFFSET, compress=True), "laz")
    geo_target = decode_point_cloud(las_bytes(scene + GEO_OFFSET, compress=False), "las")
    local_source, local_target = geo_source - GEO_OFFSET, geo_target - GEO_OFFSET
    runtime = Runtime.load(shared_tiny_bundle.dir)
    options = RegistrationOptions(steps=1, hypotheses=1, voxel_size=0.05)
    local = runtime.register(local_source, local_target, options).transform
    geo = runtime.register(geo_source, geo_target, options).transform
    # the rotations agree to 1e-8; the translations then differ by that times 5e6 m, since the
    # rotation turns about the CRS origin: what must agree is where the points go
    np.testing.assert_allclose(geo[:3, :3], local[:3, :3], rtol=0, atol=1e-7)
    np.testing.assert_allclose(apply(geo, geo_source), apply(local, local_source) + GEO_OFFSET, rtol=0, atol=1e-5)


def test_batch_of_depth_images_with_sidecar_texts_writes_both_trajectories(tmp_path, shared_tiny_bundle, rng):
    from amr.batch import discover_scans, run_batch
    from amr.geometry import invert
    from amr.runtime.runtime import RegistrationOptions

    folder = tmp_path / "frames"
    folder.mkdir()
    # a tilted floor and a wall, seen by a camera moving sideways: 3 frames, 2 pairs
    rows, columns = np.mgrid[0:120, 0:160]
    for index in range(3):
        depth = 1500 + 4 * (rows - 60) + 2 * np.abs(columns - 80 - 6 * index)
        depth[:, :10] = 0
        (folder / f"frame-{index:06d}.depth.png").write_bytes(png_bytes(depth.astype(np.uint16)))
        (folder / f"frame-{index:06d}.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    (folder / "camera-intrinsics.txt").write_text("150 0 80\n0 150 60\n0 0 1\n")
    assert [p.name for p in discover_scans(folder)] == [f"frame-{i:06d}.depth.png" for i in range(3)]

    camera = camera_from_argument(str(folder / "camera-intrinsics.txt"), "1000")
    out = tmp_path / "out" / "results.jsonl"
    summary = run_batch(folder, out, "consecutive", shared_tiny_bundle.dir,
                        RegistrationOptions(steps=1, hypotheses=1), camera=camera)
    assert summary.done + summary.failed == 2 and summary.failed == 0
    records = {json.loads(line)["id"]: json.loads(line) for line in out.read_text().splitlines()}
    kitti = np.loadtxt(out.parent / "results.kitti.txt").reshape(-1, 3, 4)
    tum = np.loadtxt(out.parent / "results.tum.txt")  # the '#' header line is a comment
    assert summary.trajectory["scans"] == 3 and kitti.shape == (3, 3, 4) and tum.shape == (3, 8)
    np.testing.assert_allclose(kitti[0], np.eye(4)[:3])
    # pose 1 maps frame 1 into frame 0: the inverse of the pair 0 -> 1
    first_pair = np.asarray(records["frame-000000.depth.png->frame-000001.depth.png"]["transform"])
    np.testing.assert_allclose(kitti[1], invert(first_pair)[:3], atol=1e-8)
    np.testing.assert_array_equal(tum[:, 0], [0, 1, 2])  # names are not times: the index
    from scipy.spatial.transform import Rotation

    for pose, line in zip(kitti, tum, strict=True):
        np.testing.assert_allclose(line[1:4], pose[:, 3], atol=1e-8)
        np.testing.assert_allclose(Rotation.from_quat(line[4:]).as_matrix(), pose[:, :3], atol=1e-7)

    with pytest.raises(ValueError, match="outside the scan folder"):
        run_batch(folder, folder / "results.jsonl", "consecutive", shared_tiny_bundle.dir, camera=camera)
    # without intrinsics the folder is refused up front: the CLI exits with 2
    with pytest.raises(MissingIntrinsicsError):
        run_batch(folder, tmp_path / "bare" / "results.jsonl", "consecutive", shared_tiny_bundle.dir)
    assert main(["batch", str(folder), "--out", str(tmp_path / "bare" / "results.jsonl"),
                 "--bundle", str(shared_tiny_bundle.dir), "--quiet"]) == 2


def test_tum_timestamps_from_numeric_names(tmp_path):
    from amr.batch import tum_timestamp

    assert tum_timestamp(tmp_path / "1305031102.175304.png", 4) == "1305031102.175304"
    assert tum_timestamp(tmp_path / "frame-000008.depth.png", 4) == "4"


# --- HTTP ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def client(shared_tiny_bundle):
    """The app over real HTTP (uvicorn on a loopback port), once its model has loaded."""
    from live_server import serving, wait_ready

    from amr.api import ApiSettings

    with serving(ApiSettings(bundle=shared_tiny_bundle.dir, warmup=False)) as http_client:
        wait_ready(str(http_client.base_url))
        yield http_client


def test_http_upload_of_depth_images_with_intrinsics_fields(client, depth_image):
    frame = png_bytes(depth_image)
    files = {"source": ("a.png", frame), "target": ("b.png", frame)}
    ok = client.post("/v1/register/files", files=files,
                     data={"intrinsics": "60,58,31.5,23.5", "depth_scale": "7scenes", "steps": "1", "hypotheses": "1"})
    assert ok.status_code == 200, ok.text
    assert ok.json()["num_points"]["source"] == int(((depth_image != 0) & (depth_image != 65535)).sum())
    missing = client.post("/v1/register/files", files=files, data={"steps": "1"})
    assert missing.status_code == 422 and missing.json()["error"]["code"] == "missing_intrinsics"
    bad = client.post("/v1/register/files", files=files, data={"intrinsics": "60,58", "steps": "1"})
    assert bad.status_code == 422 and bad.json()["error"]["code"] == "invalid_depth_camera"


@needs_laspy
@needs_pye57
def test_http_upload_of_las_e57_bin_and_corrupt_files(client, tmp_path, scene):
    laz = las_bytes(scene + GEO_OFFSET, compress=True)
    write_e57(tmp_path / "scene.e57", [(scene, GEO_OFFSET, None)])
    kitti = np.c_[scene, np.zeros(len(scene))].astype("<f4").tobytes()
    for name, data in (("a.laz", laz), ("a.e57", (tmp_path / "scene.e57").read_bytes()), ("a.bin", kitti)):
        response = client.post("/v1/register/files", data={"steps": "1", "hypotheses": "1"},
                               files={"source": (name, data), "target": (name, data)})
        assert response.status_code == 200, (name, response.text)
        assert response.json()["num_points"]["source"] == len(scene)
    for name, data in (("a.laz", laz[:400]), ("a.e57", b"ASTM-E57" + bytes(1000)), ("a.bin", kitti[:-3])):
        response = client.post("/v1/register/files", data={"steps": "1"},
                               files={"source": (name, data), "target": (name, data)})
        assert response.status_code == 422 and response.json()["error"]["code"] == "decode_error", name
