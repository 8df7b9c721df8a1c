"""The daemon's depth checks (bridge/depth.py): each refused sample counted by its reason."""
import math

from bridge.depth import DepthValidator


def test_depth_validator_counts_each_reason():
    v = DepthValidator(-1.0, 100.0, max_rate_m_s=2.0, reseed_after_s=1.0)
    assert v.offer(0.0, 5.0) is None
    assert v.offer(0.1, math.nan) == "not_finite"
    assert v.offer(0.1, math.inf) == "not_finite"
    assert v.offer(0.1, 150.0) == "out_of_range"
    assert v.offer(0.1, -3.0) == "out_of_range"
    assert v.offer(0.1, 6.0) == "rate_of_change"      # 10 m/s
    assert v.offer(0.1, 5.1) is None                  # 1 m/s
    assert v.latest.depth_m == 5.1 and v.accepted == 2
    assert v.rejected["not_finite"] == 2 and v.rejected["out_of_range"] == 2
    assert v.rejected["rate_of_change"] == 1


def test_depth_validator_reseeds_after_the_timeout():
    v = DepthValidator(-1.0, 100.0, max_rate_m_s=1.0, reseed_after_s=1.0)
    v.offer(0.0, 5.0)
    assert v.offer(0.5, 20.0) == "rate_of_change"
    assert v.offer(1.5, 20.0) is None                  # last good one is stale: a real jump


def test_depth_validator_refuses_a_sample_stamped_earlier():
    v = DepthValidator(-1.0, 100.0, 2.0, 1.0)
    v.offer(0.0, 5.0, 1000)
    assert v.offer(0.05, 5.0, 900) == "stale_stamp"


def test_depth_validator_refuses_the_same_message_twice_and_tracks_when_the_reading_changed():
    v = DepthValidator(-1.0, 100.0, 2.0, 1.0)
    assert v.offer(0.0, 5.0, 1000) is None and v.changed_t == 0.0
    assert v.offer(0.3, 5.0, 1000) == "duplicate"          # a copy must not make the reading look fresh
    assert v.latest.t_s == 0.0 and v.rejected["duplicate"] == 1
    assert v.offer(0.05, 5.0, 1050) is None and v.changed_t == 0.0     # same reading: not a change
    assert v.offer(0.10, 5.01, 1100) is None and v.changed_t == 0.10
    assert v.offer(0.15, 5.02) is None                      # no stamp (CAN): no duplicate check
    assert v.offer(0.20, 5.02) is None and v.changed_t == 0.15
