"""pwapv.plot: each function returns a Figure whose artists hold the values computed here
independently (numpy on the Dataset built by the test), and grid_dims unstacks a grid sweep
as a numpy reshape of the flat initial-condition index does."""

import json

import numpy as np
import pytest
import xarray as xr
from matplotlib.figure import Figure
from scipy import stats

import pwapv.cli as cli
from pwapv import plot
from pwapv_contract import InputError


def grid_sweep(counts=(3, 2, 4), n_prof=3, seed=0, sobol=False):
    """A sweep-file-shaped Dataset: the grid in the sweep's order (meshgrid "ij", C order)."""
    rng = np.random.default_rng(seed)
    axes = [np.linspace(-1, 1, n) for n in counts]
    pts = np.stack([m.ravel() for m in np.meshgrid(*axes, indexing="ij")], axis=1)
    if sobol:
        pts = rng.uniform(-1, 1, pts.shape)
    n_ic = len(pts)
    conv = rng.random((n_prof, n_ic)) < 0.6
    settle = np.where(conv, rng.uniform(5, 50, conv.shape), np.nan)
    return xr.Dataset(
        {"converged": (("profile", "ic"), conv),
         "failed": (("profile", "ic"), np.zeros_like(conv)),
         "finished": (("profile", "ic"), np.ones_like(conv)),
         "settling_time": (("profile", "ic"), settle),
         "y1_final": (("profile", "ic"), rng.normal(size=conv.shape))},
        coords={"profile": np.arange(n_prof), "ic": np.arange(n_ic),
                "theta_0": ("ic", pts[:, 0]), "s1_0": ("ic", pts[:, 1]),
                "y1_0": ("ic", pts[:, 2])},
        attrs={"level": "kinematic"})


def test_grid_dims_is_the_numpy_reshape_of_the_flat_index():
    ds = grid_sweep()
    g = plot.grid_dims(ds)
    assert dict(g["converged"].sizes) == {"profile": 3, "theta_0": 3, "s1_0": 2, "y1_0": 4}
    want = ds["converged"].values.reshape(3, 3, 2, 4)
    np.testing.assert_array_equal(g["converged"].transpose("profile", "theta_0", "s1_0",
                                                           "y1_0").values, want)
    np.testing.assert_array_equal(g["theta_0"].values, np.linspace(-1, 1, 3))
    np.testing.assert_array_equal(g["y1_0"].values, np.linspace(-1, 1, 4))
    # one pair by hand: flat ic = (a * 2 + b) * 4 + c
    a, b, c = 2, 1, 3
    assert g["y1_final"].sel(theta_0=1.0, s1_0=1.0, y1_0=1.0).values[1] == \
        ds["y1_final"].values[1, (a * 2 + b) * 4 + c]


def test_grid_dims_refuses_points_that_are_no_grid():
    with pytest.raises(InputError, match="not a full grid over theta_0, s1_0, y1_0"):
        plot.grid_dims(grid_sweep(sobol=True))
    shuffled = grid_sweep().isel(ic=np.random.default_rng(1).permutation(24))
    with pytest.raises(InputError, match="in the sweep's order"):
        plot.grid_dims(shuffled)


def test_roc_map_shows_the_fraction_over_profiles_on_the_slice():
    ds = grid_sweep()
    fig = plot.roc_map(ds, "theta", "y1", at={"s1": 1.0}, title="law")
    assert isinstance(fig, Figure)
    main = [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]
    assert len(main) == 2 and len(fig.axes) == 4  # two panels, two colorbars
    assert main[0].get_xlabel() == "theta_0 [rad]" and main[0].get_ylabel() == "y1_0 [m]"
    sc = main[0].collections[0]
    on = ds["s1_0"].values == 1.0  # the slice: the grid value nearest 1.0
    np.testing.assert_array_equal(sc.get_offsets(),
                                  np.stack([ds["theta_0"].values[on], ds["y1_0"].values[on]], 1))
    np.testing.assert_allclose(sc.get_array(), ds["converged"].values.mean(axis=0)[on])
    assert "s1_0 = +1" in fig.get_suptitle() and "(12 ICs × 3 profiles)" in fig.get_suptitle()


