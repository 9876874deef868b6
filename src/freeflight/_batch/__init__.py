"""`fit_batch`: thousands of independent fits, one compiled call per chunk of flights.

Every flight is its own least-squares problem (its own coefficients and initial
conditions), all with the same model and the same choice of unknowns. The flights
of a chunk are solved together by one batched Levenberg-Marquardt loop written for
the batch, not by vmapping the single-fit solver (benchmarks/README.md has the
measurements behind these choices). The modules, along the path of the data:

- `plan`: the layout every flight shares, guesses, checks, flights stacked into
  `Members` (padded to common sizes);
- `starts`: starting values (the single fit's, or vectorised Eq. A2 for
  `pitch-cubic`);
- `kernel`: the compiled residuals and forward-mode Jacobians of a batch, with
  step sequences shared by flights at the same stations;
- `solver`: the batched Levenberg-Marquardt loop and its dispatch over devices;
- `result`: `BatchResult`, `BatchFlight`;
- `fit`: `fit_batch`, which runs chunks through the solver and gathers results;
- `cache`: `enable_compilation_cache`;
- `cores`: `use_cpu_cores` (every core a device).
"""

from .cache import enable_compilation_cache as enable_compilation_cache
from .cores import use_cpu_cores as use_cpu_cores
from .fit import DEFAULT_CHUNK as DEFAULT_CHUNK, DEFAULT_CHUNK_ACCELERATOR as DEFAULT_CHUNK_ACCELERATOR
from .fit import fit_batch as fit_batch
from .kernel import Kernel as Kernel, Members as Members
from .plan import _guess_table as _guess_table, _plan as _plan
from .result import BatchFlight as BatchFlight, BatchResult as BatchResult
from .solver import STATUS as STATUS, run_members as run_members, solve_members as solve_members
from .starts import _pitch_cubic_candidates as _pitch_cubic_candidates
