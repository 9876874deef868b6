"""`fit_batch`: thousands of independent fits through the one differential-corrections
core (`freeflight._corrections`), every flight its own member.

Every flight is its own least-squares problem (its own coefficients and initial
conditions), all with the same model and the same choice of unknowns; they queue
through fixed slots on every device, with the numerical policy of every fit
(`freeflight._policy`). The modules, along the path of the data:

- `plan`: the layout every flight shares, guesses, checks, flights stacked into
  members (padded to common sizes);
- `starts`: starting values (the single fit's, or the model's vectorised start);
- `fit`: `fit_batch`: the queues (one per set of common stations, which then share
  one step sequence), rescues, and the results gathered;
- `result`: `BatchResult`, `BatchFlight`.
"""

from .fit import DEFAULT_CHUNK as DEFAULT_CHUNK, DEFAULT_CHUNK_ACCELERATOR as DEFAULT_CHUNK_ACCELERATOR
from .fit import fit_batch as fit_batch
from .plan import _guess_table as _guess_table, _plan as _plan
from .result import BatchFlight as BatchFlight, BatchResult as BatchResult
