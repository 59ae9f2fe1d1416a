"""Figures 4 and 5 (quadcosim.cosim.plots): the PNGs are written and show the CSV's data."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from quadcosim.cosim import plots  # noqa: E402

from helpers import GC_PROBE, start_run  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
T = 1.0 / 14.0


def synthetic_results(duration: float = 3.0) -> dict[str, np.ndarray]:
    """A decaying response towards hover at 30 cm, sampled at k T, with an unknown column."""
    t = np.arange(0.0, duration + 1e-9, T)
    d = {"time": t}
    d["x_ref"] = 0.1 * np.sin(0.5 * t)
    d["y_ref"] = np.zeros_like(t)
    d["z_ref"] = np.full_like(t, 0.3)
    d["psi_ref"] = np.full_like(t, 0.05)
    d["x"] = d["x_ref"] + 0.2 * np.exp(-t) * np.cos(2 * t)
    d["y"] = -0.1 * np.exp(-0.7 * t)
    d["z"] = 0.3 * (1 - np.exp(-1.5 * t))
    d["psi"] = 0.05 + 0.2 * np.exp(-t)
    d["theta"] = 0.05 * np.exp(-t) * np.sin(3 * t)
    d["phi"] = -0.03 * np.exp(-t) * np.sin(3 * t)
    d["u"] = 4.9 + 2.0 * np.exp(-2 * t)
    d["tau_psi"] = -0.4 * np.exp(-t)
    d["tau_theta"] = np.clip(-3 * np.exp(-t) * np.cos(3 * t), -2, 2)
    d["tau_phi"] = np.clip(2.5 * np.exp(-t) * np.cos(3 * t), -2, 2)
    for i in range(1, 5):
        d[f"w{i}"] = 650.0 + 10 * i * np.exp(-t)
    d["battery_voltage"] = np.full_like(t, 11.1)       # not a known column: ignored
    return d


def write_csv(path, results: dict[str, np.ndarray], columns=None) -> None:
    columns = list(results) if columns is None else columns
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(columns)
        for i in range(len(results["time"])):
            w.writerow([repr(float(results[c][i])) for c in columns])


def png_shape(path):
    """(height, width) of a PNG, after checking its magic bytes."""
    from matplotlib.image import imread

    with open(path, "rb") as f:
        assert f.read(8) == PNG_MAGIC, f"{path} is not a PNG"
    return imread(path).shape[:2]


def line(fig, axes_label: str, gid: str):
    (ax,) = [a for a in fig.axes if a.get_label() == axes_label]
    found = [ln for ln in ax.get_lines() if ln.get_gid() == gid]
    assert found, f"no line {gid!r} in axes {axes_label!r}"
    return found


@pytest.fixture(scope="module")
def data():
    return synthetic_results()


@pytest.fixture(scope="module")
def csv_path(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("results") / "results.csv"
    write_csv(path, data)
    return path


def test_module_import_does_not_import_matplotlib():
    code = "import sys, quadcosim.cosim.plots; assert 'matplotlib' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_read_results_round_trip(csv_path, data):
    results = plots.read_results(csv_path)
    assert set(results) == set(data)
    for name, values in data.items():
        np.testing.assert_array_equal(results[name], values)


def test_write_figures_writes_two_pngs_of_the_documented_size(csv_path, tmp_path):
    paths = plots.write_figures(csv_path, tmp_path / "figs", title="hover",
                                saturation={"theta": 2.0, "phi": 2.0})
    assert paths == [tmp_path / "figs" / "fig4.png", tmp_path / "figs" / "fig5.png"]
    w4, h4 = (round(s * plots.DPI) for s in plots.FIG4_SIZE)
    w5, h5 = (round(s * plots.DPI) for s in plots.FIG5_SIZE)
    assert png_shape(paths[0]) == (h4, w4) == (1000, 800)
    assert png_shape(paths[1]) == (h5, w5)


def test_figure4_lines_are_the_csv_columns(csv_path, data, tmp_path):
    results = plots.read_results(csv_path)
    fig = plots.figure4(results, tmp_path / "fig4.png")
    assert png_shape(tmp_path / "fig4.png") == (1000, 800)
    assert [a.get_label() for a in fig.axes] == ["x", "y", "z", "psi", "theta", "phi"]
    refs = {"x": "x_ref", "y": "y_ref", "z": "z_ref", "psi": "psi_ref"}
    for col in ["x", "y", "z", "psi", "theta", "phi"]:
        (measured,) = line(fig, col, f"{col}:measured")
        (reference,) = line(fig, col, f"{col}:reference")
        np.testing.assert_array_equal(measured.get_xdata(), data["time"])
        np.testing.assert_array_equal(measured.get_ydata(), data[col])
        np.testing.assert_array_equal(reference.get_xdata(), data["time"])
        expected_ref = data[refs[col]] if col in refs else np.zeros_like(data["time"])
        np.testing.assert_array_equal(reference.get_ydata(), expected_ref)
        assert measured.get_linestyle() == "-"
        assert reference.get_linestyle() == ":"
    # the z panel in particular: solid z, dotted z_ref
    (z_line,) = line(fig, "z", "z:measured")
    np.testing.assert_array_equal(z_line.get_ydata(), data["z"])
    # shared time axis, labelled once at the bottom; units in the y labels
    assert fig.axes[-1].get_xlabel() == "t [s]"
    assert all(a.get_shared_x_axes().joined(a, fig.axes[0]) for a in fig.axes)
    assert [a.get_ylabel().split()[-1] for a in fig.axes] == ["[m]"] * 3 + ["[rad]"] * 3
    labels = [t.get_text() for leg in fig.legends for t in leg.get_texts()]
    assert labels == ["measured", "reference"]


def test_figure5_lines_and_saturation(data, tmp_path):
    fig = plots.figure5(data, tmp_path / "fig5.png", saturation={"theta": 2.0, "phi": 1.5})
    assert [a.get_label() for a in fig.axes] == ["u", "tau_psi", "tau_theta", "tau_phi"]
    for col in ["u", "tau_psi", "tau_theta", "tau_phi"]:
        (ln,) = line(fig, col, f"{col}:input")
        np.testing.assert_array_equal(ln.get_xdata(), data["time"])
        np.testing.assert_array_equal(ln.get_ydata(), data[col])
    for col, m in [("tau_theta", 2.0), ("tau_phi", 1.5)]:
        sat = line(fig, col, f"{col}:saturation")
        assert sorted(float(s.get_ydata()[0]) for s in sat) == [-m, m]
        assert all(s.get_linestyle() == "--" for s in sat)
    for col in ["u", "tau_psi"]:
        (ax,) = [a for a in fig.axes if a.get_label() == col]
        assert not [ln for ln in ax.get_lines() if ln.get_gid() == f"{col}:saturation"]
    assert fig.axes[0].get_ylabel() == "u [N]"
    assert all(a.get_ylabel().endswith("[rad/s²]") for a in fig.axes[1:])
    # without saturation: no dashed lines at all
    fig = plots.build_figure5(data)
    data_lines = [ln for a in fig.axes for ln in a.get_lines()
                  if ln.get_gid() not in ("value ticks", "value grid", "time grid",
                                          "time ticks")]
    assert data_lines and all(ln.get_linestyle() == "-" for ln in data_lines)


def test_header_only_csv_gives_no_data_figures(tmp_path):
    path = tmp_path / "empty.csv"
    path.write_text(",".join(plots.REQUIRED_COLUMNS) + "\n")
    results = plots.read_results(path)
    assert all(len(v) == 0 for v in results.values())
    paths = plots.write_figures(path, tmp_path / "figs", saturation={"theta": 2.0})
    assert png_shape(paths[0]) == (1000, 800)
    assert png_shape(paths[1]) == (800, 800)
    for fig in (plots.build_figure4(results), plots.build_figure5(results)):
        texts = [t.get_text() for a in fig.axes for t in a.texts]
        assert texts == ["no data"] * len(fig.axes)


def test_early_stop_with_cut_last_line(tmp_path, data):
    path = tmp_path / "short.csv"
    write_csv(path, {k: v[:5] for k, v in data.items()})
    with open(path, "a") as f:
        f.write("0.357,0.1,0.2")                  # killed while writing row 6
    results = plots.read_results(path)
    assert len(results["time"]) == 5
    fig = plots.build_figure4(results)
    (z_line,) = line(fig, "z", "z:measured")
    np.testing.assert_array_equal(z_line.get_ydata(), data["z"][:5])


@pytest.mark.parametrize("column", ["z_ref", "tau_phi", "w4", "time"])
def test_missing_column_is_named(tmp_path, data, column):
    path = tmp_path / "missing.csv"
    write_csv(path, data, [c for c in data if c != column])
    with pytest.raises(ValueError, match=rf"\b{column}\b"):
        plots.read_results(path)
    with pytest.raises(ValueError, match=rf"\b{column}\b"):
        plots.write_figures(path, tmp_path / "figs")
    assert not (tmp_path / "figs").exists()


def test_builders_check_their_columns(data):
    with pytest.raises(ValueError, match="psi_ref"):
        plots.build_figure4({k: v for k, v in data.items() if k != "psi_ref"})
    with pytest.raises(ValueError, match="tau_theta"):
        plots.build_figure5({k: v for k, v in data.items() if k != "tau_theta"})
    with pytest.raises(ValueError, match="one length"):
        plots.build_figure4({**data, "z": data["z"][:-1]})


def test_bad_input(tmp_path, data):
    path = tmp_path / "bad.csv"
    write_csv(path, {k: v[:3] for k, v in data.items()})
    text = path.read_text().splitlines()
    fields = text[2].split(",")
    fields[3] = "oops"
    text[2] = ",".join(fields)
    path.write_text("\n".join(text) + "\n")
    with pytest.raises(ValueError, match="line 3.*oops"):
        plots.read_results(path)
    (tmp_path / "void.csv").write_text("")
    with pytest.raises(ValueError, match="no header"):
        plots.read_results(tmp_path / "void.csv")
    with pytest.raises(ValueError, match="unknown saturation"):
        plots.build_figure5(data, saturation={"pitch": 2.0})
    with pytest.raises(ValueError, match="> 0"):
        plots.build_figure5(data, saturation={"theta": -1.0})


def _with_saturation_flags(data):
    """data plus sat{i}_theta / sat{i}_phi columns active on known time intervals."""
    t = data["time"]
    d = dict(data)
    windows = {("theta", 1): [(0.5, 1.0)], ("theta", 3): [(0.0, 0.3), (2.0, 2.5)],
               ("phi", 4): [(1.2, 3.1)]}  # the last runs to the end of the data
    for a in ("theta", "phi"):
        for i in range(1, 5):
            flags = np.zeros_like(t)
            for lo, hi in windows.get((a, i), []):
                flags[(t >= lo) & (t < hi)] = 1.0
            d[f"sat{i}_{a}"] = flags
    return d, windows


def test_figure5_shades_the_intervals_of_each_active_saturation_level(data):
    d, windows = _with_saturation_flags(data)
    t = d["time"]
    fig = plots.build_figure5(d, saturation={"theta": 2.0, "phi": 2.0})
    for col, a in (("tau_theta", "theta"), ("tau_phi", "phi")):
        (ax,) = [x for x in fig.axes if x.get_label() == col]
        for i in range(1, 5):
            found = [c for c in ax.collections if c.get_gid() == f"{col}:sat{i}"]
            expected = []
            for lo, hi in windows.get((a, i), []):
                # the samples in [lo, hi), each standing for [t_k, t_k + T)
                inside = t[(t >= lo) & (t < hi)]
                expected.append((inside[0], inside[-1] + T))
            if not expected:
                assert not found, (col, i)
                continue
            (bars,) = found
            spans = sorted((p.vertices[:, 0].min(), p.vertices[:, 0].max())
                           for p in bars.get_paths())
            np.testing.assert_allclose(spans, expected, atol=1e-12)
    labels = [t.get_text() for leg in fig.legends for t in leg.get_texts()]
    assert labels == ["saturation ±M1", "level 1 active", "level 3 active",
                      "level 4 active"]
    # the u and yaw panels have no levels; without the columns nothing is shaded
    assert not [c for x in fig.axes[:2] for c in x.collections]
    assert not [c for x in plots.build_figure5(data).axes for c in x.collections]


def _y_tick_labels(fig, ax):
    """The y tick labels of a panel, and its offset text if any (plots._value_ticks)."""
    return [t for t in ax.texts if t.get_gid() in ("tick label", "offset")]


@pytest.mark.parametrize("which", ["fig4", "fig5"])
def test_fixed_layout_keeps_every_label_inside_the_figure_and_aligned(data, which):
    d, _ = _with_saturation_flags(data)
    d["u"] = d["u"] * 1000.0  # long tick labels: 6 characters
    fig = (plots.build_figure4(d, title="a long title: hover") if which == "fig4"
           else plots.build_figure5(d, title="a long title: hover", saturation={"phi": 2.0}))
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    box = fig.bbox
    texts = [fig._suptitle, *(t for leg in fig.legends for t in leg.get_texts())]
    for ax in fig.axes:
        texts += [ax.yaxis.label, ax.xaxis.label, ax.title, ax._left_title]
        lo, hi = ax.get_xlim()
        texts += [tick.label1 for tick in ax.xaxis.get_major_ticks()  # the drawn ones
                  if min(lo, hi) <= tick.get_loc() <= max(lo, hi)]
        texts += _y_tick_labels(fig, ax)
    for text in texts:
        if not text.get_text() or not text.get_visible():
            continue
        e = text.get_window_extent(r)
        assert box.x0 <= e.x0 and e.x1 <= box.x1 and box.y0 <= e.y0 and e.y1 <= box.y1, \
            text.get_text()
    # y labels clear of the tick labels, and aligned
    xs = {round(ax.yaxis.label.get_window_extent(r).x1, 6) for ax in fig.axes}
    assert len(xs) == 1
    for ax in fig.axes:
        ticks = [t.get_window_extent(r).x0 for t in _y_tick_labels(fig, ax)]
        assert ticks and ax.yaxis.label.get_window_extent(r).x1 < min(ticks)
    # stacked panels do not overlap one another
    for upper, lower in zip(fig.axes, fig.axes[1:], strict=False):
        assert lower.get_window_extent(r).y1 < upper.get_window_extent(r).y0


def _variants(data):
    """Data whose y ticks take each of the formatter's forms: plain, long labels, tiny
    values (a scientific offset), values far from zero (an additive offset), one point,
    and none."""
    d, _ = _with_saturation_flags(data)
    out = {"plain": d, "long labels": {**d, "u": d["u"] * 1000.0}}
    out["tiny"] = {k: (v * 1e-6 if k != "time" else v) for k, v in d.items()}
    out["offset"] = {k: (v + 1000.0 if k != "time" else v) for k, v in d.items()}
    out["one point"] = {k: v[:1] for k, v in d.items()}
    out["no data"] = {k: v[:0] for k, v in d.items()}
    return out


@pytest.mark.parametrize("which", ["fig4", "fig5"])
def test_the_y_ticks_are_pixel_for_pixel_matplotlibs_own(data, which, monkeypatch):
    """The y ticks made as three kinds of artist (plots._value_ticks) against the same
    figure with matplotlib's own ticks (_value_ticks made a no-op: matplotlib's locator,
    formatter and Tick artists draw them)."""

    def pixels(d):
        fig = (plots.build_figure4(d, title="hover") if which == "fig4"
               else plots.build_figure5(d, title="hover", saturation={"phi": 2.0}))
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba()).copy()

    variants = _variants(data)
    ours = {name: pixels(d) for name, d in variants.items()}
    monkeypatch.setattr(plots, "_value_ticks", lambda fig, ax: None)
    for name, d in variants.items():
        theirs = pixels(d)
        assert ours[name].shape == theirs.shape
        differ = np.argwhere((ours[name] != theirs).any(axis=2))
        assert not differ.size, f"{name}: {len(differ)} pixels differ, e.g. at {differ[:3]}"


@pytest.mark.parametrize("which", ["fig4", "fig5"])
def test_the_time_ticks_above_the_bottom_panel_are_pixel_for_pixel_matplotlibs_own(
        data, which, monkeypatch):
    """The upper panels' time grid and tick marks (plots._time_grid) against matplotlib's
    own shared time axis: every panel with the bottom panel's locator, whose inner tick
    labels matplotlib hides."""
    from matplotlib.ticker import MaxNLocator

    d, _ = _with_saturation_flags(data)

    def pixels():
        fig = (plots.build_figure4(d, title="hover") if which == "fig4"
               else plots.build_figure5(d, title="hover", saturation={"phi": 2.0}))
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba()).copy()

    ours = pixels()

    def shared_axis_figure(size, nrows, layout):
        fig = plots._agg_figure(size)
        axes = fig.subplots(nrows, 1, sharex=True, squeeze=False, gridspec_kw=layout)[:, 0]
        for ax in axes:
            ax.grid(True, **plots._GRID)
            ax.yaxis.set_major_locator(MaxNLocator(4))
            ax.yaxis.set_label_coords(plots._YLABEL_X, 0.5)
        axes[-1].xaxis.set_major_locator(MaxNLocator(8))
        axes[-1].set_xlabel("t [s]")
        return fig, axes

    monkeypatch.setattr(plots, "_new_figure", shared_axis_figure)
    monkeypatch.setattr(plots, "_time_grid", lambda axes: None)
    differ = np.argwhere((ours != pixels()).any(axis=2))
    assert not differ.size, f"{len(differ)} pixels differ, e.g. at {differ[:3]}"


# ---- the figure process (quadcosim.cosim.figure_job) ---------------------------------

def test_the_figure_process_draws_the_pngs_this_process_draws(data, tmp_path):
    from quadcosim.cosim.figure_job import FigureJob

    d, _ = _with_saturation_flags(data)  # every column that is sent, and one that is not
    kwargs = {"title": "hover: completed", "saturation": {"theta": 2.0, "phi": 1.5}}
    with FigureJob.start() as job:
        job.submit(d, tmp_path / "child", **kwargs)
        paths = job.wait()
    assert paths == [tmp_path / "child" / "fig4.png", tmp_path / "child" / "fig5.png"]
    here = plots.write_figures(None, tmp_path / "here", results=d, **kwargs)
    for drawn, expected in zip(paths, here, strict=True):
        assert drawn.read_bytes() == expected.read_bytes(), drawn.name


def test_the_figure_process_names_a_png_it_cannot_write(data, tmp_path):
    from quadcosim.cosim.figure_job import FigureJob

    (tmp_path / "fig5.png").mkdir()  # not a file that can be written
    with FigureJob.start() as job:
        job.submit(data, tmp_path)
        with pytest.raises(OSError) as e:
            job.wait()
    assert e.value.filename == str(tmp_path / "fig5.png")
    assert e.value.strerror == "Is a directory"
    assert png_shape(tmp_path / "fig4.png") == (1000, 800)  # the other one is written


def test_a_failure_in_the_figure_process_is_reported_with_its_reason(data, tmp_path):
    from quadcosim.cosim.figure_job import FigureError, FigureJob

    with FigureJob.start() as job:
        job.submit({k: v for k, v in data.items() if k != "psi_ref"}, tmp_path)
        with pytest.raises(FigureError, match="fig4: ValueError: missing .*psi_ref"):
            job.wait()


FORKED = """
import sys, numpy as np
from pathlib import Path
from quadcosim.cosim.figure_job import FigureJob, _Forked
d = dict(np.load(sys.argv[1]))
out = Path(sys.argv[2])
with FigureJob.start(fork=True) as job:
    assert isinstance(job.proc, _Forked), job.proc  # one thread here, on Linux: a fork
    if sys.argv[3] == "die":  # the parent dies before it sends anything
        print(job.proc.pid, flush=True)
        import os; os._exit(3)
    job.submit(d, out, title="hover: completed", saturation={"theta": 2.0, "phi": 1.5})
    print(job.wait())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the fork is Linux only")
