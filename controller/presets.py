"""Named controller presets: sets of [controller] keys over the paper's defaults.

Pure data and the functions that turn a preset into keys or into
``ControllerParams``; no I/O, so the daemon can import it as readily as the
bench, the tests and the study (``depth-sim compare``, sim/compare.py), which
take their option sets from here.

A preset is "tank-matched" when its tank design must follow the vehicle's
tank model (the option a user sets for their vehicle), and with it the
valve's dwell times: a leaky tank needs continuous flow to hold water, so
without dwell the valve would switch at the control rate; an integrating
one holds its water with no dwell needed.
"""
from __future__ import annotations

from typing import NamedTuple

from .design import ControllerParams

SD = dict(pwm_quantiser="sigma-delta", pwm_sd_leak_s=3.0, ballast_quantiser="sigma-delta")
DWELL_LEAKY = dict(ballast_min_on_s=2.0, ballast_min_off_s=2.0)

SENSOR = object()          # a key whose value is the depth sensor's own (see preset_keys)


class Preset(NamedTuple):
    description: str
    keys: dict                   # [controller] keys over the paper's defaults
    tank_matched: bool | dict    # False; True (DWELL_LEAKY on a leaky tank); or the keys a leaky tank gets instead


PRESETS: dict[str, Preset] = {
    "paper": Preset("the paper's controller (Table 1, eqs. 31-32)", {}, False),
    "thrusters-only": Preset("the paper's comparison: all force on the thrusters",
                             {"allocation": "thrusters-only"}, False),
    "ardusub": Preset("ArduSub ALT_HOLD-style cascade, thrusters only", {"law": "ardusub"}, False),
    "applied": Preset("(a) applied allocation", {"allocation": "applied"}, False),
    "applied+sd": Preset("(a) + (b) sigma-delta PWM (leak 3 s) and ballast, dwell 2 s",
                         {"allocation": "applied", **SD, **DWELL_LEAKY}, False),
    "applied+sd+tank": Preset("(a) + (b) + (c) tank design = plant's", {"allocation": "applied", **SD}, True),
    "fast-split": Preset("(a)-(c) + tau_f 2 s", {"allocation": "applied", **SD, "tau_f_s": 2.0}, True),
    "model-ff": Preset("(a)-(c) + tau_f 2 s + model reference/feedforward",
                       {"allocation": "applied", **SD, "tau_f_s": 2.0, "feedforward": "model", "ff_filter_s": 0.5},
                       True),
    "adaptive": Preset("(a)-(c) + tau_f 2 s + adaptive reference/feedforward (M, beta identified online)",
                       {"allocation": "applied", **SD, "tau_f_s": 2.0, "feedforward": "adaptive",
                        "ff_filter_s": 0.5}, True),
    # Dwell on a leaky tank: 1 s here, since with the damping scheduled a 2 s dwell
    # lets the valve chase a 2-3 cm limit cycle on a lightly damped vehicle; 2 s elsewhere.
    "matched": Preset("(a)-(c) + tau_f 2 s + adaptive feedforward + damping scheduled to the design's M/beta, "
                      "1 s dwell",
                      {"allocation": "applied", **SD, "tau_f_s": 2.0, "feedforward": "adaptive", "ff_filter_s": 0.5,
                       "damping_schedule": "match"}, dict(ballast_min_on_s=1.0, ballast_min_off_s=1.0)),
}
# The loop on depth filtered through the (identified) heave model and the force applied: the
# sensor's noise inside the loop's bandwidth no longer drives the valve (controller/estimator.py).
PRESETS["filtered"] = Preset(
    "matched + the loop on depth filtered through the identified heave model (Kalman, force walk 1e-4 N/sqrt(s))",
    {**PRESETS["matched"].keys, "depth_filter": "model"},       # force walk: the default, 1e-4
    PRESETS["matched"].tank_matched)
# And the PI slowed to the identified vehicle's M/beta: the scheduled D acts only above the
# thrusters' smallest pulse, so for a trim's small motions the PI must suit the bare vehicle.
PRESETS["scheduled"] = Preset(
    "filtered + the PI slowed to the identified vehicle's M/beta (tau_pi x r, k_pi / r^2)",
    {**PRESETS["filtered"].keys, "pi_schedule": "match"},
    PRESETS["filtered"].tank_matched)
# And the reference led along the planned profile by its own lag: no lag on a ramp, and a
# reference that coasts like the vehicle into the end of it, so no braking.  The depth sensor's
# own delay is told to the model filter and the identifier (SENSOR: the vehicle's sensor's, as
# the integrator configures it).
PRESETS["preview"] = Preset(
    "scheduled + the reference driven by the planned setpoint its lag (M/beta + 0.55 s) ahead, "
    "and the sensor's delay compensated",
    {**PRESETS["scheduled"].keys, "preview": "setpoint", "depth_delay_s": SENSOR},
    PRESETS["scheduled"].tank_matched)

RECOMMENDED = "preview"          # the preset a vehicle of one's own should start from


def preset_keys(name: str, tank_model: str, sensor_delay_s: float = 0.0) -> dict:
    """The [controller] keys of a preset for a vehicle with this tank model and depth sensor.

    A key given as SENSOR takes the sensor's value: the integrator knows the
    depth sensor's own delay as they know the tank (``depth_delay_s``).
    """
    _, keys, matched = PRESETS[name]
    keys = {k: (sensor_delay_s if v is SENSOR else v) for k, v in keys.items()}
    if matched:
        keys["tank_design"] = tank_model
        if tank_model == "leaky":
            keys.update(DWELL_LEAKY if matched is True else matched)
    return keys


def preset_params(name: str, tank_model: str, tank_initial_kg: float = 0.0,
                  base: ControllerParams | None = None, sensor_delay_s: float = 0.0) -> ControllerParams:
    """``base`` (default: the paper's design) with a preset's keys; a preset beyond the paper's
    is also told the tank's initial water (the paper's controller keeps ``base``'s, so it stays
    the paper's)."""
    base = base or ControllerParams()
    p = base.with_(**preset_keys(name, tank_model, sensor_delay_s))
    if not p.is_paper:
        p = p.with_(tank_initial_kg=tank_initial_kg)
    return p
