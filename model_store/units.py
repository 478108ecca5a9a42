"""Numbers in the schema's units, scaled for people to read (torch-free, numpy only).

Every report, plot and CLI line prints a variable in the unit its stage schema declares.
When that unit is an SI unit (optionally already prefixed: ``m``, ``mm``, ``um``, ``kN``,
``Pa``, ``s``...) the value is shown with the SI prefix that puts the typical magnitude in
[1, 1000): a pitch error of 2.1e-6 m prints as ``2.1 µm``, not ``0.00 m``.  Other units
(``degC``, ``%``, plant units) keep their unit and are printed with significant digits.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["Scale", "format_value", "scale_for", "ratio_unit"]

# SI prefixes by exponent; 'u' is accepted on input and printed as 'µ'
_PREFIX = {-12: "p", -9: "n", -6: "µ", -3: "m", 0: "", 3: "k", 6: "M", 9: "G"}
_PARSE = {"p": -12, "n": -9, "u": -6, "µ": -6, "μ": -6, "m": -3, "c": -2, "k": 3, "M": 6, "G": 9}
# base units that take SI prefixes ('g' for grams; 'degC' and plant units are left alone)
_BASES = ("m", "s", "N", "Pa", "g", "A", "V", "W", "Hz", "J", "K", "m/s", "N/m", "L")


_DIMENSIONLESS = ("", "1", "-")


class Scale:
    """A display scale: ``shown = value * factor``, printed with ``unit``."""

    __slots__ = ("factor", "unit")

    def __init__(self, factor: float, unit: str) -> None:
        self.factor, self.unit = factor, unit

    def __call__(self, value):
        return np.asarray(value, float) * self.factor if np.ndim(value) else float(value) * self.factor

    def __repr__(self) -> str:
        return f"Scale({self.factor:g}, {self.unit!r})"


def _split(unit: str) -> tuple[int, str] | None:
    """(exponent of the unit's prefix, base) for a prefixable SI unit, else None."""
    u = unit.strip()
    if u in _BASES:
        return 0, u
    if len(u) > 1 and u[0] in _PARSE and u[1:] in _BASES:
        return _PARSE[u[0]], u[1:]
    return None


def scale_for(unit: str, typical: float | np.ndarray) -> Scale:
    """The display scale of values in `unit` whose magnitude is about `typical` (e.g. an
    RMSE, a standard deviation or the largest |value| of a plotted series)."""
    mag = float(np.nanmax(np.abs(np.asarray(typical, float)))) if np.size(typical) else 0.0
    parsed = _split(unit)
    if parsed is None or not math.isfinite(mag) or mag == 0.0:
        return Scale(1.0, unit)
    exp0, base = parsed
    si = mag * 10.0 ** exp0  # magnitude in the base unit
    exp = int(math.floor(math.log10(si) / 3) * 3)
    exp = min(max(exp, min(_PREFIX)), max(_PREFIX))
    return Scale(10.0 ** (exp0 - exp), f"{_PREFIX[exp]}{base}")


def format_value(value: float, unit: str, typical: float | None = None, digits: int = 3) -> str:
    """One number with its (scaled) unit: ``format_value(2.1e-6, 'm') == '2.1 µm'``."""
    s = scale_for(unit, abs(value) if typical is None else typical)
    text = f"{s(value):.{digits}g}"
    return text if s.unit in _DIMENSIONLESS else f"{text} {s.unit}"


def ratio_unit(num: str, den: str) -> str:
    """The unit of a gain ∂num/∂den, e.g. ``ratio_unit('um', 'N') == 'um/N'``."""
    if not den:
        return num
    return f"{num or '1'}/{den}" if "/" not in den else f"{num or '1'}/({den})"
