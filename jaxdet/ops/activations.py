"""ReLU whose gradient reads its output, not its input.

``jax.nn.relu``'s derivative is ``x > 0`` of the *input* ``x``, so in a training step the pre-activation of
every layer stays alive until the backward pass. Session 19's train-step profile on an H200 shows what XLA
makes of that: the pre-activations written by cuDNN's convolution + bias, and ReLU passes of their own over
them (``loop_maximum_fusion`` kernels, ~0.7 ms per batch-8 step), where inference's profile has the ReLU inside
cuDNN's fused convolution + bias + activation. ``relu(x) > 0`` holds exactly where ``x > 0`` holds, so the
same mask comes from the output, which the next layer keeps for its own weight gradient anyway; nothing is
stored twice and the forward matches inference's fused kernels.

The gradient is the same as ``jax.nn.relu``'s everywhere: 1 where x > 0; 0 where x <= 0, at x = 0, and at
NaN (NaN > 0 is false; the value itself is NaN, as ``jnp.maximum`` gives). A ``custom_vjp``: reverse mode
(``jax.grad``, ``jax.vjp``) only; ``jax.jvp`` / ``jax.jacfwd`` through it raise, as through any custom VJP.

``GRAD_FROM = "input"`` makes :func:`relu` ``jax.nn.relu`` itself (experiments/detector/bench_detector.py's A/B rows;
read when a function is traced). Not timed on a GPU yet (session 20 had no device time; the bench's
``relu_grad=input`` rows are the A/B).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

GRAD_FROM = "output"


@jax.custom_vjp
def _relu_out(x):
    return jnp.maximum(x, jnp.zeros((), x.dtype))


def _fwd(x):
    y = _relu_out(x)
    return y, y


def _bwd(y, g):
    return (jnp.where(y > 0, g, jnp.zeros((), g.dtype)),)


_relu_out.defvjp(_fwd, _bwd)


def relu(x: jax.Array) -> jax.Array:
    """``max(x, 0)`` elementwise, any shape, float dtype kept; gradient 1 where x > 0 else 0, computed from
    the output (module docstring). Raises TypeError for non-float input."""
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise TypeError(f"relu expects a float array, got dtype {x.dtype}")
    if GRAD_FROM == "input":
        return jax.nn.relu(x)
    if GRAD_FROM != "output":
        raise ValueError(f"jaxdet.ops.activations.GRAD_FROM must be 'output' or 'input', got {GRAD_FROM!r}")
    return _relu_out(x)
