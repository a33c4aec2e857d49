"""The owner rule (firmware_bridge/owner.py): vent when the sender of the setpoint in force is not present."""

from firmware_bridge.owner import Owners, refusal
from shared.keys import Keys

GRACE_S = 2.0


def test_an_owner_that_was_present_and_went_is_vented_at_once():
    o = Owners(GRACE_S)
    o.token("client-calibrate", True)
    assert o.check("client-calibrate", 0.0) == ""
    o.token("optimizer", True)
    o.token("optimizer", False)  # someone else leaving is not the rig's business
    assert o.check("client-calibrate", 0.1) == ""
    o.token("client-calibrate", False)
    assert "client-calibrate vanished" in o.check("client-calibrate", 0.2)


def test_an_owner_without_a_token_gets_the_grace_then_is_vented():
    o = Owners(GRACE_S)
    assert o.check("ghost", 10.0) == ""
    assert o.check("ghost", 10.0 + GRACE_S - 0.01) == ""
    assert "ghost has no liveliness token" in o.check("ghost", 10.0 + GRACE_S)


def test_a_token_that_comes_after_its_setpoint_keeps_it():
    o = Owners(GRACE_S)
    assert o.check("client-12345", 0.0) == ""
    o.token("client-12345", True)  # the fresh session's token, behind its first setpoint
    assert o.check("client-12345", GRACE_S + 1.0) == ""


def test_a_new_session_of_a_name_that_left_before_gets_the_grace_too():
    """A second calibrate after the first one ended: its first setpoint may beat its token."""
    o = Owners(GRACE_S)
    o.token("client-calibrate", True)
    assert o.check("client-calibrate", 0.0) == ""
    assert o.check("", 1.0) == ""  # the first one's end vented the rig
    o.token("client-calibrate", False)
    assert o.check("client-calibrate", 5.0) == ""  # the second one's setpoint, its token on its way
    o.token("client-calibrate", True)
    assert o.check("client-calibrate", 5.0 + GRACE_S) == ""


def test_nothing_in_force_is_nothing_to_vent():
    o = Owners(GRACE_S)
    assert o.check("", 0.0) == "" and o.check("", 100.0) == ""


def test_a_source_that_can_never_be_a_token_is_refused():
    keys = Keys("sim")
    assert refusal("client-calibrate", keys) == ""
    for bad in ("", "a/b", "*", "x" * 100):
        assert "names no liveliness token" in refusal(bad, keys), bad
