"""PCD (Point Cloud Library) files as LiDAR drivers write them: ascii, binary and binary_compressed.

A PCD file is a text header (``VERSION``, ``FIELDS``, ``SIZE``, ``TYPE``, ``COUNT``, ``WIDTH``,
``HEIGHT``, ``VIEWPOINT``, ``POINTS``, ``DATA``) followed by the data: whitespace-separated rows (ascii),
packed little-endian records (binary), or, for ``binary_compressed``, two uint32 sizes (compressed,
uncompressed) and an LZF stream that expands to one contiguous block per field (all points' values of
field 1, then field 2, ...). Our header parser validates (and names the file and field in every
error); ``pypcd4`` decodes the binary and binary_compressed data (C LZF: a 120k-point cloud reads in a
few ms). The ascii data stays ours: pypcd4 splits rows on single spaces only and rejects the tabs,
repeated and trailing spaces that other writers emit.
"""

from __future__ import annotations

import io
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fsd.data.raw import GroundOffset, points_to_frame
from fsd.structures import Frame

_TYPE_CODES = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4",
               ("I", 8): "<i8", ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8"}  # fmt: skip

#: Field names tried, in order, as the intensity channel of a PCD cloud.
INTENSITY_FIELDS = ("intensity", "reflectivity", "reflectance", "i", "remission")


@dataclass(frozen=True)
class PcdHeader:
    """Parsed PCD header: per-field name, byte size, type letter (F/I/U) and count; cloud shape; data kind."""

    fields: tuple[str, ...]
    sizes: tuple[int, ...]
    types: tuple[str, ...]
    counts: tuple[int, ...]
    width: int
    height: int
    points: int
    data: str  # "ascii" | "binary" | "binary_compressed"

    def column_names(self) -> list[str]:
        """One name per output column: fields with COUNT > 1 expand to ``name_0, name_1, ...``."""
        out = []
        for name, count in zip(self.fields, self.counts, strict=True):
            out.extend([name] if count == 1 else [f"{name}_{k}" for k in range(count)])
        return out

    def column_fields(self) -> list[int]:
        """Index of the field each output column comes from."""
        return [i for i, count in enumerate(self.counts) for _ in range(count)]

    def record_dtype(self) -> np.dtype:
        """Packed numpy dtype of one binary record (fields named f0, f1, ... to allow repeated names)."""
        return np.dtype(
            [
                (f"f{i}", _TYPE_CODES[(t, s)], (c,))
                for i, (t, s, c) in enumerate(zip(self.types, self.sizes, self.counts, strict=True))
            ]
        )


def _parse_header(path: Path, blob: bytes) -> tuple[PcdHeader, int]:
    """Header of a PCD byte string and the offset where its data starts."""
    entries: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = blob.find(b"\n", pos)
        if end < 0:
            raise ValueError(f"{path}: PCD header ends before its DATA line")
        try:
            line = blob[pos:end].decode("ascii").strip()
        except UnicodeDecodeError as exc:
            raise ValueError(f"{path}: PCD header has non-ASCII bytes before a DATA line") from exc
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        entries[key.upper()] = values
        if key.upper() == "DATA":
            break
    for key in ("FIELDS", "SIZE", "TYPE", "WIDTH", "HEIGHT"):
        if key not in entries:
            raise ValueError(f"{path}: PCD header has no {key} line")
    fields = tuple(entries["FIELDS"])
    n = len(fields)
    counts_raw = entries.get("COUNT", ["1"] * n)
    for key, vals in (("SIZE", entries["SIZE"]), ("TYPE", entries["TYPE"]), ("COUNT", counts_raw)):
        if len(vals) != n:
            raise ValueError(f"{path}: PCD {key} has {len(vals)} entries but FIELDS has {n}")
    try:
        sizes = tuple(int(v) for v in entries["SIZE"])
        counts = tuple(int(v) for v in counts_raw)
        width, height = int(entries["WIDTH"][0]), int(entries["HEIGHT"][0])
        points = int(entries["POINTS"][0]) if "POINTS" in entries else width * height
    except (ValueError, IndexError) as exc:
        raise ValueError(f"{path}: PCD SIZE/COUNT/WIDTH/HEIGHT/POINTS must be integers ({exc})") from exc
    types = tuple(t.upper() for t in entries["TYPE"])
    for name, t, s, c in zip(fields, types, sizes, counts, strict=True):
        if (t, s) not in _TYPE_CODES:
            raise ValueError(f"{path}: PCD field {name!r} has unsupported TYPE {t} with SIZE {s}")
        if c < 1:
            raise ValueError(f"{path}: PCD field {name!r} has COUNT {c} < 1")
    if points != width * height:
        raise ValueError(f"{path}: PCD POINTS {points} != WIDTH {width} x HEIGHT {height}")
    data = entries["DATA"][0].lower() if entries["DATA"] else ""
    if data not in ("ascii", "binary", "binary_compressed"):
        raise ValueError(f"{path}: PCD DATA must be ascii, binary or binary_compressed, got {data!r}")
    return PcdHeader(fields, sizes, types, counts, width, height, points, data), pos


