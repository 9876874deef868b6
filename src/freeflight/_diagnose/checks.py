"""Residual checks: what a careful reviewer looks at before believing a fit.

Every check is run per flight and channel on the residuals r = measured - fitted at
the measured stations, and tests one way in which r differs from independent noise of
one size. Each gives a p-value under that null hypothesis; a check is *flagged* when
its p-value is below alpha / (number of checks), a Bonferroni bound, so a correctly
specified model flags nothing in all but a fraction alpha of data sets.

- ``sd``: this flight's (or channel's) residual variance against the others pooled
  (F-test, one-sided: larger).
- ``bias``: the mean residual (t-test, two-sided).
- ``runs``: runs of equal sign (Wald-Wolfowitz, normal approximation, two-sided).
- ``ljung-box``: autocorrelation at lags 1..h, h = min(10, n // 5), in station order
  (chi-square with h degrees of freedom).
- ``phase-drift``: a timing error that grows along the path, the signature of a
  frequency mismatch (the paper's run 582: the fit leads the data early and lags it
  late). A small shift tau(x) of the motion gives r ~ -f'(x) tau(x), f' the slope of
  the fitted channel; r is regressed on f' and f' u (u the station position scaled to
  [-1, 1]) and the coefficient of f' u is t-tested.
- ``period-drift``: a timing error growing quadratically, the signature of a period
  that changes along the path (density or speed change): the coefficient of
  f' (u^2 - 1/3) in a regression on f', f' u and f' (u^2 - 1/3).
- ``amplitude``: residual size growing with the local amplitude of the motion,
  A^2 = f^2 + (f'/omega)^2 (omega the fit's mean angular frequency): the signature
  of a missing nonlinear term (correlation of r^2 with A^2, one-sided t-test).
- ``roll-frequency`` (models with a roll rate): residual content at the roll angle
  phi(x) = p x (+ p1 x^2 / 2): regression on cos phi, sin phi, F-test with 2 degrees
  of freedom.
- ``outlier``: the largest whitened residual against a robust scale of the others
  (1.4826 x their median absolute deviation), Sidak-corrected over the stations: a
  gross error at one station (a misread film, a timer fault).
- ``station`` (one per channel, flights that share stations): at every station
  measured on three or more flights, the mean of the flights' residuals there, each
  divided by its flight's robust scale, times sqrt(flights); the largest of them,
  Sidak-corrected over the stations: an offset that one station puts on every flight
  (a station's survey or timing error), which no per-flight check sees.

The slope f' comes from the fitted motion integrated on a fine grid (`FitResult.predict`).

**Colored residuals.** Neighbouring residuals are often correlated (colored noise,
or model error); a test that assumes independence then flags the correlation itself.
The regression checks (``bias``, ``phase-drift``, ``period-drift``,
``roll-frequency``) are generalised least squares: the noise left after the check's
own regression gets an AR model by BIC (`freeflight._statistics.series_correlation`)
and the regression is whitened by it, so colored noise widens the test while the
structure the check looks for, removed before the noise is estimated, is not taken
for noise. ``sd``, ``runs``, ``ljung-box`` and ``amplitude`` look at the residuals
whitened by the fit's own residual model (`FitResult.residual_correlation`, pooled
over the flights): structure beyond the noise the fit allows for. With white
residuals every check is the independent-noise one.
"""

from __future__ import annotations

import math

import numpy as np

from .._errors import FreeflightError
from .._statistics import series_correlation, stated_sigma_test, variance_inflation, whiten
from .findings import Check
from .stats import chi2_sf, f_sf, normal_sf, t_sf, t_two_sided

#: Fewest measured stations of one flight and channel for the checks to run.
MIN_STATIONS = 8
#: Points of the fine grid on which the fitted motion is differentiated.
GRID_POINTS = 2049


