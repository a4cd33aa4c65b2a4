"""Point cloud file formats and validation (amr.io)."""

from __future__ import annotations

import io

import numpy as np
import pytest
from conftest import SHARED_DATA, requires_shared

from amr.io import (
    SUPPORTED_FORMATS,
    InvalidPointCloudError,
    PointCloudDecodeError,
    PointCloudError,
    UnsupportedFormatError,
    decode_point_cloud,
    decode_velodyne_bin,
    encode_pcd,
    encode_ply,
    read_point_cloud,
    validate_points,
    write_point_cloud,
)
from amr.io.pcd import lzf_decompress

REAL = SHARED_DATA
BUNNY = REAL / "stanford_bunny_scans"
LIDAR = REAL / "lidar_pair_small_gicp"


@pytest.fixture
def points() -> np.ndarray:
    """A random (200, 3) float64 cloud spanning all three axes."""
    rng = np.random.default_rng(7)
    return rng.normal(size=(200, 3)) * [2.0, 1.0, 0.5] + [10.0, -3.0, 1.0]


def as_f32(points: np.ndarray) -> np.ndarray:
    return points.astype(np.float32).astype(np.float64)


def ply_with(encoding: str, elements: list[tuple[str, np.ndarray, str]]) -> bytes:
    """A PLY from structured arrays: (element name, rows, property lines) in file order.

    For binary encodings the rows' bytes are written as they are; for ascii,
    each row is written as space-separated values.
    """
    header = f"ply\nformat {encoding} 1.0\ncomment made by the tests\n"
    body = b""
    for name, rows, properties in elements:
        header += f"element {name} {len(rows)}\n{properties}"
        if encoding == "ascii":
            body += "".join(" ".join(str(v) for v in row) + "\n" for row in rows.tolist()).encode()
        else:
            body += rows.tobytes()
    return (header + "end_header\n").encode() + body


# ------------------------------------------------------------------ round trips


@pytest.mark.parametrize(
    ("suffix", "exact"),
    [(".ply", False), (".pcd", False), (".xyz", True), (".txt", True), (".npy", True)],
)
def test_write_read_round_trip(tmp_path, points, suffix, exact):
    path = write_point_cloud(tmp_path / "sub" / f"cloud{suffix}", points)
    loaded = read_point_cloud(path)
    assert loaded.dtype == np.float64 and loaded.shape == (200, 3)
    assert loaded.flags.c_contiguous
    np.testing.assert_array_equal(loaded, points if exact else as_f32(points))


@pytest.mark.parametrize("encoding", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_encodings_round_trip(points, encoding):
    data = encode_ply(points, encoding)
    assert f"format {encoding} 1.0".encode() in data
    expected = points if encoding == "ascii" else as_f32(points)  # ascii is written lossless
    np.testing.assert_array_equal(decode_point_cloud(data, "ply"), expected)


@pytest.mark.parametrize("kind", ["ascii", "binary"])
def test_pcd_encodings_round_trip(points, kind):
    data = encode_pcd(points, kind)
    expected = points if kind == "ascii" else as_f32(points)  # ascii is written lossless
    np.testing.assert_array_equal(decode_point_cloud(data, ".PCD"), expected)


def test_csv_with_header_comments_and_extra_columns():
    text = (
        "# exported by a scanner\r\n"
        "x,y,z,intensity\r\n"
        "1.5,2,3,0.1  # first\r\n"
        "\r\n"
        "4,5.25,6,0.2\r\n"
        "-7,8,9e-1,0.3\r\n"
    )
    cloud = decode_point_cloud(text.encode(), "csv", name="scan.csv")
    np.testing.assert_array_equal(cloud, [[1.5, 2, 3], [4, 5.25, 6], [-7, 8, 0.9]])


def test_xyz_whitespace_with_colour_columns():
    text = "0 0 0 255 0 0\n1\t0 0 0 255 0\n0 1 0 0 0 255\n0 0 1 9 9 9\n"
    cloud = decode_point_cloud(text.encode(), "xyz")
    np.testing.assert_array_equal(cloud, np.vstack([np.zeros(3), np.eye(3)]))


def test_npy_variants_take_first_three_columns(points):
    six = np.hstack([points, -points]).astype(np.float32)
    buffer = io.BytesIO()
    np.save(buffer, np.asfortranarray(six))
    np.testing.assert_array_equal(decode_point_cloud(buffer.getvalue(), "npy"), as_f32(points))
    integers = io.BytesIO()
    np.save(integers, np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.int16))
    assert decode_point_cloud(integers.getvalue(), "npy").dtype == np.float64


