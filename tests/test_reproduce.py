"""`pwapv reproduce` end to end (needs the synthesis side), and its summary numbers."""

import math
import re

import numpy as np
import pytest

import pwapv
from pwapv_jax._metrics import gain_usability, settling_time


def test_settling_time():
    t = np.linspace(0, 10, 11)
    x1 = np.zeros((11, 3))
    x1[:4, 0] = 1.0  # θ out of tolerance up to t = 3
    x1[6, 2] = 0.05  # y1 out at t = 6
    assert settling_time(t, x1) == pytest.approx(7.0)
    x1[-1, 1] = 0.1  # s1 out at the end: never settled, unless s1 is ignored
    assert math.isnan(settling_time(t, x1))
    assert settling_time(t, x1, include_s1=False) == pytest.approx(7.0)


def test_gain_usability_rejects_huge_gains():
    import jax.numpy as jnp

    import pwapv_jax as pj

    ctl = pj.PWAPVController.from_artifact(pj.demo_artifact())
    ok, why, kmax = gain_usability(ctl, -1.0, 1.0)
    assert ok and kmax < 10
    big = pj.PWAPVController(ctl.Q0 * 1e-6, ctl.Q1 * 1e-6, ctl.Y0, ctl.Y1, ctl.k0, ctl.k1,
                             ctl.edges, ctl.alpha, istar=ctl.istar)
    ok, why, kmax = gain_usability(big, -1.0, 1.0)
    assert not ok and "exceeds" in why and kmax > 1e3
    bad = pj.PWAPVController(-ctl.Q0, ctl.Q1, ctl.Y0, ctl.Y1, ctl.k0, ctl.k1, ctl.edges,
                             ctl.alpha, istar=ctl.istar)
    assert not gain_usability(bad, -1.0, 1.0)[0]
    assert jnp.isfinite(ctl.max_abs_gain(jnp.linspace(-1, 1, 5)))


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    """`pwapv reproduce`'s exit code and output folder. The job takes minutes, so where a run
    of it already exists (CI's first stage runs it from a bare install), the environment
    variable PWAPV_REPRODUCE_OUT names its folder and the tests read that; its exit code was
    checked by whoever ran it (CI stops there on a failure)."""
    import os
    from pathlib import Path

    from pwapv.cli import main

    done = os.environ.get("PWAPV_REPRODUCE_OUT")
    if done:
        out = Path(done)
        assert (out / "report.md").is_file(), f"PWAPV_REPRODUCE_OUT={done!r} has no report.md"
        return 0, out
    out = tmp_path_factory.mktemp("reproduce")
    return main(["reproduce", "--out", str(out)]), out


