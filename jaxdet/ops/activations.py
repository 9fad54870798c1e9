"""ReLU whose gradient reads its output, not its input.

``jax.nn.relu``'s derivative is ``x > 0`` of the *input* ``x``, so in a training step the pre-activation of
every layer stays alive until the backward pass. A train-step profile on an H200 shows what XLA
makes of that: the pre-activations written by cuDNN's convolution + bias, and ReLU passes of their own over
them (``loop_maximum_fusion`` kernels, ~0.7 ms per batch-8 step), where inference's profile has the ReLU inside
cuDNN's fused convolution + bias + activation. ``relu(x) > 0`` holds exactly where ``x > 0`` holds, so the
same mask comes from the output, which the next layer keeps for its own weight gradient anyway; nothing is
stored twice and the forward matches inference's fused kernels.

The gradient is the same as ``jax.nn.relu``'s everywhere: 1 where x > 0; 0 where x <= 0, at x = 0, and at
NaN (NaN > 0 is false; the value itself is NaN, as ``jnp.maximum`` gives). A ``custom_vjp``: reverse mode
(``jax.grad``, ``jax.vjp``) only; ``jax.jvp`` / ``jax.jacfwd`` through it raise, as through any custom VJP.

``relu(x, grad_from="input")`` is ``jax.nn.relu`` itself (the model's ``ModelConfig.impl.relu_grad``; the
benchmarks' A/B rows).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

GRAD_FROMS = ("output", "input")
"""The values of :func:`relu`'s ``grad_from``."""


@jax.custom_vjp
def _relu_out(x):
    return jnp.maximum(x, jnp.zeros((), x.dtype))


def _fwd(x):
    y = _relu_out(x)
    return y, y


def _bwd(y, g):
    return (jnp.where(y > 0, g, jnp.zeros((), g.dtype)),)


_relu_out.defvjp(_fwd, _bwd)


def relu(x: jax.Array, *, grad_from: str = "output") -> jax.Array:
    """``max(x, 0)`` elementwise, any shape, float dtype kept; gradient 1 where x > 0 else 0.

    ``grad_from`` (static): "output" (default: the gradient computed from the output, see the module
    docstring) or "input" (``jax.nn.relu``, whose backward keeps a mask of the input).
    Raises TypeError for non-float input, ValueError for another ``grad_from``."""
    if grad_from not in GRAD_FROMS:
        raise ValueError(f"relu: grad_from must be one of {GRAD_FROMS}, got {grad_from!r}")
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise TypeError(f"relu expects a float array, got dtype {x.dtype}")
    if grad_from == "input":
        return jax.nn.relu(x)
    return _relu_out(x)
