#!/usr/bin/env python3
"""Independent vectorised-numpy implementation of suncal's estimators, the baseline of
BENCHMARKS.md ("NLSQ, centroid and linear phase against numpy").

Written from docs/estimate.md's equations, not from the Rust code: detection (median and
1.4826 MAD background, threshold level + max(8 noise, 0.1 (max - level)), eq 2.10 maxima with the
strict-left / non-strict-right tie rule, 3-point vertex), matching of four-peak frames (eq 2.14
over the six assignments of four peaks to two ordered pairs, both terms within 1.5 px), then
one estimator over every matched frame at once:

- nlsq: eq 2.17-2.27, four Gaussians sampled at pixel centres, parameters (a1..a4, d_x, d_y),
  windows of 4 sigma around each coarse peak (merged), inverse-variance weights from the model,
  Levenberg-Marquardt on the Jacobi-scaled normal equations (lambda 1e-3, x0.1 / x10), the
  cost-change acceptance rule and the 1e-3 trusted step, converged below 1e-5 px / 1e-5 rel.
- centroid: eq 2.15-2.16, background-subtracted first moment over +-max(2, ceil(2.6 sigma))
  px, re-centred up to twice.
- linear-phase: eq 2.28-2.34, per pair a 64-point sub-image (frame less background and less the
  other pair's model) against the model pair, cross-spectrum phase slope weighted by |R|^2 over
  bins with at least 0.1 of the largest reference power, up to 8 rounds.

What it leaves out against suncal (so it does less work, never more): frames that are not four
resolved peaks (3-peak overlaps, blends, ambiguity checks) are counted as failures, and the
inverse model (positions to sun vectors) is not run. It writes the pixel positions, so a run
can be checked against suncal's CSV (`--compare`).

Usage: numpy_ref.py DATASET_DIR --algorithm nlsq|centroid|linear-phase --spacing SX,SY
       --delta DX,DY --chip 128 --noise INV_GAIN,VAR_FLOOR,BIAS,SAT [--sigma 1.15]
       [--out positions.csv] [--compare suncal.csv] [--chunk 65536]
"""

import argparse
import itertools
import sys
import time

import numpy as np


def detect(frames):
    """Background, threshold and the eq 2.10 maxima of every frame (N x P)."""
    level = np.median(frames, axis=1)
    noise = 1.4826 * np.median(np.abs(frames - level[:, None]), axis=1)
    top = frames.max(axis=1)
    thr = level + np.maximum(8.0 * noise, 0.1 * (top - level))
    n, p = frames.shape
    pad = np.full((n, p + 4), -np.inf, dtype=np.float64)
    pad[:, 2:-2] = frames
    v = pad[:, 2:-2]
    is_max = (v > pad[:, 1:-3]) & (v > pad[:, 0:-4]) & (v >= pad[:, 3:-1]) & (v >= pad[:, 4:])
    is_max &= v > thr[:, None]
    return level, noise, is_max


def vertex(frames, idx):
    """Parabola vertex through idx-1, idx, idx+1, clamped to +-0.5 (idx at the array ends)."""
    p = frames.shape[1]
    rows = np.arange(frames.shape[0])[:, None]
    lo = np.clip(idx - 1, 0, p - 1)
    hi = np.clip(idx + 1, 0, p - 1)
    a, b, c = frames[rows, lo], frames[rows, idx], frames[rows, hi]
    den = a - 2 * b + c
    off = np.where(den < 0, np.clip(0.5 * (a - c) / np.where(den < 0, den, -1.0), -0.5, 0.5), 0.0)
    off = np.where((idx == 0) | (idx == p - 1), 0.0, off)
    return idx + off


def match(pos, spacing, delta, chip):
    """Eq 2.14 over the assignments of four peaks to pairs (x1 < x2, y1 < y2): chip-1 coordinates
    of the best assignment per frame and whether it is consistent (both terms within 1.5 px)."""
    n = pos.shape[0]
    edge = chip - 0.5
    best = np.full(n, np.inf)
    u_best = np.zeros((n, 4))
    for xa, xb in itertools.combinations(range(4), 2):
        ya, yb = [k for k in range(4) if k not in (xa, xb)]
        ux = [np.where(pos[:, k] >= edge, pos[:, k] + delta[0], pos[:, k]) for k in (xa, xb)]
        uy = [np.where(pos[:, k] >= edge, pos[:, k] + delta[1], pos[:, k]) for k in (ya, yb)]
        tx = ux[1] - ux[0] - spacing[0]
        ty = uy[1] - uy[0] - spacing[1]
        phi = tx * tx + ty * ty
        ok = (np.abs(tx) < 1.5) & (np.abs(ty) < 1.5)
        better = ok & (phi < best)
        best = np.where(better, phi, best)
        u_best[better] = np.stack([ux[0], ux[1], uy[0], uy[1]], axis=1)[better]
    return u_best, np.isfinite(best)


