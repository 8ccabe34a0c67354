"""The independent numpy implementations of bench/ (the baselines of `suncal bench numpy`) against
the CLI: a second implementation of the renderer and of the vector calibration, written from the
docs, so each checks the other. A drift on either side fails here, not in a benchmark.

Tolerances are what the two f32/f64 implementations can differ by, not what passes: the ideal
frames differ by the renderer's f32 rounding (observed 1.5e-5 of the peak over 20 000 frames),
the calibrations by the simplex's last steps (observed 3.4e-5 of a standard error).
"""

import json
import os
import re
import subprocess
import sys

import numpy as np

from conftest import ROOT

BENCH = ROOT / "bench"


def script(name, *args):
    p = subprocess.run([sys.executable, str(BENCH / name), *map(str, args)], capture_output=True, text=True)
    assert p.returncode == 0, f"{name} failed:\n{p.stderr}"
    return p


def test_numpy_renderer_draws_suncals_frames(cli, tmp_path):
    ds = tmp_path / "set"
    cli.run("render", "--points", 300, "--annuli", 10, "--fov-deg", 70, "--seed", 9, "--backend", "cpu", "--out", ds)
    script("numpy_render.py", "--sensor", ds / "manifest.json", "--truth", ds / "truth.csv",
           "--out", tmp_path / "np.npy", "--ideal-out", tmp_path / "np_ideal.npy")  # fmt: skip
    ours = np.load(ds / "frames_ideal.npy").astype(np.float64)
    theirs = np.load(tmp_path / "np_ideal.npy").astype(np.float64)
    assert ours.shape == theirs.shape == (300, 256)
    height = ours.max(axis=1) - np.median(ours, axis=1)
    lit = height > 100.0
    assert lit.sum() > 250, lit.sum()
    rel = np.abs(theirs - ours)[lit] / height[lit, None]
    assert rel.max() < 1e-4, f"ideal frames differ by {rel.max():.2e} of the peak"
    # The noisy counts: the same model, other draws (numpy's generator): the residual about the
    # ideal frame has the same spread, within the sampling error of 77 000 pixels.
    noisy = np.load(tmp_path / "np.npy").astype(np.float64)
    ref = np.load(ds / "frames.npy").astype(np.float64)
    bright = (ours > 500.0) & (ours < 4000.0)
    s_np, s_ref = (noisy - ours)[bright].std(), (ref - ours)[bright].std()
    assert abs(s_np / s_ref - 1.0) < 0.05, (s_np, s_ref)


def manufactured(tmp_path):
    """The default sensor with the geometry errors of `suncal demo`'s manufactured one."""
    text = (ROOT / "assets" / "ss411.toml").read_text()
    for key, value in {"phi": 0.002, "psi": 0.7883981633974483, "rho_x": -0.00566, "rho_y": -0.00573,
                       "h": 0.00405}.items():  # fmt: skip
        text, n = re.subn(rf"^{key} = [^#\n]*", f"{key} = {value!r} ", text, count=1, flags=re.M)
        assert n == 1, key
    path = tmp_path / "manufactured.toml"
    path.write_text(text)
    return path


