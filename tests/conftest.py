"""Test configuration: every test runs JAX in float64, as the reference integrator does."""

import os


os.environ.setdefault("JAX_ENABLE_X64", "1")

try:  # the synthesis tests run without JAX
    import jax

    jax.config.update("jax_enable_x64", True)
except ImportError:  # pragma: no cover
    pass


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def synthesized():
    """One synthesized artifact per formulation on the thesis data, built on first use.

    Returns a function `get(formulation) -> (artifact, Synthesizer)`.
    """
    import pwapv
    import synthesis

    cache = {}

    def get(formulation):
        if formulation not in cache:
            cfg = synthesis.preset("thesis")
            cfg = synthesis.recommended(cfg) if formulation == "robust" else cfg.replace(
                formulation=formulation)
            s = synthesis.Synthesizer(cfg)
            art = pwapv.validate_artifact(s.run())
            cache[formulation] = (art, s)
        return cache[formulation]

    return get
