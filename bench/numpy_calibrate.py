#!/usr/bin/env python3
"""Independent vectorised-numpy implementation of suncal's vector-domain calibration, the numpy
baseline for the "vector calibration of 800 frames" goal of BENCHMARKS.md. It does what

    suncal calibrate --domain vector --algorithm nlsq --solver nelder-mead --cost sum
                     --no-bias-correction

does (docs/calibrate.md, thesis §2.4.4), written from docs/calibrate.md, docs/estimate.md and
docs/geometry.md, every frame at once wherever the work is per frame:

- Peaks: detection (numpy_ref.detect / numpy_ref.vertex: median / MAD background, threshold,
  eq 2.10 maxima, parabola vertex), eq 2.14 matching of 3- and 4-peak frames (every assignment of
  ordered pairs x1 < x2, y1 < y2, the pairs sharing at most one peak; consistent within 1.5 px,
  + 2.5 px for a pair with a shared peak; most peaks explained, then least Phi; a rival as
  complete moving a logical peak > 1 px is ambiguous; a shared peak's logical positions from its
  partner +- the spacing), blending (x/y logical peaks < 3 px apart), the saturation check
  (a pixel within 2 px of a matched peak at full scale), then weighted NLSQ (numpy_ref's Model and
  the same Levenberg-Marquardt loop as numpy_ref.nlsq), extended as docs/estimate.md describes:
  blended peaks' windows left out, their amplitudes tied to their partners' (the tied column is
  the sum of both Gaussians). Chip-1 coordinates u = m (+ delta_f on chip 2) with delta_f from
  docs/geometry.md's chip-2 crossing, the chip rule back to pixels (in_gap when neither chip).
- Inverse model (docs/geometry.md eq 2.5-2.9, gaps, inverse refraction by n_glass and -phi, no
  refraction when the tangential length >= 1, out_of_fov beyond the field half angle, off_array
  beyond [-0.5, N - 0.5]) over all frames at once; truth = sun vectors through the boresight
  rotation Rx(rx) Ry(ry) Rz(rz). Observations: the frames whose status is `ok`.
- Objective eq 2.41: sum of atan2(|a x b|, a.b) over the observations; a frame without solution
  adds 0.1 sqrt 2 rad, a state outside the sensor file's valid ranges costs 1e3 N.
- Nelder-Mead in scaled units (scale per parameter), the textbook moves (reflection 1,
  expansion 2, contraction 1/2, shrink 1/2, as fminsearch), initial simplex x0 + 1 scale along
  each axis, stop when the sample standard deviation of the simplex costs < 1e-12 or after
  500 (p + 1) iterations, restarted from the best vertex with a fresh simplex up to 3 times while
  the best cost improves by more than 1e-9 of itself.
- Re-fit: when a fitted parameter shapes the peak fit (psi, d_x, d_y, pixel_pitch, gap_long,
  gap_trans), the peaks are estimated again with the fitted sensor and the fit repeated from it.
- Statistics: residuals r = the error rotation t x e scaled to its angle, two components on a
  fixed basis of the truth's tangent plane (2N; a failed frame gives 0.1 per component);
  central-difference Jacobian, step 1e-3 scale units; cov = s^2 (J^T J)^+ (singular values below
  1e-12 |J^T J|_F dropped), s^2 = |r|^2 / (2N - p); std errors = sqrt(diag) x scale.

Where the docs are silent and the Rust code was read (nothing else was taken from it): the
scales (src/calibrate/params.rs: rho 1e-4 m, phi, psi 1e-3 rad, h 1e-4 m, d 1e-5 m, n 1e-2,
pitch 1e-7 m, gaps 1e-5 m, boresight 1e-3 rad), the Nelder-Mead set-up, its tolerance, cap and
restarts (src/calibrate/solve.rs `nelder_mead`, argmin 0.11's NelderMead: sd of the vertex costs),
the no-solution penalty and the invalid-state cost (`NO_SOLUTION_PENALTY`, `Problem::cost`), the
Jacobian step and pseudo-inverse cut (`fd_jacobian`, `statistics_from`), which frames become
observations (status ok; src/calibrate/mod.rs `observations`), and NLSQ's handling of blended
peaks (src/estimate/nlsq.rs `setup`: windows only around non-blended peaks, amplitude 0.5 of the
nearest pixel then tied to the partner's). docs/estimate.md gives delta_x as
"gap_long / gamma plus gap_trans tan psi / gamma"; docs/geometry.md's derivation of the chip-2
crossing gives delta_x = (gap_long - gap_trans tan psi) / gamma and delta_y = (gap_long +
gap_trans cot psi) / gamma: this script uses the derivation (the two docs disagree in sign).

Not done (suncal does it, so it does more work than this script): the peak-noise model of the
report (Cramér-Rao bounds on rendered frames: `std_error_noise_model`, chi2), the identifiability
search, FOV maps, errors.csv and report.json. Frames with other than 3 or 4 maxima count as
failures (suncal matches the brightest 8 of up to 16; rendered sets have 3 or 4).

Usage: numpy_calibrate.py DATASET --sensor START_SENSOR.toml --params rho_x,rho_y,h,phi,psi
       [--out fitted.json] [--compare suncal_report.json] [--compare-estimate suncal_estimate.csv]
"""

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy_ref  # noqa: E402
from numpy_render import keep_heap, load_sensor  # noqa: E402

