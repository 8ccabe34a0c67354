"""Sensor: defaults, files, dicts, attribute access, replace, and the CLI's error messages."""

import pickle

import numpy as np
import pytest

import suncal
from conftest import ROOT


def test_default_is_the_embedded_file():
    s = suncal.Sensor.default()
    assert s == suncal.Sensor.from_toml(ROOT / "assets" / "ss411.toml")
    assert s == suncal.Sensor()
    assert s.pixels == 256 and s.n_glass == 1.51 and s.h == 4.0e-3
    assert isinstance(s.mounting, dict) and s.mounting["r2"] == [0.0, 0.0, 0.0]
    assert set(["phi", "psi", "rho_x", "detector", "boresight"]) <= set(s.keys())


def test_every_key_round_trips():
    s = suncal.Sensor.default()
    d = s.to_dict()
    assert suncal.Sensor.from_dict(d) == s
    assert suncal.Sensor.from_toml_str(s.to_toml()) == s
    for k in s.keys():
        assert getattr(s, k) == d[k]
    assert pickle.loads(pickle.dumps(s)) == s


def test_replace_changes_only_what_it_names(tmp_path):
    s = suncal.Sensor.default()
    t = s.replace(h=4.1e-3, mounting={"eta1": 1e-3}, **{"boresight.rx": 2e-3})
    assert t.h == 4.1e-3 and t.mounting["eta1"] == 1e-3 and t.boresight["rx"] == 2e-3
    assert t.mounting["eta2"] == 0.0 and t.psi == s.psi and s.h == 4.0e-3
    assert t != s
    assert suncal.Sensor(h=4.1e-3).h == 4.1e-3
    # numpy values are accepted
    u = s.replace(h=np.float32(4.2e-3), pixels=np.int64(256), mounting={"r2": np.array([1e-3, 0.0, 0.0])})
    assert u.pixels == 256 and u.mounting["r2"][0] == 1e-3
    p = tmp_path / "t.toml"
    t.to_toml(p)
    assert suncal.Sensor.from_toml(p) == t


def test_bad_values_name_the_key():
    s = suncal.Sensor.default()
    with pytest.raises(ValueError, match=r"key `h`: -1 is not physical"):
        s.replace(h=-1.0)
    with pytest.raises(ValueError, match=r"unknown field `hh`"):
        s.replace(hh=1.0)
    with pytest.raises(ValueError, match=r"unknown field `widht`"):
        s.replace(slits={"widht": 1e-4})
    with pytest.raises(ValueError, match=r"expected u32"):
        s.replace(pixels=256.5)
    with pytest.raises(ValueError, match=r"(?i)key `d_x`: nan is not physical"):
        s.replace(d_x=float("nan"))
    with pytest.raises(ValueError, match=r"missing field `h`"):
        d = s.to_dict()
        del d["h"]
        suncal.Sensor.from_dict(d)
    with pytest.raises(AttributeError, match="immutable"):
        s.h = 1.0
    with pytest.raises(AttributeError, match="no key `nope`"):
        s.nope


def test_file_errors_match_the_cli(cli, tmp_path):
    bad = tmp_path / "bad.toml"
    text = (ROOT / "assets" / "ss411.toml").read_text().replace("n_glass = 1.51", "n_glass = 0.9")
    assert text != (ROOT / "assets" / "ss411.toml").read_text()
    bad.write_text(text)
    (tmp_path / "sun.csv").write_text("id,s0x,s0y,s0z\n0,0,0,1\n")
    msg = cli.error("forward", "--sensor", bad, "--sun", tmp_path / "sun.csv", "--out", tmp_path / "o.csv")
    with pytest.raises(ValueError) as e:
        suncal.Sensor.from_toml(bad)
    assert str(e.value) == msg
    bad.write_text(text.replace("n_glass = 0.9", "n_glass = 1.5\nhh = 2"))
    msg = cli.error("forward", "--sensor", bad, "--sun", tmp_path / "sun.csv", "--out", tmp_path / "o.csv")
    with pytest.raises(ValueError) as e:
        suncal.forward(str(bad), [[0.0, 0.0, 1.0]])
    assert str(e.value) == msg
    missing = tmp_path / "missing.toml"
    msg = cli.error("forward", "--sensor", missing, "--sun", tmp_path / "sun.csv", "--out", tmp_path / "o.csv")
    with pytest.raises(ValueError) as e:
        suncal.Sensor.from_toml(missing)
    assert str(e.value) == msg
