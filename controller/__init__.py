"""Pure control math: design, discretisation, the controllers, quantisers.  No I/O.

``make_controller(params)`` builds the controller a parameter set asks for;
every controller has the same ``step(z_d, z) -> ControlOutput``, ``reset()``,
``state()`` and ``retune(params)``:

* the paper's complementary controller (``ComplementaryController``) when
  every option beyond the paper is at its default (``params.is_paper``),
* ``AugmentedController`` (controller/beyond.py) for the complementary law
  with any option beyond the paper (applied allocation, quantisers with
  memory, dwell times, integrating-tank design, rate feedforward),
* ``ArduSubDepthController`` (controller/ardusub.py) for ``law = "ardusub"``.
"""
from __future__ import annotations

from .complementary import ComplementaryController, ControlOutput
from .design import ControllerParams


def make_controller(params: ControllerParams | None = None):
    p = params or ControllerParams()
    if p.law == "ardusub":
        from .ardusub import ArduSubDepthController
        return ArduSubDepthController(p)
    if p.is_paper:
        return ComplementaryController(p)
    from .beyond import AugmentedController
    return AugmentedController(p)


__all__ = ["make_controller", "ComplementaryController", "ControlOutput", "ControllerParams"]
