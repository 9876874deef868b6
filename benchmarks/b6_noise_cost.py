"""B6: the cost of the noise models and of the integration check (issue #15).

Compiled calls (each case run once first), medians of 7, alternating in one run:
a tricyclic flight of 120 stations with alpha noise 0.05 deg and beta 1 deg fitted
with common and per-channel noise from a 5%-off guess (the model's own start, 1.7 s of
matrix-pencil SVD on 120 stations, left out); the bundled Gemini flights by `fit`
(which refits once at 100x tighter tolerances to check its integration) against the
corrections alone (`solve`). Run: ``python benchmarks/b6_noise_cost.py``.
"""
import time, warnings, numpy as np, freeflight as ff, platform, os
from freeflight._fit import solve
warnings.simplefilter("ignore")
model = ff.models.get("tricyclic")
fl = ff.synthesize(model, model.example.values, stations=120, length=400.0, noise=0.0, constants={"Ix_Iy": 0.6})[0]
rng = np.random.default_rng(3)
fl = fl.replace(columns={**fl.columns, "alpha": fl.columns["alpha"] + rng.normal(0, 0.05, 120), "beta": fl.columns["beta"] + rng.normal(0, 1.0, 120)})
from freeflight.data import bundled
GUESS = {k: v * 1.05 for k, v in model.example.values.items()}
gem = ff.read_flights(bundled("gemini.csv"))
cases = {
    "tricyclic 1x120, common": lambda: ff.fit(model, fl, noise="common", guess=GUESS, restart=False),
    "tricyclic 1x120, per-channel": lambda: ff.fit(model, fl, noise="per-channel", guess=GUESS, restart=False),
    "gemini 4x24, fit (with the integration check)": lambda: ff.fit("pitch-cubic", gem),
}
p = ff.Problem.build(model=ff.models.get("pitch-cubic"), flights=gem)
start = p.start_candidates()
cases["gemini 4x24, the solve alone"] = lambda: solve(p, start)
for f in cases.values(): f()
ts = {k: [] for k in cases}
for _ in range(7):
    for k, f in cases.items():
        t = time.perf_counter(); r = f(); ts[k].append(time.perf_counter() - t)
for k, v in ts.items(): print(f"| {k} | {np.median(v)*1000:.1f} ms |")
print(platform.processor() or platform.machine(), os.cpu_count(), "cores")
