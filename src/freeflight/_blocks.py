"""The block-arrow structure of a joint fit, and least squares that exploit it.

In a fit of F flights every flight's residual rows (its stations and channels) depend
on the *shared* unknowns (those several flights use: the aerodynamic coefficients)
and on its *own* (its initial conditions, a coefficient of its own), never on another
flight's own unknowns. Ordering the columns shared first, the Jacobian is::

    J = [ Js_1  Jo_1                ]      Js_f (n, ps): flight f's rows, shared columns
        [ Js_2        Jo_2          ]      Jo_f (n, k):  its rows, its own columns
        [  ...              ...     ]
        [ Js_F                 Jo_F ]

and the damped normal equations ``(J^T J + lambda I) d = J^T r`` are solved by
eliminating each flight's own unknowns (the Schur complement, as bundle adjustment
does, e.g. Ceres Solver's DENSE_SCHUR)::

    A = sum_f Js_f^T Js_f + lambda I,   B_f = Js_f^T Jo_f,   C_f = Jo_f^T Jo_f + lambda I
    S = A - sum_f B_f C_f^-1 B_f^T
    S d_s = g_s - sum_f B_f C_f^-1 g_f,   d_f = C_f^-1 (g_f - B_f^T d_s)

in O(F n (ps + k)^2 + ps^3) instead of the dense O(F n p^2) with p = ps + F k. The
inverses are pseudo-inverses by eigendecomposition (eigenvalues below
``RANK_TOLERANCE`` of the largest count as zero): an unknown with a zero column (an
inert padding unknown) stays where it is, as with the dense minimum-norm solve. The
covariance of a fit comes from the same blocks (`inverse`): the shared block is
``S^-1``, the others follow.

Flights with fewer own unknowns than the most are padded with zero columns (index -1).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

#: Joint fits of at least this many flights are solved by blocks (measured in
#: benchmarks/b8_joint_fits.py: below it the dense solve is as fast).
MIN_FLIGHTS = 8
#: Eigenvalues below this fraction of the largest, times the matrix's size, are zero
#: (the resolution of normal equations: the dense SVD resolves singular values to
#: `freeflight._policy.RANK_TOLERANCE`, the eigenvalues here are their squares).
RANK_TOLERANCE = 1e-15


@dataclasses.dataclass(frozen=True)
class Blocks:
    """Which free unknowns are shared and which each flight owns (static: part of a
    compiled program's identity).

    - `shared`: indices of the unknowns that several flights use (or none);
    - `own`: per flight, the indices of its own unknowns, padded with -1 to a common count;
    - `rows`: residual rows per flight (stations x channels);
    - `shared_at`, `own_at`: per flight, where each shared and own unknown sits among
      the flight's local unknowns (a Jacobian in flight blocks,
      `freeflight._evaluate.Evaluation.local`), -1 where the flight does not use it.
    """

    shared: tuple[int, ...]
    own: tuple[tuple[int, ...], ...]
    rows: int
    shared_at: tuple[tuple[int, ...], ...] = ()
    own_at: tuple[tuple[int, ...], ...] = ()

    @property
    def n_flights(self) -> int:
        return len(self.own)

    @property
    def n_free(self) -> int:
        return len(self.shared) + sum(i >= 0 for row in self.own for i in row)

    @classmethod
    def of(cls, coefficient_slots, initial_slots, n_free: int, rows: int) -> "Blocks | None":
        """The blocks of a fit whose flights read ``concat(theta, fixed)`` at
        `coefficient_slots` and `initial_slots` ``(F, .)`` (`freeflight._parameters.Layout`),
        or None where blocks do not pay: fewer than `MIN_FLIGHTS` flights, or no
        unknown of a flight's own."""
        slots = np.concatenate([np.asarray(coefficient_slots), np.asarray(initial_slots)], axis=1)
        n_flights = slots.shape[0]
        if n_flights < MIN_FLIGHTS:
            return None
        users = [set() for _ in range(n_free)]
        for f, row in enumerate(slots):
            for i in row:
                if i < n_free:
                    users[i].add(f)
        shared = tuple(i for i in range(n_free) if len(users[i]) != 1)
        own = [[] for _ in range(n_flights)]
        for i in range(n_free):
            if len(users[i]) == 1:
                own[next(iter(users[i]))].append(i)
        k = max(len(o) for o in own)
        if k == 0:
            return None
        own = [o + [-1] * (k - len(o)) for o in own]

        def at(row, indices):
            where = {int(i): position for position, i in enumerate(row)}
            return tuple(where.get(i, -1) if i >= 0 else -1 for i in indices)

        return cls(shared, tuple(map(tuple, own)), int(rows), tuple(at(slots[f], shared) for f in range(n_flights)),
                   tuple(at(slots[f], own[f]) for f in range(n_flights)))

    # -- arrays (static, NumPy) ----------------------------------------------------------

    def _own_index(self) -> np.ndarray:
        return np.asarray(self.own, dtype=int).reshape(self.n_flights, -1)

    def probes(self) -> np.ndarray:
        """``(ps + k, p)``: a unit vector per shared unknown, then one vector per own
        position j with a 1 at every flight's j-th own unknown (their columns touch
        disjoint rows, so one product of the Jacobian gives them all)."""
        own = self._own_index()
        out = np.zeros((len(self.shared) + own.shape[1], self.n_free))
        out[np.arange(len(self.shared)), list(self.shared)] = 1.0
        for j in range(own.shape[1]):
            used = own[:, j][own[:, j] >= 0]
            out[len(self.shared) + j, used] = 1.0
        return out

    # -- the blocks of a Jacobian ---------------------------------------------------------

    def split(self, jacobian):
        """``(Js (F, n, ps), Jo (F, n, k))`` of a dense Jacobian ``(F n, p)``."""
        xp = jnp if isinstance(jacobian, jax.Array) else np
        own = self._own_index()
        per_flight = jacobian.reshape(self.n_flights, self.rows, jacobian.shape[-1])
        js = per_flight[:, :, np.asarray(self.shared, dtype=int)]
        jo = xp.take_along_axis(per_flight, np.maximum(own, 0)[:, None, :], axis=2)
        return js, xp.where((own >= 0)[:, None, :], jo, 0.0)

    def split_local(self, jacobian):
        """`split` of a Jacobian in flight blocks ``(F, n, K)``."""
        xp = jnp if isinstance(jacobian, jax.Array) else np

        def take(at):
            at = np.asarray(at, dtype=int).reshape(self.n_flights, -1)
            values = xp.take_along_axis(jacobian, np.maximum(at, 0)[:, None, :], axis=2)
            return xp.where((at >= 0)[:, None, :], values, 0.0)

        return take(self.shared_at), take(self.own_at)

    def from_probes(self, columns):
        """`split` from the products of the Jacobian with `probes` ``(ps + k, F n)``."""
        ps = len(self.shared)
        js = columns[:ps].reshape(ps, self.n_flights, self.rows).transpose(1, 2, 0)
        jo = columns[ps:].reshape(-1, self.n_flights, self.rows).transpose(1, 2, 0)
        return js, jo * (self._own_index() >= 0)[:, None, :]

    def gradient(self, js, jo, residuals):
        """``(J^T r)`` in blocks: ``(g_s (ps,), g_o (F, k))``."""
        xp = jnp if isinstance(js, jax.Array) else np
        r = residuals.reshape(self.n_flights, self.rows)
        return xp.einsum("fni,fn->i", js, r), xp.einsum("fnj,fn->fj", jo, r)

    def gather(self, vector):
        """A flat ``(p,)`` vector as ``(v_s, v_o (F, k))`` (0 at padding)."""
        xp = jnp if isinstance(vector, jax.Array) else np
        own = self._own_index()
        return vector[np.asarray(self.shared, dtype=int)], xp.where(own >= 0, vector[np.maximum(own, 0)], 0.0)

    def scatter(self, shared, own):
        """``(v_s, v_o)`` back into a flat ``(p,)`` vector."""
        n_free = self.n_free
        index = self._own_index()
        keep = index >= 0
        if isinstance(shared, jax.Array) or isinstance(own, jax.Array):
            out = jnp.zeros(n_free, jnp.result_type(shared, own)).at[np.asarray(self.shared, dtype=int)].set(shared)
            return out.at[np.where(keep, index, n_free)].set(own, mode="drop")
        out = np.zeros(n_free, np.result_type(shared, own))
        out[np.asarray(self.shared, dtype=int)] = shared
        out[index[keep]] = own[keep]
        return out