def test_velodyne_bin_reads_xyz_and_drops_reflectance(points):
    scan = np.hstack([points, np.full((len(points), 1), 0.5)]).astype("<f4")
    np.testing.assert_array_equal(decode_velodyne_bin(scan.tobytes()), as_f32(points))
    with pytest.raises(PointCloudDecodeError, match="multiple of 16"):
        decode_velodyne_bin(scan.tobytes()[:-3], "000001.bin")


# ----------------------------------------------------------------- PLY layouts


def mixed_vertex_rows(points: np.ndarray, byte_order: str) -> tuple[np.ndarray, str]:
    """Vertex rows with x double, y int32, z float and other properties around them."""
    dtype = np.dtype([("flags", "u1"), ("x", byte_order + "f8"), ("y", byte_order + "i4"),
                      ("z", byte_order + "f4"), ("confidence", byte_order + "u2")])  # fmt: skip
    rows = np.zeros(len(points), dtype=dtype)
    rows["flags"], rows["confidence"] = 3, 999
    rows["x"], rows["y"], rows["z"] = points[:, 0], np.round(points[:, 1] * 100), points[:, 2]
    properties = (
        "property uchar flags\nproperty double x\nproperty int y\n"
        "property float z\nproperty ushort confidence\n"
    )
    return rows, properties


