"""The transports' table (bridge/transports/__init__.py): each row a Transport, chosen by the config alone."""
from __future__ import annotations

import pytest

from bridge.common.config import CONFIG_DIR
from bridge.daemon_config import ACTUATOR_SINKS, DaemonConfig
from bridge.transports import BACKENDS, ActuatorSink, Transport, transport_class, used_by


@pytest.mark.parametrize("name", list(BACKENDS))
def test_each_row_names_a_transport_built_from_a_daemon(name):
    cls = transport_class(name)
    assert issubclass(cls, Transport)
    assert cls.name == name                       # what [outputs] actuators and the stats call it
    assert cls.build.__func__ is not Transport.build.__func__, f"{cls.__name__} has no build()"


def test_every_actuator_choice_is_a_transport_that_can_carry_the_commands():
    for name in ACTUATOR_SINKS:
        assert name in BACKENDS
        assert issubclass(transport_class(name), ActuatorSink)


@pytest.mark.parametrize("config, names", [
    ("bridge.toml", ["mavlink"]),
    ("bridge-ardusub.toml", ["mavlink"]),
    ("bridge-can.toml", ["can"]),
    ("bridge-zenoh.toml", ["mavlink", "zenoh"]),
])
def test_the_config_alone_says_which_transports_a_daemon_builds(config, names):
    assert used_by(DaemonConfig(CONFIG_DIR / config)) == names
