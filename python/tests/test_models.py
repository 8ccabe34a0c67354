"""forward, inverse and fieldpoints against `suncal forward / inverse / fieldpoints`."""

import numpy as np
import pytest

import suncal
from conftest import num, read_csv, same, write_sun_csv


def test_forward_equals_cli(cli, tmp_path, suns):
    sensor = suncal.Sensor.default().replace(gap_long=1.2e-4, gap_trans=3e-5, phi=0.01)
    sensor.to_toml(tmp_path / "s.toml")
    write_sun_csv(tmp_path / "sun.csv", suns)
    cli.run("forward", "--sensor", tmp_path / "s.toml", "--sun", tmp_path / "sun.csv", "--out", tmp_path / "m.csv")
    c = read_csv(tmp_path / "m.csv")
    m, status = suncal.forward(sensor, suns)
    assert m.dtype == np.float64 and m.shape == (len(suns), 4)
    assert status == c["status"]
    assert "behind_sensor" in status and "out_of_fov" in status and status.count("ok") > 100
    same(m, np.column_stack([num(c[k]) for k in suncal.PEAK_NAMES]))


def test_inverse_equals_cli(cli, tmp_path, suns):
    sensor = suncal.Sensor.default()
    m, _ = suncal.forward(sensor, suns)
    m = np.nan_to_num(m, nan=300.0)  # rows with no answer become peaks off the array
    m[3] = [10.0, 250.0, 20.0, 240.0]  # no sun gives these
    with open(tmp_path / "m.csv", "w") as f:
        f.write("id,m_x1,m_x2,m_y1,m_y2\n")
        for i, r in enumerate(m):
            f.write(f"{i}," + ",".join(repr(float(v)) for v in r) + "\n")
    cli.run("inverse", "--peaks", tmp_path / "m.csv", "--out", tmp_path / "s.csv")
    c = read_csv(tmp_path / "s.csv")
    s0, status = suncal.inverse(sensor, m)
    assert status == c["status"] and status.count("ok") > 100 and len(set(status)) > 1
    same(s0, np.column_stack([num(c[k]) for k in ("s0x", "s0y", "s0z")]))
    # forward then inverse is the identity where both have an answer
    ok = np.array(status) == "ok"
    ok[3] = False
    unit = suns / np.linalg.norm(suns, axis=1, keepdims=True)
    assert np.abs(s0[ok] - unit[ok]).max() < 1e-12


def test_fieldpoints_equal_cli(cli, tmp_path):
    cli.run("fieldpoints", "--points", 57, "--annuli", 4, "--fov-deg", 62.5, "--out", tmp_path / "f.csv")
    c = read_csv(tmp_path / "f.csv")
    p = suncal.fieldpoints(57, 4, 62.5)
    assert p.shape == (57, 3) and p.dtype == np.float64
    same(p, np.column_stack([num(c[k]) for k in ("s0x", "s0y", "s0z")]))


def test_bad_inputs_raise(cli, tmp_path):
    msg = cli.error("fieldpoints", "--points", 0, "--annuli", 3, "--fov-deg", 60, "--out", tmp_path / "f.csv")
    with pytest.raises(ValueError) as e:
        suncal.fieldpoints(0, 3, 60.0)
    assert str(e.value) == msg
    msg = cli.error("fieldpoints", "--points", 10, "--annuli", 3, "--fov-deg", 95, "--out", tmp_path / "f.csv")
    with pytest.raises(ValueError) as e:
        suncal.fieldpoints(10, 3, 95.0)
    assert str(e.value) == msg
    with pytest.raises(ValueError, match=r"s0 must have shape \[N, 3\], got \(3,\)"):
        suncal.forward(None, [0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match=r"m must have shape \[N, 4\], got \(2, 3\)"):
        suncal.inverse(None, np.zeros((2, 3)))
    with pytest.raises(TypeError, match="sensor must be"):
        suncal.forward(3, [[0.0, 0.0, 1.0]])
    # non-finite inputs are a status, as in the model, not an exception
    _, st = suncal.forward(None, [[np.nan, 0.0, 1.0], [0.0, 0.0, 0.0]])
    assert st == ["invalid_input", "invalid_input"]
