"""suncal from Python, end to end: render -> estimate -> calibrate -> a matplotlib figure.

A "manufactured" SS-411 whose glass, array offset and mask rotation are off the nominal design
is shown the calibration field points; NLSQ turns its frames into sun vectors; the nominal sensor
is calibrated back against the known truth, and the figure compares the errors before and after.

    pip install ./python matplotlib
    python examples/python/render_estimate_calibrate.py --out calibration.png

Units: sun vectors are unit vectors (sensor frame, boresight +z), frames ADC counts [ADU],
peak positions pixels, sensor parameters SI (m, rad), errors radians (shown in arcseconds).
"""

import argparse

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import suncal  # noqa: E402

ARCSEC = np.pi / 180 / 3600  # [rad]


def fov_xy(s0):
    """Where each sun lies in the field of view: zeta cos(az), zeta sin(az) [deg]."""
    zeta = np.degrees(np.arctan2(np.hypot(s0[:, 0], s0[:, 1]), s0[:, 2]))
    az = np.arctan2(s0[:, 1], s0[:, 0])
    return zeta * np.cos(az), zeta * np.sin(az)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="calibration.png", help="the figure (PNG)")
    ap.add_argument("--points", type=int, default=400, help="calibration field points")
    ap.add_argument("--seed", type=int, default=1, help="seed of the noise draws")
    ap.add_argument("--backend", default="auto", help="auto, gpu or cpu")
    args = ap.parse_args()

    nominal = suncal.Sensor.default()  # the design (assets/ss411.toml)
    true = nominal.replace(h=4.04e-3, rho_x=-5.68e-3, rho_y=-5.71e-3, phi=2e-3)  # what was built [m, rad]
    s0 = suncal.fieldpoints(args.points, 6, 60.0)  # [N, 3] unit vectors over a 60 deg cone

    # Render: uint16 counts [ADU] with shot and read noise, and the noise-free float32 frames.
    frames, ideal = suncal.render(true, s0, seed=args.seed, backend=args.backend)
    print(f"rendered {len(frames)} frames of {true.pixels} pixels on {suncal.backend_info(args.backend)['engine']}")

    # Estimate with the nominal sensor: the design's geometry misreads the manufactured one.
    before = suncal.estimate(nominal, frames, "nlsq", truth=s0, backend=args.backend)
    ok = before["status"] == "ok"
    print(f"nominal sensor: {ok.sum()}/{len(ok)} ok, mean error {np.nanmean(before['err_rad']) / ARCSEC:.1f} arcsec")

    # Calibrate the nominal sensor against the truth (thesis §2.4.4): a scipy-like result.
    res = suncal.calibrate((frames, s0), nominal, params=["h", "rho_x", "rho_y", "phi"], backend=args.backend)
    print(res.message)
    for name, x, se, t in zip(res.names, res.x, res.std_errors, [true.h, true.rho_x, true.rho_y, true.phi]):
        print(f"  {name:6s} {x: .6e} +- {se:.1e}   (true {t: .6e})")
    after = suncal.estimate(res.sensor, frames, "nlsq", truth=s0, backend=args.backend)
    print(f"calibrated sensor: mean error {np.nanmean(after['err_rad']) / ARCSEC:.2f} arcsec")

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.6), constrained_layout=True)
    k = int(np.argmax(np.linalg.norm(s0[:, :2], axis=1) > 0.5))  # a frame well off boresight
    ax[0].plot(frames[k], lw=0.8, label="counts (noisy)")
    ax[0].plot(ideal[k], lw=0.8, label="noise-free")
    for m, name in zip(after["m"][k], suncal.PEAK_NAMES):
        if np.isfinite(m):
            ax[0].axvline(m, color="k", lw=0.5, ls=":")
    ax[0].set(xlabel="pixel", ylabel="ADU", title=f"frame {k}: four slit images, peaks dotted")
    ax[0].legend(loc="upper right")
    x, y = fov_xy(s0)
    err = np.stack([before["err_rad"], after["err_rad"]]) / ARCSEC
    lo, hi = np.nanpercentile(err, 1), np.nanpercentile(err, 99.5)
    norm = matplotlib.colors.LogNorm(vmin=max(lo, 1e-2), vmax=hi)
    for a, e, title in ((ax[1], err[0], "before"), (ax[2], err[1], "after")):
        sc = a.scatter(x, y, c=e, s=14, norm=norm, cmap="viridis")
        a.set(xlabel="zeta cos(az) [deg]", ylabel="zeta sin(az) [deg]", aspect="equal",
              title=f"error {title}: mean {np.nanmean(e):.2f} arcsec")  # fmt: skip
    fig.colorbar(sc, ax=ax[1:], label="error [arcsec]")
    fig.savefig(args.out, dpi=120)
    print(f"figure: {args.out}")


if __name__ == "__main__":
    main()
