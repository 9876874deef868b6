"""Write the example notebooks (``python notebooks/build.py [--execute]``).

The notebooks are generated, not edited by hand, so that they stay plain and
reviewable. ``--execute`` runs each at full size and stores its outputs (figures and
tables visible on the repository page); the committed notebooks are stored so.
Each reproduces one of Chapman & Kirk's cases and reads ``FREEFLIGHT_NOTEBOOK_SMALL=1``
to run at a small size for a quick check. The test suite executes them at full size
and checks that the committed cells are what this file writes
(`tests/test_notebooks.py`). Why a generator and not jupytext pairing:
`notebooks/README.md`.
"""

from __future__ import annotations

import pathlib

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = pathlib.Path(__file__).parent

SETUP = '''\
import os

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display

import freeflight as ff

try:
    from freeflight import synthesize
except ImportError:  # where it is not re-exported at the top
    from freeflight._synthesize import synthesize

SMALL = os.environ.get("FREEFLIGHT_NOTEBOOK_SMALL") == "1"  # a small version, for a quick check
plt.rcParams.update({"figure.figsize": (7.5, 3.6), "axes.grid": True, "grid.alpha": 0.3})'''


def md(text: str):
    return new_markdown_cell(text.strip("\n"))


def code(text: str):
    return new_code_cell(text.strip("\n"))


# -- 01 ------------------------------------------------------------------------------------

LINEAR_TRICYCLIC = [
    md(r"""
# Case 1: linear aerodynamics, the tricyclic motion

Chapman & Kirk (AIAA J. 1970) first checked their method on a motion whose closed-form
solution is known: a rolling body with linear aerodynamics and a body-fixed trim
(their Eq. 9), primes being derivatives with respect to distance $x$:

$$\alpha'' + A_1\alpha' + A_2\alpha - A_3\sin px + A_4\cos px + \frac{I_x}{I_y}p\beta' = 0$$
$$\beta'' + A_1\beta' + A_2\beta + A_3\cos px + A_4\sin px - \frac{I_x}{I_y}p\alpha' = 0$$

Nine unknowns: the roll rate $p$, $A_1$ (damping), $A_2$ (static moment), $A_3, A_4$
(trim), and four initial conditions. With an exact trajectory and every unknown started
at least 20% off, the paper's fit converged as 7.33°, 2.97°, 0.92°, 0.104°, 0.001°.
This notebook does the same with `freeflight`'s catalog model `tricyclic`.
"""),
    code(SETUP),
    md("""
## An exact trajectory

`synthesize` integrates a catalog model and returns flights in the same form that
`read_flights` reads from a CSV file (noise 0 here: the trajectory is exact).
"""),
    code('''
truth = {"p": 0.05, "A1": 0.004, "A2": 0.01, "A3": 0.002, "A4": -0.001}       # rad/ft, 1/ft, 1/ft^2, deg/ft^2
initial = {"alpha0": 5.0, "dalpha0": 0.1, "beta0": -3.0, "dbeta0": 0.2}        # deg, deg/ft
flights = synthesize("tricyclic", {**truth, **initial}, stations=30, length=200.0, constants={"Ix_Iy": 0.6})
flight = flights[0]
flight
'''),
    md("""
## Fit from a start at least 20% off

Every one of the nine unknowns starts 25% away from the truth, alternately above and
below. A base name such as `alpha0` in `guess` applies to every flight. By default a guess
is fitted beside the model's data-based start and the better fit is kept;
`restart=False` makes the guess the only start, as in the paper.
"""),
    code('''
everything = {**truth, **initial}
guess = {name: value * (1.25 if i % 2 == 0 else 0.75) for i, (name, value) in enumerate(everything.items())}
result = ff.fit("tricyclic", flights, guess=guess, restart=False)  # from the guess alone, as the paper
display(Markdown(result.summary()))
'''),
    md("""
The paper-style convergence log: the standard deviation of the fit at every
iteration, and the largest relative correction of any unknown.
"""),
    code('''
print("iteration   sd (deg)   largest relative correction")
for record in result.log:
    print(f"{record.iteration:9d}   {record.sd:8.3g}   {record.max_relative_correction:.3g}")

recovered = {name: result.parameters[name if name in truth else f"{name}[{flight.name}]"].value
             for name in everything}
worst = max(abs(recovered[n] / v - 1) for n, v in everything.items())
print(f"largest relative error of the nine unknowns: {worst:.1e}")
assert worst < 2e-5
'''),
    md("""
The data are exact, so the error left is the integration's: the fit minimises the
sum of squares of the integrated model at the default tolerance (`ff.Integrator()`,
rtol = atol = 1e-6), a few millionths here. `integrator=ff.Integrator(rtol=1e-8,
atol=1e-8)` brings it to 5e-8 at twice the cost; with measured data, whose noise is
a thousand times the integration error, it changes nothing that matters.
"""),
    md("""
## The motion (the paper's Fig. 1)

Left: the resultant angle of attack $\\sqrt{\\alpha^2 + \\beta^2}$ against distance; the
distance between successive peaks is constant, as it must be for a linear system.
Right: the crossplot of $\\alpha$ against $\\beta$.
"""),
    code('''
curve = result.predict(flight.name)
fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
left.plot(curve["x"], np.hypot(curve["alpha"], curve["beta"]), label="fitted")
left.plot(flight.x, np.hypot(flight.columns["alpha"], flight.columns["beta"]), "o", mfc="none", label="data")
left.set(xlabel="distance x (ft)", ylabel="resultant angle of attack (deg)", title="Resultant angle of attack")
left.legend()
right.plot(curve["beta"], curve["alpha"], label="fitted")
right.plot(flight.columns["beta"], flight.columns["alpha"], "o", mfc="none", label="data")
right.set(xlabel="beta (deg)", ylabel="alpha (deg)", title="alpha against beta", aspect="equal")
fig.tight_layout()
'''),
    code('''
fig, ax = plt.subplots(figsize=(6, 3.6))
ax.semilogy(result.sd_history, "o-", label="freeflight")
ax.semilogy(range(5), [7.33, 2.97, 0.92, 0.104, 0.001], "s--", color="0.5", label="paper")
ax.set(xlabel="iteration", ylabel="standard deviation of the fit (deg)", title="Convergence")
ax.legend();
'''),
]


