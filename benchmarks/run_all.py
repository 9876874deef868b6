"""Run every benchmark table (B1-B10) and write benchmarks/results/*.json.

Usage: ``python benchmarks/run_all.py [--quick] [--only b1 b3 ...]``

``--quick`` passes each script its quick option (fewer repeats and starts, B3 up to
N = 1,000): about 10 minutes on a 2-core machine; the full run takes about 30. The
benchmark-only dependencies are the ``bench`` extra: ``pip install -e ".[bench]"``.
"""

from __future__ import annotations

import argparse
import pathlib
import subprocess
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
SCRIPTS = {
    "b1": "b1_single_flight.py",
    "b2": "b2_gemini.py",
    "b3": "b3_throughput.py",
    "b4": "b4_robustness.py",
    "b5": "b5_jacobian_accuracy.py",
    "b6": "b6_noise_cost.py",
    "b7": "b7_diagnosis_round.py",
    "b8": "b8_joint_fits.py",
    "b9": "b9_range.py",
    "b10": "b10_one_off.py",
}
QUICK = {"b1": ["--quick"], "b2": ["--quick"], "b3": ["--quick"], "b4": ["--quick"], "b5": [], "b6": [], "b7": [],
         "b8": [], "b9": ["--quick"], "b10": ["--rounds", "3"]}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--only", nargs="+", choices=sorted(SCRIPTS), default=sorted(SCRIPTS))
    args = parser.parse_args(argv)
    failed = []
    for key in args.only:
        command = [sys.executable, str(HERE / SCRIPTS[key])] + (QUICK[key] if args.quick else [])
        print(f"\n=== {key}: {' '.join(command[1:])}", flush=True)
        began = time.perf_counter()
        if subprocess.run(command).returncode:
            failed.append(key)
        print(f"=== {key}: {time.perf_counter() - began:.0f} s", flush=True)
    if failed:
        raise SystemExit(f"failed: {', '.join(failed)}")


if __name__ == "__main__":
    main()
