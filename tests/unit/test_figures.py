"""Tests of flightctl.figures: files written, valid PNGs, plausible size, NaN-safe."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from flightctl import figures

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
REPO_ROOT = Path(__file__).resolve().parents[2]


def make_result(controller="PD", trajectory="helix", n=2001, offset=0.05, seed=0):
    """A helix reference with a slightly offset, noisy 'flown' copy."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 10.0, n)
    w = 2 * np.pi / 5.0
    ref_p = np.column_stack([np.cos(w * t), np.sin(w * t), 0.5 + 0.1 * t])
    ref_v = np.column_stack([-w * np.sin(w * t), w * np.cos(w * t), np.full(n, 0.1)])
    p = ref_p + offset + 0.01 * rng.standard_normal((n, 3))
    v = ref_v + 0.02 * rng.standard_normal((n, 3))
    rotors = 2000.0 + 50.0 * np.sin(w * t[:, None] + np.arange(4)[None, :])
    return SimpleNamespace(
        t_s=t, position_m=p, velocity_m_s=v, ref_position_m=ref_p, ref_velocity_m_s=ref_v,
        rotor_speed_cmd_rad_s=rotors, controller=controller, trajectory=trajectory,
    )


def assert_png(path: Path, min_wh=(300, 200)):
    assert path.is_file(), path
    with path.open("rb") as fh:
        assert fh.read(8) == PNG_SIGNATURE, path
    import matplotlib.image as mpimg

    img = mpimg.imread(path)
    h, w = img.shape[:2]
    assert w >= min_wh[0] and h >= min_wh[1], (path, img.shape)
    assert w <= 4000 and h <= 4000, (path, img.shape)
    # Not a blank canvas: something was drawn.
    assert float(np.ptp(img[..., :3])) > 0.1, path


def test_plot_flight_writes_four_pngs(tmp_path):
    out = tmp_path / "nested" / "figs"  # parents must be created
    paths = figures.plot_flight(make_result(), out)
    names = [p.name for p in paths]
    assert names == [
        "PD_helix_path3d.png", "PD_helix_position.png",
        "PD_helix_velocity.png", "PD_helix_motors.png",
    ]
    for p in paths:
        assert p.parent == out
        assert_png(p)
    # dpi 110 and the documented figure sizes (7x6 in for the 3-D path).
    import matplotlib.image as mpimg

    h, w = mpimg.imread(paths[0]).shape[:2]
    assert (w, h) == (770, 660)


def test_default_prefix_is_filename_safe():
    flight = figures._Flight(make_result(controller="PD/v2", trajectory="fig 8", n=10))
    assert figures._default_prefix(flight) == "PD_v2_fig_8"


def test_nan_references_still_plot(tmp_path):
    r = make_result(trajectory="velocity_only")
    r.ref_position_m = np.full_like(r.ref_position_m, np.nan)  # velocity-only reference
    r.ref_velocity_m_s[100:200] = np.nan  # partial gap in velocity reference too
    paths = figures.plot_flight(r, tmp_path, prefix="run7")  # explicit prefix too
    assert [p.name for p in paths] == [
        f"run7_{s}.png" for s in ("path3d", "position", "velocity", "motors")]
    for p in paths:
        assert_png(p)
    cmp_paths = figures.plot_comparison([r, make_result(controller="LQR")], tmp_path,
                                        name="mixed")
    for p in cmp_paths:
        assert_png(p)


def test_plot_comparison(tmp_path):
    results = [make_result("PD", offset=0.08, seed=1), make_result("LQR", offset=0.02, seed=2)]
    paths = figures.plot_comparison(results, tmp_path / "cmp", name="seed001")
    assert [p.name for p in paths] == [
        "seed001_compare_path3d.png", "seed001_compare_position_error.png"]
    for p in paths:
        assert_png(p)
    import matplotlib.image as mpimg

    h, w = mpimg.imread(paths[0]).shape[:2]
    assert w > h  # two subplots side by side


def test_plot_comparison_rejects_empty(tmp_path):
    with pytest.raises(ValueError):
        figures.plot_comparison([], tmp_path, name="none")


def test_shape_mismatch_is_a_clear_error(tmp_path):
    r = make_result()
    r.rotor_speed_cmd_rad_s = r.rotor_speed_cmd_rad_s[:, :3]
    with pytest.raises(ValueError, match="rotor_speed_cmd_rad_s"):
        figures.plot_flight(r, tmp_path)


def test_downsample_index():
    idx = figures._downsample_index(100_000, figures.MAX_POINTS)
    assert len(idx) <= figures.MAX_POINTS
    assert idx[0] == 0 and idx[-1] == 99_999
    assert np.all(np.diff(idx) > 0)
    assert np.array_equal(figures._downsample_index(10, figures.MAX_POINTS), np.arange(10))


def test_long_flight_is_downsampled():
    r = make_result(n=200_001)
    flight = figures._Flight(r)
    assert len(flight.t_s) <= figures.MAX_POINTS
    assert flight.position_m.shape == (len(flight.t_s), 3)
    assert flight.t_s[0] == r.t_s[0] and flight.t_s[-1] == r.t_s[-1]


@pytest.mark.integration  # a child interpreter, for a heap and sys.modules of its own
def test_import_is_lazy_and_pyplot_free():
    code = """
import sys, tempfile
import numpy as np
import flightctl.figures as f
assert "matplotlib" not in sys.modules, "matplotlib imported at module import"
n = 20
z3, z4 = np.zeros((n, 3)), np.ones((n, 4))
r = type("R", (), dict(t_s=np.arange(n) * 0.1, position_m=z3, velocity_m_s=z3,
                       ref_position_m=z3, ref_velocity_m_s=z3, rotor_speed_cmd_rad_s=z4,
                       controller="PD", trajectory="hover"))()
f.plot_flight(r, tempfile.mkdtemp())
assert "matplotlib.pyplot" not in sys.modules, "pyplot was imported"
"""
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT,
                          env={"PYTHONPATH": str(REPO_ROOT)},
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