# -- 02 ------------------------------------------------------------------------------------

GEMINI = [
    md(r"""
# Case 2: nonlinear aerodynamics, four Gemini flights at once

Four nearly planar ballistic-range flights of Gemini capsule models, fitted together
with the one-degree-of-freedom equation (Eq. 2 of Chapman & Kirk):

$$\alpha'' + (C_1 + C_2\alpha^2)\alpha' + (C_3 + C_4\alpha^2)\alpha = 0$$

$C_1, C_2$ define the nonlinear damping moment and $C_3, C_4$ the nonlinear static
moment; each flight has its own initial conditions $\alpha(0), \alpha'(0)$: twelve
unknowns in all. The paper found $C_1 = -0.00607$/ft, $C_2 = 0.000105$/(ft deg²),
$C_3 = 0.0208$/ft², $C_4 = -0.0000375$/(ft² deg²), SD 0.7424°. It also notes that the
nonlinearities "were not strong enough to allow determination from a single flight":
fitting the flights together is what makes $C_2$ and $C_4$ measurable.

The data bundled with freeflight (`gemini.csv`) are four synthetic flights made from
the paper's coefficients, 24 stations over 5-200 ft, 0.5° noise.
"""),
    code(SETUP + '''
from freeflight.data import bundled'''),
    code('''
flights = ff.read_flights(bundled("gemini.csv"))
print(flights)
flights.names, flights[0].n_stations
'''),
    code('''
result = ff.fit("pitch-cubic", flights)
display(Markdown(result.summary()))
'''),
    md("""
The coefficients against the paper's, with the standard errors of the fit
(`to_dataframe()` gives the table as a pandas DataFrame). The static-moment terms
$C_3, C_4$ miss the values the data were made from by many standard errors: a first
sign that one set of coefficients does not suit all four flights.
"""),
    code('''
paper = {"C1": -0.00607, "C2": 0.000105, "C3": 0.0208, "C4": -0.0000375}
table = result.to_dataframe().loc[list(paper), ["value", "stderr"]]
table["paper"] = list(paper.values())
table["(value - paper) / stderr"] = (table["value"] - table["paper"]) / table["stderr"]
table
'''),
    md("## The four motions (the paper's Fig. 2)"),
    code('''
fig, axes = plt.subplots(2, 2, figsize=(11, 6), sharex=True)
for ax, flight in zip(axes.ravel(), flights):
    curve = result.predict(flight.name)
    ax.plot(curve["x"], curve["alpha"], label="fitted")
    ax.plot(flight.x, flight.columns["alpha"], "o", ms=4, mfc="none", label="data")
    ax.set(title=flight.name, ylabel="alpha (deg)")
for ax in axes[1]:
    ax.set_xlabel("distance x (ft)")
axes[0, 0].legend()
fig.tight_layout()
'''),
    md("""
## The static moment (the paper's Fig. 3)

The restoring moment per unit inertia, $(C_3 + C_4\\alpha^2)\\alpha$, against the angle
of attack: the fitted curve with a band of one standard error (propagated from the
covariance of $C_3, C_4$), and the paper's.
"""),
    code('''
static = ff.moment_curves(result)["static"]  # over the measured angles, band from the covariance
alpha, moment, spread = static.alpha, static.value, static.stderr
fig, ax = plt.subplots(figsize=(6.5, 4))
ax.fill_between(alpha, moment - spread, moment + spread, alpha=0.3, label="fit +- 1 standard error")
ax.plot(alpha, moment, label="fit")
ax.plot(alpha, (paper["C3"] + paper["C4"] * alpha**2) * alpha, "--", color="0.3", label="paper")
ax.set(xlabel="angle of attack (deg)", ylabel="(C3 + C4 alpha^2) alpha (deg/ft^2)", title="Static moment")
ax.legend();
'''),
    md("""
## Residuals, and run 582

The paper remarks that run 582 "leads the data points at the early stations,
reproduces the data well in the middle of the flight, and lags the data points at
the end": its model had no simulated window cutouts. Its residuals are the ones to
look at; notebook 05 lets `freeflight.diagnose` find the cause automatically.
"""),
    code('''
STRIP = 4.0  # deg between the flights' zero lines: one strip per flight
fig, ax = plt.subplots(figsize=(8, 4.4))
for k, flight in enumerate(flights):
    ax.axhline(-k * STRIP, color="k", lw=0.6)
    ax.plot(flight.x, result.residuals[flight.name]["alpha"] - k * STRIP, "o-", ms=3, lw=0.8,
            color="C1" if flight.name == "run582" else "C0")
ax.set_yticks([-k * STRIP for k in range(len(flights))], flights.names)
ax.set(xlabel="distance x (ft)",
       title=f"Residuals (measured - fitted), one strip per flight, zero lines {STRIP:g} deg apart");
'''),
    md("""
As in the paper, the three flights whose models had the same geometry can be analysed
without run 582: the standard deviation falls, and $C_3$ moves back to within about a
standard error of the value the three flights were made from (0.0208/ft²). (The small
run used by the test suite skips this refit.)
"""),
    code('''
if not SMALL:
    three = ff.fit("pitch-cubic", flights.without("run582"))
    print(f"four flights: sd {result.sd:.4f} deg; without run582: sd {three.sd:.4f} deg")
    display(three.to_dataframe().loc[list(paper), ["value", "stderr"]].assign(paper=list(paper.values())))
'''),
]