SCALES = {
    "rho_x": 1e-4, "rho_y": 1e-4, "phi": 1e-3, "psi": 1e-3, "h": 1e-4, "d_x": 1e-5, "d_y": 1e-5,
    "n_glass": 1e-2, "pixel_pitch": 1e-7, "gap_long": 1e-5, "gap_trans": 1e-5,
    "rx": 1e-3, "ry": 1e-3, "rz": 1e-3,
}
REFITS = {"psi", "d_x", "d_y", "pixel_pitch", "gap_long", "gap_trans"}
PENALTY = 0.1
SIGMA = 1.15


def get(s, name):
    return s["boresight"][name] if name in ("rx", "ry", "rz") else s[name]


def put(s, name, v):
    if name in ("rx", "ry", "rz"):
        s["boresight"][name] = v
    else:
        s[name] = v


def valid(s):
    """The sensor file's ranges of the parameters a fit can move."""
    b = s["boresight"]
    return (
        abs(s["phi"]) <= np.pi and 0 < s["psi"] < np.pi / 2 and abs(s["rho_x"]) < 0.1 and abs(s["rho_y"]) < 0.1
        and 1e-4 <= s["h"] <= 5e-2 and 1e-5 <= s["d_x"] <= 5e-2 and 1e-5 <= s["d_y"] <= 5e-2
        and 1.0 <= s["n_glass"] < 5.0 and 1e-6 <= s["pixel_pitch"] <= 1e-3
        and -1 < s["gap_long"] / s["pixel_pitch"] < s["pixels"] and abs(s["gap_trans"] / s["pixel_pitch"]) < s["pixels"]
        and s["slits"]["width"] < 2 * min(s["d_x"], s["d_y"]) and all(abs(b[k]) <= np.pi for k in ("rx", "ry", "rz"))
    )


# ---------------------------------------------------------------- layout and inverse model


class Layout:
    """Pair spacings and chip-2 offsets in chip-1 coordinates (docs/geometry.md, estimate.md)."""

    def __init__(self, s):
        g, c, sn = s["pixel_pitch"], np.cos(s["psi"]), np.sin(s["psi"])
        self.N, self.chip = s["pixels"], s["pixels"] // 2
        self.edge = self.chip - 0.5
        self.spacing = np.array([2 * s["d_x"] / (g * c), 2 * s["d_y"] / (g * sn)])
        # Chip-1 crossing minus chip-2 crossing, from the chip-2 line rho + G_T v + t u.
        self.delta = np.array([(s["gap_long"] - s["gap_trans"] * sn / c) / g, (s["gap_long"] + s["gap_trans"] * c / sn) / g])

    def u_of_m(self, f, m):
        return np.where(m >= self.edge, m + self.delta[f], m)

    def m_of_u(self, f, u):
        """Pixel coordinate of chip-1 coordinate u, NaN in the gap."""
        m2 = u - self.delta[f]
        return np.where(u < self.edge, u, np.where(m2 >= self.edge, m2, np.nan))


