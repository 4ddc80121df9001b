"""Every shipped sweep config in `pwapv/examples/` loads, validates and fits the default size
limits.

The README's commands name these files; a key renamed in a schema without the file following
would otherwise surface only when a user runs the command.
"""

from pathlib import Path

import pytest

import pwapv


ROOT = Path(__file__).resolve().parents[1]
SWEEPS = sorted(p.name for p in (ROOT / "pwapv" / "examples").glob("sweep*.toml"))


@pytest.mark.parametrize("name", SWEEPS)
def test_shipped_sweep_configs_load_and_fit_the_default_limits(name):
    cfg = pwapv.load_sweep_config(ROOT / "pwapv" / "examples" / name)
    cfg.check_size()  # the defaults of --max-memory / --max-steps
    assert cfg.n_pairs >= 1


def test_the_million_sweep_is_a_million_pairs_at_the_issue_settings():
    """issue 14's measurement: 10^6 kinematic trajectories of 200 s at dt 0.05 s."""
    cfg = pwapv.load_sweep_config(ROOT / "pwapv" / "examples" / "sweep-million.toml")
    s = cfg.simulation
    assert cfg.n_pairs == 2 ** 20
    assert (s["level"], s["t_final"], s["dt"]) == ("kinematic", 200.0, 0.05)