# -- 03 ------------------------------------------------------------------------------------

DENSITY = [
    md(r"""
# Case 3: linear aerodynamics with the density varying along the path

In a countercurrent range the air density can change along the trajectory. Chapman &
Kirk's Eq. 10 multiplies the aerodynamic terms of Eq. 9 by a known density ratio
$\rho(x)$:

$$\alpha'' + \rho(x)\,[B_1\alpha' + B_2\alpha - B_3\sin px + B_4\cos px] + \frac{I_x}{I_y}p\beta' = 0$$

(and likewise for $\beta$). The paper generated an exact trajectory through a density
that falls strongly along the range (their Fig. 4), fitted it with Eq. 10 (SD 4.99°,
1.37°, 0.13°, 0.002°) and with the conventional constant-density program: an "average"
fit whose static moment is nearly right (-0.321 vs -0.316) and whose damping is not
(-6.37 vs -4.0). The catalog model `tricyclic-density` reads $\rho$ from a column
`density` of the data.
"""),
    code(SETUP),
    code('''
length = 200.0  # ft
def density(x):
    """Density ratio falling by a factor of 3 over the range."""
    return np.exp(-np.asarray(x) / length * np.log(3.0))

truth = {"p": 0.05, "B1": 0.004, "B2": 0.0165, "B3": 0.0033, "B4": -0.00165}
initial = {"alpha0": 5.0, "dalpha0": 0.1, "beta0": -3.0, "dbeta0": 0.2}
flights = synthesize("tricyclic-density", {**truth, **initial}, stations=41, length=length,
                     constants={"Ix_Iy": 0.6}, profiles={"density": density})
flight = flights[0]
print(flight, "columns:", list(flight.columns))
'''),
    code('''
x, rho = flight.profile("density")
fig, ax = plt.subplots(figsize=(6, 3.4))
ax.plot(x, rho, "o-", ms=3)
ax.set(xlabel="distance x (ft)", ylabel="density ratio rho(x)", title="Assumed density variation (Fig. 4)");
'''),
    md("## Eq. 10, with the density known"),
    code('''
exact = ff.fit("tricyclic-density", flights)
display(Markdown(exact.summary()))
print("paper: 4.99, 1.37, 0.13, 0.002 deg; here:", ", ".join(f"{s:.3g}" for s in exact.sd_history))
'''),
    md("## The constant-density fit: an average motion"),
    code('''
average = ff.fit("tricyclic", flights)
mean_density = np.trapezoid(rho, x) / (x[-1] - x[0])
rows = []
for a, b, what in (("A2", "B2", "static moment"), ("A1", "B1", "damping")):
    expected = truth[b] * mean_density
    rows.append(f"| {what} | {average.parameters[a].value:.4g} | {expected:.4g} | "
                f"{100 * (average.parameters[a].value / expected - 1):+.0f}% |")
display(Markdown(f"Constant-density fit: sd {average.sd:.3g} deg (Eq. 10: {exact.sd:.2g} deg)\\n\\n"
                 "| term | constant-density fit | truth x mean density | difference |\\n|---|---|---|---|\\n"
                 + "\\n".join(rows)))
'''),
    md("""
## The motions (Figs. 5 and 6)

The distance between successive peaks grows with distance as the density falls; the
constant-density fit can only average it.
"""),
    code('''
fit_exact, fit_average = exact.predict(flight.name), average.predict(flight.name)
fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
left.plot(fit_exact["x"], np.hypot(fit_exact["alpha"], fit_exact["beta"]), label="Eq. 10 (density known)")
left.plot(fit_average["x"], np.hypot(fit_average["alpha"], fit_average["beta"]), "--", label="constant density")
left.plot(flight.x, np.hypot(flight.columns["alpha"], flight.columns["beta"]), "o", ms=3, mfc="none", label="data")
left.set(xlabel="distance x (ft)", ylabel="resultant angle of attack (deg)", title="Resultant angle of attack")
left.legend(fontsize=8)
right.plot(fit_exact["beta"], fit_exact["alpha"], label="Eq. 10")
right.plot(fit_average["beta"], fit_average["alpha"], "--", label="constant density")
right.plot(flight.columns["beta"], flight.columns["alpha"], "o", ms=3, mfc="none", label="data")
right.set(xlabel="beta (deg)", ylabel="alpha (deg)", title="alpha against beta", aspect="equal")
fig.tight_layout()
'''),
]