def rotation(b):
    rx, ry, rz = b["rx"], b["ry"], b["rz"]
    Rx = np.array([[1, 0, 0], [0, np.cos(rx), -np.sin(rx)], [0, np.sin(rx), np.cos(rx)]])
    Ry = np.array([[np.cos(ry), 0, np.sin(ry)], [0, 1, 0], [-np.sin(ry), 0, np.cos(ry)]])
    Rz = np.array([[np.cos(rz), -np.sin(rz), 0], [np.sin(rz), np.cos(rz), 0], [0, 0, 1]])
    return Rx @ Ry @ Rz


def inverse(s, m):
    """Eq 2.5-2.9 and inverse refraction over all frames: (N x 4) pixel coordinates -> unit sun
    vectors (N x 3) in the mounting frame and whether each has a solution inside the FOV."""
    cp, sp = np.cos(s["psi"]), np.sin(s["psi"])
    chip2 = m >= s["pixels"] // 2 - 0.5
    tau = m * s["pixel_pitch"] + np.where(chip2, s["gap_long"], 0.0)
    g = np.where(chip2, s["gap_trans"], 0.0)
    X = s["rho_x"] + tau[:, :2] * cp - g[:, :2] * sp
    Y = s["rho_y"] + tau[:, 2:] * sp + g[:, 2:] * cp
    tx, ty = -X.mean(1) / s["h"], -Y.mean(1) / s["h"]
    sz = 1.0 / np.sqrt(1.0 + tx * tx + ty * ty)
    gx, gy = tx * sz, ty * sz
    cf, sf = np.cos(s["phi"]), np.sin(s["phi"])
    x = s["n_glass"] * (gx * cf - gy * sf)
    y = s["n_glass"] * (gx * sf + gy * cf)
    t2 = x * x + y * y
    z = np.sqrt(np.maximum(1.0 - t2, 0.0))
    ok = np.isfinite(m).all(1) & ((m >= -0.5) & (m <= s["pixels"] - 0.5)).all(1) & (t2 < 1.0)
    ok &= np.arctan2(np.sqrt(t2), z) <= np.radians(s["field"]["fov_half_angle_deg"])
    return np.stack([x, y, z], axis=1), ok


def angles(a, b):
    c = np.cross(a, b)
    return np.arctan2(np.linalg.norm(c, axis=1), (a * b).sum(1)), c


# ---------------------------------------------------------------- peaks


def assignments(n):
    """Every candidate (x1, x2, y1, y2) over n peaks (pairs ordered, sharing at most one peak),
    in the enumeration order x pairs outer, y pairs inner."""
    pairs = list(itertools.combinations(range(n), 2))
    out = []
    for x in pairs:
        for y in pairs:
            if x != y:
                out.append(x + y)
    return np.array(out)


def match(pos, lay, n):
    """Eq 2.14 over every frame with n maxima (pos: F x n pixel coordinates in pixel order):
    coarse chip-1 coordinates (F x 4), the shared (i, j) or -1, and whether a unique consistent
    assignment exists."""
    F = len(pos)
    A = assignments(n)
    ux = lay.u_of_m(0, pos)[:, A[:, :2]]  # F x C x 2
    uy = lay.u_of_m(1, pos)[:, A[:, 2:]]
    u = np.concatenate([ux, uy], axis=2)  # F x C x 4
    # Which logical peaks share a physical one: (0 or 1) with (2 or 3).
    sh = np.full((len(A), 2), -1)
    for c, (x1, x2, y1, y2) in enumerate(A):
        if x1 in (y1, y2):
            sh[c] = (0, 2 if x1 == y1 else 3)
        elif x2 in (y1, y2):
            sh[c] = (1, 2 if x2 == y1 else 3)
    shared = sh[:, 0] >= 0
    merged_x = shared  # a shared peak is always one x and one y peak: both pairs merged
    ex = u[:, :, 1] - u[:, :, 0] - lay.spacing[0]
    ey = u[:, :, 3] - u[:, :, 2] - lay.spacing[1]
    tol = 1.5 + np.where(merged_x, 2.5, 0.0)
    ok = (np.abs(ex) <= tol) & (np.abs(ey) <= tol)
    phi = ex * ex + ey * ey
    used = np.where(shared, 3, 4)
    # Shared peaks' logical positions from their partners and the spacing.
    for c in np.flatnonzero(shared):
        for k in sh[c]:
            f = k // 2
            u[:, c, k] = u[:, c, k + 1] - lay.spacing[f] if k % 2 == 0 else u[:, c, k - 1] + lay.spacing[f]
    best_used = np.where(ok, used, 0).max(1)
    cand = ok & (used == best_used[:, None])
    b = np.argmin(np.where(cand, phi, np.inf), axis=1)
    rows = np.arange(F)
    ub = u[rows, b]
    found = cand.any(1)
    rival = (cand & (np.abs(u - ub[:, None, :]) > 1.0).any(2)).any(1)
    return ub, sh[b], found & ~rival


