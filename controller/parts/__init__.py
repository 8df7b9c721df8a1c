"""The options beyond the paper as parts, and the builder that composes them for a parameter set.

Each part owns its state and has its own ``step`` (or ``measure``),
``reset`` and ``take_over(old)``: the state hand-over of a retune, from
the old part of the same kind (no part writes another's fields).  The
parts that follow the online identification have ``follow(M, beta)``.

    allocation.py    allocation (+ ballast_quantiser, dwell, tank_design, tank_*)
    quantisers.py    pwm_quantiser, ballast_quantiser
    reference.py     feedforward = model / adaptive
    preview.py       preview = setpoint
    damping.py       damping_n_s_m, damping_schedule
    pi_schedule.py   pi_schedule
    depth.py         depth_filter, depth_delay_s (and the heave rate for damping)
    controller/identify.py   the identifier of feedforward = adaptive

``build(params)`` checks the parameters (controller.design.make_discrete)
and makes the parts they select; controller/composed.py runs them.
"""
from __future__ import annotations

from dataclasses import dataclass

from ..design import ControllerParams, DiscreteDesign, make_discrete
from ..identify import HeaveIdentifier
from .allocation import ComplementarySplit, make_allocation
from .damping import Damping, MatchedDamping
from .depth import MeasuredDepth, ModelFilteredDepth
from .pi_schedule import PISchedule
from .preview import SetpointPreview
from .quantisers import NearestPWM, SigmaDeltaPWM
from .reference import ModelReference


@dataclass
class Parts:
    """What one parameter set is made of; None: the option is off."""

    discrete: DiscreteDesign
    allocation: ComplementarySplit
    pwm: NearestPWM | SigmaDeltaPWM
    depth: MeasuredDepth | ModelFilteredDepth | None
    reference: ModelReference | None
    damping: Damping | None
    identifier: HeaveIdentifier | None
    pi_schedule: PISchedule | None

    @property
    def followers(self) -> tuple:
        """The parts told each new estimate of the identifier (``follow(M, beta)``)."""
        return tuple(x for x in (self.depth, self.reference, self.damping) if hasattr(x, "follow"))


def build(p: ControllerParams) -> Parts:
    """The parts the parameters select (raises ValueError, before anything is made, if they are unsound)."""
    if p.law != "complementary":
        raise ValueError(f"law {p.law!r}: use controller.make_controller()")
    dd = make_discrete(p)
    adaptive = p.feedforward == "adaptive"
    if p.pwm_quantiser == "sigma-delta":
        pwm = SigmaDeltaPWM(p.alpha2_n, p.pwm_step_pct, p.pwm_max_pct, p.pwm_sd_leak_s, p.rate_hz)
    else:
        pwm = NearestPWM(p.alpha2_n, p.pwm_step_pct, p.pwm_max_pct)
    reference = None
    if p.feedforward in ("model", "adaptive"):
        reference = ModelReference(p, SetpointPreview(p.rate_hz) if p.preview == "setpoint" else None)
    damping = None
    if p.damping_schedule == "match":
        damping = MatchedDamping(p)
    elif p.damping_n_s_m != 0.0:
        damping = Damping(p)
    depth = None
    if p.depth_filter == "model":
        depth = ModelFilteredDepth(p)
    elif damping is not None or adaptive:
        depth = MeasuredDepth(p)                # for the heave rate, and the identifier's held samples
    identifier = None
    if adaptive:
        identifier = HeaveIdentifier(p.rate_hz, p.model_mass_kg, p.model_damping_n_s_m,
                                     depth_noise_m=p.estimator_noise_m)
    return Parts(dd, make_allocation(p, dd), pwm, depth, reference, damping, identifier,
                 PISchedule(p) if p.pi_schedule == "match" else None)
