"""Scale-out and failover: rendezvous ownership, liveliness membership, workers behind one router.

Unit part: the rendezvous hash is stable, balanced and moves only the sensors of a leaving (or towards a
joining) member, checked against a brute-force ranking; Membership follows real liveliness tokens.
Cluster part: one router (its own process, so it can be killed) and 3 worker processes as zenoh clients on
127.0.0.1: every frame is processed by exactly one worker; a SIGKILL'd worker's sensors are served by a
survivor within 3 s; a new worker takes its share; a SIGSTOP'd (hung) worker loses its sensors after the
2 s lease; after a router restart the same worker processes resume within 5 s.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import zenoh
from service_helpers import ROOT, WorkerProcess, clean_env, free_port

from schemas import DetectionsV1, HealthV1
from service.codec import encode_cloud
from service.membership import (
    Membership,
    StaticOwnership,
    rendezvous_owner,
    rendezvous_weight,
    worker_from_key,
)
from service.settings import load_client_settings, load_worker_settings
from service.tools import query_health
from service.transport import MSGPACK, open_session

# ----------------------------------------------------------------------------------- rendezvous hashing


def brute_owner(sensor: str, members: list[str]) -> str:
    """Oracle: rank every member by an independently computed blake2b weight, take the top one."""
    import hashlib

    def weight(m: str) -> int:
        return int(hashlib.blake2b(f"{m}/{sensor}".encode(), digest_size=8).hexdigest(), 16)

    return sorted(members, key=lambda m: (weight(m), m))[-1]


def test_rendezvous_owner_matches_brute_force_and_handles_edges() -> None:
    members = [f"w{i}" for i in range(5)]
    for i in range(200):
        assert rendezvous_owner(f"s{i}", members) == brute_owner(f"s{i}", members)
    assert rendezvous_owner("front", []) is None
    assert rendezvous_owner("front", ["only"]) == "only"
    assert rendezvous_owner("front", ["a", "b"]) == rendezvous_owner("front", ["b", "a", "a"])  # order, dups


def test_rendezvous_is_stable_across_processes_and_pinned() -> None:
    # Golden values: a change of the hash breaks every mixed-version deployment, so it must fail here.
    assert rendezvous_weight("w0", "front") == int.from_bytes(
        __import__("hashlib").blake2b(b"w0/front", digest_size=8).digest(), "big"
    )
    members = ["w0", "w1", "w2"]
    here = [rendezvous_owner(f"s{i}", members) for i in range(20)]
    code = "from service.membership import rendezvous_owner as o;"
    code += f"print(','.join(o(f's{{i}}', {members!r}) for i in range(20)))"
    env = {**clean_env(), "PYTHONHASHSEED": "12345"}
    other = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True)
    assert other.returncode == 0, other.stderr
    assert other.stdout.strip().split(",") == here


def test_rendezvous_is_balanced() -> None:
    members = [f"worker-{i}" for i in range(5)]
    counts = Counter(rendezvous_owner(f"lidar-{i}", members) for i in range(3000))
    assert set(counts) == set(members)
    assert all(abs(c - 600) < 90 for c in counts.values()), counts  # 600 +- 4 sigma of a binomial


def test_rendezvous_moves_only_what_it_must() -> None:
    members = [f"w{i}" for i in range(4)]
    sensors = [f"s{i}" for i in range(400)]
    before = {s: rendezvous_owner(s, members) for s in sensors}
    # A member leaves: only its sensors move, each to its brute-force owner among the survivors.
    survivors = [m for m in members if m != "w2"]
    after = {s: rendezvous_owner(s, survivors) for s in sensors}
    moved = {s for s in sensors if before[s] != after[s]}
    assert moved == {s for s in sensors if before[s] == "w2"} and moved
    assert all(after[s] == brute_owner(s, survivors) for s in moved)
    # A member joins: only sensors that now go to the newcomer move.
    joined = {s: rendezvous_owner(s, [*members, "w9"]) for s in sensors}
    changed = {s for s in sensors if joined[s] != before[s]}
    assert changed == {s for s in sensors if joined[s] == "w9"}
    assert 40 < len(changed) < 130  # about 1/5 of 400


def test_membership_set_updates_seed_and_self() -> None:
    changes = []
    m = Membership("w0", "fsd/workers", on_change=lambda: changes.append(1))
    assert m.members() == ("w0",) and m.owns("anything")
    m.add("w1")
    m.add("w1")
    assert m.members() == ("w0", "w1") and len(changes) == 1
    sensors = [f"s{i}" for i in range(50)]
    assert m.owned(sensors) == tuple(sorted(s for s in sensors if brute_owner(s, ["w0", "w1"]) == "w0"))
    since = time.monotonic_ns()
    m.remove("w1")
    m.remove("w0")  # our own token's DELETE (router gone) never removes us
    m.seed(["w1", "w2"], since)  # w1's DELETE came after the get started: the stale reply is ignored
    assert m.members() == ("w0", "w2")
    assert worker_from_key("fsd/workers", "fsd/workers/w7") == "w7"
    assert worker_from_key("fsd/workers", "fsd/workers/a/b") is None
    assert worker_from_key("fsd/workers", "fsd/other/w7") is None


def test_static_ownership() -> None:
    listed = StaticOwnership("w", ["front", "rear"])
    assert listed.owns("front") and not listed.owns("left")
    assert listed.owned(["left"]) == ("front", "rear") and listed.members() == ("w",)
    everything = StaticOwnership("w")
    assert everything.owns("left") and everything.owned(["b", "a"]) == ("a", "b")


def test_static_settings() -> None:
    assert load_worker_settings().sharding == "dynamic"
    s = load_worker_settings(static_sensors="front, rear")
    assert (s.sharding, s.static_sensors) == ("static", ["front", "rear"])
    with pytest.raises(Exception, match="sharding"):
        load_worker_settings(sharding="dynamic", static_sensors=["front"])
    with pytest.raises(Exception, match="membership_key"):
        load_worker_settings(membership_key="fsd/*")


def _peer(port: int, listen: bool) -> zenoh.Session:
    ends = {"listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}} if listen else {}
    ends.setdefault("connect", {"endpoints": [] if listen else [f"tcp/127.0.0.1:{port}"]})
    cfg = {
        "mode": "peer",
        **ends,
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    return zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))


def test_membership_follows_real_liveliness_tokens() -> None:
    port = free_port()
    a, b = _peer(port, True), _peer(port, False)
    try:
        m = Membership("a")
        sub = a.liveliness().declare_subscriber("fsd/workers/*", m.on_sample, history=True)
        token = b.liveliness().declare_token("fsd/workers/b")
        other = b.liveliness().declare_token("fsd/other/c")  # another prefix: ignored
        deadline = time.monotonic() + 5
        while m.members() != ("a", "b") and time.monotonic() < deadline:
            time.sleep(0.01)
        assert m.members() == ("a", "b")
        token.undeclare()
        while m.members() != ("a",) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert m.members() == ("a",)
        other.undeclare()
        sub.undeclare()
    finally:
        b.close()
        a.close()


# ------------------------------------------------------------------------------ the cluster on loopback

ROUTER = """
import json, signal, sys, threading, zenoh
port = int(sys.argv[1])
cfg = {"mode": "router", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
       "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
session = zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
stop.wait()
session.close()
"""

CLOUD_POINTS = 2000
RATE_HZ = 2.0  # per sensor, during the failover phases
SETTLE_S = 0.6  # time for in-flight frames to come out before a phase is checked


def _wait_port(port: int, proc: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"process exited with {proc.returncode}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise RuntimeError(f"nothing listened on {port}") from None
            time.sleep(0.05)


class Router:
    """A zenoh router in its own process on 127.0.0.1:port; kill() and start() again on the same port."""

    def __init__(self, port: int):
        self.port = port
        self.proc: subprocess.Popen | None = None

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def start(self) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", ROUTER, str(self.port)], env=clean_env())
        _wait_port(self.port, self.proc, 20)

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


@dataclass(frozen=True)
class Seen:
    """One DetectionsV1 as the observer saw it; recv is time.monotonic() at arrival."""

    sensor: str
    seq: int
    worker: str
    recv: float
    infer_ms: float


class Bus:
    """The test's client session: publishes clouds and records every DetectionsV1 (callbacks only append)."""

    def __init__(self, endpoint: str, clouds: list[np.ndarray]):
        self.session = open_session(load_client_settings(mode="client", connect=[endpoint], listen=[]))
        self.clouds = clouds
        self.lock = threading.Lock()
        self.seen: list[Seen] = []
        self.published: dict[tuple[str, int], float] = {}
        self.next_seq: dict[str, int] = defaultdict(int)
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._sub = self.session.declare_subscriber("fsd/detections", self._on_detection)

    def _on_detection(self, sample: zenoh.Sample) -> None:
        d = DetectionsV1.model_validate_json(sample.payload.to_bytes())
        with self.lock:
            self.seen.append(Seen(d.sensor_id, d.seq, d.worker_id, time.monotonic(), d.timing.infer_ms))

    def publish(self, sensor: str) -> tuple[str, int]:
        pub = self._pubs.get(sensor)
        if pub is None:
            pub = self._pubs[sensor] = self.session.declare_publisher(
                f"lidar/{sensor}/points", encoding=MSGPACK, congestion_control=zenoh.CongestionControl.BLOCK
            )
        seq = self.next_seq[sensor]
        self.next_seq[sensor] += 1
        cloud = self.clouds[seq % len(self.clouds)]
        with self.lock:
            self.published[(sensor, seq)] = time.monotonic()
        pub.put(encode_cloud(cloud, sensor, "lidar", time.time_ns(), seq))
        return sensor, seq

    def since(self, t: float) -> list[Seen]:
        with self.lock:
            return [s for s in self.seen if s.recv >= t]

    def wait(self, predicate, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(0.02)
        return predicate()

    def close(self) -> None:
        self.session.close()


class Feeder:
    """Publishes one cloud per sensor every 1/rate s from a thread, until stopped (bounded by max_s)."""

    def __init__(self, bus: Bus, sensors: tuple[str, ...], rate_hz: float = RATE_HZ, max_s: float = 30.0):
        self.bus, self.sensors, self.period, self.max_s = bus, sensors, 1.0 / rate_hz, max_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Feeder:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(10)

    def _run(self) -> None:
        t_end = time.monotonic() + self.max_s
        while not self._stop.is_set() and time.monotonic() < t_end:
            for sensor in self.sensors:
                self.bus.publish(sensor)
            self._stop.wait(self.period)


@dataclass
class Cluster:
    """Router + worker processes (zenoh clients) + the test's bus; workers are killed at teardown."""

    router: Router
    bus: Bus
    checkpoint: Path
    tmp: Path
    sensors: tuple[str, ...]
    workers: dict[str, WorkerProcess] = field(default_factory=dict)
    gone: set[str] = field(default_factory=set)  # killed or hung: not expected in the live set
    static: set[str] = field(default_factory=set)  # statically sharded: never in the pool

    def live(self) -> list[str]:
        """Dynamic workers expected in the pool now."""
        ok = [
            w for w, p in self.workers.items() if w not in self.gone | self.static and p.proc.poll() is None
        ]
        return sorted(ok)

    def spawn(self, worker_ids: list[str], *extra: str, pool: bool = True) -> None:
        """Start workers in parallel and wait (bounded) until all answer ready (pool: with every member)."""
        for wid in worker_ids:
            log_path = self.tmp / f"worker-{wid}.log"
            cmd = [sys.executable, "-m", "service.cli", "run", "--mode", "client", *extra]
            cmd += [
                "--connect",
                self.router.endpoint,
                "--worker-id",
                wid,
                "--checkpoint",
                str(self.checkpoint),
            ]
            cmd += ["--warmup-points", "1000", "--max-wait-ms", "5"]
            cmd += ["--health-period-s", "0.5"]
            env = {
                **clean_env(),
                "OMP_NUM_THREADS": "1",
            }  # several workers share 2 cores: no oversubscription
            with open(log_path, "w") as log:
                proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
            self.workers[wid] = WorkerProcess(proc, self.router.port, wid, log_path)
        deadline = time.monotonic() + 120
        while True:
            health = [h for h in self.health() if h.sharding == "dynamic" or h.worker_id in worker_ids]
            ready = {h.worker_id for h in health if h.state == "ready"}
            pooled = all(set(h.members) == set(self.live()) for h in health if h.sharding == "dynamic")
            if set(worker_ids) <= ready and (pooled or not pool):
                return
            for wid in worker_ids:
                if self.workers[wid].proc.poll() is not None:
                    raise RuntimeError(f"worker {wid} exited:\n{self.workers[wid].log()}")
            if time.monotonic() > deadline:
                raise RuntimeError("workers never became ready:\n" + self.workers[worker_ids[0]].log())
            time.sleep(0.2)

    def health(self, timeout_s: float = 1.0) -> list[HealthV1]:
        return query_health(self.bus.session, None, timeout_s)

    def owners(self, members: list[str]) -> dict[str, str]:
        return {s: rendezvous_owner(s, members) for s in self.sensors}


def pick_sensors(members: list[str], per_worker: int = 2) -> tuple[str, ...]:
    """Sensor ids with exactly per_worker owned by each member (deterministic: the hash is stable)."""
    picked: dict[str, list[str]] = {m: [] for m in members}
    for i in range(10_000):
        sid = f"lidar{i}"
        owner = rendezvous_owner(sid, members)
        if len(picked[owner]) < per_worker:
            picked[owner].append(sid)
        if all(len(v) == per_worker for v in picked.values()):
            return tuple(sorted(s for v in picked.values() for s in v))
    raise AssertionError("unreachable for a sane hash")


@pytest.fixture(scope="module")
def cluster(checkpoint, clouds, tmp_path_factory):
    rng = np.random.default_rng(0)
    small = [c[rng.choice(len(c), CLOUD_POINTS, replace=False)] for c in clouds[:4]]
    router = Router(free_port())
    router.start()
    bus = Bus(router.endpoint, small)
    ids = ["w0", "w1", "w2"]
    c = Cluster(router, bus, checkpoint, tmp_path_factory.mktemp("scaleout"), pick_sensors(ids))
    try:
        c.spawn(ids)
        yield c
    finally:
        for w in c.workers.values():
            if w.proc.poll() is None:
                os.kill(w.proc.pid, signal.SIGCONT)
                w.proc.kill()
                w.proc.wait(10)
        bus.close()
        router.kill()


def _report(name: str, **numbers) -> None:
    """Print a measurement (visible with `pytest -s`); docs/SCALING.md quotes these lines."""
    print(f"\n[scaleout] {name}: " + ", ".join(f"{k}={v}" for k, v in numbers.items()), flush=True)


def _first_after(seen: list[Seen], sensor: str, workers: set[str]) -> float | None:
    times = [s.recv for s in seen if s.sensor == sensor and s.worker in workers]
    return min(times) if times else None


def _lost(bus: Bus, sensors: list[str], since: float) -> list[tuple[str, int]]:
    """Frames of sensors published from since until 1 s ago that no worker processed."""
    until = time.monotonic() - 1.0  # younger frames may still be in flight
    done = {(x.sensor, x.seq) for x in bus.since(since)}
    with bus.lock:
        sent = [k for k, t in bus.published.items() if since <= t <= until and k[0] in sensors]
    return sorted(k for k in sent if k not in done)


def test_steady_state_every_frame_is_processed_by_exactly_one_worker(cluster: Cluster) -> None:
    live = cluster.live()
    owners = cluster.owners(live)
    before = {h.worker_id: h for h in cluster.health()}
    t0 = time.monotonic()
    rounds = 4
    sent = []
    for _ in range(rounds):  # lockstep rounds: every worker keeps up, so nothing is dropped by backpressure
        keys = [cluster.bus.publish(s) for s in cluster.sensors]
        sent += keys
        done = lambda k=set(keys): k <= {(s.sensor, s.seq) for s in cluster.bus.since(t0)}  # noqa: E731
        assert cluster.bus.wait(done, 20), [w.log()[-2000:] for w in cluster.workers.values()]
    time.sleep(SETTLE_S)  # a duplicate would arrive by now
    seen = [s for s in cluster.bus.since(t0) if (s.sensor, s.seq) in set(sent)]
    counts = Counter((s.sensor, s.seq) for s in seen)
    assert counts == Counter(sent), "every frame exactly once"
    assert all(s.worker == owners[s.sensor] for s in seen)
    after = {h.worker_id: h for h in cluster.health()}
    assert set(after) == set(live)
    for wid, h in after.items():
        assert h.sharding == "dynamic" and h.members == tuple(live)
        assert h.owned_sensors == tuple(sorted(s for s in cluster.sensors if owners[s] == wid))
        old = {s.sensor_id: s for s in before[wid].sensors}
        for st in h.sensors:
            assert st.received == st.processed + st.dropped + st.rejected + st.not_owned  # idle: exact
            if st.sensor_id not in cluster.sensors:
                continue
            prev = old.get(st.sensor_id)
            d_proc = st.processed - (prev.processed if prev else 0)
            d_not = st.not_owned - (prev.not_owned if prev else 0)
            mine = owners[st.sensor_id] == wid
            assert (d_proc, d_not) == ((rounds, 0) if mine else (0, rounds)), (wid, st)
            assert st.dropped == 0 and st.rejected == 0
    infer = sorted(s.infer_ms for s in seen)
    _report(
        "steady",
        workers=len(live),
        sensors=len(cluster.sensors),
        frames=len(sent),
        duplicates=0,
        infer_ms_p50=f"{infer[len(infer) // 2]:.0f}",
        seconds=f"{time.monotonic() - t0:.1f}",
    )


def _victim(cluster: Cluster, live: list[str]) -> str:
    owners = cluster.owners(live)
    return max(live, key=lambda w: (sum(o == w for o in owners.values()), w))


def test_sigkill_moves_the_victims_sensors_to_survivors_within_3s(cluster: Cluster) -> None:
    live = cluster.live()
    assert len(live) >= 2
    victim = _victim(cluster, live)
    survivors = [w for w in live if w != victim]
    before, after = cluster.owners(live), cluster.owners(survivors)
    moved = [s for s in cluster.sensors if before[s] == victim]
    with Feeder(cluster.bus, cluster.sensors):
        t_warm = time.monotonic()
        warm = lambda: {s.sensor for s in cluster.bus.since(t_warm)} >= set(cluster.sensors)  # noqa: E731
        assert cluster.bus.wait(warm, 15)
        t_kill = time.monotonic()
        cluster.workers[victim].proc.kill()
        cluster.gone.add(victim)
        served = lambda: all(  # noqa: E731
            _first_after(cluster.bus.since(t_kill), s, set(survivors)) for s in moved
        )
        assert cluster.bus.wait(served, 10)
        time.sleep(1.0 + SETTLE_S)
    seen = cluster.bus.since(t_kill)
    takeover = {s: _first_after(seen, s, set(survivors)) - t_kill for s in moved}
    assert max(takeover.values()) < 3.0, takeover
    assert all(x.worker == after[x.sensor] for x in seen if x.sensor in moved and x.worker != victim)
    # Minimal movement: sensors the victim did not own never changed hands.
    assert all(x.worker == before[x.sensor] for x in seen if x.sensor not in moved)
    # Once taken over, every frame is processed at most once.
    late = [x for x in seen if cluster.bus.published[(x.sensor, x.seq)] > t_kill + max(takeover.values())]
    assert max(Counter((x.sensor, x.seq) for x in late).values()) == 1
    lost = _lost(cluster.bus, moved, t_kill - 1.0)
    _report(
        "sigkill",
        takeover_max_s=f"{max(takeover.values()):.3f}",
        takeover_s={s: round(t, 3) for s, t in takeover.items()},
        frames_lost=len(lost),
        rate_hz=RATE_HZ,
    )


def test_a_new_worker_takes_its_share(cluster: Cluster) -> None:
    live = cluster.live()
    newcomer = next(f"wj{i}" for i in range(100) if f"wj{i}" in cluster.owners([*live, f"wj{i}"]).values())
    before, after = cluster.owners(live), cluster.owners([*live, newcomer])
    moved = [s for s in cluster.sensors if after[s] == newcomer]
    with Feeder(cluster.bus, cluster.sensors):
        cluster.spawn([newcomer])
        t_ready = time.monotonic()
        served = lambda: all(  # noqa: E731
            _first_after(cluster.bus.since(t_ready), s, {newcomer}) for s in moved
        )
        assert cluster.bus.wait(served, 5)
        time.sleep(1.0 + SETTLE_S)
    seen = cluster.bus.since(t_ready)
    t_switch = max(_first_after(seen, s, {newcomer}) for s in moved)
    late = [x for x in seen if cluster.bus.published[(x.sensor, x.seq)] > t_switch]
    assert late and all(x.worker == after[x.sensor] for x in late)
    assert max(Counter((x.sensor, x.seq) for x in late).values()) == 1
    assert all(x.worker == before[x.sensor] for x in seen if x.sensor not in moved)
    dup = [k for k, n in Counter((x.sensor, x.seq) for x in seen).items() if n > 1]
    _report("join", newcomer=newcomer, moved=moved, duplicates_during_join=len(dup))


def test_a_hung_worker_loses_its_sensors_after_the_lease(cluster: Cluster) -> None:
    live = cluster.live()
    assert len(live) >= 2
    victim = _victim(cluster, live)
    survivors = [w for w in live if w != victim]
    before, after = cluster.owners(live), cluster.owners(survivors)
    moved = [s for s in cluster.sensors if before[s] == victim]
    pid = cluster.workers[victim].proc.pid
    with Feeder(cluster.bus, cluster.sensors):
        t_warm = time.monotonic()
        warm = lambda: {s.sensor for s in cluster.bus.since(t_warm)} >= set(cluster.sensors)  # noqa: E731
        assert cluster.bus.wait(warm, 15)
        t_stop = time.monotonic()
        os.kill(pid, signal.SIGSTOP)
        cluster.gone.add(victim)
        served = lambda: all(  # noqa: E731
            _first_after(cluster.bus.since(t_stop), s, set(survivors)) for s in moved
        )
        assert cluster.bus.wait(served, 10)
        t_served = time.monotonic()
        takeover = {s: _first_after(cluster.bus.since(t_stop), s, set(survivors)) - t_stop for s in moved}
        assert all(x.worker == after[x.sensor] for x in cluster.bus.since(t_served) if x.sensor in moved)
        # The hung worker resumes: its session reconnects, its token returns and it takes its share back.
        os.kill(pid, signal.SIGCONT)
        t_cont = time.monotonic()
        cluster.gone.discard(victim)
        back = lambda: all(_first_after(cluster.bus.since(t_cont), s, {victim}) for s in moved)  # noqa: E731
        rejoined = cluster.bus.wait(back, 8)
        t_back = time.monotonic() - t_cont
    # Lease 2 s (keep-alive every 0.5 s): the router declares the silent worker gone after 1-2.5 s.
    assert 0.8 < min(takeover.values()) and max(takeover.values()) < 4.0, takeover
    assert rejoined, cluster.workers[victim].log()[-3000:]
    _report(
        "sigstop",
        takeover_max_s=f"{max(takeover.values()):.3f}",
        takeover_s={s: round(t, 3) for s, t in takeover.items()},
        frames_lost=len(_lost(cluster.bus, moved, t_stop - 1.0)),
        rejoin_after_sigcont_s=f"{t_back:.3f}",
    )


def test_workers_resume_after_a_router_restart_without_restarting(cluster: Cluster) -> None:
    live = cluster.live()
    pids = {w: cluster.workers[w].proc.pid for w in live}
    uptime = {h.worker_id: h.uptime_s for h in cluster.health()}
    owners = cluster.owners(live)
    with Feeder(cluster.bus, cluster.sensors):
        t_warm = time.monotonic()
        warm = lambda: {s.sensor for s in cluster.bus.since(t_warm)} >= set(cluster.sensors)  # noqa: E731
        assert cluster.bus.wait(warm, 15)
        cluster.router.kill()
        time.sleep(1.0)
        cluster.router.start()
        t_up = time.monotonic()
        resumed = lambda: all(_first_after(cluster.bus.since(t_up), s, set(live)) for s in cluster.sensors)  # noqa: E731
        assert cluster.bus.wait(resumed, 8)
        resume = {s: _first_after(cluster.bus.since(t_up), s, set(live)) - t_up for s in cluster.sensors}
        time.sleep(1.0 + SETTLE_S)
    assert max(resume.values()) < 5.0, resume
    assert {w: cluster.workers[w].proc.pid for w in live} == pids
    assert all(cluster.workers[w].proc.poll() is None for w in live)
    health = {h.worker_id: h for h in cluster.health()}
    assert set(health) == set(live)
    assert all(health[w].uptime_s > uptime[w] and health[w].members == tuple(live) for w in live)
    t_conv = t_up + max(resume.values()) + 0.5
    late = [x for x in cluster.bus.since(t_conv) if cluster.bus.published[(x.sensor, x.seq)] > t_conv]
    assert late and all(x.worker == owners[x.sensor] for x in late)
    assert max(Counter((x.sensor, x.seq) for x in late).values()) == 1
    _report("router-restart", resume_max_s=f"{max(resume.values()):.3f}", workers=len(live))


def test_a_static_worker_takes_exactly_its_sensors_and_stays_out_of_the_pool(cluster: Cluster) -> None:
    # Static shards live on their own key space here (a dynamic pool on the same key would serve them too).
    cluster.static.add("ws")
    cluster.spawn(["ws"], "--input-key", "fixed/*/points", "--static-sensors", "a,c", pool=False)
    session = cluster.bus.session
    pubs = {
        sid: session.declare_publisher(
            f"fixed/{sid}/points", encoding=MSGPACK, congestion_control=zenoh.CongestionControl.BLOCK
        )
        for sid in "abc"
    }
    t0 = time.monotonic()
    for seq in range(2):
        for sid, pub in pubs.items():
            pub.put(encode_cloud(cluster.bus.clouds[0], sid, "lidar", time.time_ns(), seq))
        want = {(sid, seq) for sid in "ac"}
        got = lambda w=want: w <= {(x.sensor, x.seq) for x in cluster.bus.since(t0)}  # noqa: E731
        assert cluster.bus.wait(got, 15), cluster.workers["ws"].log()[-2000:]
    time.sleep(SETTLE_S)
    seen = Counter((x.sensor, x.seq, x.worker) for x in cluster.bus.since(t0))
    assert seen == Counter({(sid, seq, "ws"): 1 for sid in "ac" for seq in range(2)})
    health = {h.worker_id: h for h in cluster.health()}
    ws = health["ws"]
    assert (ws.sharding, ws.owned_sensors, ws.members) == ("static", ("a", "c"), ("ws",))
    counts = {st.sensor_id: (st.received, st.processed, st.not_owned) for st in ws.sensors}
    assert counts == {"a": (2, 2, 0), "b": (2, 0, 2), "c": (2, 2, 0)}
    assert all("ws" not in h.members for h in health.values() if h.sharding == "dynamic")
    assert cluster.workers["ws"].terminate() == 0