# -- 04 ------------------------------------------------------------------------------------

ROLLING = [
    md(r"""
# Case 4: large-amplitude motion of a rolling, trimmed capsule

Apollo Command Module models ballasted to trim near 30° sometimes rolled fast in the
range; with large angles, a large trim and roll, the closed-form methods diverged. The
paper fitted the Euler angles $\theta$ (pitch) and $\psi$ (yaw) with several sets of
equations; the roll angle $\varphi$ was not measured. Its best fit let the roll rate
vary linearly, $p = p_0 + \dot p_0 t$, which fitted "significantly better" than a
constant roll rate.

The catalog model `rolling-trim` (see `docs/models_rolling_trim.md`) integrates the
Euler angles and body rates along the path with $p = p_0 + p_1 x$ and a static moment
nonlinear in the total angle of attack. Here the data come from it with a roll rate
that falls by 20% along the path, plus 0.3° noise; we fit with constant and with linear
roll.
"""),
    code(SETUP + '''
from freeflight.models import rolling_trim'''),
    code('''
case = dict(rolling_trim.CASE4)          # trim 28 deg, ~3 roll turns over 60 ft
ratio = case.pop("Ix_Iy")
truth = {**case, "p1": -0.001}           # rad/ft^2: the roll rate falls along the path
flights = synthesize("rolling-trim", truth, stations=rolling_trim.CASE4_STATIONS, length=rolling_trim.CASE4_LENGTH,
                     constants={"Ix_Iy": ratio}, noise=0.3, seed=0)
flight = flights[0]
integrator = ff.Integrator(blow_up=1e6)  # angles legitimately grow far beyond their start
flight
'''),
    md("""
At these angles the model's linear-theory start is not good enough, so both fits start
from values about 10% off (alternating signs), as an analyst's reading of the data
would; the constant-roll fit starts from the mean roll rate.
"""),
    code('''
def near(values, fraction=0.1):
    return {k: v * (1 + fraction if i % 2 == 0 else 1 - fraction) for i, (k, v) in enumerate(values.items())}

constant_guess = {k: v for k, v in truth.items() if k != "p1"}
constant_guess["p0"] = truth["p0"] + truth["p1"] * rolling_trim.CASE4_LENGTH / 2
constant = ff.fit("rolling-trim", flights, guess=near(constant_guess), integrator=integrator)
linear = ff.fit("rolling-trim", flights, free=["p1"], guess=near(truth), integrator=integrator)
for label, fit in (("constant roll", constant), ("linear roll", linear)):
    print(f"{label:>14}: sd {fit.sd:.3f} deg ({fit.status}), trim {fit.parameters['trim'].value:.1f} deg")
'''),
    code('''
display(Markdown(linear.summary()))
'''),
    md("## Theta against psi (the paper's Fig. 7)"),
    code('''
fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.6))
for ax, fit, title in ((left, constant, "constant roll rate"), (right, linear, "roll rate linear in x")):
    curve = fit.predict(flight.name)
    ax.plot(curve["psi"], curve["theta"], label="fitted")
    ax.plot(flight.columns["psi"], flight.columns["theta"], "o", ms=3, mfc="none", label="data")
    ax.set(xlabel="psi (deg)", ylabel="theta (deg)", title=f"{title}: sd {fit.sd:.2f} deg", aspect="equal")
left.legend()
fig.tight_layout()
'''),
    md("""
The resultant angle of attack, $\\cos\\alpha_t = \\cos\\theta\\cos\\psi$, reaches more than
40°; the roll angle, never measured, comes out of the integration.
"""),
    code('''
curve = linear.predict(flight.name)
total = np.degrees(np.arccos(np.cos(np.radians(curve["theta"])) * np.cos(np.radians(curve["psi"]))))
measured = np.degrees(np.arccos(np.cos(np.radians(flight.columns["theta"])) * np.cos(np.radians(flight.columns["psi"]))))
fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
top.plot(curve["x"], total, label="fitted")
top.plot(flight.x, measured, "o", ms=3, mfc="none", label="data")
top.set(ylabel="total angle of attack (deg)", title="Linear-roll fit")
top.legend()
bottom.plot(curve["x"], curve["phi"] / 360.0)
bottom.set(xlabel="distance x (ft)", ylabel="roll angle phi (turns)")
fig.tight_layout()
'''),
]


