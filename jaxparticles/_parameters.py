r"""The trained leaves of a model as one flat vector $\theta$ `(P,)`, in the space a fit works
in ($\log$ of a positive leaf), and the Jacobian of a residual function with respect to it.

$\theta$ holds the leaves in the order of `where(model)`, each flattened in C order; a leaf
kept positive enters as $\theta = \log p$, so a step in $\theta$ is relative to the value's size
and the value stays positive.
"""

from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
from jaxtyping import Array, Float

from ._validation import concrete

# A dense Jacobian takes a forward pass per value: the least-squares fit and the uncertainty
# form one for up to this many values.
DENSE_MAX = 256


class Parameters:
    """The leaves `where(model)` of `model` as a flat working vector.

    - `theta`: the working vector `(P,)` (`log` of positive leaves).
    - `to_model(theta)`: the model with the trained leaves set from `theta`.
    - `values(theta)`: the trained leaves' values `(P,)` (`exp` where positive).
    - `unflatten(flat)`: a `(P,)` vector as a tuple like `where(model)` (same shapes).
    - `names`: one readable name per entry, e.g. `model.forces[1].stiffness` or
        `model.forces[1].stiffness[3]`.
    - `positive`: a `(P,)` boolean array, where the working space is `log`.
    """

    def __init__(self, model, where: Callable, positive, caller: str):
        picked = where(model)
        self.single = not isinstance(picked, tuple)
        leaves = (picked,) if self.single else picked
        if not leaves:
            raise ValueError(f"{caller}: where(model) picks no leaf")
        if isinstance(positive, bool):
            flags = (positive,) * len(leaves)
        elif isinstance(positive, tuple) and len(positive) == len(leaves) and all(isinstance(f, bool) for f in positive):
            flags = positive
        else:
            raise ValueError(f"{caller}: positive must be a bool, or a tuple of {len(leaves)} bools (one per leaf of "
                             f"where(model)), got {positive!r}")
        paths = _paths(model, leaves)
        for leaf, path, flag in zip(leaves, paths, flags):
            if not eqx.is_array(leaf) and not isinstance(leaf, (float, int)):
                raise ValueError(f"{caller}: where picks model{path}, which is not an array ({type(leaf).__name__})")
            dtype = jnp.result_type(leaf)
            if not jnp.issubdtype(dtype, jnp.inexact):
                raise ValueError(f"{caller}: where picks the leaf model{path} of dtype {dtype}; integer (and boolean) "
                                 "leaves cannot be trained (no gradient flows to them): pick float leaves")
            value = concrete(leaf)
            if value is not None and not np.all(np.isfinite(value)):
                raise ValueError(f"{caller}: the trained leaf model{path} is not finite")
            if flag and value is not None and np.any(value <= 0):
                raise ValueError(f"{caller}: the trained leaf model{path} has a value <= 0 (minimum "
                                 f"{float(np.min(value))}), but positive=True works on log(value); start it above 0, "
                                 "or pass positive=False for it")
        self.model, self.where = model, where
        self.shapes = tuple(jnp.shape(leaf) for leaf in leaves)
        self.sizes = tuple(int(np.prod(s)) for s in self.shapes)
        self.dtype = jnp.result_type(*leaves)
        self.flags = flags
        self.positive = np.concatenate([np.full(n, f) for n, f in zip(self.sizes, flags)])
        self.names = tuple(name for path, shape in zip(paths, self.shapes) for name in _entry_names(path, shape))
        values = jnp.concatenate([jnp.ravel(jnp.asarray(leaf, self.dtype)) for leaf in leaves])
        self.theta = jnp.where(self.positive, jnp.log(jnp.where(self.positive, values, 1.0)), values)
        self.size = int(self.theta.shape[0])

    def values(self, theta: Float[Array, " P"]) -> Float[Array, " P"]:
        return jnp.where(self.positive, jnp.exp(theta), theta)

    def unflatten(self, flat) -> tuple:
        flat = jnp.asarray(flat)
        parts, start = [], 0
        for size, shape in zip(self.sizes, self.shapes):
            parts.append(flat[start:start + size].reshape(shape))
            start += size
        return tuple(parts)

    def to_model(self, theta: Float[Array, " P"]):
        return place(self.layout, self.model, theta)

    @property
    def layout(self) -> tuple:
        """What `place` needs besides the model and `theta`: hashable, so a compiled program
        keyed on it serves every model of the same structure (another noise draw, another
        start)."""
        return (self.where, self.single, self.shapes, self.flags)


def place(layout: tuple, model, theta):
    """`model` with the leaves `where(model)` set from the working vector `theta` (traceable)."""
    where, single, shapes, flags = layout
    parts, start = [], 0
    for shape, flag in zip(shapes, flags):
        size = int(np.prod(shape))
        part = theta[start:start + size].reshape(shape)
        parts.append(jnp.exp(part) if flag else part)
        start += size
    return eqx.tree_at(where, model, parts[0] if single else tuple(parts))


def _paths(model, leaves) -> list[str]:
    """The key path of each picked leaf in `model`, found by identity (a leaf picked that is
    not an array of the model, or one array at two places, is named by its position)."""
    by_id = {}
    for path, leaf in jtu.tree_flatten_with_path(model)[0]:
        by_id.setdefault(id(leaf), _leaf_name(path))
    return [by_id.get(id(leaf), f"<where leaf {k}>") for k, leaf in enumerate(leaves)]