def nlsq_tied(frames, bg, u, lay, blended, a):
    """numpy_ref.nlsq's fit with blended peaks left out of the windows and their amplitudes tied
    to their partners' (docs/estimate.md, Merged / blended peaks). blended: F x 4 bools."""
    n, p = frames.shape
    refs = np.rint(u[:, [0, 2]])
    fam = np.array([0, 0, 1, 1])
    mc = np.stack([lay.m_of_u(fam[k], u[:, k]) for k in range(4)], axis=1)
    mc = np.where(np.isnan(mc), u, mc)
    half = int(np.ceil(4.0 * SIGMA))
    rows = np.arange(n)[:, None]
    c = np.clip(np.rint(mc).astype(np.int64), 0, p - 1)
    k = c[:, :, None] + np.arange(-half, half + 1)[None, None, :]
    k = np.where(blended[:, :, None], -1, k).reshape(n, -1)
    k.sort(axis=1)
    ok_k = (k >= 0) & (k < p)
    ok_k[:, 1:] &= k[:, 1:] != k[:, :-1]
    k = np.clip(k, 0, p - 1)
    y_raw = frames[rows, k]
    ok_k &= y_raw < a.sat
    y = y_raw - bg[:, None]
    amp = np.maximum((frames[rows, c] - bg[:, None]) * np.where(blended, 0.5, 1.0), 1.0)
    partner = np.array([1, 0, 3, 2])
    tied = blended  # a blended peak takes its pair partner's amplitude
    amp = np.where(tied, amp[:, partner], amp)
    th = np.concatenate([amp, u[:, [0]] - refs[:, [0]], u[:, [2]] - refs[:, [1]]], axis=1)
    start = th[:, 4:6].copy()
    model = numpy_ref.Model(k.astype(np.float64), refs, lay.spacing, lay.delta, lay.chip, SIGMA)
    lam = np.full(n, 1e-3)
    status = np.full(n, 1)
    it = np.zeros(n, dtype=np.int64)
    act = np.arange(n)
    while act.size:
        th_a = th[act]
        m, J = numpy_ref.model_jac(model, act, th_a)
        tie_a = tied[act]
        # A tied amplitude's column joins its partner's; its own is zero (its step is the partner's).
        Jp = J[:, :, partner]
        J[:, :, :4] = np.where(tie_a[:, None, :], 0.0, J[:, :, :4] + np.where(tie_a[:, partner][:, None, :], Jp[:, :, :4], 0.0))
        yv, vv = y[act], ok_k[act]
        w = vv / (np.maximum(m + bg[act, None] - a.bias, 0.0) * a.inv_gain + a.floor)
        r = yv - m
        cost = (w * r * r).sum(axis=1)
        A = np.einsum("nk,nki,nkj->nij", w, J, J)
        g = np.einsum("nk,nki,nk->ni", w, J, r)
        diag = np.einsum("nii->ni", A)
        dsc = np.where(diag > 0, 1.0 / np.sqrt(np.where(diag > 0, diag, 1.0)), 1.0)
        As = A * dsc[:, :, None] * dsc[:, None, :]
        As[:, np.arange(6), np.arange(6)] = 1.0 + lam[act, None]
        x = np.linalg.solve(As, (g * dsc)[:, :, None])[:, :, 0]
        step = x * dsc
        step[:, :4] = np.where(tie_a, step[:, partner], step[:, :4])
        trial = th_a + step
        scale = np.maximum(np.abs(th_a[:, :4]), 1.0)
        small = (np.abs(step[:, 4:]) < 1e-5).all(1) & (np.abs(step[:, :4]) < 1e-5 * scale).all(1)
        trusted = (np.abs(step[:, 4:]) < 1e-3).all(1) & (np.abs(step[:, :4]) < 1e-3 * scale).all(1)
        mt = numpy_ref.model_value(model, act, trial)
        dm = mt - m
        change = (w * dm * (dm - 2.0 * r)).sum(axis=1)
        accept = trusted | (change <= 1e-6 * cost)
        th[act] = np.where(accept[:, None], trial, th_a)
        lam[act] = np.where(accept, np.maximum(lam[act] * 0.1, 1e-9), lam[act] * 10.0)
        it[act] += 1
        moved = (np.abs(th[act, 4:] - start[act]) > 3.0).any(1) | ~np.isfinite(th[act]).all(1)
        status[act] = np.where(small, 0, np.where(moved, 2, np.where(it[act] >= 50, 2, 1)))
        act = act[status[act] == 1]
    ok = (status == 0) & (th[:, :4] > 0).all(1)
    return refs[:, 0] + th[:, 4], refs[:, 1] + th[:, 5], ok


