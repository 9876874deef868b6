"""The records of a diagnosis: `Check`, `Finding`, `Diagnosis` (frozen, with JSON).

Conventions: standard deviations as in `FitResult` (``sqrt(SSR / (n - p))``, channel
units); ``p_value`` of the nested-model F-test; ``delta_bic = BIC(after) -
BIC(before)`` (negative favours the extension); ``holdout_gain = 1 - E_after /
E_before``, E the squared prediction error on held-out stations (positive: the
extension predicts unseen stations better; None where not computed). Non-finite
numbers become ``null`` in JSON.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np

from .._io import provenance
from .._text import cell, number

#: Candidates whose BIC comes within this of the adopted one's are its rivals: the
#: data do not tell them apart (2: "not worth more than a bare mention", Kass &
#: Raftery 1995).
RIVAL_MARGIN = 2.0


def _plain(value):
    """JSON-ready: NaN/inf -> None, numpy scalars -> Python, mappings and tuples walked."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


@dataclasses.dataclass(frozen=True)
class Check:
    """One residual check of one flight and channel.

    - `name`: ``"sd"``, ``"bias"``, ``"runs"``, ``"ljung-box"``, ``"phase-drift"``,
      ``"period-drift"``, ``"amplitude"``, ``"roll-frequency"``, ``"outlier"`` or
      ``"station"``;
    - `flight`, `channel`: where (``"all flights"`` for ``station``);
    - `statistic`: the test statistic (see `text`), `p_value` its p-value under "the
      residuals are independent noise of one size";
    - `flagged`: ``p_value < alpha / (number of checks)`` (Bonferroni over all checks);
    - `text`: one plain sentence.
    """

    name: str
    flight: str
    channel: str
    statistic: float
    p_value: float
    flagged: bool
    text: str

    def to_dict(self) -> dict:
        return _plain(dataclasses.asdict(self))


@dataclasses.dataclass(frozen=True, eq=False)
class Finding:
    """One candidate extension, tried: what it adds, what it gains, and whether it was
    accepted.

    - `effect`: the extension's name (``"flight-specific"``, ``"nonlinear-static"``, ...);
    - `target`: the flight or channel it concerns, or None;
    - `parameters`: the added unknowns ``{name: {"value": v, "stderr": s}}`` of the
      extended fit (empty if the refit failed);
    - `sd_before`, `sd_after`, `p_value`, `delta_bic`, `holdout_gain`: see the module;
    - `accepted`: whether the search adopted it;
    - `cause`: a plain sentence naming the cause;
    - `before`, `after`: the fits without and with it (`after` None if the refit failed);
    - `converged`: whether the extended refit converged;
    - `label`: a short name of the candidate (``"C3[run582]"``);
    - `notes`: why it was or was not accepted, and anything unusual;
    - `rivals`: the other candidates of its round whose BIC came within
      `RIVAL_MARGIN` of its own: the data do not tell them apart (set for the
      adopted finding);
    - `moved`: for a per-flight extension (its target a flight), ``{name: shift in
      standard errors}`` of the shared unknowns of the fit before it that moved by
      more than one standard error when it was adopted.
    """

    effect: str
    target: str | None
    parameters: Mapping[str, Mapping[str, float | None]]
    sd_before: float
    sd_after: float
    p_value: float
    delta_bic: float
    holdout_gain: float | None
    accepted: bool
    cause: str
    before: object
    after: object | None
    converged: bool
    label: str = ""
    notes: tuple[str, ...] = ()
    rivals: tuple[str, ...] = ()
    moved: Mapping[str, float] = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        return _plain({
            "effect": self.effect,
            "target": self.target,
            "label": self.label,
            "parameters": {k: dict(v) for k, v in self.parameters.items()},
            "sd_before": self.sd_before,
            "sd_after": self.sd_after,
            "p_value": self.p_value,
            "delta_bic": self.delta_bic,
            "holdout_gain": self.holdout_gain,
            "cause": self.cause,
            "accepted": self.accepted,
            "converged": self.converged,
            "notes": list(self.notes),
            "rivals": list(self.rivals),
            "moved": dict(self.moved),
        })

    def _row(self) -> str:
        added = ", ".join(
            f"{n} = {number(v['value'])} ± {number(v['stderr'], 2)}" for n, v in self.parameters.items()
        ) or "—"
        verdict = "**yes**" if self.accepted else ("no" if self.after is not None and self.converged else "failed")
        return (f"| {cell(self.effect)} | {cell(self.target or '—')} | {cell(self.label or '—')} | {cell(added)} | "
                f"{number(self.sd_before)} | {number(self.sd_after)} | {number(self.p_value, 3)} | "
                f"{number(self.delta_bic, 4)} | {number(self.holdout_gain, 3)} | {verdict} |")


_TABLE_HEAD = ("| effect | target | candidate | added | sd before | sd after | p | ΔBIC | holdout gain | accepted |\n"
               "|---|---|---|---|---|---|---|---|---|---|")


