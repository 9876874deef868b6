"""Starting values of `six-dof` and `six-dof-roll` from a range programme's data alone
(`six_dof_start`): drag from the times of flight, the angular motion's arms by a
matrix pencil and linear theory, the normal force from the swerve, the aliases of
arms that the stations sample too sparsely, and the roll's phase law.

Equations and conventions: `freeflight.models.six_dof` and docs/range.md.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from .. import _policy as policy
from .._interpolate import spline_coefficients
from .._start import matrix_pencil, mode_amplitudes
from . import _range

DEG = _range.DEG


def six_dof_start(model, flights, fixed):
    """Starting values from the data of each shot (no guess):

    - drag, ``t0`` and ``u0`` from a quadratic fit of the time of arrival
      (`_range.time_of_flight_start`);
    - the angular motion as two rotating modes of ``xi = psi + i theta`` (gravity's
      turn of the path removed): their exponents by a matrix pencil per shot, then
      the median over the shots (the exponents per unit distance depend on the spin
      per unit distance and the static moment, which a programme's shots share; the
      median passes over a shot whose motion is too small for its own pencil); each
      shot's initial angles and rates from a linear fit at those exponents. Linear
      theory's ``phi_f phi_s = M`` and ``phi_f + phi_s = -P`` give Cma and the spin,
      the sum of the damping rates the damping (Cmq, after the normal force's share);
    - the normal force from the swerve: ``y'' = k_N (psi - psi_path)``, ``z'' = g/u^2 -
      k_N (theta - theta_path)``, ``k_N = rho S CNa / (2 m)``, a linear fit of the
      positions against the twice-integrated angles;
    - ``y0``, ``z0``, ``v0``, ``w0`` from the same fits; CX2, CYpa, Cnpa and Clp start
      at 0 (small effects; the fit's first corrections find them);
    - stations too sparse for the fast arm (fewer than two a cycle) show it at an
      alias, ``l + 2 pi i k / spacing``: the pencil's pair and its aliases
      (`_alias_pairs`) are each taken through linear theory and the swerve fit, and
      aliases whose fits beat the pencil's by `ALIAS_CHI2` replace it. Where the
      data give the rifling's ``twist`` (a column, calibers per turn), the best pair
      that agrees with its spin wins; else, with several such aliases, each is
      fitted in full and the best fit is the start (`_judged`);
    - with a roll channel (`six-dof-roll`), each shot's ``phi0``, spin and the spin
      damping Clp from the roll angles' phase law (`_roll`).

    Shared coefficients are the medians over the shots; a Mach law starts flat at
    that value.
    """
    shots = [s for s in (_guarded(_timed, f) for f in flights) if s is not None]
    if not shots:
        return {}
    pencils = [s["modes"] for s in shots if s.get("modes") is not None]
    if not pencils:
        return _assemble(model, [{**s, **(_guarded(_swerve, s) or {})} for s in shots])
    modes = np.median(np.real(pencils), axis=0) + 1j * np.median(np.imag(pencils), axis=0)
    spacing = np.median([np.median(np.diff(s["angles"][0])) for s in shots if s.get("angles") is not None])
    pairs = _alias_pairs(modes, spacing)
    rate = _twist_rate(shots)
    fitted = [_at_modes(shots, pair) for pair in pairs]
    chi2 = _chi2(fitted)
    if rate is not None:  # the measured or rifled spin: the best of the aliases that agree with it
        agree = [i for i, pair in enumerate(pairs) if abs(float(np.sum(pair.imag)) + rate) <= TWIST_AGREES * abs(rate)]
        if agree:
            best = min(agree, key=lambda i: chi2[i])
            return _assemble(model, [_rolled(model, {**shot, **_rifled_spin(shot)}) for shot in fitted[best]])
    better = [i for i in np.argsort(chi2) if chi2[i] < chi2[0] - ALIAS_CHI2]
    candidates = [_assemble(model, [_rolled(model, shot) for shot in fitted[i]])
                  for i in (better[: policy.CANDIDATES] or [0])]
    return _judged(model, flights, fixed, candidates) if len(candidates) > 1 else candidates[0]


def _twist_rate(shots):
    """Linear theory's gyroscopic rate ``P = (Ix / Iy) p / u = (Ix / Iy) 2 pi / (twist
    d)`` (rad/m), the median over the shots whose data give the rifling's ``twist``
    (calibers per turn, positive right-handed); None where no shot gives it."""
    rates = [2.0 * math.pi * s["k"]["Ix"] / (s["k"]["Iy"] * s["twist"] * s["k"]["diameter"])
             for s in shots if np.isfinite(s.get("twist", np.nan))]
    return float(np.median(rates)) if rates else None


def _rifled_spin(shot):
    """The spin at the muzzle from the rifling, ``p0 = 2 pi u0 / (twist d)``, where the
    shot gives its twist."""
    if not np.isfinite(shot.get("twist", np.nan)):
        return {}
    return {"p0": 2.0 * math.pi * shot["u0"] / (shot["twist"] * shot["k"]["diameter"])}


#: The roll search (`_roll`): the spin per unit distance within this fraction of
#: the estimate (and within half the stations' alias spacing ``pi / spacing``: the
#: stations sample a roll rate and the rate ``2 pi / spacing`` away alike), and its
#: change along the range (drag and spin damping together) up to this fraction.
ROLL_RATE_WITHIN = 0.05
ROLL_CHANGE_WITHIN = 0.5

#: The least coherence ``|mean exp(i (phi - phase))|`` of a roll search's best phase
#: law that is taken for the roll's: 0.9 is a phase scatter of 0.46 rad (26 deg, far
#: above a pin's reading), while a law through noise at ~10^6 trials reaches ~0.7 at
#: 25 stations.
ROLL_COHERENCE = 0.9


def _rolled(model, shot):
    """`shot` with its roll's start (`_roll` about its spin estimate): ``phi0``, the
    spin ``p0`` and the spin damping ``Clp``, where the model has a roll and the
    roll's phase law is coherent."""
    if "phi0" not in model.initial_names or not np.isfinite(shot.get("p0", np.nan)) or not shot["p0"]:
        return shot
    found = _guarded(_roll, shot, shot["p0"] / shot["u0"])
    if found is None or found["coherence"] < ROLL_COHERENCE:
        return shot
    if found["aliased"]:
        warnings.warn(f"shot {shot['flight']!r}: the roll stations are up to {found['spacing']:.3g} m apart, in which "
                      f"the body turns {found['turns']:.3g} times: spins {100 * found['alias']:.2g}% apart read the same "
                      f"roll there, and the start knows the spin to {100 * ROLL_RATE_WITHIN:g}% only, so the fit may "
                      "end at an alias (fit six-dof without phi, or give stations closer together)", stacklevel=2)
    return {**shot, **{n: found[n] for n in ("p0", "phi0", "Clp") if np.isfinite(found.get(n, np.nan))}}


def _roll(shot, omega):
    """The roll's phase law ``phi = phi0 + a s + b s^2`` (``s = x / L``, L the last
    roll station) of most coherence ``|mean exp(i (phi - a s - b s^2))|``: the
    rate ``a / L`` within `ROLL_RATE_WITHIN` of `omega` (rad/m) and half the
    stations' alias spacing (the roll alias nearest `omega`), its change ``c = 2 b /
    (a L)`` (per m; ``omega(x) = omega0 exp(c x)``) within `ROLL_CHANGE_WITHIN` over
    the range; a grid (a matrix product), then a finer one about its best. ``c =
    kappa + k``: the spin damping ``kappa = rho S d^2 Clp / (2 Ix)`` and the drag's
    slowing ``k``. Returns the coherence, ``omega`` = a / L, ``p0 = omega u0``,
    ``phi0`` (deg), Clp, and whether the stations alias the roll within the search
    (``aliased``, with the ``spacing``, the ``turns`` between stations and the
    ``alias`` spacing of spins, relative)."""
    x, phi = _series(shot["flight_data"], "phi")
    if len(x) < 4:
        return None
    k, u0 = shot["k"], shot["u0"]
    length = float(x[-1])
    s = x / length
    z = np.exp(1j * phi * DEG)
    spacing = float(np.max(np.diff(x)))
    band = math.pi / spacing  # half the roll rates' alias spacing
    area = _range.reference_area(k["diameter"])
    a_half = max(min(ROLL_RATE_WITHIN * abs(omega), band), 1e-3) * length
    b_half = ROLL_CHANGE_WITHIN * abs(omega) * length / 2.0 + 2.0 * math.pi
    slowing = k["rho"] * area * shot["CX0"] / (2.0 * k["mass"])
    a_mid, b_mid = omega * length, slowing * omega * length**2 / 2.0

    def best_of(a_grid, b_grid):
        power = np.abs((np.exp(-1j * np.outer(b_grid, s**2)) * z) @ np.exp(-1j * np.outer(s, a_grid))) / len(s)
        j, i = np.unravel_index(int(np.argmax(power)), power.shape)
        return a_grid[i], b_grid[j]

    a, b = best_of(a_mid + np.arange(-a_half, a_half + 0.25, 0.25), b_mid + np.arange(-b_half, b_half + 1.0, 1.0))
    a, b = best_of(a + np.linspace(-0.25, 0.25, 51), b + np.linspace(-1.0, 1.0, 41))
    total = np.mean(z * np.exp(-1j * (a * s + b * s**2)))
    rate = a / length
    change = 2.0 * b / (a * length) if abs(a) > 2.0 * math.pi else np.nan
    clp = (change - slowing) * 2.0 * k["Ix"] / (k["rho"] * area * k["diameter"] ** 2)
    return {"coherence": float(np.abs(total)), "omega": rate, "p0": rate * u0,
            "phi0": float(np.angle(total)) / DEG, "Clp": clp, "aliased": band < ROLL_RATE_WITHIN * abs(omega),
            "spacing": spacing, "turns": abs(rate) * spacing / (2 * math.pi),
            "alias": 2.0 * band / max(abs(rate), 1e-12)}


_JUDGING = []  # set while `_judged` fits: the inner fits' own starts do not judge again

#: Corrections each alias's fit may take in `_judged` (the right alias converged in
#: 46-51 in the programmes measured; a wrong one may wander for hundreds).
JUDGE_STEPS = 100


def _judged(model, flights, fixed, candidates):
    """Of several alias candidates, the solution of the one whose own fit fits the
    data best: aliases that the stations sample alike part only in the nonlinear
    motion (the arms' frequencies drift apart as the shot slows), which linear
    theory does not see but a fit does. Each candidate is fitted in full (up to
    `JUDGE_STEPS` corrections; the first fit's per-channel sigmas, where it
    estimates them, are the others' known ones; converged fits only) and scored by
    ``sum_c n_c log(SSR_c / n_c)`` over the channels c (the likelihood with each
    channel's noise its own, whatever weights the fits chose); the candidates as
    they are where none converges. A warning says what was chosen, and by how much."""
    if _JUDGING:
        return candidates
    scored, noise = [], None
    for start in candidates:
        result = _inner_fit(model, flights, fixed, start, noise=noise, max_iterations=JUDGE_STEPS)
        if result is None:
            continue
        if noise is None and result.noise_model == "per-channel":  # estimated once: the others' are known
            noise = dict(result.noise)
        if result.converged:
            scored.append((_channel_likelihood(result), result))
    if not scored:
        return candidates
    scored.sort(key=lambda pair: pair[0])
    margin = scored[1][0] - scored[0][0] if len(scored) > 1 else np.inf
    spin = np.median([v for k, v in scored[0][1].values.items() if k.startswith("p0")])
    warnings.warn(f"the stations sample the fast arm of the angular motion fewer than two times a cycle: the start "
                  f"chose among {len(candidates)} aliases of it by fitting each ({len(scored)} converged; the best, "
                  f"spin {spin:.4g} rad/s, ahead by {margin / 2:.3g} in log-likelihood"
                  f"{'' if margin > 20 else ', which is not decisive'}); a 'twist' column (calibers per turn) decides it",
                  stacklevel=2)
    return {k: v for k, v in scored[0][1].values.items() if k in scored[0][1].free}


def _inner_fit(model, flights, fixed, start, **options):
    """A fit of the start's own (`_judged`) from `start` alone: no integration
    check, no warnings, no start of its own. None where it fails."""
    from .._data import Flights
    from .._errors import FreeflightError
    from .._fit import fit

    fixed = dict(fixed)
    freed = tuple(k for k in model.held if k not in fixed)
    _JUDGING.append(True)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return fit(model, Flights(list(flights)), fix=fixed, free=freed, guess=start, restart=False,
                       check_integration=False, **options)
    except (FreeflightError, ArithmeticError, ValueError, np.linalg.LinAlgError):
        return None
    finally:
        _JUDGING.pop()


def _channel_likelihood(result) -> float:
    """``sum_c n_c log(SSR_c / n_c)`` of a fit's residuals in each channel's units."""
    score = 0.0
    for channel in result.model.channel_names:
        r = np.concatenate([np.asarray(per[channel], dtype=float) for per in result.residuals.values()
                            if channel in per])
        r = r[np.isfinite(r)]
        if len(r):
            score += len(r) * np.log(max(float(np.sum(r**2)), 1e-300) / len(r))
    return score


#: Multiples of the stations' sampling frequency (2 pi / spacing) by which
#: `_alias_pairs` shifts each mode of the pencil.
ALIAS_SHIFTS = (-1, 0, 1)

#: Alias pairs replace the pencil's pair as start candidates only where their modal
#: and swerve fits beat the pencil's by more than this chi-square (`_chi2`): on
#: well-sampled stations every alias fits the angles alike, and the fit's own
#: ranking must not choose among them by noise.
ALIAS_CHI2 = 25.0

#: A pair of modes agrees with a measured or rifled spin where linear theory's ``P =
#: -(phi_f + phi_s)`` lies within this fraction of the spin's (`_twist_rate`,
#: `_roll_rate`): the spin at the muzzle is the twist's within a few per cent, a
#: neighbouring alias is off by the stations' sampling frequency.
TWIST_AGREES = 0.1


def _alias_pairs(modes, spacing):
    """The pencil's pair of modes first, then its aliases: stations ``spacing`` apart
    sample ``exp(l x)`` and ``exp((l + 2 pi i k / spacing) x)`` alike, so a fast arm
    of less than two stations a cycle shows at a frequency it does not have (its
    alias in the band the stations resolve). Pairs whose modes coincide are dropped."""
    shift = 2j * math.pi / spacing
    pairs = [modes]
    for k0 in ALIAS_SHIFTS:
        for k1 in ALIAS_SHIFTS:
            pair = modes + shift * np.array([k0, k1])
            if (k0, k1) != (0, 0) and abs(pair[0].imag - pair[1].imag) > 1e-3 * abs(shift):
                pairs.append(pair[np.argsort(-np.abs(pair.imag))])
    return pairs


def _at_modes(shots, modes):
    """Every shot's linear-theory and swerve estimates (`_angular`, `_swerve`) at the
    shared `modes`, with the residuals of both fits."""
    out = []
    for shot in shots:
        shot = dict(shot)
        if shot.get("angles") is not None:
            shot.update(_guarded(_angular, shot, modes) or {})
        shot.update(_guarded(_swerve, shot) or {})
        out.append(shot)
    return out


def _chi2(candidates):
    """Each candidate's modal and swerve fits as one chi-square: each fit's sum of
    squares over the shots scaled by its least over the candidates (its noise
    estimated by the best candidate) and weighted by its number of values."""
    def total(shots, key):
        values = [s.get(key, np.nan) for s in shots]
        return float(np.sum(values)) if values and np.all(np.isfinite(values)) else np.inf

    sums = np.array([[total(c, key) for key in ("angle_ssr", "swerve_ssr")] for c in candidates])
    counts = np.array([total(candidates[0], key) for key in ("angle_n", "swerve_n")])
    least = np.min(sums, axis=0)
    usable = np.isfinite(least) & (least > 0) & np.isfinite(counts)
    with np.errstate(invalid="ignore"):
        return np.sum(np.where(usable, counts * sums / np.where(usable, least, 1.0), 0.0), axis=1)


def _assemble(model, shots):
    """One start candidate from the shots' estimates: shared coefficients their
    medians, the rest per shot."""
    start = {}
    for name in ("CX0", "CNa", "Cma", "Cmq", "Clp"):
        values = [s[name] for s in shots if np.isfinite(s.get(name, np.nan))]
        if values:
            value = float(np.median(values))
            start.update({n: value for n in _names_of(model, name)})
    for name in ("CX2", "CYpa", "Cnpa", "Clp"):
        if not any(n in start for n in _names_of(model, name)):
            start.update({n: 0.0 for n in _names_of(model, name)})
    for s in shots:
        start.update({f"{n}[{s['flight']}]": s[n] for n in model.initial_names if n in s and np.isfinite(s[n])})
    return start


def _names_of(model, name):
    """The unknowns of coefficient `name` in `model`: itself or its Mach-law knot values."""
    if name in model.coefficients:
        return (name,)
    return tuple(c for c in model.coefficients if c.startswith(name + "_") and c[len(name) + 1:].isdigit())


def _guarded(function, *args):
    """`function(*args)`, or None where the numbers of absurd data fail: one shot's
    failure leaves the others' estimates."""
    try:
        return function(*args)
    except (ArithmeticError, ValueError, np.linalg.LinAlgError, KeyError):
        return None


def _series(flight, channel):
    if channel not in flight.columns:
        return np.zeros(0), np.zeros(0)
    values = flight.columns[channel]
    given = np.isfinite(values)
    return flight.x[given], values[given]


def _timed(flight):
    """One shot's time-of-flight start and, where the angles allow, its own pencil's
    two modes (fast first)."""
    x_t, t = _series(flight, "t")
    if len(x_t) < 4:
        return None
    constants = {n: flight.constant(n) for n in ("mass", "Ix", "Iy", "diameter", "rho")}
    t0, u0, cx0 = _range.time_of_flight_start(x_t, t, constants["mass"], constants["diameter"], constants["rho"])
    shot = {"flight": flight.name, "flight_data": flight, "k": constants, "t0": t0, "u0": u0, "CX0": cx0,
            "v0": 0.0, "w0": 0.0, "y0": 0.0, "z0": 0.0, "p0": 0.0, "theta0": 0.0, "psi0": 0.0, "dtheta0": 0.0,
            "dpsi0": 0.0, "angles": None, "modes": None,
            "twist": flight.constant("twist") if "twist" in flight.columns else np.nan}
    x_a, theta = _series(flight, "theta")
    x_b, psi = _series(flight, "psi")
    both = np.intersect1d(x_a, x_b)
    if len(both) >= 8:
        path_turn = _range.G * both / u0**2 / DEG  # gravity turns the path down (deg)
        xi = np.interp(both, x_b, psi) + 1j * (np.interp(both, x_a, theta) + path_turn)
        shot["angles"] = (both, xi)
        exponents = _guarded(matrix_pencil, *_uniform(both, xi), 3)
        if exponents is not None and np.all(np.isfinite(exponents)):
            constant = int(np.argmin(np.abs(exponents)))
            modes = np.array([exponents[j] for j in range(3) if j != constant])
            modes = _best_pair(both, xi, modes)
            shot["modes"] = modes[np.argsort(-np.abs(modes.imag))]
    return shot


#: The grid on which `_best_pair` searches the second mode: frequencies (fractions of
#: the anchor's) and damping rates (1/m).
PAIR_FREQUENCIES = np.linspace(-1.0, 1.0, 201)
PAIR_DAMPINGS = np.linspace(0.0, 0.05, 11)


def _best_pair(x, xi, modes):
    """The two modes of the angular motion, robust to a pencil that misses the weaker
    one (a shot whose slow arm is small next to the noise): each pencil mode in turn
    is the anchor, the other is searched on a grid of frequencies (up to the
    anchor's, either sense) and damping rates, the amplitudes of the anchor, the
    searched mode and a constant fitted linearly; the pair of least residual wins
    (the pencil's own pair among them)."""
    best, best_ssr = modes, _pair_ssr(x, xi, modes[None])[0]
    for anchor in modes:
        grid = (-PAIR_DAMPINGS[:, None] + 1j * abs(anchor.imag) * PAIR_FREQUENCIES[None, :]).ravel()
        grid = grid[np.abs(grid.imag - anchor.imag) > 0.05 * abs(anchor.imag)]
        grid = grid[np.abs(grid.imag) > 1e-3 * abs(anchor.imag)]
        pairs = np.stack([np.full(grid.shape, anchor), grid], axis=1)
        ssr = _pair_ssr(x, xi, pairs)
        k = int(np.argmin(ssr))
        if ssr[k] < best_ssr:
            best, best_ssr = pairs[k], ssr[k]
    return best


def _pair_ssr(x, xi, pairs):
    """Residual sums of squares of `xi` against ``a exp(l1 x) + b exp(l2 x) + c`` for
    every pair ``(G, 2)`` of exponents (normal equations, all pairs at once)."""
    u = x - x[0]
    basis = np.concatenate([np.exp(pairs[:, None, :] * u[None, :, None]), np.ones((len(pairs), len(u), 1))], axis=2)
    gram = np.einsum("gsi,gsj->gij", basis.conj(), basis)
    rhs = np.einsum("gsi,s->gi", basis.conj(), xi)
    with np.errstate(all="ignore"):
        coef = np.linalg.solve(gram + 1e-12 * np.eye(3), rhs[..., None])[..., 0]
    fitted = np.einsum("gsi,gi->gs", basis, coef)
    ssr = np.sum(np.abs(xi[None, :] - fitted) ** 2, axis=1)
    return np.where(np.isfinite(ssr), ssr, np.inf)


def _angular(shot, modes):
    """Linear theory of the angular motion (McCoy ch. 10, in distance) at the shared
    `modes`: Cma, Cmq (moment share), the spin, and the shot's initial angles and rates
    from the amplitudes of the two modes and a constant."""
    k, u0 = shot["k"], shot["u0"]
    iy, ix, d, rho = k["Iy"], k["Ix"], k["diameter"], k["rho"]
    area = _range.reference_area(d)
    frequencies, dampings = modes.imag, -modes.real  # rad/m; 1/m, > 0 decaying
    x, xi = shot["angles"]
    exponents = np.concatenate([modes, [0.0]])
    amplitudes = mode_amplitudes(x, xi, exponents)
    angle_ssr = float(np.sum(np.abs(xi - np.exp(np.outer(x, exponents)) @ amplitudes) ** 2))
    xi0 = amplitudes.sum()
    dxi0 = (amplitudes[:2] * modes).sum()
    cmq_moment = -2.0 * iy * float(np.sum(dampings)) / (rho * area * d**2)
    return {"Cma": 2.0 * iy * float(np.prod(frequencies)) / (rho * area * d),  # phi_f phi_s = M
            "p0": -float(np.sum(frequencies)) * u0 * iy / ix,  # phi_f + phi_s = -P
            "Cmq_moment": cmq_moment, "psi0": float(xi0.real), "theta0": float(xi0.imag),
            "dpsi0": float(dxi0.real), "dtheta0": float(dxi0.imag) - _range.G / u0**2 / DEG,
            "xi": (amplitudes, modes), "angle_ssr": angle_ssr,
            "angle_n": 2 * len(x)}


def _uniform(x, values):
    """``(x - x0, values)`` on equally spaced stations: the data as they are where the
    stations are (within 1% of a spacing), else a cubic spline through them (a
    range's stations carry a few samples per fast cycle: linear interpolation would
    lose it)."""
    spacing = np.diff(x)
    uniform = np.linspace(x[0], x[-1], len(x))
    if np.max(np.abs(x - uniform)) <= 0.01 * np.mean(spacing):
        return x - x[0], values
    index = np.clip(np.searchsorted(x, uniform, side="right") - 1, 0, len(x) - 2)
    dx = uniform - x[index]
    parts = []
    for component in (values.real, values.imag):
        a, b, c, d = spline_coefficients(x, component)[index].T
        parts.append(a + dx * (b + dx * (c + dx * d)))
    return uniform - x[0], parts[0] + 1j * parts[1]


def _swerve(shot):
    """``y0, v0, z0, w0`` and CNa from the positions against the doubly integrated
    angles of the modal fit (`_angular`); then Cmq, the damping rates less the normal
    force's share ``rho S (CNa - CX0) / (2 m)``."""
    flight, u0, k = shot["flight_data"], shot["u0"], shot["k"]
    m, rho, area = k["mass"], k["rho"], _range.reference_area(k["diameter"])
    found = {}
    x_y, y = _series(flight, "y")
    x_z, z = _series(flight, "z")
    modal = shot.get("xi")

    def double_integral(x, component):
        if modal is None:
            return np.zeros_like(x)
        amplitudes, modes = modal
        # twice integrated from 0: sum a_j exp(l_j x) over the oscillating modes (the mean is the path)
        value = np.sum([a * (np.exp(l * x) - 1.0 - l * x) / l**2 for a, l in zip(amplitudes[:2], modes)], axis=0)
        return (value.real if component == "y" else value.imag) * DEG

    rows, targets = [], []
    for channel, xs, values, sign in (("y", x_y, y, 1.0), ("z", x_z, z, -1.0)):
        if len(xs) < 4:
            continue
        drop = _range.G * xs**2 / (2 * u0**2) if channel == "z" else np.zeros_like(xs)
        design = np.zeros((len(xs), 5))
        offset = 0 if channel == "y" else 2
        design[:, offset] = 1.0
        design[:, offset + 1] = xs
        design[:, 4] = sign * double_integral(xs, channel)
        rows.append(design)
        targets.append(values - drop)
    if not rows:
        return found
    design, target = np.concatenate(rows), np.concatenate(targets)
    used = np.any(design != 0, axis=0)
    solution = np.zeros(5)
    solution[used] = np.linalg.lstsq(design[:, used], target, rcond=None)[0]
    found.update(swerve_ssr=float(np.sum((design @ solution - target) ** 2)), swerve_n=len(target))
    found.update({"y0": solution[0], "v0": solution[1] * u0, "z0": solution[2], "w0": solution[3] * u0})
    if used[4] and modal is not None:
        found["CNa"] = float(2.0 * m * solution[4] / (rho * area))
        if "Cmq_moment" in shot:  # the lift's share of the damping rates
            found["Cmq"] = shot["Cmq_moment"] + k["Iy"] / (m * k["diameter"] ** 2) * (found["CNa"] - shot["CX0"])
    elif "Cmq_moment" in shot:
        found["Cmq"] = shot["Cmq_moment"]
    return found
