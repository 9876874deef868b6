"""How results are written as text: numbers and Markdown table cells.

One place for what every ``summary()`` and report prints: a number that is not finite
(an undetermined value, a zero sum of squares' ``-inf`` AIC) is written ``—``, never
``inf`` or ``nan``; text in a Markdown table cell (a flight or parameter name) has
``|`` escaped and line breaks removed, so a name cannot break the table.
"""

from __future__ import annotations

import math
import re


def number(value, digits: int = 4) -> str:
    """`value` with `digits` significant digits (``g`` format); ``—`` when it is None or
    not finite."""
    if value is None or not math.isfinite(float(value)):
        return "—"
    return f"{float(value):.{digits}g}"


def cell(text) -> str:
    """`text` safe inside a Markdown table cell."""
    return " ".join(str(text).split()).replace("|", "\\|")


def in_length(unit: str, length_unit: str | None) -> str:
    """A model's unit string with its length symbol ``L`` written as `length_unit`
    (``"1/(L deg^2)"`` -> ``"1/(ft deg^2)"``); unchanged when `length_unit` is None."""
    return unit if not length_unit else re.sub(r"\bL\b", length_unit, unit)
