"""Cascades of first-order discrete sections as flat coefficient tuples: run, rest, re-seat.

A cascade of one or two sections (b0 + b1 z^-1) / (1 + a1 z^-1) is kept as
the flat tuple (b0, b1, a1[, b0, b1, a1]) and a list of two states (the
second unused for one section): on the hot path that is plain floats
and no allocation.  The set-up functions here put a cascade at rest for
a constant input (``dc_states``) and re-seat it on new coefficients so
its next output is unchanged (``next_outputs`` then ``reseat``: a
bumpless retune).
"""
from __future__ import annotations

from .design import DiscreteFilter


def unpack(f: DiscreteFilter) -> tuple[float, ...]:
    """The flat coefficient tuple of a discrete filter's sections."""
    flat: list[float] = []
    for s in f.sections:
        flat += [s.b0, s.b1, s.a1]
    return tuple(flat)


def cascade(c, s: list, x: float) -> float:
    """Run one or two first-order sections (coefficients c = b0, b1, a1[, b0, b1, a1],
    states s, updated in place) on input x; returns the output.  Plain floats."""
    y = c[0] * x + s[0]
    s[0] = c[1] * x - c[2] * y
    if len(c) == 6:
        x = y
        y = c[3] * x + s[1]
        s[1] = c[4] * x - c[5] * y
    return y


def cascade2(c, s: list, x: float) -> float:
    """``cascade`` for exactly two sections (no length test: the allocation's double-pole filters)."""
    y = c[0] * x + s[0]
    s[0] = c[1] * x - c[2] * y
    z = c[3] * y + s[1]
    s[1] = c[4] * y - c[5] * z
    return z


def dc_states(coef: tuple[float, ...], x: float) -> list[float]:
    """States of a cascade at rest with the constant input x."""
    states = [0.0, 0.0]
    for i in range(len(coef) // 3):
        b0, b1, a1 = coef[3 * i: 3 * i + 3]
        y = (b0 + b1) / (1.0 + a1) * x
        states[i] = y - b0 * x
        x = y
    return states


def next_outputs(coef, states, x) -> list[float]:
    """Each section's next output for input x (the states are not changed)."""
    ys = []
    for i in range(len(coef) // 3):
        x = coef[3 * i] * x + states[i]
        ys.append(x)
    return ys


def reseat(coef, ys, x) -> list[float]:
    """States for which the cascade coef gives the section outputs ys for input x."""
    states = [0.0, 0.0]
    for i in range(len(coef) // 3):
        states[i] = ys[i] - coef[3 * i] * x
        x = ys[i]
    return states