# -- solves on the blocks (JAX or NumPy alike) ---------------------------------------------


def _xp(*arrays):
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class Factor:
    """The damped normal matrix ``J^T J + damping I`` of blocks ``(Js, Jo)``, factored
    by the Schur complement of the own blocks (see the module docstring); JAX or
    NumPy arrays alike (`of`)."""

    b: object  # (F, ps, k) B_f
    c_inv: object  # (F, k, k) C_f^-1
    c_null: object  # (F, k, k) eigenvectors of C_f (columns), and (F, k) which of them are null
    c_kept: object
    bc: object  # (F, ps, k) B_f C_f^-1
    s_inv: object  # (ps, ps) S^-1
    s_null: object  # (ps, ps) eigenvectors of S, and (ps,) which are null
    s_kept: object

    @classmethod
    def of(cls, js, jo, damping=0.0) -> "Factor":
        xp = _xp(js, jo)
        ps, k = js.shape[-1], jo.shape[-1]
        a = xp.einsum("fni,fnj->ij", js, js) + damping * xp.eye(ps)
        b = xp.einsum("fni,fnj->fij", js, jo)
        c = xp.einsum("fni,fnj->fij", jo, jo) + damping * xp.eye(k)
        c_inv, c_vectors, c_kept = _pinv(xp, c)
        bc = xp.einsum("fik,fkl->fil", b, c_inv)
        schur = a - xp.einsum("fil,fjl->ij", bc, b)
        s_inv, s_vectors, s_kept = _pinv(xp, 0.5 * (schur + schur.T))
        return cls(b, c_inv, c_vectors, c_kept, bc, s_inv, s_vectors, s_kept)

    def solve(self, gs, go):
        """``(J^T J + damping I)^-1 g`` for ``g = (g_s, g_o)``: ``(d_s, d_o)``."""
        xp = _xp(self.s_inv, gs)
        ds = self.s_inv @ (gs - xp.einsum("fil,fl->i", self.bc, go))
        do = xp.einsum("fkl,fl->fk", self.c_inv, go - xp.einsum("fik,i->fk", self.b, ds))
        return ds, do

    @property
    def rank(self):
        xp = _xp(self.s_kept, self.c_kept)
        return xp.sum(self.s_kept) + xp.sum(self.c_kept)

    def inverse(self):
        """The shared rows of ``(J^T J)^-1`` as blocks: ``(shared (ps, ps), cross
        (F, ps, k))``; the own blocks follow (`dense_inverse`)."""
        return self.s_inv, -_xp(self.s_inv).einsum("ij,fjl->fil", self.s_inv, self.bc)


