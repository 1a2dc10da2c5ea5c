r"""Hard constraints: Witkin's constrained dynamics with Lagrange multipliers.

For behaviour functions stacked into one vector $C(x)$ (every [`jaxparticles.HardConstraint`][]'s
values, flattened), with $J = \partial C/\partial x$ and the inverse masses $W = M^{-1}$ (zero on
pinned particles), the multipliers $\lambda$ solve (Witkin, *Constrained Dynamics*, in *Physically
Based Modeling*, SIGGRAPH 2001)

$$J W J^\top \lambda = -\dot J \dot x - J W Q - k_s C - k_d \dot C,$$

and the constraint force $\hat Q = J^\top \lambda$ added to the applied forces $Q$ makes
$\ddot C = -k_s C - k_d \dot C$: $C = 0$ is held, and drift from it decays. Everything comes from
$C$ by automatic differentiation: $C$ is linearised once per evaluation (`jax.linearize`), and
$J v$, $J^\top \lambda$ (`jax.linear_transpose`) and, for a few constraints, the dense $J$ (its
rows $J^\top e_i$) all reuse that one linearisation, so $J W J^\top$ is applied matrix-free,
formed densely, or solved by least squares on its factor $J W^{1/2}$; $\dot J \dot x$ is the
second directional derivative of $C$ along $\dot x$ (nested `jax.jvp`).
"""

import warnings
from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
from jaxtyping import Array, Float, Int

from ._forces.base import wrap_fn
from ._forces.constraint import row_axes, rows_applied
from ._preconditioner import band_preconditioner
from ._relative import Relative
from ._validation import as_float, as_index, check_index_range, check_scalar_or, concrete

# Feedback against drift: C̈ = -ks C - kd Ċ is critically damped at ω = 10 rad/s (a 0.1 s decay).
DEFAULT_STIFFNESS = 100.0
DEFAULT_DAMPING = 20.0
# Up to this many scalar constraints the multipliers are solved densely (SVD), beyond them
# matrix-free (`solver_for`).
DENSE_LIMIT = 128
# Conjugate gradients on constraints whose J W Jᵀ is banded this narrowly or less (a chain:
# 1) are preconditioned by the band's own factorisation (`jaxparticles._preconditioner.band_preconditioner`).
BAND_LIMIT = 8


def _row_band(indices) -> int | None:
    """The largest `|i - j|` over rows `i`, `j` of `(M, k)` `indices` that share a particle
    (0 for `(k,)`: one constraint), or `None` for traced indices."""
    idx = concrete(indices)
    if idx is None:
        return None
    rows = np.atleast_2d(idx)
    n = int(rows.max()) + 1 if rows.size else 0
    lo, hi = np.full(n, rows.shape[0], dtype=np.int64), np.full(n, -1, dtype=np.int64)
    row = np.repeat(np.arange(rows.shape[0]), rows.shape[1])
    np.minimum.at(lo, rows.ravel(), row)
    np.maximum.at(hi, rows.ravel(), row)
    used = hi >= 0
    return int(np.max(hi[used] - lo[used])) if np.any(used) else 0