@pytest.mark.parametrize("encoding", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_mixed_types_and_elements_before_and_after_vertex(points, encoding):
    byte_order = ">" if encoding == "binary_big_endian" else "<"
    camera = np.zeros(2, dtype=[("focal", byte_order + "f8"), ("id", "i1")])
    camera["focal"], camera["id"] = 1234.5, [-1, 7]
    vertices, vertex_properties = mixed_vertex_rows(points, byte_order)
    # A face list after the vertices: arbitrary bytes that must never be parsed.
    faces = np.array(
        [(3, 0, 1, 2), (3, 2, 1, 0)],
        dtype=[("n", "u1")] + [(f"v{k}", byte_order + "i4") for k in range(3)],
    )
    data = ply_with(
        encoding,
        [
            ("camera", camera, "property double focal\nproperty char id\n"),
            ("vertex", vertices, vertex_properties),
            ("face", faces, "property list uchar int vertex_indices\n"),
        ],
    )
    expected = np.stack([points[:, 0], np.round(points[:, 1] * 100), as_f32(points)[:, 2]], axis=1)
    np.testing.assert_allclose(decode_point_cloud(data, "ply"), expected, rtol=0, atol=1e-12)


def test_ascii_ply_skips_list_elements_before_vertex(points):
    faces = "3 0 1 2\n4 0 1 2 3\n"
    body = "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in points.tolist())
    data = (
        "ply\nformat ascii 1.0\nelement face 2\nproperty list uchar int vertex_indices\n"
        f"element vertex {len(points)}\nproperty double x\nproperty double y\nproperty double z\n"
        "end_header\n" + faces + body
    ).encode()
    np.testing.assert_array_equal(decode_point_cloud(data, "ply"), points)


def test_binary_ply_list_element_before_vertex_is_unsupported(points):
    data = (
        b"ply\nformat binary_little_endian 1.0\nelement face 1\n"
        b"property list uchar int vertex_indices\nelement vertex 3\n"
        b"property float x\nproperty float y\nproperty float z\nend_header\n"
    ) + bytes(64)
    with pytest.raises(UnsupportedFormatError, match="'face' with list properties comes before"):
        decode_point_cloud(data, "ply", name="mesh.ply")


@requires_shared
def test_real_bunny_scan_matches_its_npy_copy():
    # bun000.ply is ASCII with a range_grid list element after the 40256 vertices.
    cloud = read_point_cloud(BUNNY / "scans" / "bun000.ply")
    reference = np.load(BUNNY / "npy" / "bun000.npy", allow_pickle=False)
    assert cloud.shape == (40256, 3)
    np.testing.assert_array_equal(cloud, reference)


@requires_shared
def test_real_lidar_pcd_matches_the_same_scan_as_ply():
    # Provenance: small_gicp's target.ply is fast_gicp's 251370668.pcd point for point.
    pcd = read_point_cloud(LIDAR / "fast_gicp_251370668.pcd")
    ply = read_point_cloud(LIDAR / "small_gicp_target.ply")
    assert pcd.shape == (69088, 3)
    np.testing.assert_array_equal(pcd, ply)
    # 5032 rows are (0, 0, 0) "no return" placeholders; the rest is the npy copy.
    nonzero = pcd[np.any(pcd != 0.0, axis=1)]
    reference = np.load(LIDAR / "npy" / "target_nonzero.npy", allow_pickle=False)
    assert len(pcd) - len(nonzero) == 5032
    np.testing.assert_array_equal(nonzero, reference.astype(np.float64))


# ----------------------------------------------------------------- PCD layouts


def rich_pcd_header(n_points: int, data: str, width: int, height: int) -> bytes:
    return (
        "# .PCD v0.7\nVERSION 0.7\nFIELDS intensity _ y x _ z normal\n"
        "SIZE 2 1 8 4 1 4 4\nTYPE U U F F I F F\nCOUNT 1 3 1 1 1 1 3\n"
        f"WIDTH {width}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n_points}\nDATA {data}\n"
    ).encode()


def rich_pcd_records(points: np.ndarray) -> np.ndarray:
    dtype = np.dtype([("intensity", "<u2"), ("pad0", "u1", (3,)), ("y", "<f8"), ("x", "<f4"),
                      ("pad1", "i1"), ("z", "<f4"), ("normal", "<f4", (3,))])  # fmt: skip
    rows = np.zeros(len(points), dtype=dtype)
    rows["intensity"], rows["normal"] = 40000, 0.5
    rows["x"], rows["y"], rows["z"] = points[:, 0], points[:, 1], points[:, 2]
    return rows


def test_binary_pcd_any_field_layout_and_nan_rows_dropped(points):
    organised = points[:8].copy()
    organised[[2, 5]] = np.nan  # "no return" pixels of an organised 4 x 2 cloud
    data = rich_pcd_header(8, "binary", width=4, height=2) + rich_pcd_records(organised).tobytes()
    cloud = decode_point_cloud(data, "pcd")
    expected = np.delete(organised, [2, 5], axis=0)
    expected[:, [0, 2]] = as_f32(expected[:, [0, 2]])
    np.testing.assert_array_equal(cloud, expected)


def test_ascii_pcd_any_field_layout(points):
    rows = points[:5]
    body = "".join(f"7 0 0 0 {y!r} {x!r} -1 {z!r} 0 0 1\n" for x, y, z in rows.tolist())
    data = rich_pcd_header(5, "ascii", width=5, height=1) + body.encode()
    np.testing.assert_array_equal(decode_point_cloud(data, "pcd"), rows)


def literal_lzf(raw: bytes) -> bytes:
    """A valid LZF stream made of literal runs only (32 bytes at most each)."""
    return b"".join(
        bytes([len(raw[k : k + 32]) - 1]) + raw[k : k + 32] for k in range(0, len(raw), 32)
    )


def test_binary_compressed_pcd_field_major_layout(points):
    n = len(points)
    intensity = np.arange(n, dtype="<u2")
    # Compressed PCD stores each field contiguously, in FIELDS order.
    raw = intensity.tobytes() + b"".join(points[:, k].astype("<f4").tobytes() for k in range(3))
    compressed = literal_lzf(raw)
    header = (
        "VERSION 0.7\nFIELDS intensity x y z\nSIZE 2 4 4 4\nTYPE U F F F\nCOUNT 1 1 1 1\n"
        f"WIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA binary_compressed\n"
    ).encode()
    data = header + np.array([len(compressed), len(raw)], dtype="<u4").tobytes() + compressed
    np.testing.assert_array_equal(decode_point_cloud(data, "pcd"), as_f32(points))
    with pytest.raises(PointCloudDecodeError, match="truncated binary_compressed"):
        decode_point_cloud(data[:-10], "pcd")


def test_lzf_back_references_including_overlapping_ones():
    # literal "abc", then copy 5 bytes from 3 back (overlaps itself).
    assert lzf_decompress(b"\x02abc\x60\x02", 8) == b"abcabcab"
    # literal "a", then a long reference (length 7 + 11 + 2 = 20) at distance 1.
    assert lzf_decompress(b"\x00a\xe0\x0b\x00", 21) == b"a" * 21
    with pytest.raises(PointCloudDecodeError, match="reference before start"):
        lzf_decompress(b"\x00a\x20\x05", 4)
    with pytest.raises(PointCloudDecodeError, match="truncated"):
        lzf_decompress(b"\x05ab", 6)


def test_binary_compressed_pcd_written_by_open3d(tmp_path):
    o3d = pytest.importorskip("open3d")
    # A coarse grid repeats values, so the LZF stream has real back references.
    grid = (
        np.stack(np.meshgrid(np.arange(12), np.arange(10), np.arange(5)), axis=-1).reshape(-1, 3)
        * 0.25
    )
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(grid))
    path = tmp_path / "grid.pcd"
    o3d.io.write_point_cloud(str(path), cloud, compressed=True)
    assert b"DATA binary_compressed" in path.read_bytes()[:400]
    loaded = read_point_cloud(path)
    assert loaded.shape == grid.shape
    np.testing.assert_array_equal(loaded, grid)


