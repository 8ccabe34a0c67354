"""calibrate against `suncal calibrate` on the same rendered set."""

import json

import numpy as np
import pytest

import suncal
from conftest import ROOT


@pytest.fixture(scope="module")
def manufactured(cli, tmp_path_factory):
    """A set rendered from a sensor off its nominal design (h, rho_x, phi moved)."""
    d = tmp_path_factory.mktemp("cal")
    true = suncal.Sensor.default().replace(h=4.04e-3, rho_x=-5.68e-3, phi=2e-3)
    true.to_toml(d / "true.toml")
    cli.run("render", "--sensor", d / "true.toml", "--points", 150, "--annuli", 5, "--fov-deg", 60,
            "--seed", 11, "--backend", "cpu", "--out", d / "set")  # fmt: skip
    return d, true


@pytest.mark.parametrize("solver", ["nelder-mead", "gauss-newton"])
def test_calibration_equals_cli(cli, manufactured, solver):
    d, true = manufactured
    nominal = ROOT / "assets" / "ss411.toml"
    params = "h,rho_x,phi"
    cli.run("calibrate", "--dataset", d / "set", "--sensor", nominal, "--params", params, "--solver", solver,
            "--backend", "cpu", "--out", d / f"cal-{solver}.toml", "--report", d / f"rep-{solver}")  # fmt: skip
    rep = json.loads((d / f"rep-{solver}" / "report.json").read_text())
    r = suncal.calibrate(d / "set", suncal.Sensor.from_toml(nominal), params=params.split(","), solver=solver,
                         backend="cpu")  # fmt: skip
    assert isinstance(r, suncal.CalibrationResult)
    # The library's pass, the same one the CLI runs: the same counts, status and message.
    for key in ["success", "status", "message", "nfev", "njev", "stop_reason", "solver", "cost_definition"]:
        assert r[key] == rep[key], key
    assert r.fun == rep["cost"] and r.chi2_dof == rep["residuals"]["chi2_dof"]
    assert r.misfit == rep["residuals"]["misfit"]
    assert r.success == (r.status > 0) and r.status in (-1, 0, 2)
    assert isinstance(r.nfev, int) and r.nfev > r.nit
    if solver == "gauss-newton":
        assert r.success and r.njev >= r.nit > 0 and "GaussNewton" in r.solver
    else:
        assert r.njev == 0 and "NelderMead" in r.solver
    np.testing.assert_allclose(r.std_errors_noise, [rep["parameters"][n]["std_error_noise_model"] for n in r.names])
    assert r.names == ["h", "rho_x", "phi"] and r.x.shape == (3,) and r.covariance.shape == (3, 3)
    assert r.nit == rep["iterations"] and r.frames_used == rep["frames_used"]
    for k, name in enumerate(r.names):
        p = rep["parameters"][name]
        assert r.x[k] == p["value"] and r.x0[k] == p["start"]
        assert r.std_errors[k] == p["std_error"]
        assert abs(r.x[k] - getattr(true, name)) < 5 * r.std_errors[k] + 1e-9
    assert r.before["mean"] == rep["mean_error_rad_before"] and r.after["mean"] == rep["mean_error_rad_after"]
    np.testing.assert_array_equal(r.correlations, np.array(rep["correlations"]["matrix"]))
    np.testing.assert_allclose(np.diag(r.covariance), r.std_errors**2, rtol=1e-12)
    assert r.sensor == suncal.Sensor.from_toml(d / f"cal-{solver}.toml")
    assert r.after["mean"] < 0.2 * r.before["mean"]
    assert r["x"] is r.x and "mean error" in r.message


