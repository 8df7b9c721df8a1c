"""One declaration per controller parameter: type, default, allowed values, doc, config section.

``ControllerParams`` (controller/design.py) declares each of its fields with
``option(...)``; everything else that lists the parameters is made from
those declarations:

* ``ControllerParams``' own checks (``controller.design.check_options``):
  the allowed choices, the range, and what an option needs of another;
* ``ControllerParams.is_paper``: an option with ``paper=`` values selects
  something beyond the paper's controller whenever it is outside them;
* the config keys of ``[controller]`` and ``[actuators]`` (bridge/common/config.py
  makes one ``Key`` per option, with this type, range, choices and doc),
  and the mapping of a checked config back to ``ControllerParams``.

So adding an option is one ``option(...)`` field in ``ControllerParams``
and the part that implements it (controller/parts/).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

SECTIONS = ("controller", "actuators")


@dataclass(frozen=True)
class Option:
    """What one ControllerParams field is, as the config file and the checks see it."""

    name: str
    type: type                           # float, int or str
    default: Any
    doc: str
    section: str = "controller"          # the config section the key lives in
    choices: tuple | None = None         # the allowed values (an enumeration)
    min: float | None = None             # the allowed range, inclusive
    max: float | None = None
    nullable: bool = False               # None allowed (the config says "auto" or leaves it out)
    paper: tuple | None = None           # values under which the option leaves the paper's controller as is
    needs: tuple[str, tuple] | None = None   # (other option, its values) required when not at the default

    def problem(self, value) -> str | None:
        """Why value is not allowed for this option, or None."""
        if value is None:
            return None if self.nullable else "a value is required"
        if self.choices is not None and value not in self.choices:
            return f"is not one of {self.choices}"
        if self.min is not None and not value >= self.min or self.max is not None and not value <= self.max:
            lo = "-inf" if self.min is None else f"{self.min:g}"
            hi = "inf" if self.max is None else f"{self.max:g}"
            return f"is outside [{lo}, {hi}]"
        return None


def option(default, doc: str, **kw) -> Any:
    """A ControllerParams field declared with what the checks and the config need to know of it.

    The name and the type are the field's own (filled in by ``declared``).
    """
    return field(default=default, metadata={"option": (doc, kw)})


def declared(cls) -> tuple[Option, ...]:
    """The Option of every field of a dataclass declared with ``option``, in field order."""
    import dataclasses
    types = {float: float, int: int, str: str, "float": float, "int": int, "str": str,
             "float | None": float}
    out = []
    for f in dataclasses.fields(cls):
        doc, kw = f.metadata["option"]
        t = types[f.type]
        out.append(Option(f.name, t, f.default, doc, nullable=f.type == "float | None", **kw))
    for o in out:
        if o.section not in SECTIONS:
            raise ValueError(f"option {o.name}: unknown section {o.section!r}")
        if o.problem(o.default) is not None:
            raise ValueError(f"option {o.name}: its default {o.default!r} {o.problem(o.default)}")
    return tuple(out)