class HardConstraint(eqx.Module):
    r"""A behaviour function held at zero by a Lagrange multiplier (Witkin's constrained
    dynamics), instead of pulled towards it by a spring ([`jaxparticles.Constraint`][]).

    **Arguments:**

    - `fn`: the behaviour function `fn(xs) -> c` of the chosen positions `xs` `(k, d)` (m), a
        scalar or an array: e.g. [`jaxparticles.Distance`][]`(r)` (a rigid rod),
        [`jaxparticles.Coincidence`][]`()` (a ball joint), or any function, such as
        `lambda xs: jnp.sum(xs[0] ** 2) - R**2` for a bead on a circular wire of radius `R`
        about the origin (an `eqx.Module` keeps its parameters differentiable).
    - `indices`: which particles, `(k,)` for one constraint or `(M, k)` for `M` of the same
        function (vectorised with `jax.vmap`). A [`jaxparticles.Distance`][] may have one
        length per row, `(M,)`: rods of different lengths in one constraint.
    - `stiffness`: $k_s$ (1/s²), the feedback gain on $c$ against drift, `>= 0`, a scalar or
        `(M,)`. Default 100.
    - `damping`: $k_d$ (1/s), the feedback gain on $\dot c$, `>= 0`, a scalar or `(M,)`.
        Default 20: with the default stiffness, drift decays critically damped at 10 rad/s.

    The gains do not set how well the constraint holds (the multipliers hold it exactly, up to
    the integration error); they set how fast that error is pulled back. Choose
    $k_s = \omega^2$, $k_d = 2\omega$ with $\omega h \ll 1$ for a step `h`.
    """

    fn: object
    indices: Int[Array, "*M k"]
    stiffness: Float[Array, "*M"]
    damping: Float[Array, "*M"]
    # The largest row distance between two constraints that share a particle, from the indices
    # as given (None if they were traced): what makes J W Jᵀ banded (`jaxparticles._preconditioner.band_preconditioner`).
    row_band: int | None = eqx.field(static=True)

    def __init__(self, fn, indices, *, stiffness=DEFAULT_STIFFNESS, damping=DEFAULT_DAMPING):
        self.fn = wrap_fn(fn, "HardConstraint.fn")
        indices = as_index(indices, "HardConstraint.indices")
        if indices.ndim not in (1, 2) or indices.shape[-1] == 0:
            raise ValueError(f"HardConstraint.indices: expected shape (k,) or (M, k), got shape {indices.shape}")
        self.indices = indices
        row_axes(self.fn, indices, "HardConstraint")
        self.row_band = _row_band(indices)
        shape = indices.shape[:-1]
        for name, value in (("stiffness", stiffness), ("damping", damping)):
            a = check_scalar_or(as_float(value, f"HardConstraint.{name}", sign="nonnegative"), shape,
                                f"HardConstraint.{name}", "one per constraint")
            setattr(self, name, a)

    def check(self, x: Float[Array, "N d"]) -> Float[Array, "N d"]:
        """The index range against `x` `(N, d)`, and the behaviour function's output: it must
        accept the chosen positions `(k, d)` and return floats. Raises `ValueError` naming the
        field."""
        x = check_index_range(self.indices, x.shape[0], "HardConstraint.indices", x)
        xs = jax.ShapeDtypeStruct((self.indices.shape[-1], x.shape[1]), x.dtype)
        fn = self.fn
        if row_axes(fn, self.indices, "HardConstraint") is not None:
            fn = jax.tree.map(lambda a: a[0], fn)  # one row's function
        try:
            out = jax.eval_shape(fn, xs)
        except Exception as e:
            raise ValueError(f"HardConstraint.fn: cannot be called with the chosen positions of shape "
                             f"{xs.shape} (k, d): {type(e).__name__}: {e}") from None
        leaves = jax.tree_util.tree_leaves(out)
        if len(leaves) != 1 or not jnp.issubdtype(leaves[0].dtype, jnp.floating):
            raise ValueError(f"HardConstraint.fn: must return one float array (a scalar or an array c), got {out}")
        return x

    def check_consistent(self, x, pinned) -> None:
        """A constraint whose particles are all pinned cannot be satisfied by moving them: with
        concrete `x` `(N, d)` and `pinned` `(N,)` (bool), such a constraint must already hold
        (to sqrt(eps) of the positions' scale), else `ValueError`."""
        xs, pins, idx = concrete(x), concrete(pinned), concrete(self.indices)
        leaves = jax.tree_util.tree_leaves(self.fn)
        if xs is None or pins is None or idx is None or any(concrete(leaf) is None for leaf in leaves):
            return
        rows = np.atleast_2d(idx)
        stuck = np.all(pins[rows], axis=-1)
        if not np.any(stuck):
            return
        c = np.asarray(self.values(jnp.asarray(xs))).reshape(rows.shape[0], -1)
        tol = np.sqrt(np.finfo(xs.dtype).eps) * (1.0 + np.max(np.abs(xs)))
        bad = stuck & np.any(np.abs(c) > tol, axis=-1)
        if np.any(bad):
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"HardConstraint.indices: constraint {i} (particles {rows[i].tolist()}) involves only "
                             f"pinned particles and does not hold (|c| = {float(np.max(np.abs(c[i]))):.3g}): "
                             "nothing can move to satisfy it")

    def warn_if_violated(self, x, v, index: int = 0) -> None:
        r"""With concrete positions and velocities `(N, d)` (and concrete parameters), warn
        (`UserWarning`) when `c` or `ċ` is far from 0 at the start — beyond sqrt(eps) of the
        positions' (or velocities') scale — saying how far: the multipliers hold
        $\ddot c = -k_s c - k_d \dot c$, so such a start is pulled onto the constraint over
        about `1/sqrt(ks)` seconds, or snapped onto it by the first projected step."""
        xs, vs = concrete(x), concrete(v)
        if xs is None or vs is None or any(concrete(leaf) is None for leaf in jax.tree_util.tree_leaves(self.fn)):
            return
        with jax.ensure_compile_time_eval():  # (evaluated now, also while a `jit` traces)
            c, c_dot = jax.jvp(self.values, (jnp.asarray(xs),), (jnp.asarray(vs),))
            c, c_dot = np.asarray(c), np.asarray(c_dot)
        eps = np.sqrt(np.finfo(xs.dtype).eps)
        far_c = float(np.max(np.abs(c))) if c.size else 0.0
        far_v = float(np.max(np.abs(c_dot))) if c.size else 0.0
        tol_c, tol_v = eps * (1.0 + float(np.max(np.abs(xs)))), eps * (1.0 + float(np.max(np.abs(vs))))
        if far_c > tol_c or far_v > tol_v:
            warnings.warn(f"HardConstraint {index} does not hold at the start: max |c| = {far_c:.3g}, "
                          f"max |dc/dt| = {far_v:.3g} (tolerances {tol_c:.2g}, {tol_v:.2g}). Its multipliers pull it "
                          "onto c = 0 over about 1/sqrt(stiffness) s; a projected step (simulate's default with "
                          "fixed steps) snaps it there at once. Start the particles on the constraint to "
                          "simulate it from the state given.", UserWarning, stacklevel=5)

    def values(self, x: Float[Array, "N d"]) -> Float[Array, "..."]:
        """`c` of every constraint at positions `x`: `fn`'s output, with a leading `(M,)` axis for
        `(M, k)` indices."""
        if self.indices.ndim == 1:
            return jnp.asarray(self.fn(x[self.indices]))
        axes = row_axes(self.fn, self.indices, "HardConstraint")
        return rows_applied(lambda fn, xs: jnp.asarray(fn(xs)), self.fn, axes, x[self.indices])

    def _gains(self, shape: tuple, dtype) -> tuple[Array, Array]:
        """`(ks, kd)` broadcast to the shape of `values` and flattened."""
        def expand(g):
            g = g.astype(dtype)
            return jnp.broadcast_to(jnp.reshape(g, g.shape + (1,) * (len(shape) - g.ndim)), shape).ravel()

        return expand(self.stiffness), expand(self.damping)


