"""Fair sharing of nerdf-serve's render slots and queue between client addresses (pure logic).

Capacity is ``slots`` renders running at once plus ``queue`` waiting; an address alone may use all
of it. Cost is counted in pixels (width x height of the frame), so one huge frame weighs as much
as many small ones. Three rules share the capacity when several addresses want it:

- Admission (push-out). When running + waiting requests fill the capacity, a newcomer whose
  address would then have less work in flight (pixels running and waiting, its own request
  included) than the heaviest address would keep after losing its newest waiting request takes
  that request's place: the pushed-out request is refused at once (nerdf-serve answers 503 with
  Retry-After). Otherwise the newcomer is refused. One address's burst therefore fills an empty
  server but cannot keep a lighter address out of it.
- Order (start-time fair queuing by pixels). Each request gets a virtual start tag: the later of
  the server's virtual time and the finish tag (start + pixels) of its address's previous
  request. A free slot goes to the waiting request with the smallest start tag, so addresses are
  served in proportion to pixels, not requests: a 640x480 frame is charged 200 times a 48x32 one.
- Bands. A large frame renders in bands (nerdf-serve: serve.BAND_PIXELS) and goes back to the
  queue between two (``between_bands``), so a lighter request waits for one band, not one frame.
- Slots. While several addresses are active (work in flight, or a request that arrived or
  finished less than ``linger`` seconds ago), one address runs at most ceil(slots / active addresses) renders at
  once. A viewer that sends one frame after another thus finds its slot free instead of waiting
  behind another address's large frame each time; the held slot idles at most ``linger`` s.

Everything here runs on one thread (nerdf-serve's event loop): no locks. ``Ticket.notify`` is
called when a waiting ticket starts running or is pushed out; ``wakeup()`` says when to call
``dispatch()`` again for a slot held by an address that has gone quiet.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable

LINGER_S = 2.0    # an address seen this recently still counts as active: long enough to cover a
#                   client's turnaround between frames and a retry after Retry-After: 1, short
#                   enough that a slot kept for it idles briefly


@dataclasses.dataclass(eq=False)
class Ticket:
    """One render request: its client address, cost in pixels and where it stands."""

    address: str
    cost: int
    seq: int
    start: float = 0.0                # virtual start tag (see the module docstring)
    state: str = "queued"             # queued -> running -> done, or queued -> refused
    resumed: bool = False             # back in the queue between two bands of its frame
    reason: str = ""                  # why it was refused
    notify: Callable[["Ticket"], None] | None = None


class FairShare:
    """The render slots and queue of one server, shared between addresses by pixels."""

    def __init__(self, slots: int, queue: int, linger: float = LINGER_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.slots, self.capacity = slots, slots + queue
        self.linger, self.clock = linger, clock
        self.queued: list[Ticket] = []
        self.running: list[Ticket] = []
        self._finish: dict[str, float] = {}      # address -> finish tag of its last request
        self._last_seen: dict[str, float] = {}   # address -> its last request's arrival or end
        self._virtual = 0.0
        self._seq = 0
        self.stats = {"admitted": 0, "refused": 0, "pushed_out": 0, "timed_out": 0}

    # ------------------------------------------------------------------------- queries

    def in_flight(self, address: str) -> int:
        """Pixels of the address's running and waiting requests."""
        return sum(t.cost for t in self.running + self.queued if t.address == address)

    def share(self) -> int:
        """Renders one address may run at once now: ceil(slots / active addresses)."""
        now = self.clock()
        for address, when in list(self._last_seen.items()):
            if now - when >= self.linger:
                del self._last_seen[address]
        active = {t.address for t in self.running + self.queued} | set(self._last_seen)
        return math.ceil(self.slots / max(1, len(active)))

    def wakeup(self) -> float | None:
        """Seconds until a slot held for a quiet address is released (call dispatch() then), or
        None when no waiting request is held back."""
        if not self.queued or len(self.running) >= self.slots or not self._last_seen:
            return None
        now = self.clock()
        return max(0.0, min(when + self.linger - now for when in self._last_seen.values()))

    # ------------------------------------------------------------------------- changes

    def admit(self, address: str, cost: int,
              notify: Callable[[Ticket], None] | None = None) -> Ticket:
        """A new request: its ticket is running, queued or (capacity full) refused."""
        ticket = Ticket(address, max(1, int(cost)), self._seq, notify=notify)
        self._seq += 1
        self._last_seen[address] = self.clock()   # active, even if refused: it will retry
        if len(self.queued) + len(self.running) >= self.capacity:
            victim = self._victim(address, ticket.cost)
            if victim is None:
                self.stats["refused"] += 1
                ticket.state, ticket.reason = "refused", "full"
                return ticket
            self.queued.remove(victim)
            self._finish[victim.address] = victim.start   # it was that address's newest
            self.stats["pushed_out"] += 1
            self._refuse(victim, "pushed_out")
        ticket.start = max(self._virtual, self._finish.get(address, 0.0))
        self._finish[address] = ticket.start + ticket.cost
        self.queued.append(ticket)
        self.stats["admitted"] += 1
        self.dispatch()
        return ticket

    def between_bands(self, ticket: Ticket, done: int) -> None:
        """A large frame rendered ``done`` more pixels: its ticket goes back to the queue with
        its start tag advanced by them, and the slot goes to the smallest tag (often the same
        ticket again; a lighter address's request when one waits). Not timed out or pushed out
        while there: it was admitted and has started."""
        self.running.remove(ticket)
        ticket.start += max(1, int(done))
        ticket.state, ticket.resumed = "queued", True
        self.queued.append(ticket)
        self.dispatch()

    def release(self, ticket: Ticket) -> None:
        """A request is over (rendered, failed or abandoned): its slot or its place in the
        queue goes to the next waiting request."""
        if ticket in self.queued:
            self.queued.remove(ticket)
            ticket.state = "done"
            self.dispatch()
            return
        self.running.remove(ticket)
        ticket.state = "done"
        self._last_seen[ticket.address] = self.clock()
        if not self.in_flight(ticket.address) and \
                self._finish.get(ticket.address, 0.0) <= self._virtual:
            self._finish.pop(ticket.address, None)   # no credit or debt left to remember
        self.dispatch()

    def cancel(self, ticket: Ticket) -> None:
        """A waiting request gave up (its queue timeout passed)."""
        if ticket in self.queued:
            self.queued.remove(ticket)
            self.stats["timed_out"] += 1
            ticket.state, ticket.reason = "refused", "timed_out"
            self.dispatch()

    def dispatch(self) -> None:
        """Start waiting requests while slots are free: smallest start tag first, each address
        within its share of the slots."""
        while len(self.running) < self.slots and self.queued:
            share = self.share()
            counts: dict[str, int] = {}
            for t in self.running:
                counts[t.address] = counts.get(t.address, 0) + 1
            candidates = [t for t in self.queued if counts.get(t.address, 0) < share]
            if not candidates:
                return   # the free slot is held for an active address (wakeup() says how long)
            ticket = min(candidates, key=lambda t: (t.start, t.seq))
            self.queued.remove(ticket)
            self.running.append(ticket)
            self._virtual = max(self._virtual, ticket.start)
            ticket.state = "running"
            if ticket.notify is not None:
                ticket.notify(ticket)

    # ------------------------------------------------------------------------- helpers

    def _victim(self, address: str, cost: int) -> Ticket | None:
        """The waiting request a newcomer may push out: the newest one of the address with the
        most pixels in flight, if the newcomer's address would still have no more than it."""
        mine = self.in_flight(address) + cost
        best, best_load = None, -1
        waiting = [t for t in self.queued if not t.resumed]
        for other in {t.address for t in waiting} - {address}:
            newest = max((t for t in waiting if t.address == other), key=lambda t: t.seq)
            load = self.in_flight(other)
            if mine <= load - newest.cost and load > best_load:
                best, best_load = newest, load
        return best

    def _refuse(self, ticket: Ticket, reason: str) -> None:
        ticket.state, ticket.reason = "refused", reason
        if ticket.notify is not None:
            ticket.notify(ticket)
