"""save_dataset → load_dataset round trips, the CLI reading saved sets, and dataset errors."""

import numpy as np
import pytest

import suncal
from conftest import num, read_csv, same


def test_round_trip(tmp_path, suns):
    sensor = suncal.Sensor.default().replace(boresight={"rz": 0.1})
    frames, ideal = suncal.render(sensor, suns, seed=3, backend="cpu")
    path = suncal.save_dataset(tmp_path / "set", frames, suns, sensor, ideal=ideal, render={"seed": 3},
                               backend="cpu")  # fmt: skip
    ds = suncal.load_dataset(path)
    assert len(ds) == len(suns) and ds.sensor == sensor and ds.notes == []
    same(ds.frames, frames)
    same(ds.ideal, ideal)
    unit = suns / np.linalg.norm(suns, axis=1, keepdims=True)
    np.testing.assert_allclose(ds.truth, unit, rtol=0, atol=2e-16)  # read back as unit vectors
    assert ds.platform_deg is None and ds.rendered and ds.manifest["render"]["seed"] == 3
    assert ds.manifest["counts"]["frames"] == len(suns)
    # the sensor frame: the truth seen through the boresight alignment (a rotation about z here)
    turn = np.arctan2(ds.sun_sensor[1:112, 1], ds.sun_sensor[1:112, 0]) - np.arctan2(suns[1:112, 1], suns[1:112, 0])
    np.testing.assert_allclose(np.abs(np.angle(np.exp(1j * turn))), 0.1, atol=1e-9)
    np.testing.assert_allclose(ds.sun_sensor[:, 2], suns[:, 2] / np.linalg.norm(suns, axis=1), atol=1e-12)
    # a Dataset saves whole, and an existing directory is kept without force
    with pytest.raises(ValueError, match="already exists"):
        suncal.save_dataset(tmp_path / "set", ds)
    suncal.save_dataset(tmp_path / "set", ds, force=True)
    same(suncal.load_dataset(tmp_path / "set").frames, frames)


def test_cli_reads_saved_sets(cli, tmp_path, suns):
    sensor = suncal.Sensor.default()
    frames, _ = suncal.render(sensor, suns, seed=5, backend="cpu")
    suncal.save_dataset(tmp_path / "set", frames.astype(np.int32), suns, sensor)
    assert suncal.load_dataset(tmp_path / "set").frames.dtype == np.uint16
    cli.run("estimate", "--dataset", tmp_path / "set", "--algorithm", "centroid", "--out", tmp_path / "e.csv")
    c = read_csv(tmp_path / "e.csv")
    e = suncal.estimate(sensor, frames, "centroid", truth=suns)
    assert list(e["status"]) == c["status"]
    same(e["err_rad"], num(c["err_rad"]))
    t = read_csv(tmp_path / "set" / "truth.csv")
    m, status = suncal.forward(sensor, suns)
    assert t["status"] == status
    same(num(t["m_x1"]), m[:, 0])


def test_lab_sets(tmp_path):
    sensor = suncal.Sensor.default().replace(mounting={"eta1": 1e-3})
    cmds = np.array([[0.0, 0.0, 0.0], [10.0, 5.0, 0.0], [-20.0, 15.0, 30.0]])
    frames = np.zeros((3, 256), np.uint16)
    suncal.save_dataset(tmp_path / "lab", frames, sensor=sensor, platform_deg=cmds)
    ds = suncal.load_dataset(tmp_path / "lab")
    assert ds.truth is None
    np.testing.assert_allclose(ds.platform_deg, cmds, rtol=0, atol=1e-12)
    assert ds.sun_sensor.shape == (3, 3)


def test_dataset_errors_match_the_cli(cli, tmp_path):
    msg = cli.error("estimate", "--dataset", tmp_path / "nothing", "--algorithm", "nlsq", "--out", tmp_path / "e.csv")
    with pytest.raises(ValueError) as e:
        suncal.load_dataset(tmp_path / "nothing")
    assert str(e.value) == msg
    suncal.save_dataset(tmp_path / "t", np.zeros((4, 256), np.uint16), np.tile([0.0, 0.0, 1.0], (4, 1)))
    raw = (tmp_path / "t" / "frames.npy").read_bytes()
    (tmp_path / "t" / "frames.npy").write_bytes(raw[:-7])
    msg = cli.error("estimate", "--dataset", tmp_path / "t", "--algorithm", "nlsq", "--out", tmp_path / "e.csv")
    with pytest.raises(ValueError) as e:
        suncal.load_dataset(tmp_path / "t")
    assert str(e.value) == msg and "truncated" in msg
    with pytest.raises(ValueError, match=r"frames must have shape \[N, 256\] \(the sensor's pixels\), got \(4, 100\)"):
        suncal.save_dataset(tmp_path / "u", np.zeros((4, 100), np.uint16))
    with pytest.raises(ValueError, match="4 truth rows but 2 frames"):
        suncal.save_dataset(tmp_path / "u", np.zeros((2, 256), np.uint16), np.ones((4, 3)))
    with pytest.raises(ValueError, match="0..=65535"):
        suncal.save_dataset(tmp_path / "u", np.full((2, 256), 70000))
    assert not (tmp_path / "u").exists()
