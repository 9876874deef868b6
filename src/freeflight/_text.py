"""How results are written as text: numbers and Markdown table cells.

One place for what every ``summary()`` and report prints: a number that is not finite
(an undetermined value, a zero sum of squares' ``-inf`` AIC) is written ``—``, never
``inf`` or ``nan``; text in a Markdown table cell (a flight or parameter name) has
``|`` escaped and line breaks removed, so a name cannot break the table.
"""

from __future__ import annotations

import math


def number(value, digits: int = 4) -> str:
    """`value` with `digits` significant digits (``g`` format); ``—`` when it is None or
    not finite."""
    if value is None or not math.isfinite(float(value)):
        return "—"
    return f"{float(value):.{digits}g}"


def cell(text) -> str:
    """`text` safe inside a Markdown table cell."""
    return " ".join(str(text).split()).replace("|", "\\|")
