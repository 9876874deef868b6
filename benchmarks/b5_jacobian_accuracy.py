"""B5: accuracy of the Jacobian along the trajectory, against the hand-derived one.

Eq. 2 at the Gemini coefficients from run575's initial state, at 201 stations over
200 ft. The reference: the paper's sensitivity equations (Eq. 5/6) derived by hand
and integrated with SciPy's DOP853 at 1e-12 (`tests/reference_equations.py`).
Compared: freeflight's forward-mode Jacobian (`freeflight.jacobian`) at the default
integrator tolerance (1e-6), at 1e-8 and at 1e-12, and finite differences of
`simulate` at 1e-8 (where they can work), one-sided (the paper's era) with relative
steps 1e-3, 1e-6, 1e-8 and central (`freeflight._sensitivity.finite_difference`) with
1e-3 and 1e-6.

Error of a column: ``max_x |J - J_ref| / max_x |J_ref|``. Writes a table, JSON and
results/b5_jacobian_accuracy.png (error along the trajectory, one panel per unknown).

Usage: ``python benchmarks/b5_jacobian_accuracy.py``
"""

from __future__ import annotations

import argparse

import numpy as np

import _common as C
import freeflight as ff
from freeflight._sensitivity import finite_difference

UNKNOWNS = ("C1", "C2", "C3", "C4", "alpha0", "dalpha0")
UNITS = {"C1": "deg ft", "C2": "deg^3 ft", "C3": "deg ft^2", "C4": "deg^3 ft^2", "alpha0": "(deg per deg)", "dalpha0": "ft"}


def one_sided(model, values, x, step, integrator):
    base = ff.simulate(model, values, x, integrator=integrator)["alpha"]
    out = {}
    for name in UNKNOWNS:
        h = step * (abs(values[name]) or 1.0)
        out[name] = (ff.simulate(model, {**values, name: values[name] + h}, x, integrator=integrator)["alpha"]
                     - base) / h
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stations", type=int, default=201)
    args = parser.parse_args(argv)
    model = ff.models.get("pitch-cubic")
    x = np.linspace(0.0, 200.0, args.stations)
    values = {**C.GEMINI, **C.B1_IC}
    _, reference = C.ref.pitch_cubic(C.GEMINI, C.B1_IC, x)  # (S, 6), hand-derived Eq. 5/6
    reference = {name: reference[:, j] for j, name in enumerate(UNKNOWNS)}
    default, fine = ff.Integrator(), ff.Integrator(rtol=1e-8, atol=1e-8)
    methods = {}
    for tol in (default.rtol, 1e-8, 1e-12):
        integrator = ff.Integrator(rtol=tol, atol=tol)
        methods[f"forward mode (rtol {tol:g})"] = ff.jacobian(model, values, x, integrator=integrator)[1]["alpha"]
    for step in (1e-3, 1e-6, 1e-8):
        methods[f"one-sided FD h={step:g}"] = one_sided(model, values, x, step, fine)
    for step in (1e-3, 1e-6):
        methods[f"central FD h={step:g}"] = finite_difference(model, values, x, relative_step=step,
                                                             integrator=fine)["alpha"]
    rows, errors = [], {}
    for method, columns in methods.items():
        row = {"method": method}
        errors[method] = {}
        for name in UNKNOWNS:
            scale = np.max(np.abs(reference[name]))
            error = np.abs(np.asarray(columns[name]) - reference[name]) / scale
            errors[method][name] = error
            row[name] = float(np.max(error))
        rows.append(row)
    print(C.table(rows, ["method", *UNKNOWNS], "B5: max relative error of each Jacobian column along the "
                                                 "trajectory (vs hand-derived Eq. 5/6)"))
    figure = plot(x, errors, reference)
    path = C.write("b5_jacobian_accuracy", {"rows": rows, "stations": args.stations, "figure": figure.name})
    print(f"\nwrote {path} and {figure}")


def plot(x, errors, reference):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(12, 7), sharex=True, layout="constrained")
    styles = {"forward mode (rtol 1e-06)": ("C6", "-", 2.0), "forward mode (rtol 1e-08)": ("C0", "-", 2.0),
              "forward mode (rtol 1e-12)": ("C0", ":", 2.0),
              "one-sided FD h=0.001": ("C1", "-", 1.0), "one-sided FD h=1e-06": ("C2", "-", 1.0),
              "one-sided FD h=1e-08": ("C3", "-", 1.0), "central FD h=0.001": ("C4", "--", 1.0),
              "central FD h=1e-06": ("C5", "--", 1.0)}
    for ax, name in zip(axes.flat, UNKNOWNS):
        for method, per in errors.items():
            colour, line, width = styles.get(method, ("k", "-", 1.0))
            ax.semilogy(x, np.maximum(per[name], 1e-17), color=colour, linestyle=line, linewidth=width, label=method)
        ax.set_title(f"d alpha / d {name}  (max |ref| = {np.max(np.abs(reference[name])):.3g} {UNITS[name]})",
                     fontsize=9)
        ax.set_ylim(1e-16, 10)
        ax.grid(True, which="major", alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("x, distance along the path (ft)")
    for ax in axes[:, 0]:
        ax.set_ylabel("|J - J_hand| / max |J_hand|")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=4, fontsize=8)
    fig.suptitle("Eq. 2 sensitivities against the hand-derived Eq. 5/6: forward mode at three tolerances, "
                 "finite differences of integrations at rtol 1e-8")
    C.RESULTS.mkdir(exist_ok=True)
    path = C.RESULTS / "b5_jacobian_accuracy.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


if __name__ == "__main__":
    main()