def estimate(frames, s):
    """NLSQ peak positions m (N x 4, NaN where not estimated) and which frames are `ok`."""
    lay = Layout(s)
    d = s["detector"]
    noise = argparse.Namespace(
        inv_gain=1.0 / d["e_per_adu"] if d["shot_noise"] else 0.0,
        floor=max((d["read_noise_e"] if d["read_noise"] else 0.0) ** 2 / d["e_per_adu"] ** 2 + 1.0 / 12.0, 1e-3),
        bias=d["bias_adu"],
        sat=float((1 << d["adc_bits"]) - 1),
    )
    n, p = frames.shape
    level, _, is_max = numpy_ref.detect(frames)
    count = is_max.sum(1)
    m_out = np.full((n, 4), np.nan)
    for npk in (3, 4):
        sel = np.flatnonzero(count == npk)
        if sel.size == 0:
            continue
        fr = frames[sel]
        idx = np.argsort(~is_max[sel], axis=1, kind="stable")[:, :npk]
        pos = numpy_ref.vertex(fr, idx)
        u, sh, found = match(pos, lay, npk)
        # Blended: the shared pair, else the first x/y pair closer than 3 px.
        blended = np.zeros((len(sel), 4), dtype=bool)
        has = sh[:, 0] >= 0
        for i in (0, 1):
            for j in (2, 3):
                near = ~has & ~blended.any(1) & (np.abs(u[:, i] - u[:, j]) < 3.0)
                has_ij = (has & (sh[:, 0] == i) & (sh[:, 1] == j)) | near
                blended[has_ij, i] = True
                blended[has_ij, j] = True
        fam = np.array([0, 0, 1, 1])
        mc = np.stack([lay.m_of_u(fam[k], u[:, k]) for k in range(4)], axis=1)
        mc = np.where(np.isnan(mc), u, mc)
        c = np.rint(mc).astype(np.int64)
        kk = np.clip(c[:, :, None] + np.arange(-2, 3), 0, p - 1)
        inside = (c[:, :, None] + np.arange(-2, 3) >= 0) & (c[:, :, None] + np.arange(-2, 3) < p)
        saturated = ((fr[np.arange(len(sel))[:, None, None], kk] >= noise.sat) & inside).any((1, 2))
        go = np.flatnonzero(found & ~saturated)
        ux, uy, conv = nlsq_tied(fr[go], level[sel][go], u[go], lay, blended[go], noise)
        uu = np.stack([ux, ux + lay.spacing[0], uy, uy + lay.spacing[1]], axis=1)
        mm = np.stack([lay.m_of_u(fam[k], uu[:, k]) for k in range(4)], axis=1)
        mm[~conv] = np.nan
        m_out[sel[go]] = mm
    _, ok = inverse(s, m_out)
    return m_out, ok


