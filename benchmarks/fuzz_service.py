"""R1 fuzz (issue 13): >= 10,000 malformed clouds interleaved with valid ones against a real worker process.

A worker (``python -m service.cli run``, a seeded random-init ``tiny`` model with score thresholds 0, so
valid clouds get boxes cheaply; ``--max-bytes 1 MiB``, ``--max-points 50000``) listens on 127.0.0.1. This
process publishes (BLOCK, paced) every category of malformed message on its own key
``lidar/fz-<category>/points`` (keys with bad characters for ``bad_key_sensor``), one valid cloud on
each category key every --valid-every messages, and valid clouds on ``lidar/good/points`` in between.
``zero_points`` (num_points 0, which the schema allows) is an edge case that must be *accepted*.

Checks, per category and in total:
  - 0 crashes: the worker is alive throughout and exits 0 on SIGTERM; its log shows no traceback;
  - every message arrived (health received == sent) and ended in exactly one counter:
    rejected == malformed sent, processed + dropped == valid sent;
  - every rejection answered: ErrorV1 on fsd/errors for the key == rejected, errors_not_published == 0;
  - valid clouds unaffected: one DetectionsV1 per processed cloud, with boxes; none for the impersonated
    sensor beyond its own clouds (impersonating clouds carry seq >= 1,000,000 to spot a leak);
  - every periodic HealthV1 obeys the counter identity.

Example (about 30 s of publishing at the default 500 msg/s):
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/fuzz_service.py --per-category 480
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent))

from service_harness import (  # noqa: E402
    ROOT,
    WorkerUnderTest,
    idle_exact,
    machine,
    make_checkpoint,
    rss_mib,
    utc_now,
)

from service.codec import encode_cloud  # noqa: E402
from service.tools import sim_frames  # noqa: E402
from service.transport import MSGPACK  # noqa: E402

MAX_BYTES = 1 << 20  # the worker's --max-bytes in this run
MAX_POINTS = 50_000  # the worker's --max-points in this run
IMPERSONATION_SEQ = 1_000_000  # seq of impersonating clouds: a detection with seq >= this leaked
REQUIRED = ("sensor_id", "frame_id", "stamp_ns", "seq", "num_points", "points")
BAD_KEY_SENSORS = ("bad~id", "bad!id", "a b", "ü")

Gen = Callable[[np.random.Generator, str, int], bytes]


@dataclass(frozen=True)
class Category:
    name: str
    gen: Gen
    accepted: bool = False  # edge cases the worker must accept (not counted as malformed)
    keys: tuple[str, ...] = ()  # key sensors; default fz-<name>


class Clouds:
    """Valid clouds: the header map of a real small cloud, and ways to pack variants of it."""

    def __init__(self, points: list[np.ndarray]):
        self.points = points

    def header(self, rng: np.random.Generator, sensor: str, seq: int) -> dict:
        """The msgpack map of a valid cloud, then sensor_id set unchecked (it may break the id rule)."""
        pts = self.points[int(rng.integers(len(self.points)))]
        h = msgpack.unpackb(encode_cloud(pts, "placeholder", "fz", time.time_ns(), seq), raw=False)
        h["sensor_id"] = sensor
        return h

    def valid(self, rng: np.random.Generator, sensor: str, seq: int) -> bytes:
        """A valid cloud (valid but for sensor_id when sensor breaks the id rule)."""
        return pack(self.header(rng, sensor, seq))


def pack(d: dict) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def pack_raw_map(items: list[tuple[object, bytes]]) -> bytes:
    """A msgpack map from (key, already packed value bytes) pairs (nesting msgpack's packer refuses)."""
    n = len(items)
    head = bytes([0x80 | n]) if n < 16 else b"\xde" + n.to_bytes(2, "big")
    return head + b"".join(msgpack.packb(k, use_bin_type=True) + v for k, v in items)


def categories(c: Clouds) -> list[Category]:
    def random_bytes(rng, s, q):
        n = int(rng.choice([0, 1, 2, 8, 64, 512, 4096, 65536]))
        return rng.bytes(n)

    def truncated(rng, s, q):
        full = c.valid(rng, s, q)
        return full[: int(rng.integers(1, len(full)))]

    def wrong_types(rng, s, q):
        h = c.header(rng, s, q)
        name = str(rng.choice(list(h)))
        wrong = {
            str: [7, 1.5, None, [1], {"a": 1}, b"fz"],
            int: ["3", 1.5, None, [1], {"a": 1}, b"\x01"],
            bytes: ["x" * 16, 3, None, [1, 2], 1.5],
            list: ["xyz", 3, None, [1, 2, 3], {"x": 1}],
        }
        kind = type(h[name]) if type(h[name]) in wrong else str
        choices = wrong[kind]
        h[name] = choices[int(rng.integers(len(choices)))]
        if name == "fields" and isinstance(h[name], list):
            h[name] = [1, 2, 3]  # a list of ints, not names
        return pack(h)

    def nonfinite(rng, s, q):
        h = c.header(rng, s, q)
        pts = np.frombuffer(h["points"], "<f4").copy()
        k = int(rng.choice([1, 10, len(pts)]))
        pts[rng.choice(len(pts), k, replace=False)] = rng.choice([np.nan, np.inf, -np.inf])
        h["points"] = pts.tobytes()
        return pack(h)

    def bad_counts(rng, s, q):
        h = c.header(rng, s, q)
        n, pts = h["num_points"], h["points"]
        v = int(rng.integers(8))
        if v == 0:
            h["num_points"] = n + int(rng.choice([-1, 1, n]))
        elif v == 1:
            h["num_points"] = -1
        elif v == 2:
            h["points"] = pts[: -int(rng.integers(1, 4))]
        elif v == 3:
            h["points"] = pts + b"\x00" * int(rng.integers(1, 17))
        elif v == 4:
            h["fields"] = ["x", "y", "z"]  # 3 columns of 4-column data
        elif v == 5:
            h["fields"] = ["x", "y", "z", "intensity", "t"]
        elif v == 6:
            h["num_points"] = 2**64 - 1
        else:
            h["num_points"], h["points"] = 0, pts  # bytes without rows
        return pack(h)

    def wrong_dtype(rng, s, q):
        h = c.header(rng, s, q)
        dt = str(rng.choice(["float64", "int32", "int16", "uint8", "f4", "<f4", "FLOAT32", "", "float16"]))
        h["dtype"] = dt
        if dt in ("float64", "int32", "int16", "uint8", "float16"):
            h["points"] = np.frombuffer(h["points"], "<f4").astype(dt).tobytes()
        return pack(h)

    def missing_fields(rng, s, q):
        h = c.header(rng, s, q)
        if rng.random() < 0.1:
            return pack({})
        for name in rng.choice(REQUIRED, int(rng.integers(1, 4)), replace=False):
            del h[str(name)]
        return pack(h)

    def extra_fields(rng, s, q):
        h = c.header(rng, s, q)
        v = int(rng.integers(5))
        if v == 0:
            h["unknown"] = 1
        elif v == 1:
            h.update({f"x{i}": i for i in range(60)})  # 69 entries: over the decoder's 64
        elif v == 2:
            h[str(rng.choice(["Points", "seq ", "sensorId", "num_points\x00"]))] = 0
        elif v == 3:
            h[1] = "int key"
        else:
            h[b"points2"] = b"raw key"
        return pack(h)

    def deep_nesting(rng, s, q):
        depth = int(rng.choice([100, 1000, 10_000, 100_000]))
        nest = b"\x91" * depth + b"\xc0" if rng.random() < 0.5 else b"\x81\xa1a" * depth + b"\xc0"
        if rng.random() < 0.3:
            return nest
        h = c.header(rng, s, q)
        name = str(rng.choice(["frame_id", "fields", "seq", "points", "extra"]))
        h[name] = None
        return pack_raw_map(
            [(k, nest if k == name else msgpack.packb(v, use_bin_type=True)) for k, v in h.items()]
        )

    def huge_strings(rng, s, q):
        h = c.header(rng, s, q)
        n = int(rng.choice([129, 10_000, 70_000, 600_000]))
        v = int(rng.integers(4))
        if v == 0:
            h["frame_id"] = "f" * n
        elif v == 1:
            h["sensor_id"] = s + "s" * n
        elif v == 2:
            # column names have no length limit of their own (an extra column named by 10k chars is
            # accepted and ignored); only the decoder's 64 KiB string limit refuses one
            h["fields"] = ["x", "y", "z", "i" * max(n, 70_000)]
        else:
            h["k" * n] = 1
        return pack(h)

    def oversized(rng, s, q):
        v = int(rng.integers(3))
        if v == 0:  # a well-formed cloud of more than --max-bytes
            rows = MAX_BYTES // 16 + int(rng.integers(1, 20_000))
            return encode_cloud(np.zeros((rows, 4), np.float32), s, "fz", time.time_ns(), q)
        if v == 1:  # under max-bytes, over max-points
            rows = MAX_POINTS + int(rng.integers(1, 10_000))
            return encode_cloud(np.zeros((rows, 3), np.float32), s, "fz", time.time_ns(), q, ("x", "y", "z"))
        h = c.header(rng, s, q)
        h["num_points"] = int(rng.choice([2**31, 2**40, 2**63 - 1]))
        return pack(h)

    def zero_points(rng, s, q):
        h = c.header(rng, s, q)
        h["num_points"], h["points"] = 0, b""
        if rng.random() < 0.5:
            h["fields"] = ["x", "y", "z"]
        return pack(h)

    def booleans(rng, s, q):
        h = c.header(rng, s, q)
        name = str(
            rng.choice(["seq", "stamp_ns", "num_points", "schema_version", "sensor_id", "points", "dtype"])
        )
        h[name] = bool(rng.random() < 0.5)
        return pack(h)

    def impersonation(rng, s, q):
        other = str(rng.choice(["good", "fz-random_bytes", "fz-booleans"]))
        return c.valid(rng, other, IMPERSONATION_SEQ + q)

    def bad_sensor_id(rng, s, q):
        h = c.header(rng, s, q)
        bad = ["a/b", f"{s}/x", "a b", "", "é", "a*b", "a$b", "a\nb", "../good", "s" * 129, f"{s} "]
        h["sensor_id"] = bad[int(rng.integers(len(bad)))]
        return pack(h)

    def bad_key_sensor(rng, s, q):
        return (
            c.valid(rng, s, q) if rng.random() < 0.8 else pack({**c.header(rng, s, q), "sensor_id": "good"})
        )

    def out_of_range(rng, s, q):
        h = c.header(rng, s, q)
        v = int(rng.integers(7))
        if v == 0:
            h["stamp_ns"] = 2**63
        elif v == 1:
            h["stamp_ns"] = 2**64 - 1
        elif v == 2:
            h["stamp_ns"] = -1
        elif v == 3:
            h["seq"] = -1
        elif v == 4:
            h["schema_version"] = int(rng.choice([0, 2, 255]))
        elif v == 5:
            h["frame_id"] = ""
        else:
            h["fields"] = ["x", "y", "z", "x"]
        return pack(h)

    def ext_types(rng, s, q):
        h = c.header(rng, s, q)
        if rng.random() < 0.2:
            return msgpack.packb(msgpack.ExtType(int(rng.integers(0, 127)), b"abc"))
        name = str(rng.choice(["stamp_ns", "points", "frame_id", "extra"]))
        h[name] = msgpack.Timestamp(1, 0) if rng.random() < 0.5 else msgpack.ExtType(5, rng.bytes(8))
        return msgpack.packb(h, use_bin_type=True, datetime=False)

    def not_a_map(rng, s, q):
        values = [[1, 2, 3], 7, "cloud", None, True, 1.5, b"\x00" * 16, list(c.header(rng, s, q).items())]
        return pack(values[int(rng.integers(len(values)))])

    cats = [
        Category("random_bytes", random_bytes),
        Category("truncated", truncated),
        Category("wrong_types", wrong_types),
        Category("nonfinite", nonfinite),
        Category("bad_counts", bad_counts),
        Category("wrong_dtype", wrong_dtype),
        Category("missing_fields", missing_fields),
        Category("extra_fields", extra_fields),
        Category("deep_nesting", deep_nesting),
        Category("huge_strings", huge_strings),
        Category("oversized", oversized),
        Category("booleans", booleans),
        Category("impersonation", impersonation),
        Category("bad_sensor_id", bad_sensor_id),
        Category("bad_key_sensor", bad_key_sensor, keys=BAD_KEY_SENSORS),
        Category("out_of_range", out_of_range),
        Category("ext_types", ext_types),
        Category("not_a_map", not_a_map),
        Category("zero_points", zero_points, accepted=True),
    ]
    return cats


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--per-category", type=int, default=600, help="messages per category (18 malformed)")
    parser.add_argument("--min-malformed", type=int, default=10_000, help="fail below this many malformed")
    parser.add_argument("--valid-every", type=int, default=25, help="a valid cloud per key every N messages")
    parser.add_argument("--rate", type=float, default=500.0, help="messages per second (0: unpaced)")
    parser.add_argument("--points", type=int, default=2000, help="points per valid cloud")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "fuzz_service.json")
    args = parser.parse_args(argv)

    rng = np.random.default_rng(args.seed)
    clouds = Clouds([f.points for f in sim_frames(args.seed, 8, args.points)])
    cats = categories(clouds)
    ckpt = make_checkpoint("tiny", ROOT / "runs" / "fuzz_tiny.pt", fg_cap=200, score_thresh=0.0)
    log_path = ROOT / "runs" / "fuzz_worker.log"
    started = utc_now()
    w = WorkerUnderTest(
        str(ckpt),
        "--sharding", "static", "--max-bytes", str(MAX_BYTES), "--max-points", str(MAX_POINTS),
        "--warmup-points", "2000", "--max-batch", "4", "--no-calibrate",
        log_path=log_path,
    )  # fmt: skip

    # the message plan: (category, key sensor, payload kind); categories interleaved in random order
    plan: list[tuple[str, str, str]] = []
    for cat in cats:
        keys = cat.keys or (f"fz-{cat.name}",)
        for i in range(args.per_category):
            kind = "accepted" if cat.accepted else "malformed"
            if (i + 1) % args.valid_every == 0 and cat.name != "bad_key_sensor":
                kind = "valid"
            plan.append((cat.name, keys[i % len(keys)], kind))
    order = rng.permutation(len(plan))
    good_every = args.valid_every // 2 or 1
    gen = {cat.name: cat.gen for cat in cats}
    pubs: dict[str, zenoh.Publisher] = {}
    sent: Counter = Counter()  # (key sensor, kind) -> messages
    seqs: Counter = Counter()
    try:
        t_pub = time.monotonic()
        crashed_at: int | None = None
        period = 1.0 / args.rate if args.rate > 0 else 0.0
        for n, idx in enumerate(order):
            name, sensor, kind = plan[idx]
            items = [(name, sensor, kind)]
            if n % good_every == 0:
                items.append(("good", "good", "valid"))
            for cat_name, sid, k in items:
                if sid not in pubs:
                    pubs[sid] = w.session.declare_publisher(
                        f"lidar/{sid}/points",
                        encoding=MSGPACK,
                        congestion_control=zenoh.CongestionControl.BLOCK,
                    )
                q = seqs[sid]
                seqs[sid] += 1
                payload = clouds.valid(rng, sid, q) if k == "valid" else gen[cat_name](rng, sid, q)
                pubs[sid].put(payload)
                sent[sid, k] += 1
            if n % 500 == 0 and not w.alive():
                crashed_at = n
                break
            if period:
                delay = t_pub + (n + 1) * period - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
        pub_s = time.monotonic() - t_pub
        total_sent = sum(sent.values())
        h, settled = w.wait_idle(total_sent, 120) if w.alive() else (None, False)
        time.sleep(1.5)  # the last periodic health records and outputs
        rec = w.record
        alive_before_stop = w.alive()
        rss_end = rss_mib(w.proc.pid)
    except BaseException:  # never leave the worker running
        w.stop()
        raise
    code = w.stop()
    problems = w.log_problems()

    stats = {s.sensor_id: s for s in h.sensors} if h is not None else {}
    errors_by_sensor = Counter(e.sensor_id for e in rec.errors)
    codes_by_sensor: dict[str, Counter] = {}
    for e in rec.errors:
        codes_by_sensor.setdefault(str(e.sensor_id), Counter())[e.code] += 1
    dets_by_sensor = Counter(d.sensor_id for *_, d in rec.detections)
    boxes_by_sensor: Counter = Counter()
    for *_, d in rec.detections:
        boxes_by_sensor[d.sensor_id] += len(d.boxes)
    leaked = sum(1 for *_, d in rec.detections if d.seq >= IMPERSONATION_SEQ)

    rows: list[dict[str, Any]] = []
    groups = [(cat.name, cat.keys or (f"fz-{cat.name}",), cat.accepted) for cat in cats]
    groups.append(("valid (good)", ("good",), True))
    for name, keys, accepted in groups:
        r: Counter[str] = Counter()
        codes: Counter[str] = Counter()
        for sid in keys:
            s = stats.get(sid)
            r["malformed"] += sent[sid, "malformed"]
            r["valid"] += sent[sid, "valid"] + sent[sid, "accepted"]
            r["received"] += s.received if s else 0
            r["rejected"] += s.rejected if s else 0
            r["processed"] += s.processed if s else 0
            r["dropped"] += s.dropped if s else 0
            r["errors"] += errors_by_sensor[sid]
            r["dets"] += dets_by_sensor[sid]
            r["boxes"] += boxes_by_sensor[sid]
            r["exact"] += int(s is not None and idle_exact(s))
            codes.update(codes_by_sensor.get(sid, Counter()))
        ok = (
            r["received"] == r["malformed"] + r["valid"]
            and r["rejected"] == r["malformed"]
            and r["errors"] == r["rejected"]
            and r["processed"] + r["dropped"] == r["valid"]
            and r["dets"] == r["processed"]
            and r["exact"] == len(keys)
        )
        rows.append({"category": name, **r, "codes": dict(codes), "ok": ok, "accepted": accepted})

    total: Counter[str] = Counter()
    for row in rows:
        for k in ("malformed", "valid", "received", "rejected", "errors", "processed", "dropped", "dets"):
            total[k] += row[k]
    valid_with_boxes = sum(1 for *_, d in rec.detections if d.boxes)
    summary: dict[str, Any] = {
        "started": started,
        "machine": machine(),
        "messages_sent": total_sent,
        "malformed_sent": total["malformed"],
        "valid_sent": total["valid"],
        "publish_s": round(pub_s, 1),
        "rate_msgs_per_s": round(total_sent / pub_s, 1),
        "settled": settled,
        "alive_before_stop": alive_before_stop,
        "crashed_at_message": crashed_at,
        "exit_code": code,
        "log_problems": problems[:20],
        "errors_v1": len(rec.errors),
        "rejected": total["rejected"],
        "errors_not_published": h.errors_not_published if h is not None else None,
        "detections": len(rec.detections),
        "detections_with_boxes": valid_with_boxes,
        "impersonation_leaks": leaked,
        "health_records": len(rec.health),
        "health_records_identity_broken": rec.health_violations(),
        "invalid_outputs": rec.invalid[:10],
        "rss_ready_mib": round(w.rss_ready_mib, 1),
        "rss_end_mib": round(rss_end, 1),
        "all_categories_ok": all(r["ok"] for r in rows),
    }
    passed = (
        crashed_at is None
        and alive_before_stop
        and code == 0
        and not problems
        and settled
        and summary["all_categories_ok"]
        and len(rec.errors) == total["rejected"]
        and summary["errors_not_published"] == 0
        and leaked == 0
        and summary["health_records_identity_broken"] == 0
        and not rec.invalid
        and total["malformed"] >= args.min_malformed
    )
    summary["passed"] = passed

    print(
        f"\n== R1 fuzz: {total_sent} messages in {pub_s:.1f} s ({summary['rate_msgs_per_s']:g}/s), {started} =="
    )
    print(f"machine: {summary['machine']}")
    head = f"{'category':<15} {'malformed':>9} {'valid':>5} {'recv':>5} {'rejected':>8} {'ErrorV1':>7} {'proc':>5} {'drop':>4} {'dets':>5} {'ok':>3}  ErrorV1 codes"
    print(head)
    for row in rows:
        seen = ", ".join(f"{k} {v}" for k, v in sorted(row["codes"].items()))
        print(
            f"{row['category']:<15} {row['malformed']:>9} {row['valid']:>5} {row['received']:>5} {row['rejected']:>8}"
            f" {row['errors']:>7} {row['processed']:>5} {row['dropped']:>4} {row['dets']:>5} {'yes' if row['ok'] else 'NO':>3}  {seen}"
        )
    print(
        f"{'total':<15} {total['malformed']:>9} {total['valid']:>5} {total['received']:>5} {total['rejected']:>8}"
        f" {total['errors']:>7} {total['processed']:>5} {total['dropped']:>4} {total['dets']:>5}"
    )
    print(
        f"\nworker alive to the end: {alive_before_stop}; exit code {code}; log problems {len(problems)}; "
        f"errors_not_published {summary['errors_not_published']}; impersonation leaks {leaked}; "
        f"detections with boxes {valid_with_boxes}/{len(rec.detections)}; health records "
        f"{len(rec.health)}, identity broken in {summary['health_records_identity_broken']}; "
        f"invalid outputs {len(rec.invalid)}; worker RSS {w.rss_ready_mib:.0f} MiB ready, {rss_end:.0f} MiB at the end"
    )
    print("PASS" if passed else "FAIL")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"summary": summary, "rows": rows}, indent=2, default=str) + "\n")
    print(f"wrote {args.out}; worker log {log_path}")
    return 0 if passed else 1


if __name__ == "__main__":
    raise SystemExit(main())