@dataclasses.dataclass(frozen=True, eq=False)
class Diagnosis:
    """The outcome of `freeflight.diagnose`.

    - `base`: the fit of the given model (`FitResult`);
    - `final`: the fit of the final extended model (`base` if nothing was found);
    - `findings`: the accepted findings, in the order found;
    - `candidates`: every candidate tried, one tuple per search round;
    - `checks`: the residual checks of the base fit;
    - `rule`: the acceptance rule, in words;
    - `alpha`: the family-wise significance level;
    - `notes`: anything that changed how the rule was applied (e.g. data too short
      for held-out validation);
    - `remaining`: what the final fit leaves unexplained, in data terms (flagged
      checks with the flight, channel and place; autocorrelated residuals; residuals
      above stated sigmas); empty when the final fit is adequate. Findings beside a
      non-empty `remaining` explain the data in part only.
    """

    base: object
    final: object
    findings: tuple[Finding, ...]
    candidates: tuple[tuple[Finding, ...], ...]
    checks: tuple[Check, ...]
    rule: str
    alpha: float
    notes: tuple[str, ...] = ()
    remaining: tuple[str, ...] = ()

    @property
    def flagged(self) -> tuple[Check, ...]:
        """The checks that flag something."""
        return tuple(c for c in self.checks if c.flagged)

    def summary(self) -> str:
        """A Markdown report: the base fit, flagged checks, findings, every candidate."""
        base, final = self.base, self.final
        lines = [
            f"## Diagnosis of `{base.model.name}` on {len(base.flights)} flight(s)",
            "",
            f"- base fit: sd {base.sd:.4g} ({base.status}), {base.n_free} unknowns, "
            f"{base.n_observations} measured values, BIC {number(base.bic, 6)}",
            f"- final fit: sd {final.sd:.4g} ({final.status}), {final.n_free} unknowns, BIC {number(final.bic, 6)}",
            f"- findings: {len(self.findings)}",
            "",
        ]
        if self.findings:
            lines += ["### Findings", ""]
            lines += [f"{i}. **{f.effect}**{f' ({f.target})' if f.target else ''}: {f.cause}"
                      for i, f in enumerate(self.findings, 1)]
            lines += ["", _TABLE_HEAD] + [f._row() for f in self.findings] + [""]
        else:
            lines += ["No extension passed the rule: the model explains the data as far as these "
                      "candidates can tell.", ""]
        lines += ["### What the final fit leaves unexplained", ""]
        if self.remaining:
            if self.findings:
                lines += ["The findings above explain the data in part only:", ""]
            lines += [f"- {text}" for text in self.remaining]
        else:
            lines += ["- nothing: its residual checks flag nothing at the "
                      f"{self.alpha:g} family-wise level and its residuals are white"]
        lines += [""]
        flagged = self.flagged
        lines += ["### Residual checks of the base fit", ""]
        if flagged:
            lines += [f"- {c.text}" for c in flagged]
        else:
            lines += [f"- none of {len(self.checks)} checks flags anything at the {self.alpha:g} family-wise level"]
        lines += [""]
        for round_index, tried in enumerate(self.candidates, 1):
            lines += [f"### Candidates, round {round_index}", "", _TABLE_HEAD] + [f._row() for f in tried] + [""]
        lines += ["### Rule", "", self.rule]
        if self.notes:
            lines += ["", "Notes:", ""] + [f"- {n}" for n in self.notes]
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.summary()

    def to_dict(self) -> dict:
        """``{"base", "findings", "final", "checks", "rule", "candidates", "alpha", "notes", "remaining"}``."""
        return _plain({
            "base": self.base.to_dict(),
            "findings": [f.to_dict() for f in self.findings],
            "final": self.final.to_dict(),
            "checks": [c.to_dict() for c in self.checks],
            "rule": self.rule,
            "candidates": [[f.to_dict() for f in tried] for tried in self.candidates],
            "alpha": self.alpha,
            "notes": list(self.notes),
            "remaining": list(self.remaining),
            "provenance": provenance(self.base.flights),
        })

    def _repr_markdown_(self) -> str:  # Jupyter shows the summary, not the record
        return self.summary()

    def __repr__(self) -> str:
        return (f"Diagnosis({self.base.model.name!r}, {len(self.findings)} finding(s), base sd "
                f"{number(self.base.sd)}, final sd {number(self.final.sd)})")

    def to_json(self, path=None, *, indent: int = 2, overwrite: bool = False) -> str:
        """The diagnosis as strict JSON text (`freeflight._io.dumps`: non-finite numbers are
        null and listed under ``"non_finite"``); also written atomically to `path` when
        given. An existing file is replaced only with ``overwrite=True``; the file the
        flights were read from, never (`DataError`)."""
        from .._io import to_json

        return to_json(self.to_dict(), path, indent=indent, overwrite=overwrite,
                       inputs=[self.base.flights.source])