def test_numpy_calibration_finds_suncals_parameters(cli, tmp_path):
    ds = tmp_path / "set"
    cli.run("render", "--sensor", manufactured(tmp_path), "--points", 400, "--annuli", 8, "--fov-deg", 60,
            "--seed", 3, "--backend", "cpu", "--out", ds)  # fmt: skip
    params = "rho_x,rho_y,h,phi,psi"
    start = ROOT / "assets" / "ss411.toml"
    cli.run("calibrate", "--backend", "cpu", "--sensor", start, "--dataset", ds, "--params", params,
            "--no-bias-correction", "--out", tmp_path / "cal.toml", "--report", tmp_path / "rep")  # fmt: skip
    script("numpy_calibrate.py", ds, "--sensor", start, "--params", params, "--out", tmp_path / "np.json")
    ours = json.loads((tmp_path / "rep" / "report.json").read_text())
    theirs = json.loads((tmp_path / "np.json").read_text())
    assert theirs["frames_used"] == ours["frames_used"]
    for k in params.split(","):
        a, b = ours["parameters"][k], theirs["parameters"][k]
        assert abs(a["value"] - b["value"]) < 0.01 * a["std_error"], (k, a, b)
        assert abs(b["std_error"] / a["std_error"] - 1.0) < 1e-3, (k, a, b)
    # The fit did something: the start is many standard errors from the manufactured geometry.
    for k in ("h", "psi", "rho_x"):
        a = ours["parameters"][k]
        assert abs(a["value"] - a["start"]) > 20 * a["std_error"], (k, a)


def test_bench_numpy_makes_its_own_sets(cli, tmp_path):
    """Without --dataset and --calibration-set, `suncal bench numpy` renders the usual set (--n
    frames) and the demo's calibration set into its scratch directory, times every row on them,
    and leaves nothing behind in the temp directory."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    args = ["bench", "numpy", "--numpy", BENCH / "numpy_ref.py", "--python", sys.executable,
            "--parts", "estimate,calibrate", "--n", 300]  # fmt: skip
    p = subprocess.run([cli.exe, *map(str, args)], capture_output=True, text=True, cwd=tmp_path,
                       env={**os.environ, "TMPDIR": str(tmp)})  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "rendering the usual set (no --dataset)" in p.stdout, p.stdout
    assert "rendering the demo's calibration set (no --calibration-set)" in p.stdout, p.stdout
    assert "bench numpy: 300 frames of" in p.stdout, p.stdout
    rows = {m[1].strip(): float(m[2]) for m in re.finditer(r"^  (\S.*?)\s+suncal .*?([\d.]+)x", p.stdout, re.M)}
    want = {"nlsq (lanes)", "nlsq (lanes), no truth", "nlsq (scalar)", "centroid", "centroid, no truth", "linear-phase",
            "linear-phase, no truth", "calibrate (vector)", "calibrate (no report)", "calibrate (lean)"}
    assert set(rows) == want, p.stdout
    assert all(r > 0 for r in rows.values()), rows
    assert "(800 frames," in p.stdout, p.stdout
    assert not [q.name for q in tmp.iterdir() if q.name.startswith("suncal-bench-numpy-")]


def test_bench_numpy_runs_outside_the_checkout(cli, tmp_path):
    """`suncal bench numpy` from a directory that is not the repository: the calibration starts
    from the embedded sensor (no --calibration-sensor), every row is timed, and a missing set is
    named before anything runs."""
    ds = tmp_path / "set"
    cli.run("render", "--sensor", manufactured(tmp_path), "--points", 200, "--annuli", 6, "--fov-deg", 60,
            "--seed", 5, "--backend", "cpu", "--out", ds)  # fmt: skip
    common = ["bench", "numpy", "--numpy", BENCH / "numpy_ref.py", "--python", sys.executable]
    p = subprocess.run([cli.exe, *map(str, common), "--parts", "render,calibrate", "--render-frames", "40",
                        "--calibration-set", ds], capture_output=True, text=True, cwd=tmp_path)  # fmt: skip
    assert p.returncode == 0, p.stderr
    rows = {m[1].strip(): float(m[2]) for m in re.finditer(r"^  (\S.*?)\s+suncal .*?([\d.]+)x", p.stdout, re.M)}
    assert set(rows) == {"render (cpu)", "calibrate (vector)", "calibrate (no report)", "calibrate (lean)"}, p.stdout
    assert all(r > 0 for r in rows.values()), rows
    missing = tmp_path / "nothing"
    err = cli.error(*common, "--parts", "calibrate", "--calibration-set", missing)
    assert err == f"bench numpy: --calibration-set: no {missing / 'frames.npy'}", err