# ---------------------------------------------------------------- the fit


class Problem:
    """The objective over one pass's observations. The cost's inner loop is lean: the peak
    columns, their chip masks and (when the boresight is not fitted) the rotated truth are
    formed once; a state is a shallow copy of the sensor with the fitted values set."""

    def __init__(self, base, names, m, truth):
        self.base, self.names, self.m, self.truth = base, names, m, truth
        self.scales = np.array([SCALES[k] for k in names])
        self.nfev = 0
        self.fit_boresight = any(k in ("rx", "ry", "rz") for k in names)
        self.chip2 = m >= base["pixels"] // 2 - 0.5
        self.cols = [m[:, k].copy() for k in range(4)]
        self.c2 = [self.chip2[:, k].astype(np.float64) for k in range(4)]  # floats: sums count chip-2 peaks
        self.fin = np.isfinite(m).all(1) & ((m >= -0.5) & (m <= base["pixels"] - 0.5)).all(1)
        t = truth @ rotation(base["boresight"]).T
        self.t = [t[:, 0].copy(), t[:, 1].copy(), t[:, 2].copy()]
        self.cos_fov = np.cos(np.radians(base["field"]["fov_half_angle_deg"]))

    def state(self, x):
        s = dict(self.base)
        if self.fit_boresight:
            s["boresight"] = dict(s["boresight"])
        for k, v in zip(self.names, x * self.scales):
            put(s, k, float(v))
        return s

    def sun(self, s):
        """inverse() on the prepared columns: (x, y, z) of the estimates and whether each exists."""
        cp, sp = np.cos(s["psi"]), np.sin(s["psi"])
        pitch, gl, gt = s["pixel_pitch"], s["gap_long"], s["gap_trans"]
        tau = [c * pitch + gl * c2 if gl else c * pitch for c, c2 in zip(self.cols, self.c2)]
        if gt:
            X = s["rho_x"] + 0.5 * ((tau[0] + tau[1]) * cp - gt * sp * (self.c2[0] + self.c2[1]))
            Y = s["rho_y"] + 0.5 * ((tau[2] + tau[3]) * sp + gt * cp * (self.c2[2] + self.c2[3]))
        else:
            X = s["rho_x"] + 0.5 * (tau[0] + tau[1]) * cp
            Y = s["rho_y"] + 0.5 * (tau[2] + tau[3]) * sp
        tx, ty = X * (-1.0 / s["h"]), Y * (-1.0 / s["h"])
        sz = 1.0 / np.sqrt(1.0 + tx * tx + ty * ty)
        cf, sf = np.cos(s["phi"]), np.sin(s["phi"])
        n = s["n_glass"]
        x = (tx * cf - ty * sf) * (n * sz)
        y = (tx * sf + ty * cf) * (n * sz)
        t2 = x * x + y * y
        z = np.sqrt(np.maximum(1.0 - t2, 0.0))
        ok = self.fin & (t2 < 1.0) & (z >= self.cos_fov)
        return x, y, z, ok

    def errors(self, s):
        x, y, z, ok = self.sun(s)
        if self.fit_boresight:
            t = self.truth @ rotation(s["boresight"]).T
            tx, ty, tz = t[:, 0], t[:, 1], t[:, 2]
        else:
            tx, ty, tz = self.t
        cx, cy, cz = ty * z - tz * y, tz * x - tx * z, tx * y - ty * x
        cn = np.sqrt(cx * cx + cy * cy + cz * cz)
        ang = np.arctan2(cn, tx * x + ty * y + tz * z)
        return ok, ang, (cx, cy, cz), cn

    def cost(self, x):
        self.nfev += 1
        s = self.state(x)
        if not valid(s):
            return 1e3 * len(self.m)
        ok, ang, _, _ = self.errors(s)
        return float(np.where(ok, ang, PENALTY * np.sqrt(2)).sum())

    def residuals(self, x):
        """The error rotation's two components on a fixed basis of the truth's tangent plane
        (truth frame), scaled so their norm is the angle."""
        s = self.state(x)
        ok, ang, c, cn = self.errors(s)
        k = np.where(cn > 0, ang / np.where(cn > 0, cn, 1.0), 1.0)
        c = np.stack(c, axis=1) @ rotation(s["boresight"])  # back into the truth frame (R^T c, row-wise)
        e1, e2 = self.basis
        r = np.stack([k * (c * e1).sum(1), k * (c * e2).sum(1)], axis=1)
        return np.where(ok[:, None], r, PENALTY).ravel()

    def mean_error(self, s):
        ok, ang, _, _ = self.errors(s)
        return ang[ok].mean()

    @property
    def basis(self):
        t = self.truth / np.linalg.norm(self.truth, axis=1, keepdims=True)
        a = np.where(np.abs(t[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
        e1 = np.cross(t, a)
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        return e1, np.cross(t, e1)


def nelder_mead(f, x0, tol=1e-12, max_iter=None):
    """The textbook simplex (reflection 1, expansion 2, contraction 1/2, shrink 1/2) from x0 + unit
    steps; stops when the sample sd of the vertex costs < tol. Returns best x, cost, iterations,
    and whether the tolerance was met."""
    n = len(x0)
    max_iter = max_iter or 500 * (n + 1)
    X = np.vstack([x0, x0 + np.eye(n)])
    C = np.array([f(v) for v in X])
    o = np.argsort(C, kind="stable")
    X, C = X[o], C[o]
    it = 0
    while it < max_iter:
        if C.std(ddof=1) < tol:
            return X[0], C[0], it, True
        it += 1
        xo = X[:-1].mean(0)
        xr = xo + (xo - X[-1])
        fr = f(xr)
        if C[0] <= fr < C[-2]:
            X[-1], C[-1] = xr, fr
        elif fr < C[0]:
            xe = xo + 2.0 * (xr - xo)
            fe = f(xe)
            X[-1], C[-1] = (xe, fe) if fe < fr else (xr, fr)
        else:
            if fr < C[-1]:
                xc = xo + 0.5 * (xr - xo)
                fc = f(xc)
                accept = fc <= fr
            else:
                xc = xo + 0.5 * (X[-1] - xo)
                fc = f(xc)
                accept = fc < C[-1]
            if accept:
                X[-1], C[-1] = xc, fc
            else:
                X[1:] = X[0] + 0.5 * (X[1:] - X[0])
                C[1:] = [f(v) for v in X[1:]]
        o = np.argsort(C, kind="stable")
        X, C = X[o], C[o]
    return X[0], C[0], it, C.std(ddof=1) < tol


def fit(prob, x0):
    x, best, total, conv = x0, np.inf, 0, False
    for _ in range(3):
        xb, c, it, conv = nelder_mead(prob.cost, x)
        total += it
        improved = c < best * (1.0 - 1e-9)
        x, best = xb, min(best, c)
        if not improved:
            break
    return x, best, total, conv


def statistics(prob, x):
    r = prob.residuals(x)
    h = 1e-3
    J = np.stack([(prob.residuals(x + h * e) - prob.residuals(x - h * e)) / (2 * h) for e in np.eye(len(x))], axis=1)
    dof = max(len(r) - len(x), 1)
    s2 = (r @ r) / dof
    jtj = J.T @ J
    U, S, Vt = np.linalg.svd(jtj)
    keep = S > 1e-12 * np.linalg.norm(jtj)
    pinv = (Vt[keep].T / S[keep]) @ U[:, keep].T
    cov = s2 * pinv
    return np.sqrt(np.maximum(np.diag(cov), 0)) * prob.scales, cov * np.outer(prob.scales, prob.scales)


def main():
    keep_heap()
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--sensor", required=True)
    ap.add_argument("--params", required=True)
    ap.add_argument("--out")
    ap.add_argument("--compare", help="suncal's report.json")
    ap.add_argument("--compare-estimate", help="suncal estimate CSV of the set with the starting sensor")
    a = ap.parse_args()
    t0 = time.perf_counter()
    start = load_sensor(a.sensor)
    names = [k.replace("boresight.", "") for k in a.params.split(",")]
    for k in names:
        if k not in SCALES:
            sys.exit(f"numpy_calibrate: parameter {k} is not supported")
    frames = np.load(f"{a.dataset}/frames.npy").astype(np.float64)
    with open(f"{a.dataset}/truth.csv") as f:
        head = f.readline().strip().split(",")
    cols = [head.index(c) for c in ("s0x", "s0y", "s0z")]
    truth = np.loadtxt(f"{a.dataset}/truth.csv", delimiter=",", skiprows=1, usecols=cols, ndmin=2)
    t_load = time.perf_counter()

    m, ok = estimate(frames, start)
    t_est = time.perf_counter() - t_load
    if a.compare_estimate:
        compare_estimate(a.compare_estimate, m, ok)
    prob = Problem(start, names, m[ok], truth[ok])
    x0 = np.array([get(start, k) for k in names]) / prob.scales
    x, cost, iters, conv = fit(prob, x0)
    passes, nfev = 1, prob.nfev
    n_used = int(ok.sum())
    if REFITS & set(names):
        s1 = prob.state(x)
        t1 = time.perf_counter()
        m, ok = estimate(frames, s1)
        t_est += time.perf_counter() - t1
        prob = Problem(s1, names, m[ok], truth[ok])
        x0 = np.array([get(s1, k) for k in names]) / prob.scales
        x, cost, it2, conv = fit(prob, x0)
        iters, passes, nfev, n_used = iters + it2, 2, nfev + prob.nfev, int(ok.sum())
    se, cov = statistics(prob, x)
    fitted = prob.state(x)
    secs = time.perf_counter() - t0
    before, after = Problem(start, names, prob.m, prob.truth).mean_error(start), prob.mean_error(fitted)
    print(
        f"numpy_calibrate: {len(frames)} frames, {n_used} used, {passes} passes, {iters} iterations, {nfev} cost "
        f"evaluations, converged {conv}, cost {cost:.10g} rad; mean error {before:.4e} -> {after:.4e} rad; "
        f"{secs:.3f} s in the script ({t_est:.3f} s peaks)",
        file=sys.stderr,
    )
    ref = json.loads(Path(a.compare).read_text()) if a.compare else None
    print(f"  {'parameter':<10} {'value':>16} {'std error':>11}" + ("   suncal value      suncal se   |diff|/se" if ref else ""))
    for k, v, e in zip(names, x * prob.scales, se):
        line = f"  {k:<10} {v:>16.9e} {e:>11.4e}"
        if ref:
            key = k if k in ref["parameters"] else f"boresight.{k}"
            rp = ref["parameters"][key]
            line += f"   {rp['value']:>16.9e} {rp['std_error']:>11.4e}   {abs(v - rp['value']) / rp['std_error']:.2e}"
        print(line)
    if ref:
        print(f"  cost: numpy {cost:.10g}, suncal {ref['cost']:.10g}; frames used: numpy {n_used}, suncal {ref['frames_used']}")
    if a.out:
        Path(a.out).write_text(json.dumps({
            "parameters": {k: {"value": float(v), "std_error": float(e)} for k, v, e in zip(names, x * prob.scales, se)},
            "covariance": cov.tolist(), "cost": cost, "frames_used": n_used, "iterations": iters, "passes": passes,
            "nfev": nfev, "converged": bool(conv), "sensor": fitted,
        }, indent=1))


def compare_estimate(path, m, ok):
    import csv

    with open(path) as f:
        rows = list(csv.DictReader(f))
    theirs = np.array([[float(r[c]) if r[c] else np.nan for c in ("m_x1", "m_x2", "m_y1", "m_y2")] for r in rows])
    tok = np.array([r["status"] == "ok" for r in rows])
    both = tok & ok
    d = np.abs(m[both] - theirs[both])
    print(
        f"compare estimate: ok numpy {ok.sum()}, suncal {tok.sum()}, both {both.sum()}; "
        f"|m numpy - suncal| median {np.median(d):.2e}, max {d.max():.2e} px",
        file=sys.stderr,
    )


if __name__ == "__main__":
    main()