# ------------------------------------------------------------------ bad inputs


@pytest.mark.parametrize("fmt", SUPPORTED_FORMATS)
def test_empty_file_is_a_decode_error(fmt):
    with pytest.raises(PointCloudDecodeError, match=rf"source\.{fmt}: file is empty"):
        decode_point_cloud(b"", fmt, name=f"source.{fmt}")


def test_file_without_points_is_invalid():
    header = b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    with pytest.raises(InvalidPointCloudError, match="empty.ply: contains no points"):
        decode_point_cloud(header, "ply", name="empty.ply")
    with pytest.raises(InvalidPointCloudError, match="contains no points"):
        decode_point_cloud(b"# only a comment\n", "xyz")


def test_truncated_binary_files_say_how_much_is_missing(points):
    ply = encode_ply(points)
    with pytest.raises(
        PointCloudDecodeError, match="200 vertices need 2400 bytes, 2390 bytes present"
    ):
        decode_point_cloud(ply[:-10], "ply", name="cut.ply")
    pcd = encode_pcd(points)
    with pytest.raises(PointCloudDecodeError, match="truncated binary PCD, 200 points"):
        decode_point_cloud(pcd[:-1], "pcd")
    buffer = io.BytesIO()
    np.save(buffer, points)
    with pytest.raises(PointCloudDecodeError, match="truncated .npy"):
        decode_point_cloud(buffer.getvalue()[:-8], "npy")


def test_truncated_ascii_files(points):
    ply = encode_ply(points, "ascii")
    lines = ply.split(b"\n")
    with pytest.raises(PointCloudDecodeError, match="200 vertices declared, 150 vertex lines"):
        decode_point_cloud(b"\n".join(lines[: 7 + 150]) + b"\n", "ply")
    pcd = encode_pcd(points, "ascii")
    with pytest.raises(PointCloudDecodeError, match="200 points x 3 values"):
        decode_point_cloud(pcd[: pcd.rindex(b"\n", 0, -1) + 1], "pcd")


def test_not_the_claimed_format():
    with pytest.raises(PointCloudDecodeError, match="not a PLY file"):
        decode_point_cloud(b"solid cube\nfacet normal 0 0 1\n", "ply", name="cube.ply")
    with pytest.raises(PointCloudDecodeError, match="no PCD 'DATA' line"):
        decode_point_cloud(b"VERSION 0.7\nFIELDS x y z\n", "pcd")
    with pytest.raises(PointCloudDecodeError, match="not an .npy file"):
        decode_point_cloud(b"\x80\x04garbage", "npy")
    with pytest.raises(PointCloudDecodeError, match="not a text file"):
        decode_point_cloud(b"\xff\xfe\x00\x01binary", "xyz")
    with pytest.raises(PointCloudDecodeError, match="could not convert"):
        decode_point_cloud(b"1 2 3\n4 five 6\n", "xyz")


def test_nan_points_are_counted_in_the_message(points):
    bad = points[:50].copy()
    bad[[3, 17], 1] = np.nan
    bad[20, 0] = np.inf
    with pytest.raises(InvalidPointCloudError) as raised:
        decode_point_cloud(encode_ply(bad), "ply", name="source.ply")
    assert str(raised.value) == "source.ply: 3 of 50 points are NaN or infinite"
    assert raised.value.code == "invalid_point_cloud"


def test_pcd_infinite_values_are_not_dropped(points):
    bad = points[:10].copy()
    bad[4, 2] = -np.inf
    with pytest.raises(InvalidPointCloudError, match="1 of 10 points are NaN or infinite"):
        decode_point_cloud(encode_pcd(bad), "pcd")


