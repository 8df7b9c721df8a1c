"""Pieces of the daemon (bridge/daemon.py) without a process: the lateness window, the MAVLink node's
decode filter."""


def test_lateness_window_keeps_the_last_n_in_order_without_growing():
    from bridge.daemon import Window
    w = Window(5)
    assert w.recent(3) == [] and w.order_stats((0.5,)) == [0.0]
    for x in range(3):
        w.append(float(x))
    assert w.recent(3) == [0.0, 1.0, 2.0] and w.recent(2) == [1.0, 2.0]
    size = len(w._a)
    for x in range(3, 12):
        w.append(float(x))
    assert w.order_stats((0.0, 0.5, 0.99)) == [7.0, 9.0, 11.0]
    assert w.recent(4) == [8.0, 9.0, 10.0, 11.0] and w.recent(99) == [7.0, 8.0, 9.0, 10.0, 11.0]
    assert len(w._a) == size


def test_lateness_order_stats_match_sorting_and_make_no_float_per_value():
    import random
    import tracemalloc

    from bridge.daemon import Window
    w = Window(50_000)
    assert w.order_stats((0.5, 0.99)) == [0.0, 0.0]
    xs = [random.random() for _ in range(70_000)]
    for x in xs:
        w.append(x)
    held = sorted(xs[-50_000:])
    n = len(held)
    assert w.order_stats((0.5, 0.99)) == [held[n // 2], held[int(n * 0.99)]]
    tracemalloc.start()
    try:
        w.order_stats((0.5, 0.99))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 50_000 * 24, peak          # one float object per value would be 1.2 MB


def test_depth_on_can_with_commands_on_mavlink_builds_and_decodes_only_what_it_handles(tmp_path, hub):
    """The MAVLink node's decode filter: the handled messages, plus the depth message only if depth is on MAVLink."""
    from bridge.common.mavlink_codec import mavlink
    from bridge.daemon import Daemon
    from bridge.daemon_config import DaemonConfig
    from sim import harness
    port, cport = harness.free_udp_port(), hub.port
    for source, has_depth in (("CAN", False), ("SCALED_PRESSURE2", True)):
        cfg = harness.write_config(tmp_path / f"{source}.toml", mavlink={"endpoint": f"udpout:127.0.0.1:{port}"},
                                depth={"source": source}, can={"port": cport})
        d = Daemon(DaemonConfig(cfg))
        try:
            w = d.node._wanted
            assert mavlink.MAVLINK_MSG_ID_HEARTBEAT in w and mavlink.MAVLINK_MSG_ID_PARAM_SET in w
            assert (mavlink.MAVLINK_MSG_ID_SCALED_PRESSURE2 in w) == has_depth
            assert mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW not in w
        finally:
            d.close()


def test_a_runtime_range_that_would_cut_the_planned_setpoint_is_refused(tmp_path):
    """SP_MIN/SP_MAX/SP_DEPTH set over MAVLink: refused, the old value kept, where the setpoint
    planned would fall outside the new range (the config refuses the same at start)."""
    from bridge.daemon import Daemon
    from bridge.daemon_config import DaemonConfig
    from sim import harness
    (tmp_path / "p.csv").write_text("time_s,depth_m\n0,2\n60,8\n")
    cfg = harness.write_config(tmp_path / "b.toml", mavlink={"endpoint": f"udpout:127.0.0.1:{harness.free_udp_port()}"},
                               setpoint={"source": "profile", "profile_file": "p.csv", "max_m": 20.0},
                               failsafe={"max_depth_m": 30.0})
    d = Daemon(DaemonConfig(cfg))
    try:
        ok, why = d.param_set("SP_MAX", 7.0)
        assert not ok and "2..8 m" in why and d.cfg["setpoint"]["max_m"] == 20.0, why
        assert d.param_set("SP_MAX", 9.0)[0] and d.setpoint.max_m == 9.0
        ok, why = d.param_set("SP_MIN", 3.0)
        assert not ok and d.cfg["setpoint"]["min_m"] == 0.0, why
    finally:
        d.close()
    cfg = harness.write_config(tmp_path / "f.toml", mavlink={"endpoint": f"udpout:127.0.0.1:{harness.free_udp_port()}"},
                               setpoint={"source": "fixed", "depth_m": 5.0, "max_m": 20.0},
                               failsafe={"max_depth_m": 30.0})
    d = Daemon(DaemonConfig(cfg))
    try:
        ok, why = d.param_set("SP_DEPTH", 25.0)
        assert not ok and d.setpoint(0.0) == 5.0, why
        assert d.param_set("SP_DEPTH", 12.0)[0] and d.setpoint(0.0) == 12.0
        assert not d.param_set("SP_MAX", 10.0)[0] and d.setpoint.max_m == 20.0
    finally:
        d.close()