class _Chain(io.RawIOBase):
    """A read-only, seekable stream over byte buffers back to back (a header, then a file's data)."""

    def __init__(self, *parts: bytes | memoryview) -> None:
        self._parts = [memoryview(p).cast("B") for p in parts]
        self._size = sum(len(p) for p in self._parts)
        self._pos = 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self._pos

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self._pos, io.SEEK_END: self._size}[whence]
        self._pos = min(max(base + offset, 0), self._size)
        return self._pos

    def readinto(self, buf: Any) -> int:
        pos = self._pos
        for part in self._parts:
            if pos < len(part):
                n = min(len(buf), len(part) - pos)
                buf[:n] = part[pos : pos + n]
                self._pos += n
                return n
            pos -= len(part)
        return 0


def _pypcd4_records(path: Path, hdr: PcdHeader, body: bytes | memoryview) -> np.ndarray:
    """Binary / binary_compressed data decoded by ``pypcd4``: a structured array [N] of one field per column.

    pypcd4 gets a canonical header made from ours (fields renamed f0, f1, ...), so what it cannot parse
    itself (no COUNT line, extra header lines, repeated or ``_`` names) still reads the same.
    """
    from pypcd4 import MetaData, PointCloud

    meta = MetaData.model_validate(
        {"fields": tuple(f"f{i}" for i in range(len(hdr.fields))), "size": hdr.sizes, "type": hdr.types,
         "count": hdr.counts, "points": hdr.points, "width": hdr.width, "height": hdr.height, "data": hdr.data}
    )  # fmt: skip
    stream = io.BufferedReader(_Chain(meta.compose_header().encode("ascii"), body))  # no copy of body
    try:
        cloud = PointCloud.from_fileobj(stream)  # type: ignore[arg-type]
    except (ValueError, RuntimeError) as exc:
        raise ValueError(f"{path}: PCD {hdr.data} data could not be decoded ({exc})") from exc
    return np.atleast_1d(cloud.pc_data)


def read_pcd(path: Path) -> tuple[np.ndarray, list[str]]:
    """Read a PCD file -> (values [N, F] float64, column names [F]); organised clouds are flattened.

    Padding fields named ``_`` are dropped. Non-finite points (no-return pixels) are kept as they are.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such PCD file: {path}")
    blob = path.read_bytes()
    hdr, start = _parse_header(path, blob)
    names = hdr.column_names()
    ncols = len(names)
    body = memoryview(blob)[start:]
    if hdr.data == "ascii":
        try:
            values = np.array(body.tobytes().split(), dtype=np.float64)
        except ValueError as exc:
            raise ValueError(f"{path}: non-numeric value in PCD ascii data ({exc})") from exc
        if values.size != hdr.points * ncols:
            raise ValueError(
                f"{path}: PCD ascii data has {values.size} values, header promises {hdr.points} x {ncols}"
            )
        table = values.reshape(hdr.points, ncols)
        for col, fi in enumerate(hdr.column_fields()):  # float32 fields hold float32 values, as in binary
            if (hdr.types[fi], hdr.sizes[fi]) == ("F", 4):
                table[:, col] = table[:, col].astype(np.float32)
    else:  # binary, binary_compressed: pypcd4 decodes (its LZF is C)
        if hdr.data == "binary" and len(body) < hdr.points * hdr.record_dtype().itemsize:
            raise ValueError(
                f"{path}: PCD binary data has {len(body)} bytes, header promises "
                f"{hdr.points} x {hdr.record_dtype().itemsize}"
            )
        if hdr.data == "binary_compressed" and hdr.points:
            if len(body) < 8:
                raise ValueError(f"{path}: PCD binary_compressed data lacks its two size words")
            comp_size, raw_size = struct.unpack_from("<II", body)
            if len(body) - 8 < comp_size:
                raise ValueError(
                    f"{path}: PCD binary_compressed stream is {len(body) - 8} bytes, header says {comp_size}"
                )
            if raw_size < hdr.points * hdr.record_dtype().itemsize:
                raise ValueError(f"{path}: PCD binary_compressed data is shorter than its fields need")
        records = _pypcd4_records(path, hdr, body)  # [N] structured, one field per column
        assert records.dtype.names is not None
        table = np.empty((hdr.points, ncols), np.float64)  # [N, F]
        for col, name in enumerate(records.dtype.names):
            table[:, col] = records[name]
    keep = [col for col, fi in enumerate(hdr.column_fields()) if hdr.fields[fi] != "_"]
    if len(keep) == ncols:
        return table, names
    return np.ascontiguousarray(table[:, keep]), [names[i] for i in keep]


def write_pcd(
    path: Path, points: np.ndarray, fields: list[str], binary: bool = True, compressed: bool = False
) -> None:
    """Write points [N, F] (one numeric dtype) as a PCD v0.7 file: ascii, binary or binary_compressed.

    Columns keep the array's dtype (float32 -> F 4, float64 -> F 8, intN/uintN -> I/U); WIDTH = N,
    HEIGHT = 1. ``compressed`` (implies binary) uses the C LZF encoder.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != len(fields):
        raise ValueError(f"points must be [N, {len(fields)}] for fields {fields}, got {pts.shape}")
    kind = pts.dtype.kind
    letter = {"f": "F", "i": "I", "u": "U"}.get(kind)
    if letter is None or (letter, pts.dtype.itemsize) not in _TYPE_CODES:
        raise ValueError(f"cannot write PCD values of dtype {pts.dtype}")
    n, f = pts.shape
    data_kind = "binary_compressed" if compressed else "binary" if binary else "ascii"
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(fields)}\nSIZE {' '.join([str(pts.dtype.itemsize)] * f)}\n"
        f"TYPE {' '.join([letter] * f)}\nCOUNT {' '.join(['1'] * f)}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data_kind}\n"
    )
    le = pts.astype(pts.dtype.newbyteorder("<"))
    if data_kind == "ascii":
        fmt = "%d" if letter != "F" else "%.9g" if pts.dtype.itemsize == 4 else "%.17g"
        lines = "\n".join(" ".join(fmt % v for v in row) for row in pts.tolist())
        payload = (lines + "\n").encode("ascii") if n else b""
    elif data_kind == "binary":
        payload = np.ascontiguousarray(le).tobytes()
    else:
        raw = np.ascontiguousarray(le.T).tobytes()  # one block per field
        comp = lzf_compress(raw)
        payload = struct.pack("<II", len(comp), len(raw)) + comp
    Path(path).write_bytes(header.encode("ascii") + payload)