def residual_checks(result, alpha: float = 0.01) -> tuple[Check, ...]:
    """Every check of every flight and channel of `result` (a `FitResult`), flagged
    at the family-wise level `alpha`."""
    raw = []  # (name, flight, channel, statistic, p, text)
    innovations = whitened_residuals(result)
    for flight in result.flights:
        slopes = _slopes(result, flight)
        for channel in result.model.channel_names:
            measured = np.isfinite(result.residuals[flight.name][channel])
            if measured.sum() < MIN_STATIONS:
                continue
            x = flight.x[measured]
            r = np.asarray(result.residuals[flight.name][channel])[measured]
            fitted = np.asarray(result.fitted[flight.name][channel])[measured]
            e = innovations[flight.name][channel]
            where = f"{flight.name} {channel}"
            found = [_sd(result, innovations, flight.name, channel, e, where), _bias(r, where), _runs(e, where),
                     _ljung_box(e, where)]
            if slopes is not None:
                grid, dense, slope = slopes[0], slopes[1][channel], slopes[2][channel]
                slope_at = np.interp(x, grid, slope)
                found += [_phase_drift(x, r, slope_at, dense, slope, where),
                          _period_drift(x, r, slope_at, where),
                          _amplitude(fitted, e, slope_at, dense, slope, where)]
            found.append(_roll_frequency(result, flight.name, x, r, where))
            found.append(_outlier(x, e, where))
            raw += [(c[0], flight.name, channel, *c[1:]) for c in found if c is not None]
    for channel in result.model.channel_names:
        check = station_offset(result, channel)
        if check is not None:
            raw.append((check[0], ALL_FLIGHTS, channel, *check[1:4]))
    bound = alpha / max(len(raw), 1)
    return tuple(
        Check(name, flight, channel, float(statistic), float(p), bool(p < bound),
              text + ("" if p >= bound else " (flagged)"))
        for name, flight, channel, statistic, p, text in raw
    )


#: The `Check.flight` of a check over every flight (``station``).
ALL_FLIGHTS = "all flights"
#: Fewest flights measured at a station for the ``station`` check to use it.
STATION_FLIGHTS = 3


def _robust_scale(r) -> float:
    """The RMS of `r` without its gross errors (beyond 3.5 x 1.4826 x the median
    absolute deviation): as efficient as the RMS for Gaussian noise (the MAD alone,
    of 20 residuals, scatters by ~27% and made these checks flag noise), and blind to
    the one station a check looks for."""
    mad = 1.4826 * float(np.median(np.abs(r - np.median(r))))
    kept = r[np.abs(r - np.median(r)) <= 3.5 * mad] if mad > 0 else r
    return float(np.sqrt(np.mean(kept**2))) if kept.size else 0.0


def _sidak(p_one: float, count: int) -> float:
    """``1 - (1 - p_one)^count``, accurate for small `p_one`."""
    return float(-np.expm1(count * np.log1p(-min(p_one, 1.0 - 1e-16))))


def _outlier(x, e, where):
    if e.size < MIN_STATIONS:
        return None
    scale = _robust_scale(e)
    if not scale > 0:
        return None
    deviation = np.abs(e) / scale
    k = int(np.argmax(deviation))
    m = float(deviation[k])
    p = _sidak(2.0 * t_sf(m, e.size - 1), e.size)  # the scale is estimated: Student's t
    return ("outlier", m, p, f"{where}: station x = {x[k]:.4g} lies {m:.3g} sds from the fit (p = {_p(p)})"
            f"{': a gross error at one station (a reading, timing or survey error)' if p < 0.01 else ''}")


