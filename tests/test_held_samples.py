"""A depth message slower than the loop: the controller is told which samples are new.

ArduSub streams SCALED_PRESSURE2 at 2 Hz unless asked; the daemon's loop runs
at 10 Hz and holds the last sample between messages.  ``step(..., fresh=False)``
says the sample is one already stepped on: an estimator predicts instead of
folding it in again, and the sample that comes is folded in with the gain for
the period it came after.
"""
from __future__ import annotations

import math
import random

import pytest

from controller import make_controller
from controller.estimator import DepthKalman, kalman_gains
from controller.presets import preset_params as controller_params
from sim.study_grid import Cell
from sim.plant import HeavePlant, PlantState


def _fly(name: str, tell: bool, hold: int = 5, noise_m: float = 0.005, seed: int = 1) -> float:
    """RMS depth error of a paper-profile flight with one sample every `hold` ticks."""
    cell = Cell("profile", 100.0, 15.8, "integrating", 0.0, 0.0, noise_m)
    ctrl = make_controller(controller_params(name, cell.tank_model, cell.initial_tank_kg))
    plant = HeavePlant(cell.vehicle(), PlantState(depth_m=cell.initial_depth_m, tank_kg=cell.initial_tank_kg))
    rng = random.Random(seed)
    se, n, z = 0.0, 0, 0.0
    for i in range(int(cell.duration_s * 10)):
        fresh = i % hold == 0
        if fresh:
            z = plant.state.depth_m + rng.gauss(0.0, noise_m)
        zd = cell.setpoint(i * 0.1)
        out = ctrl.step(zd, z, None, fresh or not tell)
        plant.advance(0.1, out.ballast_cmd, out.pwm_cmd)
        if i >= 100:
            se += (zd - plant.state.depth_m) ** 2
            n += 1
    return math.sqrt(se / n)


@pytest.mark.parametrize("name", ["ardusub", "matched", "filtered", "preview"])
def test_telling_the_controller_which_samples_are_new_is_no_worse_at_2_hz(name):
    told, untold = _fly(name, True), _fly(name, False)
    assert told <= untold * 1.02, (told, untold)
    assert told < 0.2, told


def test_the_ardusub_cascade_fed_held_samples_as_new_is_far_worse():
    # Its velocity estimate collapses to zero on every held sample and jumps on the next.
    assert _fly("ardusub", True) * 3 < _fly("ardusub", False)


def test_a_held_sample_only_predicts_and_the_next_takes_the_gain_for_its_period():
    k = DepthKalman(10.0, 0.002, 0.5)
    k.update(1.0)
    for _ in range(3):
        k.update(1.0)                                 # settle on a still vehicle
    k.w = 0.2                                         # now say it moves down at 0.2 m/s
    z0 = k.z
    for _ in range(4):
        k.update(1.0, fresh=False)                   # the same sample, held: prediction only
    assert k.w == 0.2 and k.z == pytest.approx(z0 + 4 * 0.1 * 0.2)
    assert k.ticks_since_sample == 4
    pred_z = k.z + 0.1 * k.w + k.T2 * k.a
    k.update(1.1)
    kz = kalman_gains(2.0, 0.002, 0.5)[1][0]          # five ticks at 10 Hz: the 2 Hz gain
    assert k.z == pytest.approx(pred_z + kz * (1.1 - pred_z), rel=1e-12)
    assert k.ticks_since_sample == 0
    assert kz > kalman_gains(10.0, 0.002, 0.5)[1][0]  # rarer samples are trusted more each