def _pinv(xp, matrix):
    """The pseudo-inverse of symmetric positive semi-definite matrices ``(..., n, n)``
    by eigendecomposition, their eigenvectors (columns) and which eigenvalues it kept
    (the others are the null space)."""
    if matrix.shape[-1] == 0:
        return matrix, matrix, xp.zeros(matrix.shape[:-1], bool)
    values, vectors = xp.linalg.eigh(matrix)
    top = xp.max(xp.abs(values), axis=-1, keepdims=True)
    keep = values > RANK_TOLERANCE * matrix.shape[-1] * xp.where(top > 0, top, 1.0)
    inverse = xp.where(keep, 1.0 / xp.where(keep, values, 1.0), 0.0)
    return xp.einsum("...ij,...j,...kj->...ik", vectors, inverse, vectors), vectors, keep


def dense_inverse(blocks: Blocks, factor: Factor) -> np.ndarray:
    """The whole ``(J^T J)^-1`` ``(p, p)`` (NumPy) from a NumPy `factor`."""
    shared, cross = factor.inverse()
    index = blocks._own_index()
    s = list(blocks.shared)
    out = np.zeros((blocks.n_free, blocks.n_free))
    out[np.ix_(s, s)] = shared
    bc = factor.bc  # (F, ps, k)
    for f in range(blocks.n_flights):
        keep = index[f] >= 0
        o = index[f][keep]
        out[np.ix_(s, o)] = cross[f][:, keep]
        out[np.ix_(o, s)] = cross[f][:, keep].T
    # own-own: C_f^-1 delta_fg + (C_f^-1 B_f^T) S^-1 (B_g C_g^-1)^T
    flat = index.ravel()
    keep = flat >= 0
    left = bc.transpose(0, 2, 1).reshape(-1, len(s))[keep]  # rows: every own unknown
    out[np.ix_(flat[keep], flat[keep])] = left @ shared @ left.T
    for f in range(blocks.n_flights):
        k = index[f] >= 0
        o = index[f][k]
        out[np.ix_(o, o)] += factor.c_inv[f][np.ix_(k, k)]
    return out


def gain(blocks: Blocks, residuals, jacobian):
    """``(||P r||^2, columns used)`` by blocks, of a Jacobian in flight blocks
    ``(F, n, K)``: what the full Gauss-Newton correction would gain (P the projection
    onto the Jacobian's columns), for the corrections' noise floor
    (`freeflight._corrections`)."""
    js, jo = blocks.split_local(jacobian)
    gs, go = blocks.gradient(js, jo, residuals)
    ds, do = Factor.of(js, jo).solve(gs, go)
    used = jnp.sum(jnp.sum(js**2, axis=(0, 1)) > 0) + jnp.sum(jnp.sum(jo**2, axis=1) > 0)
    return gs @ ds + jnp.sum(go * do), used