def test_image_domain_reports_what_ran(manufactured):
    d, _ = manufactured
    ds = suncal.load_dataset(d / "set")
    r = suncal.calibrate((ds.frames[:40], ds.truth[:40]), suncal.Sensor.default(), params="h", domain="image",
                         backend="cpu")  # fmt: skip
    assert "image domain" in r.solver and "NelderMead" not in r.solver
    # The kernel path (Levenberg-Marquardt): a residual to start and one per trial step (a coarse
    # trial renders its Jacobian with it, so nfev counts it once), every Jacobian with its base
    # residual, at least one (the covariance's); stopped by the step test (3), the cost test (2),
    # the iteration cap (0) or a failure (-1).
    assert r.njev >= 1 and r.nfev > r.nit and r.nfev >= r.njev
    assert r.chi2_dof > 0 and r.misfit == any("model misfit" in w for w in r.warnings)
    assert r.std_errors_noise.shape == (1,) and r.status in (-1, 0, 2, 3)


def test_arrays_and_dataset_inputs_agree(manufactured):
    d, _ = manufactured
    ds = suncal.load_dataset(d / "set")
    nominal = suncal.Sensor.default()
    a = suncal.calibrate(ds, nominal, params="h,phi", backend="cpu")
    b = suncal.calibrate((ds.frames, ds.truth), nominal, params=["h", "phi"], backend="cpu")
    c = suncal.calibrate(ds.frames, nominal, params="h,phi", truth=ds.truth, backend="cpu")
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.x, c.x)


def test_calibration_errors(cli, manufactured):
    d, _ = manufactured
    msg = cli.error("calibrate", "--dataset", d / "set", "--sensor", ROOT / "assets" / "ss411.toml",
                    "--params", "h,hh", "--out", d / "x.toml", "--report", d / "x")  # fmt: skip
    with pytest.raises(ValueError) as e:
        suncal.calibrate(d / "set", suncal.Sensor.default(), params="h,hh")
    assert str(e.value) == msg
    with pytest.raises(ValueError, match="manifest holds its true sensor"):
        suncal.calibrate(d / "set", params="h")
    ds = suncal.load_dataset(d / "set")
    with pytest.raises(ValueError, match="only 3 frames gave peak positions: cannot calibrate"):
        suncal.calibrate((ds.frames[:3], ds.truth[:3]), suncal.Sensor.default(), params="h", backend="cpu")
    with pytest.raises(ValueError, match="solver: unknown"):
        suncal.calibrate(ds, suncal.Sensor.default(), params="h", solver="lbfgs")


def test_bias_correction_moves_the_fit_and_can_be_switched_off(manufactured):
    d, true = manufactured
    nominal = suncal.Sensor.from_toml(ROOT / "assets" / "ss411.toml")
    kw = dict(params=["h", "rho_x"], solver="gauss-newton", backend="cpu")
    corrected = suncal.calibrate(d / "set", nominal, **kw)
    plain = suncal.calibrate(d / "set", nominal, bias_correction=False, **kw)
    # The plain fit carries the estimator's bias into h and rho_x; the corrected fit lies closer
    # to the sensor the set was rendered from, parameter by parameter.
    truth = np.array([true.h, true.rho_x])
    assert np.all(np.abs(corrected.x - truth) < np.abs(plain.x - truth)), (corrected.x, plain.x, truth)
    assert corrected.success and plain.success


def test_noise_check_off_is_the_same_fit_without_the_noise_model(manufactured):
    d, _ = manufactured
    nominal = suncal.Sensor.from_toml(ROOT / "assets" / "ss411.toml")
    kw = dict(params=["h", "rho_x"], bias_correction=False, backend="cpu")
    full = suncal.calibrate(d / "set", nominal, **kw)
    lean = suncal.calibrate(d / "set", nominal, noise_check=False, **kw)
    np.testing.assert_array_equal(lean.x, full.x)
    np.testing.assert_array_equal(lean.std_errors, full.std_errors)
    assert full.chi2_dof is not None and full.std_errors_noise is not None, full
    assert lean.chi2_dof is None and lean.std_errors_noise is None and not lean.misfit, lean
    with pytest.raises(ValueError, match="noise_check: the image domain"):
        suncal.calibrate(d / "set", nominal, domain="image", noise_check=False, **kw)