def _stacked(constraints, x, shapes=None):
    """`C(x)`: every constraint's values, flattened and concatenated, `(n_c,)`; their shapes
    (static) are written into the list `shapes` if one is given."""
    values = [h.values(x) for h in constraints]
    if shapes is not None:
        shapes[:] = [jnp.shape(c) for c in values]
    return jnp.concatenate([jnp.ravel(c) for c in values])


def solver_for(solver, n: int, dtype, chain: bool = False) -> lx.AbstractLinearSolver:
    """`solver`, or the default multiplier solve for `n` scalar constraints in `dtype`, for one
    constraint object that is a `chain` or not: the rule stated in [`jaxparticles.System`][]'s
    docstring (the constraints guide gives the reasons and the figures behind its tolerances).
    Iterative solves take at most `10 n` iterations. A `lineax.CG` is preconditioned by the band
    where there is one; a `lineax.LSMR` is used on the factor `J W^½` (`_least_squares`)."""
    if solver is not None:
        return solver
    if n <= DENSE_LIMIT:
        return lx.SVD()
    eps = float(np.finfo(dtype).eps)
    if chain:
        return lx.CG(rtol=eps**0.5, atol=eps**0.5, max_steps=10 * n)
    tol = min(eps**0.75, 1e-6)
    return lx.LSMR(rtol=tol, atol=tol, max_steps=10 * n)


