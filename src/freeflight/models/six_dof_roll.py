"""``six-dof-roll``: `six-dof` with the roll angle ``phi`` of painted pins, read modulo
360 deg at the stations, as a state and a channel (`six_dof.build` with ``roll``).

The roll angle is the aerospace yaw-pitch-roll sequence's, integrated from
``d phi / dt = p + psi' sin(theta)``; each shot's ``phi0`` (deg) is one more unknown.
The fit compares a measured roll with the integrated one shifted by whole turns to
the nearest (`Model.periodic`); the start reads the spin and the spin damping from
the roll (`_six_dof_start._roll`).
"""

from .six_dof import build

MODEL = build(roll=True)
