"""Shared test setup: CPU only, float32 JAX (references are float64 NumPy written in the tests).

Also shared here (the suite must stay well inside CI's 15 minutes on 2 cores, where compiles dominate):
  * ``make test`` passes ``--dist loadgroup``: tests that share one expensive compiled function (the MJX
    validation of the test cube, the tiny detector's train step) are marked with an ``xdist_group`` and run on
    one worker, so the compile happens once, not once per worker that drew one of them. Unmarked tests are
    still spread one by one. (Plain ``-n N`` ignores the groups: the workers must see ``--dist loadgroup`` on
    the command line to tag their tests with the group.)
  * ``cheap_compiles()``: XLA CPU compiles at optimization level 0 for the MJX rollouts (about half the compile
    time of the default level; the 300-step runs take a few seconds longer, far less than the compile saves).
  * Reproducible randomness: NumPy generators in the tests take fixed seeds, and hypothesis runs the
    ``repro`` profile (derandomized: the same examples on every run, so CI cannot fail by luck of the draw).
    ``pytest --hypothesis-profile=explore`` draws fresh examples when hunting for new failures.
  * One persistent JAX compilation cache per test session (``JAX_COMPILATION_CACHE_DIR``, a fresh temporary
    folder made by the controlling process and removed at its end, unless the caller set one): the xdist
    workers and the subprocesses the tests start (CLI runs, two-process training, forced-device sharding)
    inherit it, so a program compiled in one process is loaded, not compiled again, in the others. XLA's
    cache key covers the program, the compile options (``cheap_compiles`` included), the JAX version and the
    backend, so a hit is the same executable; nothing persists between sessions, so CI's clean runs and local
    ones time the same work.
  * ``cube_validation`` / ``cube_mjx``: the test cube's grasp plan, validator, candidate batch and its MJX run,
    shared by tests/test_sim.py and tests/test_sharding.py (one grasp plan, one MJX compile per session).
"""
import contextlib
import dataclasses
import os
import shutil
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402

settings.register_profile("repro", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile("repro")


@contextlib.contextmanager
def cheap_compiles(on: bool = True):
    """XLA compiles inside the block skip most optimizations (``jax_disable_most_optimizations``: backend
    optimization level 0, no expensive LLVM passes); the flag is restored afterwards. ``on=False``: compiles
    inside the block use the default options (a test of the optimized program inside a cheap module)."""
    import jax

    old = jax.config.values["jax_disable_most_optimizations"]
    jax.config.update("jax_disable_most_optimizations", bool(on))
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", old)


_CACHE_ENV = "JAX_COMPILATION_CACHE_DIR"


def pytest_configure(config):
    # the controlling process (no xdist ``workerinput``) makes the session's cache before the workers start;
    # they and every subprocess inherit the variable, which JAX reads at import
    if not hasattr(config, "workerinput") and not os.environ.get(_CACHE_ENV):
        config._jax_cache_dir = tempfile.mkdtemp(prefix="jax-compile-cache-")
        os.environ[_CACHE_ENV] = config._jax_cache_dir
    config.addinivalue_line("markers", "cheap_compiles: the module's tests and module-scoped fixtures run inside "
                                       "cheap_compiles() (set it in the module's pytestmark)")


def pytest_unconfigure(config):
    path = getattr(config, "_jax_cache_dir", None)
    if path:
        os.environ.pop(_CACHE_ENV, None)
        shutil.rmtree(path, ignore_errors=True)


@pytest.fixture(scope="module", autouse=True)
def _cheap_compiles_module(request):
    """``pytestmark = pytest.mark.cheap_compiles``: the whole module (its tests and its module-scoped fixtures,
    which autouse puts after this one) compiles at XLA's level 0. For modules whose time is compiles, not
    runs: small arrays, few iterations. Session fixtures are set up before it and keep the default options.
    (A function compiled outside the block is reused inside it; one compiled inside is compiled again
    outside.)"""
    if request.node.get_closest_marker("cheap_compiles") is None:
        yield
        return
    with cheap_compiles():
        yield


@pytest.fixture(scope="session")
def cube_validation():
    """The test cube (5 cm, 100 g) resting at the origin, its top-down grasp plan (jaxhand.planning.grasp), a
    default-config GraspValidator, and a 5-row candidate batch: a known-good pinch and power grasp (rows 0, 1),
    the power grasp 25 cm away from the cube (2: an empty-handed lift), with NaN in its closing targets (3), and
    driven 6 cm too deep (4: through the table)."""
    import jax.numpy as jnp
    import numpy as np

    from jaxhand.planning import grasp
    from jaxhand.world import objects
    from jaxhand import sim
    from jaxhand.kinematics import hand as H

    hand = H.paper_hand()
    spec = objects.ObjectSpec("cube", (0.05,), mass=0.1)
    pos = np.array([0.0, 0.0, objects.object_rest_z(spec)])
    plan = grasp.plan_grasps(hand, spec, pos, config=grasp.GraspConfig(side=False))
    i_pinch = int(np.flatnonzero((plan.preshape == "pinch") & plan.feasible)[0])
    i_power = int(np.flatnonzero((plan.preshape == "power") & plan.feasible)[0])
    good = plan.candidates[np.array([i_pinch, i_power])]
    one = plan.candidates[np.array([i_power])]
    empty = dataclasses.replace(one, wrist_pos=one.wrist_pos + jnp.array([0.25, 0.0, 0.0]))
    nan = dataclasses.replace(one, q_close=one.q_close.at[0, 7].set(jnp.nan))
    deep = dataclasses.replace(one, wrist_pos=one.wrist_pos - jnp.array([0.0, 0.0, 0.06]))
    batch = sim.GraspCandidates.concatenate([good, empty, nan, deep])
    return dict(hand=hand, spec=spec, pos=pos, v=sim.GraspValidator(hand, spec), batch=batch)


@pytest.fixture(scope="session")
def cube_mjx(cube_validation):
    """``(records, verdicts)`` of ``validator.run_mjx(batch)`` as NumPy dicts (one compile, cheap_compiles)."""
    import jax
    import numpy as np

    with cheap_compiles():
        rec, res = cube_validation["v"].run_mjx(cube_validation["batch"])
        return jax.tree.map(np.asarray, rec), res.numpy()


@pytest.fixture(scope="session")
def cube_hypotheses(cube_validation):
    """Two object hypotheses of the test cube that share its geometry, for the robust validation tests
    (tests/test_sim.py on MJX's JAX backend and C, tests/test_warp_engine.py on Warp): the cube itself, and a 300 g
    one with friction 0.6 placed 2 mm off in x and y (its disturbance 3x)."""
    from jaxhand.world import objects

    spec = cube_validation["spec"]
    other = dataclasses.replace(spec, mass=0.3, friction=(0.6, 0.01, 1e-4))
    return [(spec, None, None), (other, (0.002, -0.002, objects.object_rest_z(other)), None)]
