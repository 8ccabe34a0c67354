"""render and estimate against `suncal render` / `suncal estimate` on the same inputs."""

import json

import numpy as np
import pytest

import suncal
from conftest import num, read_csv, same, write_sun_csv

SEED = 7


@pytest.fixture(scope="module")
def rendered(cli, tmp_path_factory, suns):
    """A CLI render (CPU twins) of `suns` on a sensor whose boresight is not aligned."""
    d = tmp_path_factory.mktemp("render")
    sensor = suncal.Sensor.default().replace(boresight={"rx": 2e-3, "ry": -1e-3, "rz": 0.05}, gap_long=5e-5)
    sensor.to_toml(d / "s.toml")
    write_sun_csv(d / "sun.csv", suns)
    args = ["--sensor", d / "s.toml", "--sun", d / "sun.csv", "--seed", SEED, "--backend", "cpu"]
    cli.run("render", *args, "--out", d / "set")
    cli.run("render", *args, "--noise", "off", "--out", d / "ideal")
    cli.run("render", *args, "--optics-only", "--out", d / "optics")
    return d, sensor


def test_frames_equal_cli_bit_for_bit(rendered, suns):
    d, sensor = rendered
    frames, ideal = suncal.render(sensor, suns, seed=SEED, backend="cpu")
    assert frames.dtype == np.uint16 and ideal.dtype == np.float32 and frames.shape == (len(suns), 256)
    same(frames, np.load(d / "set" / "frames.npy"))
    assert np.array_equal(ideal.view(np.uint32), np.load(d / "set" / "frames_ideal.npy").view(np.uint32))
    _, ideal_off = suncal.render(sensor, suns, seed=SEED, noise=False, backend="cpu")
    assert np.array_equal(ideal_off.view(np.uint32), np.load(d / "ideal" / "frames_ideal.npy").view(np.uint32))
    f_opt, i_opt = suncal.render(sensor, suns, seed=SEED, optics_only=True, backend="cpu")
    same(f_opt, np.load(d / "optics" / "frames.npy"))
    same(i_opt, np.load(d / "optics" / "frames_ideal.npy"))
    assert frames.max() > 1000 and not np.array_equal(frames, f_opt)


def test_frame_ids_fix_the_noise(rendered, suns):
    _, sensor = rendered
    full, _ = suncal.render(sensor, suns, seed=SEED, backend="cpu")
    tail, _ = suncal.render(sensor, suns[50:], seed=SEED, first_id=50, backend="cpu")
    same(tail, full[50:])
    other, _ = suncal.render(sensor, suns, seed=SEED + 1, backend="cpu")
    assert not np.array_equal(other, full)
    # the default backend gives the same frames when it resolves to the CPU twins
    if suncal.backend_info("auto")["engine"] == "cpu":
        same(suncal.render(sensor, suns, seed=SEED)[0], full)


def test_render_bad_inputs():
    with pytest.raises(ValueError, match=r"s0\[1\]: sun vector has zero length"):
        suncal.render(None, [[0, 0, 1], [0, 0, 0]], seed=1, backend="cpu")
    with pytest.raises(ValueError, match=r"s0\[0\]: .* is not a finite vector"):
        suncal.render(None, [[np.inf, 0, 1]], seed=1, backend="cpu")
    with pytest.raises(ValueError, match="backend: unknown `vulkan`"):
        suncal.render(None, [[0, 0, 1]], seed=1, backend="vulkan")
    with pytest.raises(ValueError, match="2\\^32 frame ids"):
        suncal.render(None, [[0, 0, 1], [0, 0, 1]], seed=1, first_id=2**32 - 1, backend="cpu")
    f, i = suncal.render(None, np.zeros((0, 3)), seed=1, backend="cpu")
    assert f.shape == (0, 256) and i.shape == (0, 256)