@pytest.mark.parametrize("n_prof", [2, 3, 16])
def test_roc_map_fraction_bar_is_ticked_at_its_categories(n_prof):
    """The converged-fraction colour bar has P + 1 colours, one per count of converged
    profiles; its labelled ticks sit on those counts only (none outside [0, 1])."""
    fig = plot.roc_map(grid_sweep(n_prof=n_prof), "theta", "y1")
    fig.canvas.draw()
    bar = next(ax for ax in fig.axes if ax.get_label() == "<colorbar>")
    ticks = bar.get_yticks()
    k = ticks * n_prof
    np.testing.assert_allclose(k, np.round(k), atol=1e-9)  # every tick is a count k/P
    assert ticks.min() == 0.0 and ticks.max() == 1.0
    labels = [t.get_text() for t in bar.get_yticklabels()]
    assert labels == [f"{round(v)}/{n_prof}" for v in k]
    every = sorted({*ticks, *bar.yaxis.get_minorticklocs()})
    np.testing.assert_allclose(every, np.arange(n_prof + 1) / n_prof, atol=1e-12)


def test_roc_map_names_the_allowed_axes():
    with pytest.raises(InputError, match=r"y = 'u': expected one of s1, y1"):
        plot.roc_map(grid_sweep(), "theta", "u")


def test_profile_fractions_are_wilson_intervals_per_profile():
    ds = grid_sweep()
    fig = plot.profile_fractions(ds)
    ax = fig.axes[0]
    line = ax.lines[0]
    conv = ds["converged"].values
    np.testing.assert_allclose(line.get_ydata(), conv.mean(axis=1))
    lo, hi = [], []
    for p in range(3):
        ci = stats.binomtest(int(conv[p].sum()), conv.shape[1]).proportion_ci(method="wilson")
        lo.append(ci.low)
        hi.append(ci.high)
    bars = ax.collections[0].get_segments()  # the error bars, one segment per profile
    np.testing.assert_allclose([s[:, 1].min() for s in bars], lo, atol=1e-12)
    np.testing.assert_allclose([s[:, 1].max() for s in bars], hi, atol=1e-12)


def test_unfinished_pairs_are_left_out_of_the_fractions():
    """An interrupted sweep as `open_sweep` returns it: the pairs not computed are False in
    `converged` and `finished`; the fractions count the finished pairs only."""
    ds = grid_sweep(seed=3)
    finished = np.ones(ds["converged"].shape, bool)
    finished[1, 5:] = False
    finished[2] = False
    ds["finished"] = (("profile", "ic"), finished)
    ds["converged"] = ds["converged"] & ds["finished"]
    conv = ds["converged"].values
    line = plot.profile_fractions(ds).axes[0].lines[0]
    np.testing.assert_allclose(line.get_ydata()[:2], [conv[0].mean(), conv[1, :5].mean()])
    fig = plot.roc_map(ds, "theta", "y1", at={"s1": 1.0})
    on = ds["s1_0"].values == 1.0
    want = [conv[finished[:, i], i].mean() for i in np.flatnonzero(on)]
    got = [ax for ax in fig.axes if ax.get_label() != "<colorbar>"][0].collections[0]
    np.testing.assert_allclose(got.get_array(), want)


