"""The gradient checks' shared step: one jitted value_and_grad program gives both the gradient and its central
differences (a forward program beside it would be a second compile)."""

import jax


def gradient_and_central_difference(fn, x, h: float = 1e-5) -> tuple[float, float]:
    """(d fn / dx at the scalar x by reverse mode, (fn(x + h) - fn(x - h)) / 2h), both from one compiled program."""
    value_and_grad = jax.jit(jax.value_and_grad(fn))
    grad = float(value_and_grad(x)[1])
    return grad, (float(value_and_grad(x + h)[0]) - float(value_and_grad(x - h)[0])) / (2 * h)