def test_wrong_number_of_columns(points):
    with pytest.raises(InvalidPointCloudError, match="line 2 has 2 columns"):
        decode_point_cloud(b"# x y\n1 2\n3 4\n", "txt")
    buffer = io.BytesIO()
    np.save(buffer, points[:, :2])
    with pytest.raises(InvalidPointCloudError, match=r"shape \(200, 2\), expected \(N, 3\)"):
        decode_point_cloud(buffer.getvalue(), "npy")
    with pytest.raises(InvalidPointCloudError, match=r"expected an \(N, 3\) array"):
        validate_points(np.zeros((5, 4)))
    with pytest.raises(InvalidPointCloudError, match=r"got shape \(3,\)"):
        validate_points(np.zeros(3))


UNPICKLED: list[str] = []


def _record_unpickling(tag: str) -> str:
    UNPICKLED.append(tag)
    return tag


class _Payload:
    """An object whose unpickling would run code: loading it must never happen."""

    def __reduce__(self):
        return (_record_unpickling, ("payload ran",))


def test_object_npy_is_refused_without_unpickling():
    buffer = io.BytesIO()
    np.save(buffer, np.array([_Payload(), 1.0], dtype=object), allow_pickle=True)
    UNPICKLED.clear()
    with pytest.raises(UnsupportedFormatError, match="pickled data"):
        decode_point_cloud(buffer.getvalue(), "npy", name="evil.npy")
    assert UNPICKLED == []
    # A bare pickle stream (no .npy header) is not even looked at.
    with pytest.raises(PointCloudDecodeError, match="not an .npy file"):
        decode_point_cloud(b"\x80\x04\x95" + bytes(20), "npy")
    assert UNPICKLED == []


