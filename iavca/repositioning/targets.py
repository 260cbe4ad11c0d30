"""The quality targets of a posed frame (``targets.toml``): which figure, which bound.

A :class:`Target` names a figure of a case's quality record (``case.json``'s ``quality``,
``summary.csv``) and the bound it must keep; :func:`quality_targets` reads them all.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..data import package_toml


@dataclass(frozen=True)
class Target:
    """A bound on one quality figure (in the record's own unit; ``unit_scale`` converts to ``unit``)."""

    field: str
    title: str
    low: float | None = None  # the figure must be >= this
    high: float | None = None  # the figure must be <= this
    symmetric: bool = False  # the bound applies to the magnitude (``high`` = abs_max)
    unit: str = ""
    unit_scale: float = 1.0

    def met(self, value: float) -> bool:
        """Whether ``value`` keeps the bound (a NaN never does)."""
        if math.isnan(value):
            return False
        v = abs(value) if self.symmetric else value
        return (self.low is None or v >= self.low) and (self.high is None or v <= self.high)

    @property
    def label(self) -> str:
        """The bound in words and the display unit, e.g. ``<= 1 %``."""
        unit = f" {self.unit}" if self.unit else ""
        if self.symmetric:
            return f"within +-{self.high * self.unit_scale:g}{unit}"
        if self.low is not None:
            return f">= {self.low * self.unit_scale:g}{unit}"
        return f"<= {self.high * self.unit_scale:g}{unit}"


def quality_targets() -> tuple[Target, ...]:
    """The targets of ``targets.toml``, in file order."""
    out = []
    for field, t in package_toml("iavca.repositioning", "targets.toml").items():
        symmetric = "abs_max" in t
        out.append(
            Target(
                field=field,
                title=t["title"],
                low=t.get("min"),
                high=t.get("abs_max", t.get("max")),
                symmetric=symmetric,
                unit=t.get("unit", ""),
                unit_scale=float(t.get("unit_scale", 1.0)),
            )
        )
    return tuple(out)
