"""Point-cloud codec: exact round trips, zero-copy views, and a typed rejection for every malformed input."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas import PointCloudV1
from service.codec import CloudRejected, CodecLimits, decode_cloud, encode_cloud, encode_message


def _header(**over) -> dict:
    base = {
        "schema_version": 1,
        "sensor_id": "front",
        "frame_id": "velodyne",
        "stamp_ns": 123,
        "seq": 7,
        "fields": ["x", "y", "z", "intensity"],
        "dtype": "float32",
        "num_points": 2,
        "points": np.arange(8, dtype="<f4").tobytes(),
    }
    base.update(over)
    return base


def _rejection(payload: bytes, limits: CodecLimits = CodecLimits()) -> CloudRejected:
    with pytest.raises(CloudRejected) as info:
        decode_cloud(payload, limits)
    return info.value


def _rejection_for(payload: bytes, sensor_id: str) -> CloudRejected:
    with pytest.raises(CloudRejected) as info:
        decode_cloud(payload, CodecLimits(), sensor_id)
    return info.value


def test_round_trip_is_exact_and_zero_copy() -> None:
    pts = np.random.default_rng(0).normal(size=(1000, 4)).astype(np.float32)
    dec = decode_cloud(encode_cloud(pts, "front", "velodyne", 42, 3))
    assert np.array_equal(dec.points, pts) and dec.points.dtype == np.float32
    assert np.shares_memory(dec.points, np.frombuffer(dec.msg.points, np.uint8))  # a view, not a copy
    assert not dec.points.flags.writeable
    assert (dec.msg.sensor_id, dec.msg.frame_id, dec.msg.stamp_ns, dec.msg.seq) == (
        "front",
        "velodyne",
        42,
        3,
    )


def test_empty_and_single_point_clouds() -> None:
    for n in (0, 1):
        pts = np.ones((n, 4), np.float32)
        dec = decode_cloud(encode_cloud(pts, "a", "f", 0, 0))
        assert dec.points.shape == (n, 4)


def test_extra_columns_and_big_endian_input_are_normalised() -> None:
    pts = np.arange(10, dtype=">f4").reshape(2, 5)  # big-endian source array
    dec = decode_cloud(encode_cloud(pts, "a", "f", 0, 0, fields=("x", "y", "z", "intensity", "ring")))
    assert dec.msg.fields == ("x", "y", "z", "intensity", "ring")
    assert np.array_equal(dec.points, pts.astype(np.float32))


def test_wire_bytes_are_little_endian_float32_row_major() -> None:
    pts = np.array([[1.0, 2.0, 3.0, 0.5]], np.float32)
    raw = msgpack.unpackb(encode_cloud(pts, "a", "f", 0, 0))
    assert raw["points"] == pts.astype("<f4").tobytes()
    assert set(raw) == set(_header())


def _packb_reference(msg: PointCloudV1) -> bytes:
    """The payload as msgpack.packb of the whole map gives it (what the one-copy encoder must match)."""
    head = msg.model_dump()
    head["fields"] = list(head["fields"])
    return msgpack.packb(head, use_bin_type=True)


@pytest.mark.parametrize("nbytes", [0, 12, 252, 255, 256, 65532, 65535, 65536, 1_600_000])
def test_encoder_bytes_equal_packb_of_the_whole_map(nbytes: int) -> None:
    """Every bin header width (bin8 / bin16 / bin32 and their edges): the same bytes as msgpack.packb."""
    raw = np.random.default_rng(nbytes).integers(0, 256, nbytes, dtype=np.uint8).tobytes()
    msg = PointCloudV1(
        sensor_id="s",
        frame_id="f",
        stamp_ns=2**63 - 1,
        seq=5,
        fields=("x", "y", "z"),
        num_points=0,
        points=raw,
    )
    assert encode_message(msg) == _packb_reference(msg)
    if nbytes % 12 == 0:
        pts = np.frombuffer(raw, "<f4").reshape(-1, 3)
        got = encode_cloud(pts, "s", "f", 2**63 - 1, 5, fields=("x", "y", "z"))
        assert got == _packb_reference(msg.model_copy(update={"num_points": len(pts)}))


def test_encoder_validates_the_header() -> None:
    with pytest.raises(ValueError):
        encode_cloud(np.zeros((1, 4), np.float32), "bad/id", "f", 0, 0)
    with pytest.raises(ValueError):
        encode_cloud(np.zeros((1, 4), np.float32), "a", "", 0, 0)


def test_one_nonfinite_value_anywhere_is_found() -> None:
    """The all-finite check is exact: a single NaN / Inf / -Inf at any row and column is caught."""
    for bad in (np.nan, np.inf, -np.inf):
        for row, col in ((0, 0), (499, 3), (250, 1), (999, 2)):
            pts = np.random.default_rng(0).normal(size=(1000, 4)).astype(np.float32)
            pts[row, col] = bad
            err = _rejection(encode_cloud(pts, "a", "f", 0, 0))
            assert (err.code, err.field) == ("nonfinite", "points") and "1 of 1000" in err.reason


@pytest.mark.parametrize(
    "header, code, field",
    [
        (_header(points=b"\0" * 31), "schema", "points"),  # one byte short
        (_header(num_points=3), "schema", "points"),  # length disagrees with num_points
        (_header(dtype="float64"), "dtype", "dtype"),
        (_header(dtype="uint8"), "dtype", "dtype"),
        (_header(fields=["x", "y", "intensity", "w"]), "schema", "fields"),  # no z
        (_header(fields=["x", "y", "z", "z"]), "schema", "fields"),
        (_header(seq=-1), "schema", "seq"),
        (_header(seq="7"), "schema", "seq"),
        (_header(sensor_id=""), "schema", "sensor_id"),
        (_header(schema_version=2), "schema", "schema_version"),
        (_header(colour="red"), "schema", "colour"),
        ({k: v for k, v in _header().items() if k != "stamp_ns"}, "schema", "stamp_ns"),
        (_header(points="not bytes"), "schema", "points"),
        # issue 13: booleans are not integers, ids follow the key-chunk rules, stamps fit in int64
        (_header(seq=True), "schema", "seq"),
        (_header(seq=False), "schema", "seq"),
        (_header(stamp_ns=True), "schema", "stamp_ns"),
        (_header(num_points=True), "schema", "num_points"),
        (_header(schema_version=True), "schema", "schema_version"),
        (_header(sensor_id="a/b"), "schema", "sensor_id"),
        (_header(sensor_id="a*"), "schema", "sensor_id"),
        (_header(stamp_ns=2**64 - 1), "schema", "stamp_ns"),
        (_header(stamp_ns=2**63), "schema", "stamp_ns"),
        (_header(frame_id=""), "schema", "frame_id"),
    ],
)
def test_malformed_headers_name_the_field(header: dict, code: str, field: str) -> None:
    err = _rejection(msgpack.packb(header, use_bin_type=True))
    assert (err.code, err.field) == (code, field), str(err)
    out = err.to_error("lidar/front/points", "w1", "front")
    assert out.code == code and out.field == field and out.key == "lidar/front/points" and out.reason


def test_boolean_seq_is_not_echoed_into_the_error() -> None:
    err = _rejection(msgpack.packb(_header(seq=True), use_bin_type=True))
    assert err.seq is None
    assert err.to_error("lidar/front/points", "w1", "front").seq is None  # builds (True broke ErrorV1)


def test_the_key_is_the_authority_on_the_sensor() -> None:
    payload = msgpack.packb(_header(sensor_id="good"), use_bin_type=True)
    err = _rejection_for(payload, "fuzz")
    assert (err.code, err.field) == ("sensor", "sensor_id")
    assert "'fuzz'" in err.limit and "'good'" in err.reason and err.seq == 7
    assert decode_cloud(payload, CodecLimits(), "good").msg.sensor_id == "good"
    assert decode_cloud(payload).msg.sensor_id == "good"  # no key given: no check


def test_largest_int64_stamp_is_accepted() -> None:
    dec = decode_cloud(msgpack.packb(_header(stamp_ns=2**63 - 1), use_bin_type=True))
    assert dec.msg.stamp_ns == 2**63 - 1


def test_wrong_length_names_the_expected_length() -> None:
    err = _rejection(msgpack.packb(_header(points=b"\0" * 31), use_bin_type=True))
    assert err.limit is not None and "32" in err.limit
    assert err.seq == 7


@pytest.mark.parametrize(
    "payload",
    [b"", b"\xc1", b"garbage that is not msgpack \xff\xfe", msgpack.packb([1, 2, 3]), msgpack.packb(5)],
)
def test_not_a_msgpack_map_is_a_decode_error(payload: bytes) -> None:
    assert _rejection(payload).code == "decode"


def test_trailing_bytes_are_rejected() -> None:
    assert _rejection(msgpack.packb(_header(), use_bin_type=True) + b"\x00").code == "decode"


def test_ext_types_and_timestamps_are_rejected() -> None:
    ext = msgpack.packb(_header(frame_id=msgpack.ExtType(5, b"abc")), use_bin_type=True)
    assert _rejection(ext).code == "decode"
    ts = msgpack.packb(_header(stamp_ns=msgpack.Timestamp(1, 0)), use_bin_type=True, datetime=False)
    assert _rejection(ts).code == "decode"


def test_limits_on_points_and_bytes() -> None:
    pts = np.zeros((100, 4), np.float32)
    payload = encode_cloud(pts, "a", "f", 0, 0)
    err = _rejection(payload, CodecLimits(max_points=99))
    assert (err.code, err.field, err.limit) == ("limit", "num_points", "num_points <= 99")
    err = _rejection(payload, CodecLimits(max_bytes=1000))
    assert (err.code, err.limit) == ("limit", "bytes <= 1000")
    assert decode_cloud(payload, CodecLimits(max_points=100, max_bytes=len(payload))).points.shape == (100, 4)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nonfinite_policy(bad: float) -> None:
    pts = np.arange(40, dtype=np.float32).reshape(10, 4)
    pts[3, 2] = bad
    pts[7, 0] = bad
    payload = encode_cloud(pts, "a", "f", 0, 0)
    err = _rejection(payload, CodecLimits(nonfinite="reject"))
    assert (err.code, err.field) == ("nonfinite", "points") and "2 of 10" in err.reason
    kept = decode_cloud(payload, CodecLimits(nonfinite="drop")).points
    assert np.array_equal(kept, np.delete(pts, [3, 7], axis=0))


def test_huge_finite_values_are_not_mistaken_for_inf() -> None:
    pts = np.full((1000, 4), np.finfo(np.float32).max, np.float32)
    assert decode_cloud(encode_cloud(pts, "a", "f", 0, 0)).points.shape == (1000, 4)


_FIELDS = st.lists(st.text("abcdefgh", min_size=1, max_size=6), max_size=3, unique=True).map(
    lambda extra: ("x", "y", "z", *[e for e in extra if e not in "xyz"])
)


@settings(max_examples=60, deadline=None)
@given(n=st.integers(0, 300), fields=_FIELDS, seed=st.integers(0, 2**31 - 1), stamp=st.integers(0, 2**63 - 1))
def test_property_round_trip(n: int, fields: tuple[str, ...], seed: int, stamp: int) -> None:
    pts = np.random.default_rng(seed).uniform(-1e6, 1e6, size=(n, len(fields))).astype(np.float32)
    dec = decode_cloud(encode_cloud(pts, "s", "f", stamp, seed, fields=fields))
    assert dec.msg.fields == fields and dec.msg.stamp_ns == stamp
    assert np.array_equal(dec.points, pts)


@settings(max_examples=200, deadline=None)
@given(payload=st.binary(max_size=400))
def test_property_arbitrary_bytes_never_escape_as_other_errors(payload: bytes) -> None:
    try:
        decode_cloud(payload)
    except CloudRejected as err:
        assert err.code in {"decode", "schema", "dtype", "limit", "nonfinite"}


@settings(max_examples=100, deadline=None)
@given(data=st.data())
def test_property_mutated_valid_payloads_are_rejected_or_consistent(data) -> None:
    payload = bytearray(encode_cloud(np.ones((4, 4), np.float32), "s", "f", 1, 1))
    for _ in range(data.draw(st.integers(1, 4))):
        payload[data.draw(st.integers(0, len(payload) - 1))] = data.draw(st.integers(0, 255))
    try:
        dec = decode_cloud(bytes(payload))
    except CloudRejected:
        return
    assert dec.points.shape == (dec.msg.num_points, len(dec.msg.fields))
    assert np.isfinite(dec.points).all()
