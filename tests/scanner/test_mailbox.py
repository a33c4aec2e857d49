"""The newest-only mailbox between acquisition and processing: a slow taker gets the newest item, drops are counted."""

import threading

from scanner_service.service import LIVE_MAX_POINTS, LatestSlot, RateMeter, live_budget


def test_a_slow_taker_gets_only_the_newest_and_the_rest_are_counted_as_drops():
    slot = LatestSlot()
    assert slot.take(0.01) is None
    replaced = [slot.put(i) for i in range(10)]
    assert replaced == [False] + [True] * 9
    assert slot.take(0.01) == 9 and slot.dropped == 9
    assert slot.take(0.01) is None  # nothing queued behind it


def test_take_wakes_when_an_item_arrives():
    slot = LatestSlot()
    got = []
    th = threading.Thread(target=lambda: got.append(slot.take(10.0)))
    th.start()
    slot.put("frame")
    th.join(5)
    assert got == ["frame"] and slot.dropped == 0


def test_rate_meter_needs_two_ticks():
    m = RateMeter(window=5)
    assert m.rate_hz() == 0.0
    m.tick()
    assert m.rate_hz() == 0.0
    m.tick()
    assert m.rate_hz() > 0.0


def test_the_live_cloud_gets_a_view_budget_and_captures_keep_max_points():
    assert live_budget(60_000) == LIVE_MAX_POINTS == 20_000
    assert live_budget(5_000) == 5_000
    assert live_budget(0) == LIVE_MAX_POINTS  # no limit for captures; the view still has one