# -- 05 ------------------------------------------------------------------------------------

HIDDEN = [
    md(r"""
# Finding the hidden effect: `freeflight.diagnose`

The paper's authors noticed by eye that run 582 of their Gemini fit led the data early
and lagged it late, and only later learned that its model lacked the window cutouts
of the others. `diagnose` does that review automatically and honestly: it fits the
model, checks the residuals of every flight and channel, tries nested extensions of the
model (a coefficient of one flight's own, a cubic term, a channel bias, a density
gradient, ...), and accepts one only when it is significant after correcting for the
number of candidates tried, lowers the BIC and predicts held-out stations better.

The bundled `gemini.csv` hides one effect: run 582's static moment $C_3$ is 5.5%
smaller than the other flights'. Nothing tells `diagnose` so.
"""),
    code(SETUP + '''
from freeflight.data import bundled'''),
    code('''
flights = ff.read_flights(bundled("gemini.csv"))
# The small run tries only the candidates that matter here; the full run tries every extension.
extensions = ["flight-specific"] if SMALL else None
diagnosis = ff.diagnose("pitch-cubic", flights, extensions=extensions)
for finding in diagnosis.findings:
    print(f"{finding.effect} ({finding.target}): {finding.cause}")
'''),
    code('''
display(Markdown(diagnosis.summary()))
'''),
    md("""
## Before and after

The residuals of the base fit (one static moment for all four flights) and of the
extended fit (run 582 with its own $C_3$). A wrong frequency is a phase error that
grows along the path, so run 582's residuals shrink most at the ends of its flight;
with 0.5° noise the eye barely sees it, the statistics do.
"""),
    code('''
finding = diagnosis.findings[0]
STRIP = 4.0  # deg between the flights' zero lines: one strip per flight
fig, axes = plt.subplots(1, 2, figsize=(10, 4.4), sharex=True, sharey=True)
for ax, fit, label in zip(axes, (finding.before, finding.after), ("before", "after")):
    for k, flight in enumerate(flights):
        ax.axhline(-k * STRIP, color="k", lw=0.6)
        ax.plot(flight.x, fit.residuals[flight.name]["alpha"] - k * STRIP, "o-", ms=3, lw=0.8,
                color="C1" if flight.name == finding.target else "C0")
    ax.set(xlabel="distance x (ft)", title=f"{label}: sd {fit.sd:.3f} deg")
axes[0].set_yticks([-k * STRIP for k in range(len(flights))], flights.names)
fig.suptitle(f"Residuals (measured - fitted), zero lines {STRIP:g} deg apart")
fig.tight_layout()
'''),
    md("""
## Against the truth

The data were made with $C_3$ = 0.0208/ft² for three flights and 5.5% less for run 582.
"""),
    code('''
final = diagnosis.final
shared, own = final.parameters["C3"], final.parameters["C3[run582]"]
print(f"C3 (three flights) = {shared.value:.5f} +- {shared.stderr:.5f}   (truth 0.02080)")
print(f"C3[run582]         = {own.value:.5f} +- {own.stderr:.5f}   (truth {0.0208 * 0.945:.5f})")
print(f"difference: {100 * (1 - own.value / shared.value):.1f}% (truth 5.5%)")
'''),
    md("""
Everything above is also available as JSON (`diagnosis.to_json()`, or
`freeflight diagnose gemini.csv --model pitch-cubic --json out.json`); the structure is
documented in `docs/json.md`. `freeflight demo` runs this notebook's job from the shell
and writes a report with figures.
"""),
    code('''
import json
record = json.loads(diagnosis.to_json())
{key: record["findings"][0][key] for key in ("effect", "target", "parameters", "p_value", "delta_bic")}
'''),
]