def test_law_fractions_one_bar_per_law_with_its_interval():
    a, b = grid_sweep(seed=1), grid_sweep(seed=2)
    fig = plot.law_fractions({"design": a, "soeanto": b})
    ax = fig.axes[0]
    heights = [p.get_height() for p in ax.patches]
    np.testing.assert_allclose(heights, [a["converged"].values.mean(),
                                         b["converged"].values.mean()])
    assert [t.get_text() for t in ax.get_xticklabels()] == ["design", "soeanto"]
    segments = ax.collections[0].get_segments()
    for seg, h in zip(segments, heights, strict=True):
        assert seg[:, 1].min() <= h <= seg[:, 1].max()  # the interval holds its estimate
    assert "3 profiles x 24 initial conditions" in ax.get_title()
    with pytest.raises(InputError, match="sweeps is empty"):
        plot.law_fractions({})


def test_simulation_plots_the_npz_arrays(tmp_path):
    t = np.linspace(0, 10, 101)
    x = np.stack([np.exp(-t), 0.5 * np.exp(-t), np.sin(t), 0.1 + 0 * t, 0 * t], axis=1)
    path = tmp_path / "sim.npz"
    np.savez(path, t=t, x=x, state_names=np.array(["theta", "s1", "y1", "u", "r"]),
             inputs=np.stack([t, -t], 1), input_names=np.array(["T_R", "T_L"]),
             level=np.array("dynamic"))
    fig = plot.simulation(path)
    assert len(fig.axes) == 3  # kinematic errors, u and r, inputs
    kin, dyn, inp = fig.axes
    assert [ln.get_label() for ln in kin.lines] == ["theta [rad]", "s1 [m]", "y1 [m]"]
    np.testing.assert_array_equal(kin.lines[2].get_ydata(), np.sin(t))
    assert [ln.get_label() for ln in dyn.lines] == ["u [m/s]", "r [rad/s]"]
    np.testing.assert_array_equal(inp.lines[1].get_ydata(), -t)
    assert "dynamic level" in kin.get_title()
    with pytest.raises(InputError, match="has no inputs, input_names"):
        plot.simulation({"t": t, "x": x, "state_names": ["theta"]})


def test_simulation_of_a_real_simulate_run(tmp_path):
    out = tmp_path / "run.npz"
    assert cli.main(["simulate", "--controller", "tests/data/jax_demo_controller.json",
                     "--profile", str(_profile(tmp_path)), "--x0", "0.5,0.1,0.2",
                     "--t-final", "2", "--out", str(out), "-q"]) == 0
    fig = plot.simulation(out)
    data = np.load(out)
    assert len(fig.axes) == 2  # kinematic: errors and r_des
    np.testing.assert_array_equal(fig.axes[0].lines[0].get_ydata(), data["x"][:, 0])


def _profile(tmp_path):
    p = tmp_path / "profile.json"
    p.write_text(json.dumps({"t": [0.0, 10.0], "c": [0.0, 0.0]}))
    return p


def test_robustness_curve_plots_the_cells_of_an_axis():
    from pwapv._robustness import Axis, Cell, StudyResult

    axis = Axis("clip", "simulation.saturation", ("off", 12.0, 6.0))
    fr = {"a": [0.9, 0.8, 0.3], "b": [0.7, 0.7, 0.6]}
    cells = tuple(Cell("clip", k, axis.level_text(k), c, "f.nc", fr[c][k], fr[c][k] - 0.1,
                       fr[c][k] + 0.05, "", 32, 0, 10.0 + k, 5.0, 8.0, 1.0)
                  for c in fr for k in range(3))
    result = StudyResult((axis,), ("a", "b"), cells, 0.9)
    fig = plot.robustness_curve(result)
    ax0 = fig.axes[0]
    assert [ln.get_label() for ln in ax0.lines] == ["a", "b"]
    np.testing.assert_allclose(ax0.lines[0].get_ydata(), fr["a"])
    band = ax0.collections[0].get_paths()[0].vertices[:, 1]
    assert band.min() == pytest.approx(0.2) and band.max() == pytest.approx(0.95)
    assert [t.get_text() for t in ax0.get_xticklabels()] == [axis.level_text(k)
                                                             for k in range(3)]
    with pytest.raises(InputError, match="axis = 'x': expected one of clip"):
        plot.robustness_curve(result, "x")