_DENSE = (lx.SVD, lx.QR, lx.LU, lx.Cholesky)


class _Linearised(NamedTuple):
    """The stacked constraints at positions `x`, linearised once (`jax.linearize`), so that
    every product with `J` and `Jᵀ` reuses one trace of the behaviour functions."""

    c: Array  # C(x), (n_c,)
    shapes: list  # each constraint object's `values` shape
    J: Callable  # u (N, d) -> J u (n_c,)
    JT: Callable  # λ (n_c,) -> Jᵀ λ (N, d)
    solver: lx.AbstractLinearSolver
    matrix: Array | None  # J as a dense (n_c, N d) matrix, for a dense solver; else None
    band: int | None = None  # J W Jᵀ's half-bandwidth, for conjugate gradients within BAND_LIMIT


def _linearise(constraints, solver, x) -> _Linearised:
    """`C`, `J` and `Jᵀ` at `x`; with a dense solver (the default for up to `DENSE_LIMIT` scalar
    constraints) `J` is formed as a matrix, row by row from `Jᵀ` (`n_c` products: at most
    `DENSE_LIMIT`, however many particles there are)."""
    shapes = []  # recorded while linearize traces C
    c, J = jax.linearize(lambda y: _stacked(constraints, y, shapes), x)
    transpose = jax.linear_transpose(J, x)
    JT = lambda lam: transpose(lam)[0]
    band = _bandwidth(constraints, shapes)
    band = band if band is not None and band <= BAND_LIMIT else None
    solver = solver_for(solver, c.shape[0], x.dtype, chain=band is not None)
    if isinstance(solver, _DENSE):
        Jm = jax.vmap(JT)(jnp.eye(c.shape[0], dtype=x.dtype)).reshape(c.shape[0], -1)  # row i is Jᵀ e_i
        return _Linearised(c, shapes, lambda u: Jm @ jnp.ravel(u), lambda lam: (Jm.T @ lam).reshape(x.shape),
                           solver, Jm)
    return _Linearised(c, shapes, J, JT, solver, None, band if isinstance(solver, lx.CG) else None)


def _bandwidth(constraints, shapes) -> int | None:
    """The half-bandwidth of `J W Jᵀ` in the stacked scalar constraints: outside it `J W Jᵀ` is
    zero. Known for one constraint object whose indices were concrete when it was built
    (`HardConstraint.row_band`): constraints `Δ` rows apart share no particle beyond its row
    band, and each row has `each` scalar values, so the band is `(row_band + 1) each - 1`."""
    if len(constraints) != 1 or constraints[0].row_band is None:
        return None
    h, shape = constraints[0], shapes[0]
    if h.indices.ndim == 1:
        return int(np.prod(shape)) - 1
    each = int(np.prod(shape[1:]))
    return (h.row_band + 1) * each - 1


