"""B10: one-off use, a fresh `freeflight fit` process against a fresh SciPy process.

Each call is a new process, timed from outside (wall clock, as a user in a shell
sees it), on the bundled four Gemini-like flights (12 unknowns, 24 stations each):

- ``freeflight fit gemini.csv --model pitch-cubic`` with the cache warm (a folder
  that one earlier call filled);
- the same for one flight (run582 alone, 4 + 2 unknowns);
- a new file of the same model whose flights have 22 stations (the last two of
  each dropped: the same station bucket), its first call on a cache that only
  ``gemini.csv`` warmed;
- the first call ever (an empty cache folder);
- three files in one warm call (``freeflight fit gemini.csv gemini22.csv run582.csv``),
  against the three calls it replaces;
- SciPy: a fresh Python process that reads the CSV and fits it with
  ``least_squares(method="lm")`` around ``solve_ivp`` (`peers.scipy_fit`), from
  freeflight's solution with every unknown `--scipy-offset` off (default 10%; 0: from
  the solution itself, SciPy's least work).

Rounds alternate the calls, so load affects them alike; medians are reported. The
processes write and reuse Python's bytecode whatever ``PYTHONDONTWRITEBYTECODE``
says, as a user's Python does (and as a pip install compiles it).
``--baseline DIR`` also runs the warm and first calls with the freeflight source of
DIR (a checkout of an earlier commit, ``DIR/src``), in the same rounds.

Usage: ``python benchmarks/b10_one_off.py [--rounds 5] [--baseline DIR]``
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

import _common as C

SCIPY = """
import csv, json, sys
sys.path.insert(0, {bench!r})
import numpy as np
import peers

class Flight:
    def __init__(self, name, x, alpha):
        self.name, self.x, self.columns = name, np.array(x), {{"alpha": np.array(alpha)}}

rows = {{}}
with open({csv!r}) as f:
    for row in csv.DictReader(f):
        rows.setdefault(row["flight"], []).append((float(row["x"]), float(row["alpha"])))
flights = [Flight(n, [r[0] for r in v], [r[1] for r in v]) for n, v in rows.items()]
out = peers.scipy_fit(flights, json.loads({start!r}))
print(json.dumps(out))
"""


def write_csv(path, rows):
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["flight", "x", "alpha"])
        writer.writerows(rows)


def wall(command, env) -> tuple[float, str]:
    begin = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, env=env, timeout=900)
    elapsed = time.perf_counter() - begin
    if done.returncode:
        raise RuntimeError(f"{' '.join(command[:3])}: {done.stderr[-1500:]}")
    return elapsed, done.stdout


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--baseline", help="a checkout of an earlier freeflight; its src/ is timed alike")
    parser.add_argument("--scipy-offset", type=float, default=0.1, help="SciPy's start: the solution this far off")
    parser.add_argument("--scipy-only", action="store_true", help="time the SciPy process only")
    args = parser.parse_args(argv)

    import freeflight as ff
    from freeflight.data import bundled

    with tempfile.TemporaryDirectory() as folder:
        gemini = os.path.join(folder, "gemini.csv")
        shutil.copy(bundled("gemini.csv"), gemini)
        with open(gemini) as f:
            rows = list(csv.reader(f))[1:]
        one = os.path.join(folder, "run582.csv")
        write_csv(one, [r for r in rows if r[0] == "run582"])
        shorter = os.path.join(folder, "gemini22.csv")
        by_flight: dict = {}
        for r in rows:
            by_flight.setdefault(r[0], []).append(r)
        write_csv(shorter, [r for flight in by_flight.values() for r in flight[:-2]])

        solution = ff.fit("pitch-cubic", gemini)
        start = json.dumps(C.offset({n: solution.parameters[n].value for n in solution.free}, args.scipy_offset))
        scipy_code = SCIPY.format(bench=str(C.HERE), csv=gemini, start=start)

        # Python writes and reuses bytecode, as it does by default and as a pip install
        # compiles it: a shell that sets PYTHONDONTWRITEBYTECODE (this machine's does)
        # would compile freeflight's modules from source in every process (~0.1-0.2 s).
        env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
        env["JAX_PLATFORMS"] = os.environ.get("JAX_PLATFORMS", "cpu")
        trees = {} if args.scipy_only else {"freeflight": None}
        if args.baseline and not args.scipy_only:
            trees["baseline"] = os.path.join(os.path.abspath(args.baseline), "src")

        def freeflight(tree, path, cache):
            code = "import sys; from freeflight.cli import entry; sys.exit(entry())"
            extra = {"PYTHONPATH": trees[tree]} if trees[tree] else {}
            paths = [path] if isinstance(path, str) else list(path)
            return wall([sys.executable, "-c", code, "fit", *paths, "--model", "pitch-cubic", "--quiet"],
                        {**env, **extra, "FREEFLIGHT_CACHE": cache})

        warmed = {}
        for tree in trees:
            warmed[tree] = os.path.join(folder, f"warm-{tree}")
            freeflight(tree, gemini, warmed[tree])
            freeflight(tree, one, warmed[tree])
        times: dict[str, list[float]] = {}

        def note(label, seconds):
            times.setdefault(label, []).append(seconds)

        for round_ in range(args.rounds):
            note(f"scipy: fresh process, 4 flights, {args.scipy_offset:.0%} off",
                 wall([sys.executable, "-c", scipy_code], env)[0])
            for tree in trees:
                note(f"{tree}: warm, 4 flights", freeflight(tree, gemini, warmed[tree])[0])
                note(f"{tree}: warm, 1 flight", freeflight(tree, one, warmed[tree])[0])
                if tree == "freeflight":  # the earlier source fits one file per call
                    note(f"{tree}: warm, 3 files in one call (4 flights, 4 flights of 22 stations, 1 flight)",
                         freeflight(tree, [gemini, shorter, one], warmed[tree])[0])
                copy = os.path.join(folder, f"copy-{tree}-{round_}")
                shutil.copytree(warmed[tree], copy)
                note(f"{tree}: new file, 22 stations, first call", freeflight(tree, shorter, copy)[0])
                shutil.rmtree(copy)
                empty = os.path.join(folder, f"empty-{tree}-{round_}")
                note(f"{tree}: first call ever, 4 flights", freeflight(tree, gemini, empty)[0])
                shutil.rmtree(empty)

    scipy = statistics.median(times[f"scipy: fresh process, 4 flights, {args.scipy_offset:.0%} off"])
    table = [{"call": label, "median_s": statistics.median(v), "min_s": min(v), "max_s": max(v),
              "scipy_over_this": scipy / statistics.median(v), "rounds": v} for label, v in times.items()]
    print(C.table(table, ["call", "median_s", "min_s", "max_s", "scipy_over_this"],
                  f"B10: fresh processes, wall clock, median of {args.rounds} alternating rounds"))
    name = "b10_one_off" + (f"_scipy_{args.scipy_offset:g}" if args.scipy_only else "")
    path = C.write(name, {"rows": table, "rounds": args.rounds, "baseline": args.baseline,
                          "scipy_offset": args.scipy_offset})
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