def pixel_u(k, ref, delta, chip):
    """Chip-1 coordinate of pixel k relative to ref (chip-2 pixels shifted by delta)."""
    return (k - ref) + np.where(k >= chip, delta, 0.0)


class Model:
    """The four-Gaussian model of eq 2.18 on gathered pixels (N x W)."""

    def __init__(self, k, refs, spacing, delta, chip, sigma):
        self.tx = pixel_u(k, refs[:, 0:1], delta[0], chip)
        self.ty = pixel_u(k, refs[:, 1:2], delta[1], chip)
        self.s = spacing
        self.h = 0.5 / (sigma * sigma)
        self.inv_s2 = 1.0 / (sigma * sigma)

    def terms(self, th):
        g, dg = [], []
        for t, d, s in ((self.tx, th[:, 4:5], self.s[0]), (self.ty, th[:, 5:6], self.s[1])):
            for e in (t - d, t - d - s):
                q = self.h * e * e
                gg = np.where(q > 32.0, 0.0, np.exp(-np.minimum(q, 32.0)))
                g.append(gg)
                dg.append(gg * e * self.inv_s2)
        return g, dg

    def value(self, th):
        g, _ = self.terms(th)
        return sum(th[:, j : j + 1] * g[j] for j in range(4))

    def jac(self, th):
        g, dg = self.terms(th)
        m = sum(th[:, j : j + 1] * g[j] for j in range(4))
        jd_x = th[:, 0:1] * dg[0] + th[:, 1:2] * dg[1]
        jd_y = th[:, 2:3] * dg[2] + th[:, 3:4] * dg[3]
        return m, np.stack(g + [jd_x, jd_y], axis=2)


def windows(frames, centres, half):
    """Sorted, de-duplicated pixel indices of +-half windows around four centres (N x 4(2h+1)),
    with a validity mask (duplicates and out-of-array pixels invalid)."""
    p = frames.shape[1]
    c = np.clip(np.rint(centres).astype(np.int64), 0, p - 1)
    k = (c[:, :, None] + np.arange(-half, half + 1)[None, None, :]).reshape(len(c), -1)
    k.sort(axis=1)
    valid = (k >= 0) & (k < p)
    valid[:, 1:] &= k[:, 1:] != k[:, :-1]
    return np.clip(k, 0, p - 1), valid