def station_offset(result, channel):
    """``(name, statistic, p, text, x, mean, stations)`` of the ``station`` check of
    `channel` (module docstring), or None where fewer than `STATION_FLIGHTS` flights
    share a station. ``mean`` is the mean residual at station ``x`` in the channel's
    unit, ``stations`` the number of shared stations looked at."""
    by_station: dict[float, list] = {}
    dof = 0
    for flight in result.flights:
        values = np.asarray(result.residuals[flight.name][channel], dtype=float)
        measured = np.isfinite(values)
        if measured.sum() < MIN_STATIONS:
            continue
        scale = _robust_scale(values[measured])
        if not scale > 0:
            continue
        dof += int(measured.sum()) - 1
        for x, r in zip(np.asarray(flight.x)[measured], values[measured]):
            by_station.setdefault(float(x), []).append((r / scale, r))
    shared = {x: v for x, v in by_station.items() if len(v) >= STATION_FLIGHTS}
    if not shared:
        return None
    scores = {x: abs(np.mean([z for z, _ in v])) * math.sqrt(len(v)) for x, v in shared.items()}
    x = max(scores, key=scores.get)
    m = float(scores[x])
    p = _sidak(2.0 * t_sf(m, max(dof, 1)), len(shared))
    mean = float(np.mean([r for _, r in shared[x]]))
    text = (f"{channel} at station x = {x:.4g}: the residuals of the {len(shared[x])} flights measured there share "
            f"an offset of {mean:+.3g} (z = {m:.3g} over {len(shared)} shared stations, p = {_p(p)})"
            f"{': a survey or timing error of that station' if p < 0.01 else ''}")
    return ("station", m, p, text, x, mean, len(shared))


def whitened_residuals(result) -> dict:
    """``{flight: {channel: whitened residuals at the measured stations}}`` of
    `result` (its own residuals where its residual model is white)."""
    out = {}
    for flight in result.flights:
        out[flight.name] = {}
        for channel in result.model.channel_names:
            values = np.asarray(result.residuals[flight.name][channel])
            out[flight.name][channel] = whiten(values[np.isfinite(values)],
                                               result.residual_correlation.get(channel, (1.0,)))
    return out


def _slopes(result, flight):
    """``(grid, {channel: fitted on grid}, {channel: d fitted / dx on grid})``, or None
    where the fitted motion cannot be integrated."""
    try:
        dense = result.predict(flight.name, np.linspace(0.0, float(flight.x[-1]), GRID_POINTS))
    except (FreeflightError, ArithmeticError, ValueError):
        return None
    grid = dense["x"]
    channels = result.model.channel_names
    if not all(np.all(np.isfinite(dense[c])) for c in channels):
        return None
    return grid, {c: dense[c] for c in channels}, {c: np.gradient(dense[c], grid) for c in channels}


def _p(value) -> str:
    return f"{value:.2g}"


def _sd(result, innovations, flight, channel, r, where):
    others = [innovations[f.name][channel] for f in result.flights if f.name != flight]
    label = "the other flights"
    if not others:  # a single flight: against its other channels
        others = [innovations[flight][c] for c in result.model.channel_names if c != channel]
        label = "the other channels"
    pooled = np.concatenate(others) if others else np.zeros(0)
    if pooled.size < 2:
        return None
    own, rest = float(np.mean(r**2)), float(np.mean(pooled**2))
    if rest == 0:
        return None
    ratio = own / rest
    p = f_sf(ratio, r.size, pooled.size)
    return ("sd", ratio, p, f"{where}: residual RMS {math.sqrt(own):.3g} against {math.sqrt(rest):.3g} for "
            f"{label} (variance ratio {ratio:.2f}, p = {_p(p)})")


def _bias(r, where):
    fit = _regression_t([np.ones(r.size)], r, 0)
    if fit is None:
        return None
    t, coef, dof = fit
    p = t_two_sided(t, dof)
    return ("bias", t, p, f"{where}: mean residual {coef[0]:+.3g} (t = {t:.2f}, p = {_p(p)}), "
            f"{'an offset of the channel or a trim not modelled' if p < 0.05 else 'no offset'}")