# -- 06 ------------------------------------------------------------------------------------

BATCH = [
    md(r"""
# Many flights at once: `fit_batch`

Range campaigns produce hundreds of shots and Monte Carlo studies thousands of
synthetic ones. `freeflight.fit_batch` fits every flight independently (each with its
own unknowns) in one compiled call: `jax.vmap` over flights, sharded over every device
JAX sees (several GPUs, or `XLA_FLAGS=--xla_force_host_platform_device_count=N` on a
CPU). Flights that fail do not spoil the others; each has its own status. See
`docs/scaling.md` for GPUs and clusters.

Here: Gemini-like flights, Eq. 2 with the paper's case-2 coefficients, different
amplitudes, 0.5° noise, each fitted alone (6 unknowns per flight). The launch angles
are drawn inside the model's valid range: with these coefficients the restoring
moment $C_3 + C_4\alpha^2$ changes sign at $\sqrt{-C_3/C_4} \approx 23.5°$, and a
flight started near or beyond it diverges (`synthesize` then names the flight and
the blow-up guard that stopped it).
"""),
    code(SETUP),
    code('''
n = 16 if SMALL else 1000
truth = {"C1": -0.00607, "C2": 0.000105, "C3": 0.0208, "C4": -0.0000375}
rng = np.random.default_rng(1)
separatrix = np.sqrt(-truth["C3"] / truth["C4"])  # deg: the restoring moment vanishes there
starts = [{"alpha0": a, "dalpha0": r} for a, r in zip(rng.uniform(3, 18, n), rng.uniform(-0.5, 0.5, n))]
flights = synthesize("pitch-cubic", {**truth, "alpha0": 10.0, "dalpha0": 0.0}, stations=24, first=5.0,
                     length=200.0, flights=n, noise=0.5, seed=2, per_flight=starts)
len(flights), flights.names[:3]
'''),
    code('''
batch = ff.fit_batch("pitch-cubic", flights)
display(Markdown(batch.summary()))
frame = batch.to_dataframe()
frame.head()
'''),
    md("""
## What a failed flight looks like

A flight that cannot be fitted fails alone, with its status and the reason; the
others are fitted as they would be without it. Here one flight of a copy of the
campaign carries a transcription error (an angle of 1e20 deg, beyond the magnitude
limit of 1e15 on what a fit reads): it is `refused`, with the flight, row and column
named.
"""),
    code('''
import warnings

bad = flights[0].with_columns(alpha=np.where(np.arange(24) == 5, 1e20, flights[0].columns["alpha"]))
with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # the reason is also a warning; shown below from the result
    mixed = ff.fit_batch("pitch-cubic", [bad, *flights[1:4]])
record = mixed[bad.name]
print(record.status, "|", record.message)
print(mixed.info["refused"][0])
print("the others:", [mixed[f.name].status for f in flights[1:4]])
'''),
    md("""
## What one flight can and cannot tell

The linear static moment $C_3$ comes out of every flight. The cubic terms do not: a
small-amplitude flight hardly feels them, which is the paper's footnote ("the
nonlinearities were not strong enough to allow determination from a single flight")
and why case 2 fits four flights together.
"""),
    code('''
good = frame[frame["converged"]]
amplitude = np.array([abs(s["alpha0"]) for s in starts])[frame["converged"].to_numpy()]
fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
left.hist(good["C3"], bins=min(30, max(5, len(good) // 4)))
left.axvline(truth["C3"], color="k", ls="--", label="truth")
left.set(xlabel="C3 (1/ft^2)", ylabel="flights", title="C3 from single flights")
left.legend()
right.semilogy(amplitude, good["C4_stderr"] / abs(truth["C4"]), "o", ms=4, label="C4")
right.semilogy(amplitude, good["C3_stderr"] / truth["C3"], "s", ms=4, label="C3")
right.set(xlabel="initial angle alpha0 (deg)", ylabel="standard error / |truth|",
          title="Relative standard error against amplitude")
right.legend()
fig.tight_layout()
'''),
    md("""
The batch's own record of how it ran (seconds, chunks, devices); `benchmarks/` measures
throughput properly.
"""),
    code('''
dict(batch.info)
'''),
]