def column_norms(blocks: Blocks, jacobian):
    """The column norms ``(p,)`` of a Jacobian in flight blocks ``(F, n, K)``."""
    js, jo = blocks.split_local(jacobian)
    return blocks.scatter(jnp.sqrt(jnp.sum(js**2, axis=(0, 1))), jnp.sqrt(jnp.sum(jo**2, axis=1)))


def dense(blocks: Blocks, jacobian: np.ndarray) -> np.ndarray:
    """The ``(F n, p)`` Jacobian (NumPy) of one in flight blocks ``(F, n, K)``."""
    js, jo = blocks.split_local(np.asarray(jacobian))
    out = np.zeros((blocks.n_flights, blocks.rows, blocks.n_free))
    out[:, :, np.asarray(blocks.shared, dtype=int)] = js
    index = blocks._own_index()
    for j in range(index.shape[1]):
        keep = index[:, j] >= 0
        out[np.flatnonzero(keep), :, index[keep, j]] = jo[keep, :, j]
    return out.reshape(-1, blocks.n_free)


def inverse_and_null_space(blocks: Blocks, js: np.ndarray, jo: np.ndarray):
    """``(inverse (p, p), null_space (p, p), null (p,))`` of a Jacobian in blocks
    ``(Js, Jo)`` with normalised columns (NumPy), as the dense statistics take them from an SVD:
    the pseudo-inverse of ``J^T J`` and unit vectors spanning its null space (rows of
    `null_space` marked by `null`; the other rows are 0). The null space is each
    flight's own null directions and the shared ones lifted through the elimination
    (``v_s``, ``-C_f^-1 B_f^T v_s``)."""
    p = blocks.n_free
    factor = Factor.of(js, jo)
    inverse = dense_inverse(blocks, factor)
    rows = []
    index = blocks._own_index()
    for f, j in zip(*np.nonzero(~factor.c_kept)):
        keep = index[f] >= 0
        row = np.zeros(p)
        row[index[f][keep]] = factor.c_null[f][keep, j]
        if np.linalg.norm(row) > 0.5:  # a direction among the flight's real unknowns (not padding)
            rows.append(row / np.linalg.norm(row))
    for j in np.flatnonzero(~factor.s_kept):
        v = factor.s_null[:, j]
        row = blocks.scatter(v, -np.einsum("fil,i->fl", factor.bc, v))  # (v_s, -C_f^-1 B_f^T v_s)
        rows.append(row / np.linalg.norm(row))
    null_space = np.zeros((p, p))
    null = np.zeros(p, dtype=bool)
    if rows:
        null_space[: len(rows)] = np.array(rows)[:p]
        null[: min(len(rows), p)] = True
    return inverse, null_space, null


def projection_rows(blocks: Blocks, js: np.ndarray, jo: np.ndarray, inverse: np.ndarray):
    """``(left, right)`` ``(F n, ps + k)`` (NumPy) such that the projection onto the
    columns of a Jacobian in blocks ``(Js, Jo)`` has ``P[t, t'] = left[t] . right[t']`` for two
    rows t, t' of one flight: its rows restricted to the flight's columns (shared
    and own) and the matching block of ``inverse = (J^T J)^-1``."""
    index = blocks._own_index()
    shared = np.asarray(blocks.shared, dtype=int)
    right = np.concatenate([js, jo], axis=2)  # (F, n, ps + k)
    columns = np.concatenate([np.broadcast_to(shared, (blocks.n_flights, shared.size)), np.maximum(index, 0)], axis=1)
    valid = np.concatenate([np.ones((blocks.n_flights, shared.size), bool), index >= 0], axis=1)
    block = inverse[columns[:, :, None], columns[:, None, :]] * (valid[:, :, None] & valid[:, None, :])
    left = np.einsum("fnj,fjl->fnl", right, block)
    return left.reshape(-1, left.shape[-1]), right.reshape(-1, right.shape[-1])


def lstsq(js: np.ndarray, jo: np.ndarray, rhs: np.ndarray):
    """The least-squares solution of a block-arrow system (NumPy): shared columns
    `js` ``(F, n, ps)``, each flight's own columns `jo` ``(F, n, k)``, right-hand
    side `rhs` ``(F, n)`` (rows of zeros pad flights with fewer rows). Columns are
    scaled to unit norm first. Returns ``(x_s (ps,), x_o (F, k))``."""
    ns = np.linalg.norm(js, axis=(0, 1))
    no = np.linalg.norm(jo, axis=1)
    ns, no = np.where(ns > 0, ns, 1.0), np.where(no > 0, no, 1.0)
    js, jo = js / ns, jo / no[:, None, :]
    gs, go = np.einsum("fni,fn->i", js, rhs), np.einsum("fnj,fn->fj", jo, rhs)
    xs, xo = Factor.of(js, jo).solve(gs, go)
    return xs / ns, xo / no