@pytest.mark.slow
def test_reproduce_runs_and_writes_everything(reproduced):
    # No wall-time assertion: its duration depends on the machine's load (it failed at 665 s
    # on 2 shared cores); speed is measured by benchmarks, not asserted by tests.
    rc, out = reproduced
    assert rc == 0
    report = (out / "report.md").read_text()
    figures = re.findall(r"`(fig6_\d\d_[a-z_]+\.png)`", report)
    expected = {f"fig6_{k:02d}" for k in (2, 3, 4, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16)}
    assert expected <= {f[:7] for f in figures}
    for f in figures:
        assert (out / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "## Comparison with Soeanto et al." in report


@pytest.mark.slow
def test_reproduce_certificate_is_reported_honestly(reproduced):
    _, out = reproduced
    report = (out / "report.md").read_text()
    for label in ("thesis", "recommended", "virtual-target"):
        # both syntheses produce gains on the thesis data, so both artifacts must be there
        art = pwapv.load_artifact(out / f"controller-{label}.json")
        row = next(line for line in report.splitlines() if line.startswith(f"| {label} ("))
        claimed, other = (("| certified |", "**not certified**")
                          if art["certificate"]["certified"] is True
                          else ("**not certified**", "| certified |"))
        assert claimed in row and other not in row
        margin = art["certificate"]["margin"]
        assert math.isfinite(margin)
        assert f"{margin:.3g}" in row


@pytest.mark.slow
def test_reproduce_states_the_voltage_claim(reproduced):
    _, out = reproduced
    report = (out / "report.md").read_text()
    claims = re.findall(r"Thesis claim \|V\| < 20 V: (holds|does \*\*not\*\* hold) for '([^']+)'"
                        r" — the largest \|V\| over the 5 cases is ([0-9.e+]+) V", report)
    assert claims, "the report must say whether |V| < 20 V holds, with the number"
    for verdict, _, value in claims:
        assert (verdict == "holds") == (float(value) < 20.0)


def _cells(line: str) -> list[str]:
    # split a Markdown table row on the pipes that are not escaped
    return [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]


@pytest.mark.slow
def test_report_reads_like_a_table(reproduced):
    _, out = reproduced
    lines = (out / "report.md").read_text().splitlines()
    assert lines[0].startswith("# ") and "## Summary" in lines[:8], "the summary comes first"
    tables, k = 0, 0
    while k < len(lines):
        if lines[k].startswith("|") and k + 1 < len(lines) and lines[k + 1].startswith("|---"):
            header = _cells(lines[k])
            tables += 1
            k += 2
            while k < len(lines) and lines[k].startswith("|"):
                row = _cells(lines[k])
                assert len(row) == len(header), f"row {lines[k]!r} has {len(row)} cells, " \
                                                f"header {len(header)}"
                for name, value in zip(header, row, strict=True):
                    if name.startswith("final θ"):
                        assert abs(float(value)) <= math.pi + 1e-9, f"θ not wrapped: {value}"
                k += 1
        else:
            k += 1
    assert tables >= 4


@pytest.mark.slow
def test_summary_compares_the_four_on_one_sweep(reproduced):
    """The summary table has the thesis, recommended, virtual-target and Soeanto rows, each
    simulated one with a converged fraction inside its interval."""
    _, out = reproduced
    lines = (out / "report.md").read_text().splitlines()
    start = lines.index("## Summary")
    rows = {}
    for line in lines[start:]:
        if line.startswith("| ") and not line.startswith("| controller"):
            cells = _cells(line)
            rows[cells[0]] = cells
        elif rows and not line.startswith("|"):
            break
    assert set(rows) == {"thesis", "recommended", "virtual-target", "Soeanto et al."}
    for name, cells in rows.items():
        if cells[4] == "not simulated":
            continue
        m = re.match(r"([0-9.]+) \[([0-9.]+), ([0-9.]+)\]", cells[4])
        assert m, cells
        frac, lo, hi = map(float, m.groups())
        assert lo <= frac <= hi


# --------------------------------------------------------------------------- the figures


def test_break_wraps_splits_the_line_at_each_wrap_only():
    from pwapv._reproduce import _break_wraps

    t = np.linspace(0.0, 10.0, 201)
    unwrapped = 2.0 + 1.5 * t  # crosses π, 3π, 5π: three wraps
    theta = (unwrapped + np.pi) % (2 * np.pi) - np.pi
    tb, thb = _break_wraps(t, theta)
    gaps = np.isnan(thb)
    assert gaps.sum() == int((unwrapped[-1] + np.pi) // (2 * np.pi)) == 3
    np.testing.assert_array_equal(thb[~gaps], theta)
    np.testing.assert_array_equal(tb[~gaps], t)
    assert np.isnan(tb[gaps]).all()
    # the drawn segments (consecutive finite samples) never jump across the plot
    seg = np.diff(thb)
    assert np.nanmax(np.abs(seg)) < 0.1
    smooth = np.sin(t)  # no wrap, no break
    assert not np.isnan(_break_wraps(t, smooth)[1]).any()


def _drawn(fig):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return canvas.get_renderer()


def test_a_long_title_is_wrapped_inside_the_figure():
    """`_title` keeps a title of three controller names inside a 7-inch figure, where the
    same text unwrapped runs off both sides."""
    from matplotlib.figure import Figure

    from pwapv._reproduce import _title

    text = ("Trajectory, case 1 (on the path, θ0 = π): 'Soeanto et al.'; 'recommended, gains "
            "separate 1/s'; 'virtual-target, gains separate 1/s, exact derivatives'")
    for wrap, inside in ((True, True), (False, False)):
        fig = Figure(figsize=(7, 5))
        fig.subplots().plot([0, 1])
        if wrap:
            _title(fig, text)
        else:
            fig.suptitle(text, fontsize=10)
        fig.tight_layout()
        box = fig.get_suptitle() and fig._suptitle.get_window_extent(_drawn(fig))
        fits = box.x0 >= 0 and box.x1 <= fig.bbox.width and box.y1 <= fig.bbox.height
        assert fits == inside, (wrap, box, fig.bbox)


@pytest.mark.parametrize("shape", [(20.0, 4.0), (6.0, 6.0), (3.0, 9.0)])
def test_plane_axes_fill_the_figure(shape):
    """Equal-aspect X–Y axes of wide, square and tall data cover most of the canvas (a
    fixed 7 x 6 figure left half of it blank for a wide path)."""
    from pwapv._reproduce import _plane

    w, h = shape
    fig, ax = _plane([np.array([0.0, w])], [np.array([0.0, h])])
    _drawn(fig)
    ax.apply_aspect()
    box = ax.get_window_extent()
    assert box.width * box.height / (fig.bbox.width * fig.bbox.height) > 0.5
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    assert x0 <= 0 and x1 >= w and y0 <= 0 and y1 >= h  # the data all shown
    # equal scales: a metre is as long across as up
    assert box.width / (x1 - x0) == pytest.approx(box.height / (y1 - y0), rel=1e-3)


def _pngs_and_report(out):
    report = (out / "report.md").read_text()
    return sorted(p.name for p in out.glob("*.png")), report


@pytest.mark.slow
def test_report_embeds_every_figure_with_a_caption(reproduced):
    _, out = reproduced
    pngs, report = _pngs_and_report(out)
    embedded = re.findall(r"^!\[(.*)\]\(([^)\s]+\.png)\)$", report, flags=re.M)
    names = [n for _, n in embedded]
    assert sorted(names) == pngs and len(set(names)) == len(names)
    for alt, name in embedded:
        caption = re.search(rf"^`{re.escape(name)}`: (.+)$", report, flags=re.M)
        assert caption and len(caption.group(1).split()) >= 8, name
        assert alt.strip(), name


@pytest.mark.slow
def test_every_figure_has_a_title_naming_controller_and_case(reproduced):
    """Each PNG carries the title drawn on it (the `Title` text of the file, written from
    the figure's own suptitle); the per-controller figures name a controller, and those of
    the particular case say so."""
    from PIL import Image

    _, out = reproduced
    pngs, _ = _pngs_and_report(out)
    names = ("thesis", "recommended", "virtual-target", "Soeanto et al.")
    for name in pngs:
        with Image.open(out / name) as im:
            title = im.text.get("Title", "")
        assert title.strip(), f"{name} has no title"
        if name.startswith(("fig6_0", "fig6_1", "side", "fig_vt", "fig_roc")) and not \
                name.startswith(("fig6_03", "fig6_04")):
            assert any(n in title for n in names), (name, title)
        if re.match(r"(fig6_(0[6-9]|1[0-6])|side\d_0[6-8]|fig_vt)", name):
            assert "case 1 (on the path, θ0 = π)" in title, (name, title)


@pytest.mark.slow
def test_roc_pairs_are_kept_and_mapped(reproduced):
    """The summary sweep's pairs are in roc-pairs.npz; each controller's converged fraction
    over them is the one in the summary table, and each has its map."""
    _, out = reproduced
    data = np.load(out / "roc-pairs.npz")
    lines = (out / "report.md").read_text().splitlines()
    n_ic = data["theta_0"].size
    assert data["converged"].shape == (data["label"].size, 16, n_ic)
    for k, label in enumerate(data["label"]):
        row = next(_cells(x) for x in lines[lines.index("## Summary"):]
                   if x.startswith(f"| {label} |"))
        assert row[4].startswith(f"{np.mean(data['converged'][k]):.3f} "), (label, row)
        slug = re.sub(r"[^0-9a-z]+", "-", str(label).lower()).strip("-")
        assert (out / f"fig_roc_{slug}.png").is_file(), slug