def _solve(lin: _Linearised, x, w, rhs):
    """`(J W Jᵀ)⁻¹ rhs` with `J` linearised at positions `x` (a least-squares, minimum-norm
    solution for redundant constraints with a dense solver or LSMR)."""
    n = rhs.shape[0]
    tags = (lx.symmetric_tag, lx.positive_semidefinite_tag)
    if lin.matrix is not None:
        Jm = lin.matrix
        operator = lx.MatrixLinearOperator((Jm * jnp.repeat(w, x.shape[1])[None, :]) @ Jm.T, tags)
    elif isinstance(lin.solver, lx.LSMR):
        return _least_squares(lin.J, lin.JT, w, rhs, lin.solver, x)
    else:
        operator = lx.FunctionLinearOperator(lambda lam: lin.J(w[:, None] * lin.JT(lam)),
                                             jax.ShapeDtypeStruct((n,), x.dtype), tags)
    options = {}
    if lin.band is not None:
        options["preconditioner"] = band_preconditioner(operator.mv, n, lin.band, x.dtype)
    return _scaled_solve(operator, rhs, lin.solver, options)


def _on_factor(apply, w, rhs, solver, x):
    r"""$W^{1/2}$ `(N, 1)` and $u = B^+ b$ `(N, d)` for `rhs` $b$, by `solver` (LSMR) on the
    factor $B = A W^{1/2}$ of `apply` ($A$: `(N, d)` to rows) and inverse masses `w` `(N,)`:
    the least-squares, minimum-norm $u$, which lies in the range of $B^\top = W^{1/2} A^\top$.
    $W^{1/2}$ is 0, and its derivative too, on pinned particles."""
    root = jnp.where(w > 0, jnp.sqrt(jnp.where(w > 0, w, 1.0)), 0.0)[:, None]
    factor = lx.FunctionLinearOperator(lambda u: apply(root * u), jax.ShapeDtypeStruct(x.shape, x.dtype))
    return root, _scaled_solve(factor, rhs, solver)


def _least_squares(apply, apply_t, w, rhs, solver, x):
    r"""The least-squares, minimum-norm $\lambda = (A W A^\top)^+ b$ for `rhs` $b$ (a pytree
    shaped like `apply`'s output), with $A$ = `apply` (`(N, d)` to rows), $A^\top$ = `apply_t`
    and `w` `(N,)` the inverse masses, by `solver` (LSMR) on the factor $B = A W^{1/2}$ and
    its transpose: $u = B^+ b$, then $\lambda = (B^\top)^+ u$, since
    $(B B^\top)^+ = (B^\top)^+ B^+$. Each has the condition number of $B$, the square root of
    $A W A^\top$'s (LSMR on $A W A^\top$ itself would work on its square, which float32 cannot
    carry), and each gives its least-squares solution where the right-hand side is outside the
    range: redundant constraints that cannot all hold (a flat braced sheet moving out of its
    plane) get the λ that meets their equations as nearly as they can be met."""
    root, u = _on_factor(apply, w, rhs, solver, x)
    rows = jax.tree.map(lambda b: jax.ShapeDtypeStruct(jnp.shape(b), x.dtype), rhs)
    return _scaled_solve(lx.FunctionLinearOperator(lambda lam: root * apply_t(lam), rows), u, solver)


def _correction(apply, apply_t, w, rhs, solver, x, matrix_solve):
    r"""$W A^\top \lambda$ `(N, d)` for $\lambda = (A W A^\top)^+ b$ (see `_least_squares`): the
    motion the multipliers make. With LSMR it is $W^{1/2} B^+ b$, the first solve on the
    factor alone (`_on_factor`); else `w` times `apply_t` of `matrix_solve(rhs)`, the
    multipliers of the solver's own solve."""
    if isinstance(solver, lx.LSMR):
        root, u = _on_factor(apply, w, rhs, solver, x)
        return root * u
    return w[:, None] * apply_t(matrix_solve(rhs))


