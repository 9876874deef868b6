"""The registry of diagnosis extensions: ``register``, ``get``, ``names``.

An extension proposes nested extensions of a fit (`Candidate`); `freeflight.diagnose`
tries them and keeps those the data demand. See docs/diagnosis.md for the built-ins
and how to add one::

    import freeflight as ff

    class PerFlightDamping(ff.Extension):
        name = "per-flight-damping"

        def candidates(self, result):
            return [ff.extensions.Candidate(per_flight=("C1",), label="C1 per flight")]

    ff.extensions.register(PerFlightDamping())

A model opts in to the ``density-variation`` extension with its field
``density_variant`` (`scaled_coefficients` builds one)::

    mine = mine.replace(density_variant=ff.extensions.scaled_coefficients(mine.vector_field, ("A1", "A2")))
"""

from ._diagnose.extensions import (  # noqa: F401
    Candidate as Candidate,
    Extension as Extension,
    added_names as added_names,
    get as get,
    held_at_zero as held_at_zero,
    names as names,
    register as register,
    unregister as unregister,
)
from ._diagnose.variants import (  # noqa: F401
    GRADIENT as GRADIENT,
    bias_name as bias_name,
    extended as extended,
    scaled_coefficients as scaled_coefficients,
)
