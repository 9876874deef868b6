"""The distribution tails behind the diagnosis tests, pinned to a table of old values.

`stats_table.ROWS` holds, over a grid of arguments that includes the extremes, what the
hand-written (`math`-only) tails returned and a 70-digit mpmath reference (see
`make_stats_table.py`). The module must give the old values to 1e-12 relative; it may
differ more only where the old value was itself more than 1e-12 off the reference, and
then it must be nearer the reference than the old value was.
"""

import pytest

from freeflight._diagnose import stats as tails
from stats_table import ROWS

TINY = 1e-300  # below this, values count as zero (the old code's floor)


def _relative(value, target):
    return abs(value - target) / max(abs(target), TINY)


@pytest.mark.parametrize("name", sorted({row[0] for row in ROWS}))
def test_old_values_kept_to_1e12(name):
    rows = [row for row in ROWS if row[0] == name]
    for _, args, old, reference in rows:
        value = getattr(tails, name)(*args)
        assert isinstance(value, float), (name, args)
        if _relative(value, old) <= 1e-12:
            continue
        context = (name, args, value, old, reference)
        assert _relative(old, reference) > 1e-12, context  # only where the old value was off
        assert abs(value - reference) < abs(old - reference), context  # and then nearer the truth


@pytest.mark.parametrize("name", sorted({row[0] for row in ROWS}))
def test_values_match_the_reference(name):
    # Measured worst on the grid: 9.8e-14 (normal_sf in the far tail); the old code's
    # worst was 8e-7 (f_sf at F = 1e-12 with 1e5 denominator degrees of freedom).
    for _, args, _, reference in (row for row in ROWS if row[0] == name):
        assert _relative(getattr(tails, name)(*args), reference) <= 2e-13, (name, args)
