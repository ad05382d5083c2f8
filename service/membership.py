"""Sensor ownership across workers: liveliness membership plus rendezvous (highest-random-weight) hashing.

Every dynamic worker holds the liveliness token ``<membership_key>/<worker_id>`` (``fsd/workers/<id>``) and
watches ``<membership_key>/*`` with a history subscriber. The owner of a sensor is the live worker with the
highest weight ``blake2b(f"{worker_id}/{sensor_id}")``: every worker computes the same owner from the same
member set without talking to the others, and when a member leaves only the sensors it owned move (each to
the survivor that ranks second for it); a joining member takes only the sensors it now ranks first for.

A static worker (explicit sensor list, or every sensor of its input key) ignores membership for ownership
and does not join the dynamic pool: dynamic workers never hand it sensors it would not serve.

The liveliness callbacks only update an immutable member set under a short lock (docs/ARCHITECTURE.md §4.1:
they never block and never call zenoh); the cloud callback reads it lock-free.
"""

from __future__ import annotations

import hashlib
import threading
import time
from collections.abc import Callable, Iterable
from typing import Literal

import zenoh

from service.settings import StartupError, WorkerSettings

Sharding = Literal["dynamic", "static"]
SHARDING_KEY = "fsd/sharding"  # liveliness: fsd/sharding/<input key hash>/<static|dynamic>/<worker_id>


