"""The daemon's MAVLink parameters (bridge/params.py): names that fit the wire, ranges from the schema."""
import math

import pytest

from bridge.params import BY_NAME, PARAMS, from_wire, to_wire


def test_param_names_fit_mavlink_and_ranges_follow_the_schema():
    assert all(len(p.name) <= 16 for p in PARAMS)
    p = BY_NAME["CTL_K_PI"]
    assert from_wire(p, 0.2) == 0.2
    with pytest.raises(ValueError, match="allowed"):
        from_wire(p, -1.0)
    with pytest.raises(ValueError, match="finite"):
        from_wire(p, math.nan)
    with pytest.raises(ValueError, match="read-only"):
        from_wire(BY_NAME["CTL_RATE_HZ"], 20.0)
    a = BY_NAME["CTL_ALLOC"]
    assert from_wire(a, 1.0) == "thrusters-only" and to_wire(a, "thrusters-only") == 1.0
    with pytest.raises(ValueError):
        from_wire(a, 0.5)
    assert from_wire(BY_NAME["CTL_F_LIM"], 0.0) is None          # 0 = auto