def _runs(r, where):
    signs = np.sign(r[r != 0])
    n_pos, n_neg = int((signs > 0).sum()), int((signs < 0).sum())
    n = n_pos + n_neg
    if n_pos == 0 or n_neg == 0 or n < 3:
        return None
    runs = 1 + int(np.sum(signs[1:] != signs[:-1]))
    mean = 2.0 * n_pos * n_neg / n + 1.0
    variance = 2.0 * n_pos * n_neg * (2.0 * n_pos * n_neg - n) / (n * n * (n - 1.0))
    if variance <= 0:
        return None
    z = (runs - mean) / math.sqrt(variance)
    p = min(1.0, 2.0 * normal_sf(abs(z)))
    kind = "fewer" if z < 0 else "more"
    return ("runs", z, p, f"{where}: {runs} runs of one sign where independent noise gives {mean:.1f} ({kind}; "
            f"z = {z:.2f}, p = {_p(p)})")


def _ljung_box(r, where):
    n = r.size
    lags = max(1, min(10, n // 5))
    centred = r - r.mean()
    denominator = float(centred @ centred)
    if denominator == 0:
        return None
    acf = np.array([centred[:-k] @ centred[k:] / denominator for k in range(1, lags + 1)])
    q = float(n * (n + 2) * np.sum(acf**2 / (n - np.arange(1, lags + 1))))
    p = chi2_sf(q, lags)
    return ("ljung-box", q, p, f"{where}: residual autocorrelation over lags 1..{lags} (lag-1 {acf[0]:+.2f}; "
            f"Q = {q:.3g}, p = {_p(p)})")


def _scaled_position(x):
    half = 0.5 * (x[-1] - x[0])
    return (x - 0.5 * (x[-1] + x[0])) / (half if half > 0 else 1.0)


def _whitened_regression(design, r, left):
    """``(design, r, correlation)``: `design` and `r` whitened by the noise the regression `left` (its residuals):
    an AR model by BIC (`series_correlation`), so that a regression check on colored
    noise is a generalised least-squares one; unchanged where that noise is white.
    The noise is estimated under the check's alternative (its columns removed), so
    the structure the check looks for is not taken for correlated noise."""
    correlation = series_correlation(left)
    return whiten(design, correlation), whiten(r, correlation), correlation


def _effective_dof(n, k, correlation) -> float:
    """Degrees of freedom of a regression check on noise of this `correlation`: the
    stations divided by the variance inflation of their mean (``1 + 2 sum rho``),
    less the `k` columns; ``n - k`` for white noise. The estimated correlation is
    uncertain, and the t-test of the whitened regression with ``n - k`` flagged 8 of
    40 AR(1) 0.9 null data sets at 120 stations."""
    return max(n / variance_inflation(correlation) - k, 1.0)


def _regression_t(columns, r, index):
    """t-statistic of coefficient `index` of the (generalised) least-squares fit of
    r on `columns` (`_whitened_regression`)."""
    design = np.column_stack(columns)
    n, k = design.shape
    if n <= k + 1:
        return None
    norms = np.linalg.norm(design, axis=0)
    if np.any(norms <= 1e-12 * max(norms.max(), 1e-300)):
        return None
    scaled = design / norms
    coef, _, rank, singular = np.linalg.lstsq(scaled, r, rcond=None)
    if rank < k or singular[-1] < 1e-8 * singular[0]:
        return None
    scaled, r, correlation = _whitened_regression(scaled, r, r - scaled @ coef)
    coef, _, rank, singular = np.linalg.lstsq(scaled, r, rcond=None)
    if rank < k or singular[-1] < 1e-8 * singular[0]:
        return None
    fitted = scaled @ coef
    variance = float(np.sum((r - fitted) ** 2)) / (n - k)
    if variance <= 0:
        return None
    inverse = np.linalg.inv(scaled.T @ scaled)
    t = coef[index] / math.sqrt(variance * inverse[index, index])
    return float(t), coef / norms, _effective_dof(n, k, correlation)


def _period(dense, slope):
    """The fit's mean period 2 pi / omega from the RMS of the motion and of its slope."""
    motion = np.sqrt(np.mean((dense - dense.mean()) ** 2))
    rate = np.sqrt(np.mean((slope - slope.mean()) ** 2))
    return 2 * math.pi * motion / rate if rate > 0 else math.inf


def _phase_drift(x, r, slope, dense, dense_slope, where):
    u = _scaled_position(x)
    fit = _regression_t([slope, slope * u], r, 1)
    if fit is None:
        return None
    t, coef, dof = fit
    p = t_two_sided(t, dof)
    shift = -2.0 * coef[1]  # change of tau (data delay, units of x) from first to last station
    period = _period(dense, dense_slope)
    degrees = 360.0 * shift / period if math.isfinite(period) else math.nan
    if shift > 0:
        story = "the fit lags the data at the early stations and leads it at the end: the data oscillate more slowly"
    else:
        story = "the fit leads the data at the early stations and lags it at the end: the data oscillate faster"
    return ("phase-drift", t, p, f"{where}: {story} than the fit (timing drift {abs(degrees):.0f} deg of phase "
            f"across the flight; t = {t:.2f}, p = {_p(p)})")


def _period_drift(x, r, slope, where):
    u = _scaled_position(x)
    fit = _regression_t([slope, slope * u, slope * (u**2 - 1.0 / 3.0)], r, 2)
    if fit is None:
        return None
    t, coef, dof = fit
    p = t_two_sided(t, dof)
    # tau'' = -2 c: a growing delay rate means a period that lengthens along the path.
    trend = "lengthens" if coef[2] < 0 else "shortens"
    return ("period-drift", t, p, f"{where}: the oscillation period {trend} along the path relative to the fit "
            f"(a density or speed change?; t = {t:.2f}, p = {_p(p)})")


def _amplitude(fitted, r, slope, dense, dense_slope, where):
    period = _period(dense, dense_slope)
    if not math.isfinite(period):
        return None
    omega = 2 * math.pi / period
    centred = fitted - np.mean(dense)
    amplitude2 = centred**2 + (slope / omega) ** 2
    a, b = amplitude2 - amplitude2.mean(), r**2 - np.mean(r**2)
    denominator = math.sqrt(float(a @ a) * float(b @ b))
    if denominator == 0:
        return None
    rho = float(a @ b) / denominator
    n = r.size
    t = rho * math.sqrt((n - 2) / max(1.0 - rho * rho, 1e-300))
    p = t_sf(t, n - 2)
    return ("amplitude", t, p, f"{where}: residual size against the amplitude of the motion (correlation of "
            f"r^2 with amplitude^2 {rho:+.2f}; p = {_p(p)}){': a nonlinear moment?' if p < 0.05 else ''}")


def _roll_frequency(result, flight, x, r, where):
    model = result.model
    rate = model.coefficient_with_role("roll-rate")
    if rate is None:
        return None
    values = result.values_of(flight)
    acceleration = model.coefficient_with_role("roll-acceleration")
    phase = values[rate] * x + (0.5 * values[acceleration] * x**2 if acceleration else 0.0)
    design = np.column_stack([np.cos(phase), np.sin(phase)])
    n = r.size
    if n <= 4:
        return None
    coef, *_ = np.linalg.lstsq(design, r, rcond=None)
    design, r, correlation = _whitened_regression(design, r, r - design @ coef)
    whitened_coef, *_ = np.linalg.lstsq(design, r, rcond=None)
    explained = design @ whitened_coef
    rest = float(np.sum((r - explained) ** 2))
    if rest <= 0:
        return None
    statistic = (float(explained @ explained) / 2.0) / (rest / (n - 2))
    p = f_sf(statistic, 2, _effective_dof(n, 2, correlation))
    return ("roll-frequency", statistic, p, f"{where}: residual at the roll frequency, amplitude "
            f"{np.hypot(*coef):.3g} (F = {statistic:.3g}, p = {_p(p)})"
            f"{': a trim or roll effect not modelled' if p < 0.05 else ''}")


def adequacy(result, alpha: float = 0.01, checks=None) -> tuple[str, ...]:
    """What the final fit of a diagnosis leaves unexplained, in data terms (empty
    when nothing): the residual checks of `result` that flag (which flight and
    channel, what signature, and where along the path its residuals are largest),
    an autocorrelation the residual model had to allow for (colored noise or smooth
    model error: the data do not tell which), and, with known sigmas, residuals
    larger than the stated noise (the chi-square test `stated_sigma_test`, which
    allows for that autocorrelation). `checks`: the residual checks of
    `result` at `alpha`, where already made."""
    out = []
    for check in residual_checks(result, alpha) if checks is None else checks:
        if check.flagged:
            where = "" if check.flight == ALL_FLIGHTS else f"; {_where_along(result, check.flight, check.channel)}"
            out.append(f"structure remains that no candidate explains: {check.text.replace(' (flagged)', '')}"
                       f"{where}")
    for channel, (order, lag1) in result.residual_model.items():
        if order > 0:
            out.append(f"the residuals of the final fit are autocorrelated along the stations in {channel} "
                       f"(AR({order}), lag-1 correlation {lag1:.2f}): colored noise or smooth model error that no "
                       f"candidate explains (the data do not tell which){_colored_where(result, channel)}; the tests "
                       "allowed for the correlation")
    chi_square = getattr(result, "chi_square", None)
    if chi_square is not None and not result.problem.noise.estimated:
        dof = max(result.n_observations - result.n_free, 1)
        _, p = stated_sigma_test(float(chi_square), dof, result.residual_correlation.values())
        if p < alpha:
            out.append(f"the residuals are larger than the stated noise (reduced chi-square {chi_square / dof:.3g}, "
                       f"p = {_p(p)}): a cause no candidate explains, or sigmas stated too small")
    return tuple(out)


def _colored_where(result, channel) -> str:
    """Which flight carries the autocorrelation of `channel`'s residuals (its share
    of the lag-1 products, its own lag-1 correlation, the trend its residuals carry
    along the path and where they are largest) when one flight carries more than
    half of it; empty otherwise (the correlation is spread over the flights)."""
    parts = {}
    for flight in result.flights.names:
        values = np.asarray(result.residuals[flight][channel], dtype=float)
        r = values[np.isfinite(values)]
        if r.size > 2:
            parts[flight] = (float(r[1:] @ r[:-1]), float(r @ r))
    total = sum(max(lag, 0.0) for lag, _ in parts.values())
    if len(parts) < 2 or not total > 0:
        return ""
    flight = max(parts, key=lambda f: parts[f][0])
    lag, power = parts[flight]
    if lag <= 0.5 * total:
        return ""
    values = np.asarray(result.residuals[flight][channel], dtype=float)
    measured = np.isfinite(values)
    x, r = np.asarray(result.flights[flight].x, dtype=float)[measured], values[measured]
    slope = np.polyfit(x, r, 1)[0] if np.ptp(x) > 0 else 0.0
    return (f"; {lag / total:.0%} of it in {flight} (lag-1 correlation {lag / power:.2f}), whose residuals drift by "
            f"{slope * np.ptp(x):+.3g} over the path and {_where_along(result, flight, channel)}")


def _where_along(result, flight, channel) -> str:
    """Where along the path the residuals of `flight` and `channel` are largest: the
    fifth of its measured stations with the largest mean square, as a sentence."""
    values = np.asarray(result.residuals[flight][channel])
    measured = np.isfinite(values)
    x, r = result.flights[flight].x[measured], values[measured]
    blocks = [b for b in np.array_split(np.arange(r.size), 5) if b.size]
    if len(blocks) < 2:
        return "too few stations to say where"
    power = [float(np.mean(r[b] ** 2)) for b in blocks]
    k = int(np.argmax(power))
    overall = float(np.mean(r**2))
    ratio = power[k] / overall if overall > 0 else math.nan
    return (f"its residuals are largest between x = {x[blocks[k][0]]:.4g} and {x[blocks[k][-1]]:.4g} "
            f"({ratio:.2g} times their mean square)")
