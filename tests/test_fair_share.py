"""runtime/fair_share.py: nerdf-serve's render slots and queue shared between client addresses by
pixels (issue 23). Pure logic on a fake clock; tests/test_hostile.py runs it in a real server."""

from __future__ import annotations

import pytest

from nerdf.runtime.fair_share import FairShare

BIG, SMALL = 640 * 480, 48 * 32


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def clock() -> Clock:
    return Clock()


def states(tickets) -> list[str]:
    return [t.state for t in tickets]


def test_an_address_alone_uses_all_capacity(clock):
    fair = FairShare(2, 8, clock=clock)
    tickets = [fair.admit("A", BIG) for _ in range(11)]
    assert states(tickets) == ["running"] * 2 + ["queued"] * 8 + ["refused"]
    assert tickets[-1].reason == "full"


def test_a_lighter_address_pushes_out_the_heaviest_newest_request(clock):
    fair = FairShare(2, 8, clock=clock)
    flood = [fair.admit("A", BIG) for _ in range(10)]
    told = []
    flood[-1].notify = told.append
    small = fair.admit("B", SMALL)
    assert small.state == "queued"
    assert flood[-1].state == "refused" and flood[-1].reason == "pushed_out"
    assert told == [flood[-1]]                        # its waiter hears at once
    fair.release(flood[0])                            # a slot frees: the small one goes first
    assert small.state == "running" and flood[2].state == "queued"


def test_pixels_not_requests_decide_the_order(clock):
    fair = FairShare(1, 40, linger=0.0, clock=clock)
    first = fair.admit("A", BIG)
    bigs = [fair.admit("A", BIG) for _ in range(3)]
    smalls = [fair.admit("B", SMALL) for _ in range(30)]
    fair.release(first)
    served = []
    while fair.running:
        ticket = fair.running[0]
        served.append(ticket.address)
        fair.release(ticket)
    # 30 small frames weigh a tenth of one large one: all go before A's next large frame
    assert served[:30] == ["B"] * 30 and served[30:] == ["A"] * 3
    assert all(t.state == "done" for t in bigs + smalls)


def test_equal_addresses_end_up_with_equal_shares(clock):
    fair = FairShare(2, 8, clock=clock)
    a = [fair.admit("A", 1000) for _ in range(10)]
    b = [fair.admit("B", 1000) for _ in range(10)]
    assert sum(t.state != "refused" for t in a) == 5 and sum(t.state != "refused" for t in b) == 5
    assert fair.admit("B", 1000).state == "refused"   # no ping-pong once balanced


def test_a_slot_is_held_for_an_active_address_for_the_linger_time(clock):
    fair = FairShare(2, 8, linger=2.0, clock=clock)
    a = [fair.admit("A", BIG) for _ in range(4)]
    b = fair.admit("B", SMALL)
    fair.release(a[0])
    assert b.state == "running"
    fair.release(b)                   # B is quiet now, but may send its next frame any moment
    assert states(a[1:]) == ["running", "queued", "queued"]
    assert fair.share() == 1 and fair.wakeup() == pytest.approx(2.0)
    clock.now += 1.0
    fair.dispatch()
    assert a[2].state == "queued"
    b2 = fair.admit("B", SMALL)       # within the linger: its slot is free
    assert b2.state == "running"
    fair.release(b2)
    clock.now += 2.5                  # B has gone: A takes the whole server again
    assert fair.wakeup() == 0.0
    fair.dispatch()
    assert states(a[1:]) == ["running", "running", "queued"] and fair.share() == 2


def test_a_large_frame_yields_its_slot_between_bands(clock):
    fair = FairShare(1, 8, clock=clock)
    big = fair.admit("A", BIG)
    small = fair.admit("B", SMALL)
    assert big.state == "running" and small.state == "queued"
    resumed = []
    big.notify = resumed.append
    fair.between_bands(big, 16384)
    assert small.state == "running" and big.state == "queued" and big.resumed
    for _ in range(8):                # a resumed frame is never pushed out of the queue
        fair.admit("C", SMALL)
    assert big.state == "queued"
    fair.release(small)
    assert fair.running[0].address in ("A", "C")
    while big.state != "running":
        fair.release(fair.running[0])
    assert resumed == [big]


def test_a_frame_alone_keeps_its_slot_between_bands(clock):
    fair = FairShare(2, 8, clock=clock)
    big = fair.admit("A", BIG)
    for _ in range(5):
        fair.between_bands(big, 16384)
        assert big.state == "running"
    fair.release(big)
    assert not fair.running and not fair.queued


def test_cancel_and_release_of_a_waiting_request(clock):
    fair = FairShare(1, 2, clock=clock)
    running, waiting, other = (fair.admit("A", 10) for _ in range(3))
    fair.cancel(waiting)
    assert waiting.state == "refused" and waiting.reason == "timed_out"
    fair.release(other)               # abandoned while queued
    assert not fair.queued and fair.running == [running]
    fair.release(running)
    assert fair.stats["timed_out"] == 1 and not fair.running