def _scaled_solve(operator, rhs, solver, options=None):
    """`operator⁻¹ rhs` (a pytree), each right-hand side scaled to a largest entry of 1, so that
    the tolerances are relative, in the derivative rules' solves too (`Relative`). A solve that
    failed (unconverged, or non-finite from a blown-up state) gives NaN, so that the state
    becomes non-finite: the one failure every driver raises, or returns with throw=False."""
    sol = lx.linear_solve(operator, rhs, Relative(solver), options=options, throw=False)
    ok = sol.result == lx.RESULTS.successful
    return jax.tree.map(lambda a: jnp.where(ok, a, jnp.nan), sol.value)


def _rhs(constraints, solver, x, v, f, w) -> tuple[Array, _Linearised]:
    """The multipliers' right-hand side `-J̇ ẋ - J W Q - ks C - kd Ċ` `(n_c,)`, and the
    linearisation it was made with."""
    C = lambda y: _stacked(constraints, y)
    lin = _linearise(constraints, solver, x)
    c_dot = lin.J(v)
    jdot_v = jax.jvp(lambda y: jax.jvp(C, (y,), (v,))[1], (x,), (v,))[1]  # d/dt (J) v, along v
    gains = [h._gains(shape, x.dtype) for h, shape in zip(constraints, lin.shapes)]
    ks, kd = (jnp.concatenate(g) for g in zip(*gains))
    return -jdot_v - lin.J(w[:, None] * f) - ks * lin.c - kd * c_dot, lin


def inverse_masses(m, free, dtype) -> Float[Array, " N"]:
    """`W`'s diagonal `(N,)` (1/kg) in `dtype`: `1/m` on free particles (`free` 1), 0 on pinned
    ones (`free` 0): a pinned particle has infinite mass. The one place it is computed."""
    return jnp.asarray(free, dtype) / m


