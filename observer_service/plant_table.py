"""Which plants an observer keeps, makes room for, forgets, and spends timer work on; no Zenoh.

A plant id is only a key anybody can publish on: 10,000 invented ids must neither lock real plants out
of a table of ``--max-plants`` nor keep memory and CPU. The observer makes a plant only for a *valid*
message (a sample or status that decodes for its design, or its sensor's liveliness token; anything
else is counted unrouted), and this table remembers when each plant last sent one:

- **room**: a new plant that finds the table full takes the slot of a plant that has sent nothing
  valid for :data:`EVICT_QUIET` seconds, chosen in this order: unverified before verified (a plant
  whose messages passed authentication, :attr:`Tenancy.verified`; none do before authenticated
  streams), a sensor not known alive before one whose liveliness token is present, then the longest
  quiet. A burst of new ids cannot take the slot of a plant that is talking;
- **forgetting**: an unverified plant whose sensor is not alive and that has sent nothing valid for
  ``idle`` seconds is dropped altogether (its publisher undeclared), so a flood's memory is returned;
- **timers**: a plant whose sensor is not alive and that has sent nothing valid for ``dormant``
  seconds gets no timer work (real-time grid, progress queries) until its next message, so a
  thousand forged STARTs cannot keep a core busy;
- **probation** (the item handler's): a plant enters the table only once established, its sensor's
  token present or :data:`ESTABLISHED_AFTER` valid messages sent; until then its messages are held,
  a few hundred bytes each. Ten thousand one-message plants would otherwise mean ten thousand plant
  states (about 6 kB each, memory the allocator keeps), cache queries and Zenoh declarations, each
  costlier than the last (measured: over a minute of CPU, and a SIGTERM stuck in them);
- **declarations** (the service's): only a :meth:`PlantTable.vouched` plant, verified or with its
  sensor's token present, gets a Zenoh publisher and route anchor; the others' estimates are put on
  the session, so forged plants that pass probation do not make every declaration dearer.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["DEFAULT_IDLE", "DORMANT_AFTER", "ESTABLISHED_AFTER", "EVICT_QUIET", "PlantTable", "Tenancy"]

#: Wall seconds without a valid message after which a plant may give its slot to a new plant.
EVICT_QUIET = 2.0
#: Wall seconds without a valid message, beyond the gap timeout, after which a plant whose sensor is
#: not alive gets no timer work (a gap opened by its last message is still given up first).
DORMANT_AFTER = 5.0
#: Wall seconds without a valid message after which an unverified plant whose sensor is not alive is
#: forgotten (``--plant-idle``).
DEFAULT_IDLE = 60.0
#: Valid messages after which a plant is established (a real sensor sends START and samples at once,
#: and its liveliness token establishes it before that).
ESTABLISHED_AFTER = 2
#: Wall seconds between two sweeps for plants to forget.
_SWEEP_EVERY = 1.0


@dataclass
class Tenancy:
    """What the table knows of one plant.

    Attributes
    ----------
    last_valid : float
        Wall time of its last valid message (its first, when it was made).
    verified : bool
        Its messages passed authentication (set by the authentication layer; ``False`` for every
        plant until streams are authenticated): evicted last, never forgotten for being idle.
    """

    last_valid: float
    verified: bool = False


class PlantTable:
    """The tenancy of every followed plant, keyed by plant id.

    Parameters
    ----------
    max_plants : int
    alive : callable
        ``alive(pid)``: whether the plant's current sensor is known alive (its token is present).
    idle : float
        Seconds after which an idle unverified plant whose sensor is not alive is forgotten.
    dormant : float
        Seconds after which a quiet plant whose sensor is not alive gets no timer work.
    """

    def __init__(
        self,
        max_plants: int,
        alive: Callable[[str], bool],
        *,
        idle: float = DEFAULT_IDLE,
        dormant: float = DORMANT_AFTER,
    ) -> None:
        self.max_plants = int(max_plants)
        self.idle = float(idle)
        self.dormant = float(dormant)
        self._alive = alive
        self.tenants: dict[str, Tenancy] = {}
        self.evicted = 0
        self.forgotten = 0
        #: No plant may be evicted before this wall time (a full table, every plant recently heard).
        self._no_room_until = -math.inf
        self._next_sweep = -math.inf

    def __len__(self) -> int:
        return len(self.tenants)

    def add(self, pid: str, now: float) -> None:
        self.tenants[pid] = Tenancy(now)

    def remove(self, pid: str) -> None:
        self.tenants.pop(pid, None)

    def touch(self, pid: str, now: float) -> None:
        """``pid`` sent a valid message at ``now``."""
        t = self.tenants.get(pid)
        if t is not None and now > t.last_valid:
            t.last_valid = now

    def set_verified(self, pid: str, verified: bool = True) -> None:
        """Mark a plant whose messages passed authentication (the authentication layer calls it)."""
        t = self.tenants.get(pid)
        if t is not None:
            t.verified = verified

    def vouched(self, pid: str) -> bool:
        """Whether something beyond its messages speaks for ``pid``: verified, or its sensor's token present
        (worth a Zenoh publisher and route anchor of its own)."""
        t = self.tenants.get(pid)
        return t is not None and (t.verified or self._alive(pid))

    def full(self) -> bool:
        return len(self.tenants) >= self.max_plants

    def victim(self, now: float) -> str | None:
        """The plant to evict for a newcomer at ``now`` (``None``: every plant was heard from lately)."""
        if now < self._no_room_until:
            return None
        best: tuple[bool, bool, float] | None = None
        pid = None
        soonest = math.inf
        for p, t in self.tenants.items():
            if now - t.last_valid < EVICT_QUIET:
                soonest = min(soonest, t.last_valid + EVICT_QUIET)
                continue
            key = (t.verified, self._alive(p), t.last_valid)
            if best is None or key < best:
                best, pid = key, p
        if pid is None:
            self._no_room_until = soonest
        return pid

    def dormant_now(self, pid: str, now: float) -> bool:
        """No timer work for ``pid`` at ``now``: quiet for :attr:`dormant` and its sensor not alive."""
        t = self.tenants.get(pid)
        return t is not None and now - t.last_valid >= self.dormant and not self._alive(pid)

    def to_forget(self, now: float) -> list[str] | None:
        """The plants to forget at ``now``; ``None`` until :data:`_SWEEP_EVERY` after the last sweep."""
        if now < self._next_sweep:
            return None
        self._next_sweep = now + _SWEEP_EVERY
        return [
            p
            for p, t in self.tenants.items()
            if not t.verified and now - t.last_valid >= self.idle and not self._alive(p)
        ]

    def summary(self) -> dict[str, int | float]:
        return {"evicted": self.evicted, "forgotten": self.forgotten, "plant_idle": self.idle}