def _leaf_name(path) -> str:
    # `System` keeps its parts in `_forces`/`_colliders`/`_constraints`, read without the underscore.
    return (jtu.keystr(path).replace("._forces", ".forces").replace("._colliders", ".colliders")
            .replace("._constraints", ".constraints"))


def _entry_names(path: str, shape) -> list[str]:
    if not shape:
        return [f"model{path}"]
    return [f"model{path}[{', '.join(map(str, i))}]" for i in np.ndindex(*shape)]


# -- Jacobians ------------------------------------------------------------------------------------


def jacobian(fn: Callable, theta: Float[Array, " P"], *, reverse_fn: Callable | None = None,
             batch: int = 16) -> tuple[Array, Array, bool]:
    """`(fn(theta), d fn / d theta, forward)`: the value `(n,)`, the dense Jacobian `(n, P)`,
    and whether it was taken in forward mode: one Jacobian-vector product per column (`batch`
    columns at a time), or, where `fn` has no forward mode (a `jax.custom_vjp` inside, e.g. a
    reverse-only adjoint), one vector-Jacobian product per row of `reverse_fn` (or `fn`),
    which costs `n` reverse passes (callers say so: `REVERSE_WARNING`)."""
    if has_forward_mode(fn, theta):
        basis = jnp.eye(theta.shape[0], dtype=theta.dtype)
        column = lambda t: jax.jvp(fn, (theta,), (t,))
        values, columns = jax.lax.map(column, basis, batch_size=min(batch, theta.shape[0]))
        return values[0], columns.T, True
    value, pullback = jax.vjp(reverse_fn or fn, theta)
    return value, jax.vmap(pullback)(jnp.eye(value.shape[0], dtype=value.dtype))[0], False


REVERSE_WARNING = ("the residual function has no forward mode (a jax.custom_vjp inside it, such as "
                   "diffrax.RecursiveCheckpointAdjoint); its Jacobian is taken in reverse mode, one reverse pass per "
                   "residual. Build it with jp.trajectory_residuals, or simulate with adjoint=diffrax.ForwardMode(), "
                   "for one forward pass per parameter")


def residuals_and_jacobian_at(forward: Callable, backward: Callable, layout: tuple, model, theta):
    """`(r, J, forward)` of the model with its trained leaves set from `theta` (see
    `jacobian`; `forward` a 0-d boolean array). One program per residual function, layout and
    model structure (the functions and `layout` are static, the model's arrays are not): the
    least-squares steps, the uncertainty and every further fit of the same kind (another noise
    draw) share it. The model's concrete zeros are constants of the program (`freeze_zeros`)."""
    return _residuals_and_jacobian_at(forward, backward, layout, freeze_zeros(model), theta)


@eqx.filter_jit
def _residuals_and_jacobian_at(forward, backward, layout, model, theta):
    model = thaw_zeros(model)
    value, jac, fwd = jacobian(lambda th: forward(place(layout, model, th)), theta,
                               reverse_fn=lambda th: backward(place(layout, model, th)))
    return value, jac, jnp.asarray(fwd)


class _Zero(NamedTuple):
    """A concrete float array of zeros, by its shape and dtype: hashable, so a compiled program
    keyed on it holds the zeros as constants."""

    shape: tuple
    dtype: str


def freeze_zeros(tree):
    """`tree` with each concrete floating-point array that is all zeros replaced by a `_Zero`
    marker, a static leaf for `eqx.filter_jit`; `thaw_zeros` inside the program puts back NumPy
    zeros, concrete there. So the forces' specialisations on concrete zeros (a contact without
    friction skips its friction terms, `AbstractForce.specialize`) hold in a program that takes
    the model's other arrays as arguments."""

    def freeze(leaf):
        if isinstance(leaf, jax.core.Tracer) or not eqx.is_array(leaf) or not jnp.issubdtype(leaf.dtype, jnp.inexact):
            return leaf
        value = concrete(leaf)
        return _Zero(tuple(value.shape), str(value.dtype)) if value is not None and not np.any(value) else leaf

    return jtu.tree_map(freeze, tree)


def thaw_zeros(tree):
    """The inverse of `freeze_zeros`."""
    return jtu.tree_map(lambda leaf: np.zeros(leaf.shape, leaf.dtype) if isinstance(leaf, _Zero) else leaf, tree,
                        is_leaf=lambda leaf: isinstance(leaf, _Zero))


def residuals_at(fn: Callable, layout: tuple, model, theta):
    """`fn` of the model with its trained leaves set from `theta`, compiled once per residual
    function and layout (both static; the model's arrays are arguments, but for its concrete
    zeros, `freeze_zeros`)."""
    return _residuals_at(fn, layout, freeze_zeros(model), theta)


@eqx.filter_jit
def _residuals_at(fn, layout, model, theta):
    return fn(place(layout, thaw_zeros(model), theta))


def has_forward_mode(fn: Callable, theta) -> bool:
    """Whether `jax.jvp` passes through `fn` (it does not through a `jax.custom_vjp`). Lowered,
    not only traced: a custom_vjp inside a loop's body (diffrax's checkpointed adjoint) refuses
    forward mode only when the loop is lowered."""
    try:
        jax.jit(lambda t: jax.jvp(fn, (t,), (t,))).lower(theta)
    except TypeError as e:
        if "custom_vjp" in str(e) or "forward-mode" in str(e):
            return False
        raise
    return True
