"""Diagnosis: what the simulation gets wrong, its cause, the extended model, the gain.

- `checks`: residual checks per flight and channel (`Check`);
- `extensions`: the `Extension` base class, `Candidate`, the registry and built-ins;
- `variants`: the extended model (channel biases, density gradient held at 0);
- `batch`: candidates refitted together in vmapped batches;
- `search`: `diagnose`, the acceptance rule and the rounds;
- `findings`: the `Finding` and `Diagnosis` records;
- `stats`: F, t, chi-square and normal tails (from `scipy.special`);
- `terms`: the library of candidate terms (`Term`) screened by the score test.
"""

from .checks import residual_checks as residual_checks
from .extensions import Candidate as Candidate, Extension as Extension
from .findings import Check as Check, Diagnosis as Diagnosis, Finding as Finding
from .search import diagnose as diagnose