class ConstraintSet(eqx.Module):
    r"""A system's hard constraints with the solve of their multipliers: every operation a solver
    needs of them, on positions and velocities `(N, d)`, applied forces `f` `(N, d)` (N) and the
    inverse masses `w` `(N,)` (1/kg, zero on pinned particles: `inverse_masses`).

    **Fields:** `constraints`, the [`jaxparticles.HardConstraint`][]s (stacked into one $C$);
    `solver`, the lineax solver of $J W J^\top \lambda = b$, or `None` for the default
    (`solver_for`: the rule stated in [`jaxparticles.System`][]'s docstring).
    """

    constraints: tuple[HardConstraint, ...]
    solver: object = eqx.field(static=True, default=None)

    def _multipliers(self, x, v, f, w) -> tuple[Array, _Linearised]:
        b, lin = _rhs(self.constraints, self.solver, x, v, f, w)
        return _solve(lin, x, w, b), lin

    def acceleration(self, x, v, f, w) -> Float[Array, "N d"]:
        r"""$W \hat Q = W J^\top \lambda$ (m/s²) `(N, d)`, zero on pinned particles: the motion
        of the constraint force, all a vector field needs of it (one solve where `force` takes
        two with least squares on the factor; see `_correction`)."""
        b, lin = _rhs(self.constraints, self.solver, x, v, f, w)
        return _correction(lin.J, lin.JT, w, b, lin.solver, x, lambda rhs: _solve(lin, x, w, rhs))

    def multipliers(self, x, v, f, w) -> tuple[Array, ...]:
        r"""The Lagrange multipliers $\lambda$, one array per constraint object shaped like its
        `values`; see the module docstring."""
        lam, lin = self._multipliers(x, v, f, w)
        out, start = [], 0
        for shape in lin.shapes:
            size = int(np.prod(shape))
            out.append(lam[start:start + size].reshape(shape))
            start += size
        return tuple(out)

    def force(self, x, v, f, w) -> Float[Array, "N d"]:
        r"""The constraint force $\hat Q = J^\top \lambda$ `(N, d)` (N)."""
        lam, lin = self._multipliers(x, v, f, w)
        return lin.JT(lam)

    # `project` and `contact_impulse` are compiled-program boundaries, as the implicit steps
    # are: diffrax traces a step several times (to find which parts of its state are traced,
    # then in its loop), and under `grad` again; jitted, each is traced once for all of them.
    # XLA inlines them, so the program is the same.
    @eqx.filter_jit
    def project(self, x, v, w, iterations: int):
        r"""Positions and velocities `(N, d)` moved back onto $C = 0$ and $\dot C = 0$ along the
        mass-weighted normal: `iterations` Gauss–Newton steps
        $x \leftarrow x - W J^\top (J W J^\top)^{-1} C(x)$ (quadratically convergent from a
        step's small drift), then $v \leftarrow v - W J^\top (J W J^\top)^{-1} J v$ at the new
        positions. Pinned particles (`w = 0`) do not move. Differentiable (the steps are
        unrolled)."""
        def correction(lin, x, rhs):
            return _correction(lin.J, lin.JT, w, rhs, lin.solver, x, lambda b: _solve(lin, x, w, b))

        for _ in range(iterations):
            lin = _linearise(self.constraints, self.solver, x)
            x = x - correction(lin, x, lin.c)
        lin = _linearise(self.constraints, self.solver, x)
        return x, v - correction(lin, x, lin.J(v))

    @eqx.filter_jit
    def contact_impulse(self, x, v, w, normals, active) -> Float[Array, "N d"]:
        r"""Velocities `(N, d)` after the impulses of the hard constraints and of the contacts
        together (Baraff, *Analytical methods for dynamic simulation of non-penetrating rigid
        bodies*, 1989, for bilateral contacts): the velocity `v` that a contact model has just
        reset is changed by $W A^\top \mu$, with $A$ the constraints' $J$ stacked over the
        active contacts' normals, so that $J v^+ = 0$ and every active contact keeps the normal
        velocity the reset gave it ($n_i \cdot v^+_i = n_i \cdot v_i$). Where the reset was an
        impact with restitution $e$ on a rigid body, this is that body's impact: its contact
        point leaves at $-e$ times its approach speed, with the body's own impulses along the
        constraints. Without an active contact `v` is returned unchanged.

        `normals` `(K, N, d)` and `active` `(K, N)` (true in contact) per collider. The contacts
        are held at their velocities, not released where they would pull (no
        complementarity)."""
        lin = _linearise(self.constraints, self.solver, x)
        n_c = lin.c.shape[0]
        touching = jnp.any(active)
        active = active.astype(x.dtype)

        def apply_t(mu, nu):  # Aᵀ (μ, ν): (N, d)
            return lin.JT(mu) + jnp.sum((active * nu)[..., None] * normals, axis=0)

        def apply(u):  # A u: constraint rows, then one contact row per collider and particle
            return lin.J(u), active * jnp.sum(normals * u[None], axis=-1)

        def matrix(z):  # A W Aᵀ, and the identity on the inactive contact rows
            mu, nu = z
            a_mu, a_nu = apply(w[:, None] * apply_t(mu, nu))
            return a_mu, a_nu + (1 - active) * nu

        shape = (jax.ShapeDtypeStruct((n_c,), x.dtype), jax.ShapeDtypeStruct(active.shape, x.dtype))
        operator = lx.FunctionLinearOperator(matrix, shape, (lx.symmetric_tag, lx.positive_semidefinite_tag))
        rhs = (-lin.J(v), jnp.zeros_like(active))
        solver = solver_for(self.solver, n_c + active.size, x.dtype)
        kicked = v + _correction(apply, lambda z: apply_t(*z), w, rhs, solver, x,
                                 lambda b: _scaled_solve(operator, b, solver))
        return jnp.where(touching, kicked, v)
