"""PCD reader/writer: ascii, binary and binary_compressed round trips, driver-style headers, bad headers,
pypcd4 as the binary decoder (real KITTI scan bit-identical, headers pypcd4 cannot parse alone)."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from fsd.data.pcd import lzf_compress, lzf_decompress, read_pcd, read_pcd_frame, write_pcd

FIELDS = ["x", "y", "z", "intensity"]


def _cloud(n=200, seed=0, dtype=np.float32):
    rng = np.random.default_rng(seed)
    pts = rng.normal(0, 20, (n, 4)).astype(dtype)
    pts[:, 3] = rng.integers(0, 256, n)
    return pts


@pytest.mark.parametrize("mode", ["ascii", "binary", "binary_compressed"])
@pytest.mark.parametrize("n", [0, 1, 200])
def test_round_trip(tmp_path, mode, n):
    pts = _cloud(n)
    path = tmp_path / "c.pcd"
    write_pcd(path, pts, FIELDS, binary=mode != "ascii", compressed=mode == "binary_compressed")
    assert f"DATA {mode}\n".encode() in path.read_bytes()
    values, names = read_pcd(path)
    assert names == FIELDS
    assert values.shape == (n, 4)
    np.testing.assert_array_equal(values, pts.astype(np.float64))


def test_round_trip_float64_exact(tmp_path):
    pts = _cloud(50, dtype=np.float64) + 1e-9
    for binary in (False, True):
        write_pcd(tmp_path / "d.pcd", pts, FIELDS, binary=binary)
        np.testing.assert_array_equal(read_pcd(tmp_path / "d.pcd")[0], pts)


def test_driver_style_binary_mixed_types(tmp_path):
    """An Ouster/Velodyne-like record: float xyz, 4-byte padding, uint8 intensity, uint16 ring, COUNT 2."""
    n = 5
    rec = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("_", "u1", (4,)), ("intensity", "u1"),
                    ("ring", "<u2"), ("t", "<f8", (2,))])  # fmt: skip
    arr = np.zeros(n, rec)
    arr["x"], arr["y"], arr["z"] = np.arange(n), -np.arange(n), 0.5
    arr["intensity"] = [0, 10, 100, 200, 255]
    arr["ring"] = [0, 1, 2, 3, 65535]
    arr["t"] = np.arange(2 * n).reshape(n, 2) * 1e-3
    header = (
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z _ intensity ring t\nSIZE 4 4 4 1 1 2 8\nTYPE F F F U U U F\n"
        "COUNT 1 1 1 4 1 1 2\nWIDTH 5\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 5\nDATA binary\n"
    )
    path = tmp_path / "drv.pcd"
    path.write_bytes(header.encode() + arr.tobytes())
    values, names = read_pcd(path)
    assert names == ["x", "y", "z", "intensity", "ring", "t_0", "t_1"]
    np.testing.assert_array_equal(values[:, 3], arr["intensity"])
    np.testing.assert_array_equal(values[:, 4], arr["ring"])
    np.testing.assert_array_equal(values[:, 5:], arr["t"])
    frame = read_pcd_frame(path)
    np.testing.assert_allclose(frame.points[:, 3], arr["intensity"] / 255.0, rtol=1e-6)
    np.testing.assert_array_equal(frame.points[:, 0], arr["x"])


def test_organised_cloud_with_nan_and_ascii_header_variants(tmp_path):
    text = (
        "# comment\nVERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nHEIGHT 2\nPOINTS 4\nDATA ascii\n"
        "1 2 3\nnan nan nan\n4 5 6\n7 8 9\n"
    )
    path = tmp_path / "org.pcd"
    path.write_text(text)
    values, names = read_pcd(path)  # no COUNT line: counts default to 1
    assert names == ["x", "y", "z"] and values.shape == (4, 3) and np.isnan(values[1]).all()
    frame = read_pcd_frame(path, ground_z_offset=1.5)
    np.testing.assert_allclose(frame.points, [[1, 2, 4.5, 0], [4, 5, 7.5, 0], [7, 8, 10.5, 0]])


def test_compressed_file_by_hand(tmp_path):
    """binary_compressed layout: sizes, then LZF of one block per field (SoA)."""
    x = np.array([1.0, 2.0, 3.0], np.float32)
    y = np.array([0.0, 0.0, 0.0], np.float32)
    raw = x.tobytes() + y.tobytes()
    comp = bytes([len(raw) - 1]) + raw  # a single literal run is a valid LZF stream
    header = b"VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nCOUNT 1 1\nWIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA binary_compressed\n"
    path = tmp_path / "hand.pcd"
    path.write_bytes(header + struct.pack("<II", len(comp), len(raw)) + comp)
    values, _ = read_pcd(path)
    np.testing.assert_array_equal(values, np.stack([x, y], 1))


def test_lzf_known_stream_and_round_trip():
    # literal "abc", then a 6-byte back-reference at distance 3 (overlapping copy)
    assert lzf_decompress(b"\x02abc\x80\x02", 9) == b"abcabcabc"
    # long match: extended length byte
    assert lzf_decompress(b"\x00a\xe0\x05\x00", 15) == b"a" * 15
    rng = np.random.default_rng(3)
    for data in (b"", b"x", bytes(1000), rng.integers(0, 4, 5000, dtype=np.uint8).tobytes(), b"ab" * 9000):
        comp = lzf_compress(data)
        assert lzf_decompress(comp, len(data)) == data
    assert len(lzf_compress(bytes(10000))) < 200
    with pytest.raises(ValueError, match="corrupt"):
        lzf_decompress(b"\x80\x05", 8)  # back-reference before the start
    with pytest.raises(ValueError, match="corrupt"):
        lzf_decompress(b"\x02ab", 3)  # truncated literal


GOOD = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2 3\n"


@pytest.mark.parametrize(
    ("old", "new", "match"),
    [
        ("FIELDS x y z\n", "", "no FIELDS"),
        ("SIZE 4 4 4", "SIZE 4 4", "SIZE has 2 entries but FIELDS has 3"),
        ("TYPE F F F", "TYPE F F Q", "unsupported TYPE Q"),
        ("SIZE 4 4 4", "SIZE 4 4 3", "SIZE 3"),
        ("POINTS 1", "POINTS 2", "POINTS 2 != WIDTH 1"),
        ("WIDTH 1", "WIDTH one", "must be integers"),
        ("DATA ascii", "DATA lzma", "DATA must be"),
        ("DATA ascii\n1 2 3\n", "", "ends before its DATA"),
        ("1 2 3", "1 2", "has 2 values"),
        ("1 2 3", "1 2 x", "non-numeric"),
    ],
)
def test_malformed_header_errors(tmp_path, old, new, match):
    path = tmp_path / "bad.pcd"
    assert old in GOOD
    path.write_text(GOOD.replace(old, new))
    with pytest.raises(ValueError, match=match) as info:
        read_pcd(path)
    assert "bad.pcd" in str(info.value)


def test_truncated_binary_and_missing_xyz(tmp_path):
    path = tmp_path / "t.pcd"
    write_pcd(path, _cloud(10), FIELDS)
    path.write_bytes(path.read_bytes()[:-5])
    with pytest.raises(ValueError, match="binary data has"):
        read_pcd(path)
    write_pcd(path, _cloud(3)[:, :2], ["a", "b"])
    with pytest.raises(ValueError, match="no \\['x', 'y', 'z'\\]"):
        read_pcd_frame(path)
    with pytest.raises(FileNotFoundError):
        read_pcd(tmp_path / "missing.pcd")
    with pytest.raises(ValueError, match="points must be"):
        write_pcd(path, _cloud(3), ["x", "y"])


# --- pypcd4 decodes binary / binary_compressed: same arrays as the source scan, cases it cannot parse alone ---


@pytest.mark.parametrize("mode", ["ascii", "binary", "binary_compressed"])
def test_kitti_scan_as_pcd_reads_back_exactly(tmp_path, real_dir, mode):
    """A real KITTI scan written as PCD (by us and by pypcd4) reads back bit-identical, float64."""
    from pypcd4 import Encoding, PointCloud

    scan = np.fromfile(real_dir / "kitti" / "training" / "velodyne" / "000000.bin", np.float32).reshape(-1, 4)
    ours, theirs = tmp_path / "ours.pcd", tmp_path / "theirs.pcd"
    write_pcd(ours, scan, FIELDS, binary=mode != "ascii", compressed=mode == "binary_compressed")
    PointCloud.from_points(scan, FIELDS, [np.float32] * 4).save(theirs, encoding=Encoding(mode))
    for path in (ours, theirs):
        values, names = read_pcd(path)
        assert names == FIELDS and values.dtype == np.float64
        np.testing.assert_array_equal(values, scan.astype(np.float64))
    if mode != "ascii":  # pypcd4's own view of our file agrees
        np.testing.assert_array_equal(PointCloud.from_path(ours).numpy(), scan)


def test_binary_without_count_line_and_repeated_padding(tmp_path):
    """pypcd4 alone rejects a header without COUNT and repeated names; our canonical header handles both."""
    rec = np.dtype([("x", "<f4"), ("p0", "u1"), ("y", "<f4"), ("p1", "u1"), ("z", "<f4")])
    arr = np.zeros(3, rec)
    arr["x"], arr["y"], arr["z"] = [1, 2, 3], [4, 5, 6], [7, 8, 9]
    header = (
        b"VERSION 0.7\nFIELDS x _ y _ z\nSIZE 4 1 4 1 4\nTYPE F U F U F\nWIDTH 3\nHEIGHT 1\nDATA binary\n"
    )
    path = tmp_path / "nocount.pcd"
    path.write_bytes(header + arr.tobytes())
    values, names = read_pcd(path)
    assert names == ["x", "y", "z"]
    np.testing.assert_array_equal(values, [[1, 4, 7], [2, 5, 8], [3, 6, 9]])


def test_corrupt_compressed_stream_names_the_file(tmp_path):
    path = tmp_path / "corrupt.pcd"
    write_pcd(path, _cloud(50), FIELDS, compressed=True)
    blob = bytearray(path.read_bytes())
    start = blob.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n") + 8
    blob[start : start + 4] = b"\xff\xff\xff\xff"  # back-references before the start of the output
    path.write_bytes(bytes(blob))
    with pytest.raises(ValueError, match="corrupt.pcd.*could not be decoded"):
        read_pcd(path)


def test_incompressible_data_round_trips_as_literals(tmp_path):
    data = np.random.default_rng(5).integers(0, 256, 3000, dtype=np.uint8).tobytes()
    assert lzf_decompress(lzf_compress(data), len(data)) == data
    pts = np.random.default_rng(6).integers(0, 2**31, (40, 4)).astype(np.int32)
    write_pcd(tmp_path / "i.pcd", pts, FIELDS, compressed=True)
    np.testing.assert_array_equal(read_pcd(tmp_path / "i.pcd")[0], pts)