def read_pcd_frame(
    path: Path,
    intensity_field: str | None = None,
    intensity_scale: float | None = None,
    ground_z_offset: GroundOffset | None = None,
) -> Frame:
    """A PCD cloud as an unlabelled canonical Frame [N, 4] (x, y, z, intensity in [0, 1]).

    The intensity column is ``intensity_field`` or the first of INTENSITY_FIELDS present (else 0); it is
    normalised by ``intensity_scale`` or the automatic rule of ``normalise_intensity``. Points with
    non-finite x/y/z are dropped. The default ground offset is 0 m (the file's z is kept).
    """
    values, names = read_pcd(path)
    lower = [n.lower() for n in names]
    missing = [a for a in "xyz" if a not in lower]
    if missing:
        raise ValueError(f"{path}: PCD has no {missing} field(s); fields are {names}")
    if intensity_field is not None:
        if intensity_field.lower() not in lower:
            raise ValueError(f"{path}: no intensity field {intensity_field!r}; fields are {names}")
        inten: int | None = lower.index(intensity_field.lower())
    else:
        inten = next((lower.index(c) for c in INTENSITY_FIELDS if c in lower), None)
    columns = (lower.index("x"), lower.index("y"), lower.index("z"), inten)
    return points_to_frame(values, Path(path).stem, columns, intensity_scale, ground_z_offset)


# --- LZF (liblzf stream format, C codec of python-neo-lzf, pypcd4's dependency) ------------------------


def lzf_decompress(data: bytes, out_size: int) -> bytes:
    """Expand an LZF stream to exactly ``out_size`` bytes (ValueError on a corrupt stream)."""
    import lzf

    if out_size == 0:
        if data:
            raise ValueError("corrupt LZF stream: data for an empty output")
        return b""
    try:
        out = lzf.decompress(bytes(data), out_size)
    except ValueError as exc:
        raise ValueError(f"corrupt LZF stream: {exc}") from exc
    if out is None or len(out) != out_size:
        raise ValueError(f"corrupt LZF stream: does not expand to {out_size} bytes")
    return out


def lzf_compress(data: bytes) -> bytes:
    """LZF stream of ``data``; data that does not shrink is stored as literal runs (always decodable)."""
    import lzf

    out = lzf.compress(bytes(data)) if data else b""
    if out is None:  # incompressible: literal runs of up to 32 bytes, each behind its length - 1
        out = b"".join(bytes([len(data[k : k + 32]) - 1]) + data[k : k + 32] for k in range(0, len(data), 32))
    return out
