"""B9's many-shot row alone at full size: 1,000 shots fitted one by one with
``fit_batch`` against the SciPy peer's median time per shot (5 shots, same run).

Usage: ``python benchmarks/b9_batch.py [shots]`` (default 1,000); writes
``results/b9_batch.json``. See `b9_range` for the data and the peer.
"""

from __future__ import annotations

import statistics
import sys

import numpy as np

import _common as C
import b9_range as B


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    shots = int(argv[0]) if argv else 1000
    _, exact = B.motions(100, 1)
    rng = np.random.default_rng(0)
    peer = [B.scipy_fit(B.noisy([m], rng, ["peer"]), B._start(B.noisy([m], rng, ["peer"])))["seconds"]
            for m in exact[6:11]]
    row = B.batch_row(shots, exact, rng, statistics.median(peer))
    print(C.table([row], ["case", "freeflight_s", "shots_per_s", "converged", "scipy_s_estimated", "ratio",
                          "peak_rss_mb"], "B9 many shots"), flush=True)
    print(f"wrote {C.write('b9_batch', {'machine': C.machine(), 'row': row, 'peer_seconds_per_shot': peer})}")


if __name__ == "__main__":
    main()