def test_the_forked_figure_process_draws_the_pngs_this_process_draws(data, tmp_path):
    """The fork that ``quadcosim run`` makes (``FigureJob.start(fork=True)`` in a process
    with one thread) against drawing here."""
    d, _ = _with_saturation_flags(data)
    np.savez(tmp_path / "d.npz", **d)
    proc = subprocess.run([sys.executable, "-c", FORKED, str(tmp_path / "d.npz"),
                           str(tmp_path / "fork"), "draw"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    here = plots.write_figures(None, tmp_path / "here", results=d, title="hover: completed",
                               saturation={"theta": 2.0, "phi": 1.5})
    for expected in here:
        assert (tmp_path / "fork" / expected.name).read_bytes() == expected.read_bytes()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the fork is Linux only")
def test_a_forked_figure_process_ends_when_its_parent_dies(data, tmp_path):
    import time

    np.savez(tmp_path / "d.npz", **data)
    proc = subprocess.run([sys.executable, "-c", FORKED, str(tmp_path / "d.npz"),
                           str(tmp_path / "fork"), "die"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 3, proc.stdout + proc.stderr
    pid = int(proc.stdout.split()[0])
    deadline = time.monotonic() + 30  # it may still be importing matplotlib
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        os.kill(pid, signal.SIGKILL)
        pytest.fail("the figure process outlived its parent")
    assert not (tmp_path / "fork").exists()  # and it drew nothing


FIGURE_GC_PROBE = GC_PROBE + """
import numpy as np
from pathlib import Path
from quadcosim.cosim import figure_job, plots
for name in ("preload", "figure4", "figure5"):
    probe(plots, name)
d = dict(np.load(sys.argv[2]))
with figure_job.FigureJob.start(fork=True) as job:
    assert isinstance(job.proc, figure_job._Forked), job.proc
    job.submit(d, Path(sys.argv[3]), title="hover")
    print(job.wait())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the fork is Linux only")
def test_the_figure_process_imports_without_collecting_then_collects_only_what_it_makes(
        data, tmp_path):
    """The collector is off while the figure process imports matplotlib, and on while it
    draws, with the objects of the imports frozen (``gc.get_freeze_count``, matplotlib's
    are many thousands), in the process that draws fig4 and in its fork that draws fig5.
    Fails if the child never turns the collector on (a process drawing many runs in turn
    would keep every cycle), or turns it on without freezing (each collection would walk,
    and in the fork copy, the pages of every matplotlib object)."""
    np.savez(tmp_path / "d.npz", **data)
    log = tmp_path / "gc.jsonl"
    proc = subprocess.run([sys.executable, "-c", FIGURE_GC_PROBE, str(log),
                           str(tmp_path / "d.npz"), str(tmp_path / "fork")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    seen = {what: (enabled, frozen) for what, enabled, frozen in
            map(json.loads, log.read_text().splitlines())}
    assert set(seen) == {"preload", "figure4", "figure5"}
    assert seen["preload"][0] is False  # (called after matplotlib's import: still off)
    for which in ("figure4", "figure5"):
        enabled, frozen = seen[which]
        assert enabled and frozen > 10_000, (which, enabled, frozen)
    assert (tmp_path / "fork" / "fig5.png").read_bytes()[:8] == PNG_MAGIC


def test_one_figure_process_draws_several_runs_in_turn(data, tmp_path):
    """Runs sent one after the other to one job: each run's PNGs in its folder, byte for
    byte those drawn in this process; a run whose figure cannot be written is reported
    (the first such run), and the runs after it are still drawn."""
    from quadcosim.cosim.figure_job import FigureJob

    runs = _variants(data)
    names = ["plain", "offset", "one point"]
    (tmp_path / "bad" / "fig4.png").mkdir(parents=True)  # not a file that can be written
    with FigureJob.start() as job:
        for name in names:
            job.submit(runs[name], tmp_path / "child" / name, title=name)
        assert job.submitted == 3
        paths = job.wait()
    assert paths == [tmp_path / "child" / n / f for n in names for f in ("fig4.png",
                                                                       "fig5.png")]
    for name in names:
        here = plots.write_figures(None, tmp_path / "here" / name, results=runs[name],
                                   title=name)
        for expected in here:
            drawn = tmp_path / "child" / name / expected.name
            assert drawn.read_bytes() == expected.read_bytes(), drawn
    with FigureJob.start() as job:
        for name, folder in (("plain", "a"), ("offset", "bad"), ("one point", "c")):
            job.submit(runs[name], tmp_path / folder, title=name)
        with pytest.raises(OSError) as e:
            job.wait()
    assert e.value.filename == str(tmp_path / "bad" / "fig4.png")
    for folder in ("a", "c"):
        assert png_shape(tmp_path / folder / "fig4.png") == (1000, 800)
        assert png_shape(tmp_path / folder / "fig5.png") == (800, 800)


def test_a_figure_process_given_nothing_is_ended_by_close():
    from quadcosim.cosim.figure_job import FigureJob

    job = FigureJob.start()
    proc = job.proc
    assert proc is not None and proc.poll() is None
    job.close()
    assert proc.returncode is not None


HOVER = Path(__file__).resolve().parent.parent / "scenarios" / "hover.toml"


def test_run_reports_a_figure_it_cannot_write_and_keeps_the_other_files(tmp_path, fmu_path):
    out = tmp_path / "o"
    (out / "fig4.png").mkdir(parents=True)
    proc = subprocess.run([sys.executable, "-m", "quadcosim.cli", "run", str(HOVER),
                           "--stop-time", "1", "--no-progress", "--out", str(out)],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stdout + proc.stderr
    assert proc.stderr.splitlines() == [
        f"quadcosim: cannot write {out / 'fig4.png'}: Is a directory"]
    with open(out / "results.csv", newline="") as f:
        assert len(list(csv.reader(f))) == 1 + 14 + 1
    assert json.loads((out / "summary.json").read_text())["status"] == "completed"
    assert png_shape(out / "fig5.png") == (800, 800)


@pytest.mark.parametrize("closed", [(1,), (1, 2), (0, 1, 2)])
def test_a_run_started_without_stdout_or_stderr_writes_all_its_files(tmp_path, fmu_path,
                                                                    closed):
    """Started with some of 0, 1, 2 closed (a cron job, a daemon), the run and its forked
    figure process, whose pipes may then get those numbers, still write every file."""
    out = tmp_path / "o"
    close = " ".join(f"{fd}<&-" if fd == 0 else f"{fd}>&-" for fd in closed)
    proc = subprocess.run(["sh", "-c", f'exec "$@" {close}', "sh", sys.executable, "-m",
                           "quadcosim.cli", "run", str(HOVER), "--stop-time", "1",
                           "--out", str(out)], timeout=120, cwd=tmp_path)
    assert proc.returncode == 0
    assert png_shape(out / "fig4.png") == (1000, 800)
    assert png_shape(out / "fig5.png") == (800, 800)
    with open(out / "results.csv", newline="") as f:
        assert len(list(csv.reader(f))) == 1 + 14 + 1
    assert json.loads((out / "summary.json").read_text())["status"] == "completed"


def test_verify_out_draws_every_scenarios_figures_and_names_one_it_cannot_write(tmp_path,
                                                                               fmu_path):
    """``verify --out``: one figure process for all the scenarios; each folder gets its
    four files; a figure that cannot be written is one line and exit 1, the checks'
    table and every other file written."""
    scenarios = tmp_path / "s"
    scenarios.mkdir()
    for name in ("one", "two"):
        text = HOVER.read_text().replace('name = "hover"', f'name = "{name}"')
        assert f'name = "{name}"' in text
        (scenarios / f"{name}.toml").write_text(text)
    out = tmp_path / "o"

    def verify():
        return subprocess.run([sys.executable, "-m", "quadcosim.cli", "verify",
                               str(scenarios), "--out", str(out)], capture_output=True,
                              text=True, timeout=120, cwd=tmp_path)

    proc = verify()
    assert proc.returncode == 0, proc.stdout + proc.stderr
    for name in ("one", "two"):
        assert png_shape(out / name / "fig4.png") == (1000, 800)
        assert png_shape(out / name / "fig5.png") == (800, 800)
        assert json.loads((out / name / "summary.json").read_text())["status"] == "completed"
    (out / "one" / "fig4.png").unlink()
    (out / "one" / "fig4.png").mkdir()
    proc = verify()
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stdout + proc.stderr
    assert proc.stderr.splitlines() == [
        f"quadcosim: verify: cannot write {out / 'one' / 'fig4.png'}: Is a directory"]
    assert proc.stdout.splitlines()[-1].endswith("passed, 0 failed")
    assert png_shape(out / "one" / "fig5.png") == (800, 800)
    assert png_shape(out / "two" / "fig4.png") == (1000, 800)


def test_ctrl_c_stops_the_run_and_its_figures_are_still_drawn(tmp_path, fmu_path):
    """Ctrl-C at a terminal signals the whole foreground process group: the run stops at
    a communication point, and the figure process (in a session of its own) draws."""
    proc, out = start_run(tmp_path, HOVER, figures=True, own_session=True)
    os.killpg(proc.pid, signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stdout + stderr
    assert "Traceback" not in stdout + stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["reason"] == "stopped by SIGINT"
    for name, shape in (("fig4.png", (1000, 800)), ("fig5.png", (800, 800))):
        assert f"  wrote {out / name}" in stdout.splitlines()
        assert png_shape(out / name) == shape