def test_structured_and_npz_arrays_are_refused(points):
    structured = np.zeros(5, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    buffer = io.BytesIO()
    np.save(buffer, structured)
    with pytest.raises(UnsupportedFormatError, match="structured array"):
        decode_point_cloud(buffer.getvalue(), "npy")
    archive = io.BytesIO()
    np.savez(archive, points=points)
    with pytest.raises(UnsupportedFormatError, match="npz"):
        decode_point_cloud(archive.getvalue(), "npy")


def test_unknown_extension(tmp_path, points):
    path = tmp_path / "scan.obj"
    path.write_text("v 0 0 0\n")
    with pytest.raises(
        UnsupportedFormatError, match=r"scan.obj: unsupported point cloud format '.obj'.*\.ply"
    ):
        read_point_cloud(path)
    with pytest.raises(UnsupportedFormatError) as raised:
        decode_point_cloud(b"data", "obj")
    assert raised.value.code == "unsupported_format"
    with pytest.raises(UnsupportedFormatError, match="cannot write '.csv'"):
        write_point_cloud(tmp_path / "out.csv", points)


def test_degenerate_clouds():
    t = np.linspace(0.0, 5.0, 50)[:, None]
    line = np.array([1.0, 2.0, 3.0]) + t * np.array([0.3, -0.2, 0.9])
    with pytest.raises(InvalidPointCloudError, match="50 points lie on one line"):
        validate_points(line, name="line.ply")
    with pytest.raises(InvalidPointCloudError, match="all 4 points are identical"):
        validate_points(np.full((4, 3), 1000.0))
    with pytest.raises(InvalidPointCloudError, match="lie on one line"):
        decode_point_cloud(encode_ply(line), "ply")
    plane = np.hstack([np.random.default_rng(1).random((30, 2)), np.zeros((30, 1))])
    assert validate_points(plane).shape == (30, 3)  # a wall is a fine scan
    assert validate_points(line, check_degenerate=False).shape == (50, 3)
    # one far outlier in float32 data: its magnitude widens the quantisation allowance past the
    # wall's spread, but the wall is still a wall; a line with a far point on it stays a line
    wall = np.hstack([np.random.default_rng(2).random((2000, 2)), np.zeros((2000, 1))])
    assert validate_points(np.vstack([wall, [[1e7, 0.0, 0.0]]]).astype(np.float32)).shape == (2001, 3)
    far_on_the_line = np.array([1.0, 2.0, 3.0]) + 1e5 * np.array([0.3, -0.2, 0.9])
    with pytest.raises(InvalidPointCloudError, match="lie on one line"):
        validate_points(np.vstack([line, far_on_the_line]).astype(np.float32))
    # Below 3 points the caller explicitly asked for tiny clouds.
    assert validate_points(np.zeros((1, 3)), min_points=1).shape == (1, 3)


def test_point_count_limits(points):
    with pytest.raises(
        InvalidPointCloudError, match="src.npy: 200 points, at least 500 are required"
    ):
        validate_points(points, name="src.npy", min_points=500)
    with pytest.raises(InvalidPointCloudError, match="200 points exceed the limit of 100"):
        decode_point_cloud(encode_ply(points), "ply", max_points=100)


def test_validate_normalises_layout_and_dtype(points):
    view = points.astype(np.float32)[::2]
    out = validate_points(view)
    assert out.dtype == np.float64 and out.flags.c_contiguous and out.shape == (100, 3)
    with pytest.raises(InvalidPointCloudError, match="dtype complex128"):
        validate_points(points.astype(complex))


def test_errors_are_value_errors_with_codes():
    from amr.api.errors import status_of
    from amr.errors import InputError

    for error, code, status in [
        (UnsupportedFormatError, "unsupported_format", 415),
        (PointCloudDecodeError, "decode_error", 422),
        (InvalidPointCloudError, "invalid_point_cloud", 422),
    ]:
        assert issubclass(error, PointCloudError) and issubclass(error, ValueError)
        assert issubclass(error, InputError) and error.code == code
        assert status_of(error("x")) == status  # the API's mapping, the one place that knows HTTP


def test_georeferenced_float64_scans_are_not_called_lines_but_float32_noise_is_tolerated(rng):
    from amr.io import validate_points

    local = rng.uniform(0, 1, (500, 3)) * [0.9, 0.7, 0.5]  # a small patch of a survey
    far = local + [6.2e5, 5.1e6, 300.0]  # UTM-like coordinates in float64
    assert validate_points(far).shape == (500, 3)
    # a true line stays a line at that offset, in float32 (rounded to ~0.5 m there) as in float64
    t = rng.uniform(0, 10, 500)[:, None]
    line = [6.2e5, 5.1e6, 300.0] + t * [1.0, 2.0, 0.5]
    with pytest.raises(InvalidPointCloudError, match="one line"):
        validate_points(line)
    with pytest.raises(InvalidPointCloudError, match="one line"):
        validate_points(line.astype(np.float32))


def test_a_header_that_declares_too_much_is_refused_before_the_body_is_read():
    import resource

    # a 6 KB binary_compressed PCD declaring 50M points (600 MB raw): refused by its header
    header = (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
              b"WIDTH 50000000\nHEIGHT 1\nPOINTS 50000000\nDATA binary_compressed\n")
    bomb = header + np.array([6000, 600_000_000], dtype="<u4").tobytes() + bytes(6000)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(InvalidPointCloudError, match="50000000 points exceed the limit of 2000000"):
        decode_point_cloud(bomb, "pcd", max_points=2_000_000)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 100_000  # KB: nothing big allocated
    # an ASCII PLY declaring 1e20 vertices: a decode error, not an overflow deep in the reader
    lie = b"ply\nformat ascii 1.0\nelement vertex 100000000000000000000\nproperty float x\n" \
          b"property float y\nproperty float z\nend_header\n0 0 0\n1 1 1\n"
    with pytest.raises(PointCloudDecodeError, match="more than the 12 bytes after it can hold"):
        decode_point_cloud(lie, "ply")


def test_an_npy_whose_shape_overflows_is_a_decode_error():
    import io as stdio

    header = stdio.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False,
                                                  "shape": (2**62, 3)})
    forged = header.getvalue() + bytes(48)
    with pytest.raises(PointCloudDecodeError, match="truncated .npy"):
        decode_point_cloud(forged, "npy")


def test_text_tables_are_read_in_blocks_and_stop_at_the_point_limit(monkeypatch):
    from amr.io import encode_xyz, text

    monkeypatch.setattr(text, "BLOCK_BYTES", 64)  # many blocks from a small table
    rows = np.arange(300, dtype=np.float64).reshape(100, 3)
    table = encode_xyz(rows)
    np.testing.assert_array_equal(decode_point_cloud(b"x y z\n" + table, "xyz", check_degenerate=False), rows)
    ply = encode_ply(rows, "ascii")
    np.testing.assert_array_equal(decode_point_cloud(ply, "ply", check_degenerate=False), rows)
    with pytest.raises(InvalidPointCloudError, match="more than 40 points exceed the limit of 40"):
        decode_point_cloud(table, "xyz", max_points=40)
    with pytest.raises(PointCloudDecodeError, match="longer than 64 bytes"):
        decode_point_cloud(b"1 2 3 " + b"0 " * 40 + b"\n" + table, "xyz")