# -- 07 ------------------------------------------------------------------------------------

RANGE = [
    md(r"""
# A spark-range programme in six degrees of freedom: `six-dof`

A spark range records, at every station, the **time of arrival** of the shot, the
**position** of its centre of gravity across the range ($y$ right, $z$ down) and its
**orientation** (pitch $\theta$, yaw $\psi$). `six-dof` integrates a rigid, axially
symmetric projectile in six degrees of freedom (McCoy's body-axis and angular-momentum
form, $x$ down range, SI units) and fits it to all of them at once, the shots sharing
one set of aerodynamic coefficients: drag from the times, normal and Magnus force from
the swerve, the moments from the angular motion. Equations, signs and the data format:
`docs/range.md`.

Here: five shots of a 20 mm-class spin-stabilised shell at about Mach 2.7, 50 stations
over 150 m, at the noise of spark ranges (1 µs, 0.5 mm, 0.1°).
"""),
    code(SETUP),
    code('''
from freeflight.models import six_dof

shots = 3 if SMALL else 5
rng = np.random.default_rng(7)
per_shot = []
for _ in range(shots):
    u0 = 920 + rng.uniform(-20, 20)  # launch speed (m/s); the spin follows it (one twist)
    per_shot.append({"u0": u0, "p0": 12000 * u0 / 920, "theta0": rng.uniform(-3, 3), "psi0": rng.uniform(-3, 3),
                     "dtheta0": rng.uniform(-0.15, 0.15), "dpsi0": rng.uniform(-0.15, 0.15),
                     "v0": rng.uniform(-1, 1), "w0": rng.uniform(-1, 1)})
noise = {"t": 1e-6, "y": 5e-4, "z": 5e-4, "theta": 0.1, "psi": 0.1}
flights = synthesize("six-dof", six_dof.TRUTH, stations=50, first=2.0, length=150.0, flights=shots,
                     constants=six_dof.SHELL, noise=noise, seed=3, per_flight=per_shot)
flights.names, list(flights[0].columns)
'''),
    md("""
## The fit, from the data alone

Channels in five units: the known sigmas weigh them (`noise=`). The starting values
come from the data: drag from a quadratic fit of the times, the angular motion's two
arms by a matrix pencil (their exponents give Cma and the spin by linear theory, their
damping Cmq), the normal force from the swerve.
"""),
    code('''
result = ff.fit("six-dof", flights, noise=noise)
display(Markdown(result.summary()))
'''),
    code('''
rows = []
for name in ("CX0", "CX2", "CNa", "Cma", "Cmq", "CYpa", "Cnpa", "Clp"):
    p = result.parameters[name]
    rows.append(f"| {name} | {six_dof.TRUTH[name]:.4g} | {p.value:.4g} | {p.stderr:.2g} | "
                f"{(p.value - six_dof.TRUTH[name]) / p.stderr:+.2f} |")
header = "| coefficient | truth | fitted | std. error | off by (std. errors) |\\n|---|---|---|---|---|\\n"
display(Markdown(header + "\\n".join(rows)))
'''),
    md(r"""
## Swerve and the yaw card

The swerve ($y$, $z$ against $x$) carries the normal force and gravity's drop; the yaw
card ($\theta$ against $\psi$) shows the fast and slow arms of the angular motion. The
fitted curves are the dense trajectory: the stations sample the fast arm a few times a
cycle.
"""),
    code('''
name = flights.names[0]
dense = result.predict(name)
record = flights[name]
fig, (swerve, card) = plt.subplots(1, 2, figsize=(11, 4.2))
for channel, colour in (("y", "C0"), ("z", "C1")):
    swerve.plot(dense["x"], 1000 * dense[channel], color=colour, label=f"{channel} fitted")
    swerve.plot(record.x, 1000 * record.columns[channel], "o", ms=3, mfc="none", color=colour,
                label=f"{channel} measured")
swerve.set(xlabel="x (m)", ylabel="position (mm)", title=f"{name}: swerve")
swerve.legend(fontsize=8)
card.plot(dense["psi"], dense["theta"], lw=1, label="fitted")
card.plot(record.columns["psi"], record.columns["theta"], "o", ms=3, mfc="none", color="C3", label="measured")
card.set(xlabel="psi (deg)", ylabel="theta (deg)", title=f"{name}: yaw card", aspect="equal")
card.legend(fontsize=8)
fig.tight_layout()
'''),
    md("""
## Drag against Mach number

Each shot slows from about Mach 2.7 to 2.5 over the range. A programme launched at
several speeds can fit a coefficient as a **Mach law** (values at knots in Mach,
piecewise linear: `six_dof.build({"CX0": (2.2, 2.8)})`); here the launch speeds are
alike and the drag is constant. The band is one standard error of the fitted CX0 over
the Mach numbers the shots flew.
"""),
    code('''
paths = [result.predict(n) for n in flights.names]
speed = np.concatenate([np.sqrt(p["u"] ** 2 + p["v"] ** 2 + p["w"] ** 2) for p in paths])
mach = speed / six_dof.SHELL["sound_speed"]
cx0 = result.parameters["CX0"]
span = np.linspace(mach.min(), mach.max(), 2)
fig, ax = plt.subplots(figsize=(6, 3.4))
ax.fill_between(span, cx0.value - cx0.stderr, cx0.value + cx0.stderr, alpha=0.3, label="fit ± 1 std. error")
ax.plot(span, [cx0.value] * 2, label="fitted CX0")
ax.axhline(six_dof.TRUTH["CX0"], color="k", ls="--", lw=1, label="truth")
ax.set(xlabel="Mach number", ylabel="CX0", title="Zero-yaw drag over the Mach numbers flown")
ax.legend(fontsize=8)
fig.tight_layout()
'''),
]