def rendezvous_weight(worker_id: str, sensor_id: str) -> int:
    """Weight of one (worker, sensor) pair: the first 8 bytes of blake2b(f"{worker}/{sensor}"), big-endian.

    Stable across processes, machines and Python versions (unlike ``hash``, which is salted per process).
    """
    digest = hashlib.blake2b(f"{worker_id}/{sensor_id}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def rendezvous_owner(sensor_id: str, members: Iterable[str]) -> str | None:
    """Highest-random-weight owner of sensor_id among members; ties (never seen in 64 bits) go to the larger id.

    Returns None for an empty member set.
    """
    best: tuple[int, str] | None = None
    for member in members:
        key = (rendezvous_weight(member, sensor_id), member)
        if best is None or key > best:
            best = key
    return None if best is None else best[1]


def worker_from_key(membership_key: str, key: str) -> str | None:
    """Worker id of a liveliness key ``<membership_key>/<id>``; None for any other key."""
    prefix = membership_key.rstrip("/") + "/"
    if not key.startswith(prefix):
        return None
    rest = key[len(prefix) :]
    return rest if rest and "/" not in rest else None


class Membership:
    """Dynamic ownership: the live worker set seen through liveliness tokens, and who owns which sensor.

    The set always contains this worker itself (its own token is alive as long as it serves). Feed it with
    ``on_sample`` (the liveliness subscriber callback: PUT adds, DELETE removes) and ``seed`` (the replies
    of a liveliness get at start-up).
    """

    sharding: Sharding = "dynamic"

    def __init__(
        self, worker_id: str, membership_key: str = "fsd/workers", on_change: Callable[[], None] | None = None
    ):
        """on_change runs (outside the lock, on the caller's thread) after every change; it must not block."""
        self.worker_id = worker_id
        self.membership_key = membership_key
        self._on_change = on_change
        self._lock = threading.Lock()
        # (members, owner cache) swapped as one tuple: readers never need the lock.
        self._state: tuple[frozenset[str], dict[str, str]] = (frozenset({worker_id}), {})
        self._deleted_ns: dict[str, int] = {}  # last DELETE per worker, to ignore stale seed replies
        self.changes = 0  # membership changes applied since start (for logs and tests)

    # ------------------------------------------------------------------------------ updates (callbacks)
    def on_sample(self, sample: zenoh.Sample) -> None:
        """Liveliness subscriber callback: a PUT adds a member, a DELETE removes it. Never blocks."""
        member = worker_from_key(self.membership_key, str(sample.key_expr))
        if member is None:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            self.add(member)
        else:
            self.remove(member)

    def add(self, member: str) -> None:
        """A worker's token appeared."""
        with self._lock:
            self._deleted_ns.pop(member, None)
            changed = self._replace(self._state[0] | {member})
        self._changed(changed)

    def remove(self, member: str) -> None:
        """A worker's token disappeared (undeclared, process gone, or its lease expired)."""
        if member == self.worker_id:
            return  # our own token goes only when we stop serving (e.g. the router went away: we stay)
        with self._lock:
            self._deleted_ns[member] = time.monotonic_ns()
            changed = self._replace(self._state[0] - {member})
        self._changed(changed)

    def seed(self, members: Iterable[str], since_ns: int) -> None:
        """Add members listed by a liveliness get started at since_ns (monotonic), unless deleted since."""
        with self._lock:
            fresh = {m for m in members if self._deleted_ns.get(m, -1) < since_ns}
            changed = self._replace(self._state[0] | fresh)
        self._changed(changed)

    def _replace(self, members: frozenset[str]) -> bool:
        if members == self._state[0]:
            return False
        self._state = (members, {})
        self.changes += 1
        return True

    def _changed(self, changed: bool) -> None:
        if changed and self._on_change is not None:
            self._on_change()

    # -------------------------------------------------------------------------------------- queries
    def members(self) -> tuple[str, ...]:
        """Live workers now, sorted, this one included."""
        return tuple(sorted(self._state[0]))

    def owner(self, sensor_id: str) -> str:
        """The live worker that owns sensor_id now."""
        members, cache = self._state
        owner = cache.get(sensor_id)
        if owner is None:
            owner = rendezvous_owner(sensor_id, members)
            if owner is None:  # never: this worker stays a member until it stops (see remove)
                raise RuntimeError(f"membership of {self.worker_id!r} is empty; it should always hold itself")
            cache[sensor_id] = owner  # same value if two threads race
        return owner

    def owns(self, sensor_id: str) -> bool:
        """Whether this worker owns sensor_id now."""
        return self.owner(sensor_id) == self.worker_id

    def owned(self, seen: Iterable[str]) -> tuple[str, ...]:
        """The sensors among seen that this worker owns now, sorted."""
        return tuple(sorted(s for s in seen if self.owns(s)))


class StaticOwnership:
    """Static sharding: exactly the listed sensors, or (no list) every sensor the input key delivers."""

    sharding: Sharding = "static"

    def __init__(self, worker_id: str, sensors: Iterable[str] = ()):
        self.worker_id = worker_id
        self.sensors = frozenset(sensors)

    def members(self) -> tuple[str, ...]:
        """A static worker does not follow membership: only itself."""
        return (self.worker_id,)

    def owns(self, sensor_id: str) -> bool:
        """Whether sensor_id is one of this worker's sensors."""
        return not self.sensors or sensor_id in self.sensors

    def owned(self, seen: Iterable[str]) -> tuple[str, ...]:
        """The configured sensors (seen or not), or every sensor seen when no list was given."""
        return tuple(sorted(self.sensors)) if self.sensors else tuple(sorted(seen))


Ownership = Membership | StaticOwnership


# --------------------------------------------------------------------------- liveliness at start-up (zenoh)
def claim_input_key(
    liveliness: zenoh.Liveliness, settings: WorkerSettings, timeout_s: float = 1.0
) -> zenoh.LivelinessToken:
    """Refuse to start next to a worker of the other sharding kind on the same input key; then say ours.

    Static workers do not join the dynamic pool, so a dynamic and a static worker on one input key would
    both process its sensors (every frame twice). Each worker holds the liveliness token
    ``fsd/sharding/<hash of input_key>/<sharding>/<worker_id>`` (returned; undeclare it when stopping); a
    worker that finds a token of the other kind at start-up raises StartupError. (Two workers starting
    within the same instant can still miss each other; overlapping but different keys are not detected:
    give the two kinds disjoint key spaces.)
    """
    s = settings
    digest = hashlib.blake2b(s.input_key.encode(), digest_size=8).hexdigest()
    other = "static" if s.sharding == "dynamic" else "dynamic"
    found = []
    for reply in liveliness.get(f"{SHARDING_KEY}/{digest}/{other}/*", timeout=timeout_s):
        if reply.ok is not None:
            found.append(str(reply.ok.key_expr).rsplit("/", 1)[-1])
    if found:
        raise StartupError(
            f"{other} worker(s) {sorted(found)} already serve input key {s.input_key!r}; a {s.sharding} worker "
            "on the same key would process the same sensors again. Give static and dynamic workers disjoint "
            "input keys (docs/SCALING.md)."
        )
    return liveliness.declare_token(f"{SHARDING_KEY}/{digest}/{s.sharding}/{s.worker_id}")


def join_pool(
    liveliness: zenoh.Liveliness, membership: Membership, timeout_s: float = 2.0
) -> zenoh.Subscriber:
    """Watch the pool's tokens (history subscriber, returned), then list the live ones once before intake.

    The subscriber's history arrives asynchronously; the get makes sure the first cloud is already judged
    against the full member set (otherwise a joining worker would briefly think it owns everything).
    """
    pattern = f"{membership.membership_key}/*"
    subscriber = liveliness.declare_subscriber(pattern, membership.on_sample, history=True)
    since_ns = time.monotonic_ns()
    found = []
    for reply in liveliness.get(pattern, timeout=timeout_s):
        if reply.ok is not None:
            member = worker_from_key(membership.membership_key, str(reply.ok.key_expr))
            if member is not None:
                found.append(member)
    membership.seed(found, since_ns)
    return subscriber