@pytest.mark.parametrize("algorithm", ["nlsq", "centroid", "linear-phase", "profile"])
def test_estimates_equal_cli(cli, rendered, suns, algorithm):
    d, sensor = rendered
    out = d / f"est-{algorithm}.csv"
    cli.run("estimate", "--dataset", d / "set", "--algorithm", algorithm, "--backend", "cpu", "--out", out)
    c = read_csv(out)
    ds = suncal.load_dataset(d / "set")
    assert ds.sensor == sensor and ds.frames.dtype == np.uint16
    e = suncal.estimate(ds.sensor, ds.frames, algorithm, truth=ds.truth, backend="cpu")
    assert list(e)[: len(suncal.ESTIMATE_COLUMNS)] == suncal.ESTIMATE_COLUMNS
    assert list(e["status"]) == c["status"]
    assert (e["status"] == "ok").sum() > 90
    for col in ("id", "peaks", "iterations"):
        same(e[col], np.array([int(v) for v in c[col]]))
    for col in ("m_x1", "m_x2", "m_y1", "m_y2", "s0x", "s0y", "s0z", "err_rad", "residual_rms"):
        same(e[col], num(c[col]))
    same(e["m"], np.column_stack([e[k] for k in ("m_x1", "m_x2", "m_y1", "m_y2")]))
    # the frames straight from render give the same answers as the file's
    frames, _ = suncal.render(sensor, suns, seed=SEED, backend="cpu")
    e2 = suncal.estimate(sensor, frames, algorithm, truth=suns, backend="cpu")
    same(e2["s0"], e["s0"])
    # truth.csv holds the normalised vectors, `suns` are not all unit: the same angles to ~1 ulp
    np.testing.assert_allclose(e2["err_rad"], e["err_rad"], rtol=1e-9, atol=1e-15)


def test_float_frames_equal_cli(cli, rendered, suns, tmp_path):
    """float32 frames (no quantisation term), written by save_dataset and read by the CLI."""
    _, sensor = rendered
    _, ideal = suncal.render(sensor, suns, seed=SEED, noise=False, backend="cpu")
    suncal.save_dataset(tmp_path / "f", ideal, suns, sensor)
    cli.run("estimate", "--dataset", tmp_path / "f", "--algorithm", "nlsq", "--sigma", 1.3,
            "--backend", "cpu", "--out", tmp_path / "e.csv")  # fmt: skip
    c = read_csv(tmp_path / "e.csv")
    e = suncal.estimate(sensor, ideal, "nlsq", sigma=1.3, truth=suns, backend="cpu")
    assert list(e["status"]) == c["status"]
    same(e["s0x"], num(c["s0x"]))
    same(e["residual_rms"], num(c["residual_rms"]))
    # a C-contiguous float32 array is read in place; a strided one gives the same answer
    wide = np.zeros((len(suns), 512), np.float32)
    wide[:, ::2] = ideal
    e3 = suncal.estimate(sensor, wide[:, ::2], "nlsq", sigma=1.3, truth=suns, backend="cpu")
    same(e3["s0"], e["s0"])


def test_estimate_bad_inputs(cli, rendered):
    d, sensor = rendered
    frames = suncal.load_dataset(d / "set").frames
    with pytest.raises(ValueError, match="frames are 128 pixels wide but the sensor has 256 pixels"):
        suncal.estimate(sensor, frames[:, :128])
    with pytest.raises(ValueError, match="algorithm: unknown `gauss`"):
        suncal.estimate(sensor, frames, "gauss")
    with pytest.raises(ValueError, match=r"sigma 0.01: must be a width in \[0.2, 20\] px"):
        suncal.estimate(sensor, frames, sigma=0.01)
    with pytest.raises(ValueError, match="truth has 3 rows but there are"):
        suncal.estimate(sensor, frames, truth=np.ones((3, 3)))
    wm = d / "width.toml"
    wm.write_text("[x]\na = 0.0\nb = 0.0\nc = 50.0\nx0 = 0.0\n[y]\na = 0.0\nb = 0.0\nc = 1.0\nx0 = 0.0\n")
    msg = cli.error("estimate", "--dataset", d / "set", "--algorithm", "nlsq", "--width-model", wm,
                    "--out", d / "never.csv")  # fmt: skip
    with pytest.raises(ValueError) as e:
        suncal.estimate(sensor, frames, width_model=wm)
    assert str(e.value) == msg
    manifest = json.loads((d / "set" / "manifest.json").read_text())
    assert manifest["render"]["seed"] == SEED
