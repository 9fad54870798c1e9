"""A batched Cholesky on the CPU that cannot deadlock XLA's thread pool (jaxlib < 0.11).

MJX factorizes matrices with ``jax.scipy.linalg.cho_factor`` three times per step (the mass matrix, the Newton
solver's Hessian, the implicit integrator's matrix); under ``vmap`` over grasp candidates each is one batched
Cholesky. jaxlib 0.10's CPU kernel for it (LAPACK ``potrf`` through XLA's FFI) splits a batch into chunks on
XLA's intra-op thread pool and blocks the pool thread it runs on until they finish. Two such ops that XLA runs
concurrently (the mass matrix's and the Hessian's factorizations of one step do not depend on each other) can
each take a thread and then wait forever for the chunks queued behind them: on a 2-core machine (a pool of two
threads) ``jaxhand grasp`` hung for good in its validation on a rendered 128 x 160 frame, every thread of the
process asleep (``tests/test_cpu_cholesky.py`` has a reproducer). ``--xla_cpu_multi_thread_eigen=false``
does not help; jaxlib 0.11 runs the chunks inline in open-source builds, but Python 3.11 has no jaxlib 0.11.

:func:`install` lowers a batched Cholesky on the CPU as a loop (``lax.map``) of single-matrix LAPACK calls,
which jaxlib runs inline on the calling thread: the same LAPACK routine on the same matrices, so the same
factors to the bit, at about twice the batched call's time (40 x 40 matrices, batch 64 to 256, 2-core CPU).
Unbatched Choleskys, other backends and jaxlib >= 0.11 keep JAX's own lowering. ``jaxhand.sim`` installs it on
import.
"""
from __future__ import annotations

from jax import lax

_INSTALLED = False


def needed() -> bool:
    """Whether this jaxlib's CPU Cholesky fans a batch out over the thread pool (jaxlib < 0.11)."""
    import jaxlib

    major, minor = (int(p) for p in jaxlib.__version__.split(".")[:2])
    return (major, minor) < (0, 11)


def install() -> bool:
    """Register the looped CPU lowering of ``lax.linalg.cholesky_p`` (idempotent). Returns whether it is in
    place (False on jaxlib >= 0.11, where nothing is changed)."""
    global _INSTALLED
    if _INSTALLED or not needed():
        return _INSTALLED
    try:  # JAX internals of the pinned 0.10 line; another version without them keeps JAX's lowering, and a warning
        from jax._src.interpreters import mlir
        from jax._src.lax import linalg as _linalg

        single = _linalg._cholesky_cpu_lowering  # jaxlib's rule: the LAPACK potrf FFI call
        prim = _linalg.cholesky_p
    except (ImportError, AttributeError) as e:
        import warnings

        warnings.warn(f"jaxhand.sim.cpu_cholesky not installed ({e}): batched CPU Choleskys (MJX) may deadlock XLA's "
                      f"thread pool on a machine with few cores", RuntimeWarning, stacklevel=2)
        return False

    def looped(x):
        flat = x.reshape((-1,) + x.shape[-2:])
        return lax.map(prim.bind, flat).reshape(x.shape)

    def rule(ctx, operand):
        if len(ctx.avals_in[0].shape) == 2:  # one matrix: jaxlib runs it inline already
            return single(ctx, operand)
        return mlir.lower_fun(looped, multiple_results=False)(ctx, operand)

    mlir.register_lowering(prim, rule, platform="cpu")
    _INSTALLED = True
    return True


__all__ = ["install", "needed"]
