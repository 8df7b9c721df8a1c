"""The daemon's failsafes (bridge/failsafe.py): when each cause enters and clears, and which action wins."""
from bridge.failsafe import FailsafeConfig, Failsafes


def fs(**kw):
    return Failsafes(FailsafeConfig(**kw))


def test_stale_depth_enters_at_once_and_clears_after_recovery_time():
    f = fs(depth_timeout_s=1.0, recovery_s=2.0)
    assert f.update(0.0, 0.1, 5.0, 0.0) == () and f.action() is None
    tr = f.update(1.0, 1.05, None, 0.0)
    assert [(t.cause, t.entered) for t in tr] == [("depth_stale", True)]
    assert f.action() == "surface"
    # samples come back: still in failsafe until they have been good for 2 s
    assert f.update(2.0, 0.05, 5.0, 0.0) == ()
    assert f.update(3.9, 0.05, 5.0, 0.0) == () and f.action() == "surface"
    tr = f.update(4.0, 0.05, 5.0, 0.0)
    assert [(t.cause, t.entered) for t in tr] == [("depth_stale", False)]
    assert f.action() is None


def test_recovery_restarts_when_the_cause_comes_back():
    f = fs(depth_timeout_s=1.0, recovery_s=2.0)
    f.update(0.0, 2.0, None, 0.0)
    f.update(1.0, 0.1, 5.0, 0.0)
    f.update(2.5, 1.5, None, 0.0)         # bad again: the clock restarts
    assert f.update(3.1, 0.1, 5.0, 0.0) == ()
    assert f.update(4.5, 0.1, 5.0, 0.0) == () and f.action() == "surface"
    assert f.update(5.2, 0.1, 5.0, 0.0)[0].entered is False


def test_max_depth_has_hysteresis():
    f = fs(max_depth_m=10.0, max_depth_hysteresis_m=1.0, recovery_s=0.0)
    assert f.update(0, 0.0, 10.5, 0.0)[0].cause == "depth_over_max"
    assert f.update(1, 0.0, 9.5, 0.0) == () and f.action() == "surface"   # inside the band
    assert f.update(2, 0.0, 8.9, 0.0)[0].entered is False


def test_most_severe_action_wins_and_warn_keeps_control():
    f = fs(heartbeat_action="warn", depth_action="neutral", heartbeat_timeout_s=3.0)
    f.update(0, 0.0, 5.0, 4.0)
    assert f.action() == "warn"
    f.update(1, 5.0, None, 4.0)
    assert f.action() == "neutral"
    assert {k: v for k, v in f.entries.items() if v} == {"depth_stale": 1, "heartbeat_lost": 1}


def test_a_frozen_reading_is_a_failsafe_only_when_enabled_and_only_while_samples_are_fresh():
    off = fs()
    assert off.update(0, 0.05, 5.0, 0.0, 100.0) == () and off.action() is None
    f = fs(frozen_timeout_s=1.5, frozen_action="neutral", recovery_s=1.0)
    assert f.update(0.0, 0.05, 5.0, 0.0, 1.5) == ()                  # at the limit: not yet
    tr = f.update(0.1, 0.05, 5.0, 0.0, 1.6)
    assert [(t.cause, t.entered) for t in tr] == [("depth_frozen", True)] and f.action() == "neutral"
    assert "1.60 s" in tr[0].detail and "1.5 s" in tr[0].detail
    assert f.update(0.2, 0.05, 5.0, 0.0, 0.0) == ()                  # moving again: recovery starts
    assert f.update(1.1, 0.05, 5.0, 0.0, 0.1) == () and f.action() == "neutral"
    assert f.update(1.2, 0.05, 5.0, 0.0, 0.1)[0].entered is False and f.action() is None
    # A stale stream is depth_stale's business, not a frozen reading.
    g = fs(frozen_timeout_s=1.0)
    assert [t.cause for t in g.update(0.0, 5.0, None, 0.0, None)] == ["depth_stale"]
    assert g.entries["depth_frozen"] == 0