def nlsq(frames, bg, u, a):
    """Eq 2.17-2.27 over every frame at once; returns (u_x1, u_y1, converged)."""
    n, p = frames.shape
    sigma = a.sigma
    refs = np.rint(u[:, [0, 2]])
    m_coarse = np.where(u >= a.chip - 0.5 + np.array([a.delta[0]] * 2 + [a.delta[1]] * 2), u - np.repeat(a.delta, 2), u)
    half = int(np.ceil(4.0 * sigma))
    k, valid = windows(frames, m_coarse, half)
    rows = np.arange(n)[:, None]
    y_raw = frames[rows, k]
    valid &= y_raw < a.sat
    y = y_raw - bg[:, None]
    c = np.clip(np.rint(m_coarse).astype(np.int64), 0, p - 1)
    amp = np.maximum(frames[rows, c] - bg[:, None], 1.0)
    th = np.concatenate([amp, u[:, [0]] - refs[:, [0]], u[:, [2]] - refs[:, [1]]], axis=1)
    start = th[:, 4:6].copy()
    model = Model(k.astype(np.float64), refs, a.spacing, a.delta, a.chip, sigma)
    lam = np.full(n, 1e-3)
    status = np.full(n, 1)  # 1 running, 0 converged, 2 failed
    it = np.zeros(n, dtype=np.int64)
    eye = np.eye(6)
    act = np.arange(n)
    while act.size:
        th_a = th[act]
        m, J = model_jac(model, act, th_a)
        yv, vv = y[act], valid[act]
        w = vv / (np.maximum(m + bg[act, None] - a.bias, 0.0) * a.inv_gain + a.floor)
        r = yv - m
        cost = (w * r * r).sum(axis=1)
        A = np.einsum("nk,nki,nkj->nij", w, J, J)
        g = np.einsum("nk,nki,nk->ni", w, J, r)
        diag = np.einsum("nii->ni", A)
        dsc = np.where(diag > 0, 1.0 / np.sqrt(np.where(diag > 0, diag, 1.0)), 1.0)
        As = A * dsc[:, :, None] * dsc[:, None, :]
        As[:, np.arange(6), np.arange(6)] = 1.0 + lam[act, None]
        try:
            x = np.linalg.solve(As, (g * dsc)[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            x = np.zeros_like(g)
        step = x * dsc
        trial = th_a + step
        scale = np.maximum(np.abs(th_a[:, :4]), 1.0)
        small = (np.abs(step[:, 4:]) < 1e-5).all(1) & (np.abs(step[:, :4]) < 1e-5 * scale).all(1)
        trusted = (np.abs(step[:, 4:]) < 1e-3).all(1) & (np.abs(step[:, :4]) < 1e-3 * scale).all(1)
        mt = model_value(model, act, trial)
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


def model_jac(model, act, th):
    sub = Model.__new__(Model)
    sub.tx, sub.ty, sub.s, sub.h, sub.inv_s2 = model.tx[act], model.ty[act], model.s, model.h, model.inv_s2
    return sub.jac(th)


def model_value(model, act, th):
    sub = Model.__new__(Model)
    sub.tx, sub.ty, sub.s, sub.h, sub.inv_s2 = model.tx[act], model.ty[act], model.s, model.h, model.inv_s2
    return sub.value(th)


def centroid(frames, bg, u, a):
    """Eq 2.15-2.16 per logical peak; returns chip-1 coordinates (N x 4)."""
    n, p = frames.shape
    half = int(max(2.0, np.ceil(2.6 * a.sigma)))
    fam = np.array([0, 0, 1, 1])
    delta = np.array(a.delta)[fam]
    edge = a.chip - 0.5
    uu = u.copy()
    rows = np.arange(n)[:, None, None]
    off = np.arange(-half, half + 1)
    for _ in range(3):
        m = np.where(uu >= edge + delta, uu - delta, uu)
        c = np.clip(np.rint(m).astype(np.int64), 0, p - 1)
        k = c[:, :, None] + off
        inside = (k >= 0) & (k < p)
        k = np.clip(k, 0, p - 1)
        wv = np.where(inside, frames[rows, k] - bg[:, None, None], 0.0)
        ku = k + np.where(k >= a.chip, delta[None, :, None], 0.0)
        s = wv.sum(axis=2)
        uu = np.where(s > 0, (wv * ku).sum(axis=2) / np.where(s > 0, s, 1.0), uu)
    return uu


def pair_model(t, d, s, sigma):
    return np.exp(-0.5 * (t - d) ** 2 / sigma**2), np.exp(-0.5 * (t - d - s) ** 2 / sigma**2)


def linear_phase(frames, bg, u, a, grid=64, rounds=8):
    """Eq 2.28-2.34 per pair, pairs taking turns; returns (u_x1, u_y1)."""
    n, p = frames.shape
    kk = np.arange(p, dtype=np.float64)
    y = frames - bg[:, None]
    est = np.stack([u[:, 0], u[:, 2]], axis=1)
    sig = a.sigma
    for _ in range(rounds):
        moved = np.zeros(n)
        for f in (0, 1):
            o = 1 - f
            t = [kk[None, :] + np.where(kk >= a.chip, a.delta[i], 0.0)[None, :] for i in (0, 1)]
            # Model of both pairs at the current estimates, amplitudes by 2x2 least squares.
            models = []
            for i in (0, 1):
                g1, g2 = pair_model(t[i], est[:, i : i + 1], a.spacing[i], sig)
                win = (np.abs(t[i] - est[:, i : i + 1]) < 4 * sig) | (np.abs(t[i] - est[:, i : i + 1] - a.spacing[i]) < 4 * sig)
                G = np.stack([g1 * win, g2 * win], axis=2)
                GtG = np.einsum("npi,npj->nij", G, G) + 1e-9 * np.eye(2)
                Gty = np.einsum("npi,np->ni", G, y * win)
                amp = np.linalg.solve(GtG, Gty[:, :, None])[:, :, 0]
                models.append((amp[:, 0:1] * g1 + amp[:, 1:2] * g2, win))
            ref, win = models[f]
            sub = (y - models[o][0]) * win
            # A grid of `grid` samples starting 16 px before the pair.
            start = np.clip(np.rint(est[:, f] - 16).astype(np.int64), 0, p - grid)
            idx = start[:, None] + np.arange(grid)
            rows = np.arange(n)[:, None]
            D = np.fft.rfft(sub[rows, idx], axis=1)
            R = np.fft.rfft(ref[rows, idx] * win[rows, idx], axis=1)
            C = D * np.conj(R)
            pw = np.abs(R) ** 2
            use = pw >= 0.1 * pw.max(axis=1, keepdims=True)
            kf = np.arange(D.shape[1])[None, :]
            phase = np.angle(C)
            wk = pw * use
            slope = (wk * kf * phase).sum(1) / np.maximum((wk * kf * kf).sum(1), 1e-30)
            alpha = -slope * grid / (2 * np.pi)
            est[:, f] += alpha
            moved = np.maximum(moved, np.abs(alpha))
        if (moved < 1e-6).all():
            break
    return est[:, 0], est[:, 1]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--algorithm", required=True, choices=["nlsq", "centroid", "linear-phase"])
    ap.add_argument("--spacing", required=True)
    ap.add_argument("--delta", required=True)
    ap.add_argument("--chip", type=int, required=True)
    ap.add_argument("--noise", required=True, help="inv_gain,var_floor,bias,saturation")
    ap.add_argument("--sigma", type=float, default=1.15)
    ap.add_argument("--chunk", type=int, default=65536)
    ap.add_argument("--out")
    ap.add_argument("--compare")
    a = ap.parse_args()
    a.spacing = [float(v) for v in a.spacing.split(",")]
    a.delta = [float(v) for v in a.delta.split(",")]
    a.inv_gain, a.floor, a.bias, a.sat = [float(v) for v in a.noise.split(",")]
    t0 = time.perf_counter()
    data = np.load(f"{a.dataset}/frames.npy", mmap_mode="r")
    n = data.shape[0]
    out_u = np.full((n, 4), np.nan)
    n_ok = 0
    for s in range(0, n, a.chunk):
        frames = np.asarray(data[s : s + a.chunk], dtype=np.float64)
        level, _, is_max = detect(frames)
        four = is_max.sum(axis=1) == 4
        idx = np.argsort(~is_max, axis=1, kind="stable")[:, :4]
        pos = vertex(frames, idx)
        u, ok = match(pos, a.spacing, a.delta, a.chip)
        sel = np.flatnonzero(four & ok)
        fr, bg, uu = frames[sel], level[sel], u[sel]
        if a.algorithm == "nlsq":
            ux, uy, conv = nlsq(fr, bg, uu, a)
            res = np.stack([ux, ux + a.spacing[0], uy, uy + a.spacing[1]], axis=1)
            res[~conv] = np.nan
        elif a.algorithm == "centroid":
            res = centroid(fr, bg, uu, a)
        else:
            ux, uy = linear_phase(fr, bg, uu, a)
            res = np.stack([ux, ux + a.spacing[0], uy, uy + a.spacing[1]], axis=1)
        out_u[s + sel] = res
        n_ok += int(np.isfinite(res).all(axis=1).sum())
    secs = time.perf_counter() - t0
    print(f"numpy_ref {a.algorithm}: {n} frames, {n_ok} estimated, {secs:.3f} s, {n / secs:.0f} frames/s", file=sys.stderr)
    if a.out:
        np.savetxt(a.out, out_u, delimiter=",", header="u_x1,u_x2,u_y1,u_y2", comments="")
    if a.compare:
        compare(a, out_u)


def compare(a, out_u):
    """Pixel positions against suncal's CSV (frames both estimated, chip-1 -> pixel coordinates)."""
    import csv

    with open(a.compare) as f:
        rows = list(csv.DictReader(f))
    m = np.array([[float(r[c]) if r[c] else np.nan for c in ("m_x1", "m_x2", "m_y1", "m_y2")] for r in rows])
    fam_delta = np.array([a.delta[0], a.delta[0], a.delta[1], a.delta[1]])
    edge = a.chip - 0.5
    mine = np.where(out_u >= edge + fam_delta, out_u - fam_delta, out_u)
    both = np.isfinite(m).all(1) & np.isfinite(mine).all(1)
    d = np.abs(mine[both] - m[both])
    print(
        f"compare: {both.sum()} frames both, |numpy - suncal| median {np.median(d):.2e} px, "
        f"p99 {np.percentile(d, 99):.2e} px, max {d.max():.2e} px",
        file=sys.stderr,
    )


if __name__ == "__main__":
    main()