NOTEBOOKS = {
    "01_linear_tricyclic.ipynb": LINEAR_TRICYCLIC,
    "02_gemini_four_flights.ipynb": GEMINI,
    "03_variable_density.ipynb": DENSITY,
    "04_rolling_trimmed_capsule.ipynb": ROLLING,
    "05_find_the_hidden_effect.ipynb": HIDDEN,
    "06_many_flights_with_vmap.ipynb": BATCH,
    "07_spark_range_six_dof.ipynb": RANGE,
}


def build(folder: pathlib.Path = HERE, *, execute: bool = False) -> list[pathlib.Path]:
    """Write every notebook into `folder` and return their paths; with `execute`, each
    is run at full size first (20 minutes at most) and stored with its outputs."""
    written = []
    for name, cells in NOTEBOOKS.items():
        notebook = new_notebook(cells=cells, metadata={
            "kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"},
            "language_info": {"name": "python"},
        })
        for index, cell in enumerate(notebook.cells):
            cell.id = f"{name[:2]}-{index:02d}"  # stable ids: rebuilding changes nothing
        if execute:  # in a scratch folder: what a notebook writes is not kept
            import tempfile

            import nbclient

            with tempfile.TemporaryDirectory() as scratch:
                nbclient.NotebookClient(notebook, timeout=1200, kernel_name="python3",
                                        resources={"metadata": {"path": scratch}}).execute()
        nbformat.validate(notebook)
        path = folder / name
        nbformat.write(notebook, path)
        written.append(path)
    return written


def cells_of(notebook) -> list[tuple[str, str, str]]:
    """``(id, type, source)`` of every cell: what `build` writes, outputs aside."""
    return [(cell.id, cell.cell_type, cell.source) for cell in notebook.cells]


if __name__ == "__main__":
    import sys

    for path in build(execute="--execute" in sys.argv[1:]):
        print(f"wrote {path}")
