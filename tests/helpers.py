"""Independent references for the tests (Witkin's explicit force laws, written out in numpy),
central finite differences, one compiled program for a value and its derivative, and the
derivatives of an energy that implicit steps and their gradients take."""

import jax
import jax.numpy as jnp
import numpy as np


def lecture_spring_forces(x, v, pairs, ks, kd, r):
    """Witkin's damped spring, accumulated per particle:
    f1 = -[ks(|l| - r) + kd (l_dot . l)/|l|] l/|l|, f2 = -f1, with l = x1 - x2."""
    x, v = np.asarray(x, float), np.asarray(v, float)
    pairs = np.asarray(pairs)
    s = len(pairs)
    ks, kd, r = (np.broadcast_to(np.asarray(a, float), (s,)) for a in (ks, kd, r))
    f = np.zeros_like(x)
    for k, (i, j) in enumerate(pairs):
        l = x[i] - x[j]
        ldot = v[i] - v[j]
        n = np.linalg.norm(l)
        f1 = -(ks[k] * (n - r[k]) + kd[k] * ldot @ l / n) * l / n
        f[i] += f1
        f[j] -= f1
    return f


def central_difference(fn, x, eps):
    """Central finite-difference gradient of a scalar `fn` at array `x` (float64); `eps` is a
    scalar or one step per entry of `x`."""
    x = np.asarray(x, float)
    eps = np.broadcast_to(np.asarray(eps, float), x.shape)
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[idx] = eps[idx]
        g[idx] = (float(fn(x + e)) - float(fn(x - e))) / (2 * eps[idx])
    return g


def value_and_derivative(loss, argnums=0, forward=False):
    """`loss` and its derivative as one jitted function returning `(value, derivative)`:
    `jax.value_and_grad`, or with `forward` `jax.jacfwd` carrying the value as its auxiliary
    output. A test's finite differences evaluate this same compiled program's values, so the
    derivative and the differences it is checked against cost one compilation, not two."""
    if forward:
        twice = lambda value: (value, value)
        with_value = jax.jacfwd(lambda *a: twice(loss(*a)), argnums=argnums, has_aux=True)
        return jax.jit(lambda *a: tuple(reversed(with_value(*a))))
    return jax.jit(jax.value_and_grad(loss, argnums=argnums))


def step_derivatives(energy, x, v):
    """What an implicit step and its gradient take of a scalar `energy(x)`: its gradient, its
    Hessian product H v (the step's matrix) and the gradient of v.H v (the product's pullback)."""
    grad = jax.grad(energy)
    product = lambda x: jax.jvp(grad, (x,), (v,))[1]
    return grad(x), product(x), jax.grad(lambda x: jnp.vdot(v, product(x)))(x)
