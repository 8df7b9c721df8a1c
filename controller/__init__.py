"""Pure control math: design, discretisation, the controllers, quantisers.  No I/O.

``make_controller(params)`` builds the controller a parameter set asks for;
every controller has the same ``step(z_d, z) -> ControlOutput``, ``reset()``,
``state()`` and ``retune(params)``:

* the paper's complementary controller (``ComplementaryController``,
  controller/complementary.py) when every option beyond the paper is at a
  paper value (``params.is_paper``),
* ``ComposedController`` (controller/composed.py) for the complementary
  law with any option beyond the paper, each option a part
  (controller/parts/: allocation, quantisers, reference and preview,
  damping, PI schedule, depth filter) chosen by ``controller.parts.build``,
* ``ArduSubDepthController`` (controller/ardusub.py) for ``law = "ardusub"``.

Every parameter and option is declared once, in ``ControllerParams``
(controller/design.py, with controller/options.py).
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
    from .composed import ComposedController
    return ComposedController(p)


__all__ = ["make_controller", "ComplementaryController", "ControlOutput", "ControllerParams"]
