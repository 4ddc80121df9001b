"""Test configuration: every test runs JAX in float64, as the reference integrator does."""

import os


os.environ.setdefault("JAX_ENABLE_X64", "1")

# The commands run in-process and in subprocesses keep JAX's compiled programs in
# PWAPV_CACHE_DIR: a fresh folder of this test run, unless it is set (a folder shared between
# runs makes the later ones skip most compilations). Never the user's own cache folder.
if not os.environ.get("PWAPV_CACHE_DIR"):
    import atexit
    import shutil
    import tempfile

    os.environ["PWAPV_CACHE_DIR"] = tempfile.mkdtemp(prefix="pwapv-test-cache-")
    atexit.register(shutil.rmtree, os.environ["PWAPV_CACHE_DIR"], True)

try:  # the synthesis tests run without JAX
    import jax

    jax.config.update("jax_enable_x64", True)
except ImportError:  # pragma: no cover
    pass


import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_code():
    """Drop JAX's compiled executables after each test module. The suite compiles some
    hundreds of them; kept for the whole session, the process grew past 10 GB and XLA's
    compiler aborted (twice, at the same late test, tests/test_target.py; this machine's
    vm.max_map_count is 65530). No test relies on an executable compiled by another module."""
    yield
    if "jax" in globals():
        jax.clear_caches()


@pytest.fixture(scope="session")
def synthesized():
    """One synthesized artifact per formulation on the thesis data, built on first use.

    Returns a function `get(formulation) -> (artifact, Synthesizer)`.
    """
    import synthesis
    from pwapv_contract._frozen import thaw

    cache = {}

    def get(formulation):
        if formulation not in cache:
            cfg = synthesis.preset("thesis")
            cfg = synthesis.recommended(cfg) if formulation == "robust" else cfg.replace(
                formulation=formulation)
            s = synthesis.Synthesizer(cfg)
            # A mutable plain copy: tests deep-copy and edit it (the run validated it once).
            art = thaw(s.run())
            cache[formulation] = (art, s)
        return cache[formulation]

    return get


@pytest.fixture
def count_traces():
    """A context manager `count_traces(name)` yielding a list that collects one entry per jit
    trace of a function called `name` inside the block (JAX's own monitoring events)."""
    import contextlib

    import jax

    @contextlib.contextmanager
    def counting(name):
        found = []

        def listener(event, duration, **kwargs):
            if (event == "/jax/core/compile/jaxpr_trace_duration"
                    and kwargs.get("fun_name") == name):
                found.append(duration)

        jax.monitoring.register_event_duration_secs_listener(listener)
        try:
            yield found
        finally:
            jax.monitoring.unregister_event_duration_listener(listener)

    return counting
