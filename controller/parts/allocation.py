"""How the force command u_c is shared between the ballast and the thrusters (``allocation``).

Every allocation has ``step(u_c) -> (u1_kg_s, u2_n, ballast_cmd, ballast_force_n)``,
``reset(u_c0)`` (at rest with the constant command u_c0), ``take_over(old, u_c)``
(a retune: carry the old allocation's state over without a bump) and the
tank as the controller's model knows it (``ballast``, a BallastQuantiser).

ComplementarySplit, allocation = "complementary"
    The paper's: u1 = P1 u_c, u2 = P2 u_c.  The ballast command comes from
    the ballast quantiser (controller/parts/quantisers.py: nearest with
    dwell times, or sigma-delta through the tank model, aiming at the water
    C1 P1 u_c / g the unquantised ballast would hold).

AppliedSplit, allocation = "applied"
    The ballast gets u1 = P1 u_c, as in the paper.  The thrusters get
        u2 = u_c - g m_hat
    where m_hat is the model C1/g run on the flow *actually commanded*
    (after quantisation, dwell times and the tank limits known to the
    model: an empty tank cannot eject, a full one cannot take more).  In
    the linear, unquantised case m_hat = C1 P1 u_c / g and u2 = P2 u_c:
    the paper's controller.  When the ballast cannot deliver (empty tank,
    rate saturation, a flow under half a level rounded to "stop") the
    thrusters take what it did not deliver, so C1 u1_applied + u2 = u_c
    holds for what was applied, not only for what was asked.

ThrustersOnly, allocation = "thrusters-only"
    The paper's comparison: u2 = u_c, the ballast never moves (its tank
    model stays at rest, so a retune to another allocation starts from it).

tank_design = "integrating" changes the ballast's model: C1 = g/s and
P1 = (2 tau s + 1) s / (g (1 + tau s)^2) (controller.design.split_weights).
Whatever the tank, C1 P1 = (2 tau s + 1)/(tau s + 1)^2: the ballast's share
of u_c, as force, which divided by g is the sigma-delta's target.
"""
from __future__ import annotations

from ..cascade import cascade2, dc_states, next_outputs, reseat, unpack
from ..design import TF, ControllerParams, DiscreteDesign, discretise
from .quantisers import BallastQuantiser


def _ballast(p: ControllerParams) -> BallastQuantiser:
    k_model = 0.0 if p.tank_design == "integrating" else p.k_tank_1_s
    return BallastQuantiser(p.alpha1_kg_s, p.rate_hz, p.ballast_quantiser, p.ballast_min_on_s, p.ballast_min_off_s,
                            k_model, p.tank_min_kg, p.tank_max_kg, p.tank_initial_kg, p.g_m_s2)


class ComplementarySplit:
    """u1 = P1 u_c to the ballast quantiser, u2 = P2 u_c to the thrusters."""

    kind = "complementary"

    def __init__(self, p: ControllerParams, dd: DiscreteDesign):
        self.p1 = unpack(dd.P1)
        self.p2 = unpack(dd.P2)
        # C1 P1 = (2 tau s + 1)/(tau s + 1)^2 whatever the tank: the ballast's share of u_c, as force
        lp = TF.from_zpk((-0.5 / p.tau_f_s,), (-1.0 / p.tau_f_s, -1.0 / p.tau_f_s), 2.0 / p.tau_f_s)
        self.lp = unpack(discretise(lp, p.rate_hz))
        if p.allocation != "thrusters-only" and not len(self.p1) == len(self.p2) == len(self.lp) == 6:
            raise ValueError("P1, P2 and C1 P1 of the split must be of order 2 (the split's double pole)")
        self.inv_g = 1.0 / p.g_m_s2
        self.ballast = _ballast(p)
        self.reset(0.0)

    def reset(self, u_c0: float) -> None:
        """At rest with the command u_c0: every cascade at its steady state for it."""
        if u_c0 != 0.0:
            self.s1, self.s2, self.slp = dc_states(self.p1, u_c0), dc_states(self.p2, u_c0), dc_states(self.lp, u_c0)
        else:
            self.s1, self.s2, self.slp = [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]
        self.ballast.reset()

    def take_over(self, old, u_c: float) -> None:
        """Continue the old allocation's cascades from their next outputs for u_c, and its tank.

        The same allocation with cascades of the same orders is re-seated; a
        different one has no old output to continue: its split starts at rest
        (the force command itself still continues without a bump), its
        ballast target at the steady state for u_c.
        """
        if old.kind == self.kind and len(old.p1) == len(self.p1) and len(old.p2) == len(self.p2):
            self.s1 = reseat(self.p1, next_outputs(old.p1, old.s1, u_c), u_c)
            self.s2 = reseat(self.p2, next_outputs(old.p2, old.s2, u_c), u_c)
        else:
            self.s1, self.s2 = [0.0, 0.0], [0.0, 0.0]
        if len(old.lp) == len(self.lp):
            self.slp = reseat(self.lp, next_outputs(old.lp, old.slp, u_c), u_c)
        else:
            self.slp = dc_states(self.lp, u_c)
        self.ballast.take_over(old.ballast)

    def states(self) -> tuple[list[float], list[float]]:
        """The P1 and P2 section states (for the controller's state())."""
        return list(self.s1[: len(self.p1) // 3]), list(self.s2[: len(self.p2) // 3])

    def step(self, u_c: float) -> tuple[float, float, int, float]:
        u1 = cascade2(self.p1, self.s1, u_c)
        y = cascade2(self.lp, self.slp, u_c)
        bq = self.ballast
        cmd = bq.step(u1, y * self.inv_g)
        return u1, cascade2(self.p2, self.s2, u_c), cmd, bq.force_n


class AppliedSplit(ComplementarySplit):
    """u1 = P1 u_c as the paper's; u2 = u_c minus the force of the ballast as applied."""

    kind = "applied"

    def step(self, u_c: float) -> tuple[float, float, int, float]:
        u1 = cascade2(self.p1, self.s1, u_c)
        y = cascade2(self.lp, self.slp, u_c)
        bq = self.ballast
        cmd = bq.step(u1, y * self.inv_g)
        f = bq.force_n
        return u1, u_c - f, cmd, f


class ThrustersOnly(ComplementarySplit):
    """u2 = u_c; the ballast is never commanded."""

    kind = "thrusters-only"

    def __init__(self, p: ControllerParams, dd: DiscreteDesign):
        super().__init__(p, dd)
        self.lp = unpack(discretise(TF.from_zpk((), (), 0.0), p.rate_hz))     # the ballast gets no share
        self.slp = [0.0, 0.0]

    def reset(self, u_c0: float) -> None:
        super().reset(0.0)

    def step(self, u_c: float) -> tuple[float, float, int, float]:
        return 0.0, u_c, 0, 0.0


ALLOCATIONS = {"complementary": ComplementarySplit, "applied": AppliedSplit, "thrusters-only": ThrustersOnly}


def make_allocation(p: ControllerParams, dd: DiscreteDesign) -> ComplementarySplit:
    return ALLOCATIONS[p.allocation](p, dd)
