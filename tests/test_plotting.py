"""Figures and the ``python -m jaxdsc reproduce`` command (one short simulation, shared)."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure

import jaxdsc
from jaxdsc import plotting
from jaxdsc.__main__ import main
from jaxdsc.sim import Integrals, Result

NAMES = ["fig1_tracking", "fig2_observer", "fig3_control", "fig4_theta", "fig5_beta", "fig6_c_hat", "fig7_phi"]
T_SHORT = 1.0


def assert_png(path: Path) -> None:
    """A complete, valid PNG: signature, then chunks with correct CRCs up to IEND."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", path
    pos, kinds = 8, []
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind = data[pos + 4 : pos + 8]
        body = data[pos + 8 : pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length : pos + 12 + length])
        assert zlib.crc32(kind + body) & 0xFFFFFFFF == crc, (path, kind)
        kinds.append(kind)
        pos += 12 + length
    assert kinds[0] == b"IHDR" and kinds[-1] == b"IEND" and b"IDAT" in kinds, path
    w, h = struct.unpack(">II", data[16:24])
    assert w > 100 and h > 100


def make_result(z1, t, valid, diverged=False, t_diverged=np.inf, **fields):
    """A synthetic single-trajectory Result (every record field present)."""
    z1 = np.asarray(z1, np.float64)
    zeros, zeros2 = np.zeros(z1.shape), np.zeros(z1.shape + (2,))
    rec = dict(t=np.asarray(t, np.float64), y=z1, yr=zeros, z1=z1, x=zeros2, x_hat=zeros2, v=zeros, phi=zeros,
               c_hat=np.full(z1.shape, 5.0), beta1_hat=zeros, eps1_hat=zeros, theta_hat_norm=zeros2, z=zeros2,
               alpha=zeros[..., None], omega_hat=zeros[..., None], valid=np.asarray(valid, bool))
    rec.update({k: np.asarray(v, np.float64) for k, v in fields.items()})
    z = np.zeros(z1.shape[:-1])
    return Result(diverged=np.asarray(diverged), t_diverged=np.asarray(t_diverged, np.float64),
                  integrals=Integrals(z, z, z, z, z, z, z, z, z), **rec)


@pytest.fixture(scope="module")
def short_result():
    # Same scenario and settings as the CLI test below, so the compiled program is reused.
    sc = jaxdsc.presets.yue2017()
    return jaxdsc.rollout(sc, t_final=T_SHORT)


def test_plot_figures_writes_seven_pngs(short_result, tmp_path):
    paths = plotting.plot_figures(short_result, tmp_path / "figs")
    assert [p.name for p in paths] == [f"{n}.png" for n in NAMES]
    for p in paths:
        assert p.stat().st_size > 5000
        assert_png(p)
    assert not [p for p in (tmp_path / "figs").iterdir() if p.name.startswith(".")]  # no temp files left


def test_single_figure_functions_use_paper_axes(short_result):
    limits = {1: (-1.5, 2.5), 2: (-4, 8), 3: (-25, 25), 4: (0, 0.7), 5: (0.4, 2), 6: (0.5, 5), 7: (-150, 150)}
    for number, draw in plotting.FIGURES.items():
        fig = Figure()
        ax = draw(short_result, fig.add_subplot())
        assert ax.get_ylim() == pytest.approx(limits[number])
        assert ax.get_xlim() == pytest.approx((0.0, T_SHORT))
        assert ax.get_yticks()[0] == pytest.approx(limits[number][0])
        assert ax.get_yticks()[-1] == pytest.approx(limits[number][1])
    # Fig 3: v(0) = 45 is outside the paper's +-25, so the data range is noted
    fig = Figure()
    ax = plotting.fig3(short_result, fig.add_subplot())
    assert any("data range" in t.get_text() for t in ax.texts)
    # Fig 2 has both line styles of the paper
    ax = plotting.fig2(short_result, Figure().add_subplot())
    assert [ln.get_linestyle() for ln in ax.lines] == ["-.", "-"]


def test_diverged_trajectory_is_marked(tmp_path):
    t = np.arange(0, 50.01, 0.5)
    R = t.size
    valid = t < 10.0
    v = np.where(valid, 10 * np.sin(t), 1e6)  # frozen garbage after the divergence
    res = make_result(np.sin(t), t=t, valid=valid, diverged=True, t_diverged=10.0, v=v)
    ax = plotting.fig3(res, Figure().add_subplot())
    assert ax.get_xlim() == (0.0, 50.0)
    ticks = [x for x in ax.get_xticks() if 0.0 <= x <= 50.0]
    assert ticks == list(np.arange(0.0, 50.1, 5.0))  # the paper's 0, 5, ..., 50
    vlines = [ln for ln in ax.lines if np.allclose(ln.get_xdata(), 10.0)]
    assert vlines, "no vertical line at t_diverged"
    notes = " ".join(t.get_text() for t in ax.texts)
    assert "diverged at t = 10 s" in notes and "data range" not in notes  # frozen 1e6 samples are not data
    assert np.isnan(ax.lines[0].get_ydata()[valid.sum():]).all()
    out = plotting.plot_overview(res, tmp_path / "ov.png")
    assert_png(out)
    assert R == len(res.t)


def test_batched_result_is_rejected():
    res = make_result(np.zeros((2, 5)), t=np.zeros((2, 5)), valid=np.ones((2, 5)))
    with pytest.raises(ValueError, match="one trajectory"):
        plotting.fig1(res, Figure().add_subplot())


def test_cli_reproduce_end_to_end(short_result, tmp_path):
    out = tmp_path / "repro"
    rc = main(["reproduce", "--out", str(out), "--t-final", str(T_SHORT), "--formats", "png,pdf", "--quiet"])
    assert rc == 0
    for n in NAMES + ["overview"]:
        assert_png(out / f"{n}.png")
        assert (out / f"{n}.pdf").read_bytes()[:5] == b"%PDF-"
    doc = json.loads((out / "stats.json").read_text())
    s = doc["stats"]
    assert doc["settings"]["t_final"] == T_SHORT and doc["settings"]["preset"] == "yue2017"
    assert s["diverged"] is False and s["c_hat_min"] >= 0.5 - 1e-6
    assert s["rms_z1"] == pytest.approx(jaxdsc.metrics.rms(short_result), rel=1e-6)
    md = (out / "stats.md").read_text()
    assert "RMS z1 on [0, 1] s" in md and "max \\|z1\\|" in md and "min φ(v)" in md and "max ĉ" in md
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == []


def test_cli_errors(capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        main(["frobnicate"])
    assert e.value.code == 2
    assert "invalid choice: 'frobnicate'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["reproduce", "--out", str(tmp_path), "--formats", "gif2"])
    assert e.value.code == 2
    assert "unsupported format" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["reproduce", "--out", str(tmp_path), "--t-final", "-1"])
    with pytest.raises(SystemExit):
        main([])
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["reproduce", "--out", str(f), "--t-final", "1", "-q"]) == 2


def test_cli_help_subprocess():
    r = subprocess.run([sys.executable, "-m", "jaxdsc", "reproduce", "--help"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0
    for opt in ("--out", "--dt", "--t-final", "--literal", "--formats", "--transient"):
        assert opt in r.stdout
