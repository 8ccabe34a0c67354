#!/usr/bin/env python3
"""Independent vectorised-numpy implementation of suncal's physically based renderer, the numpy
baseline for the "frames" goal of BENCHMARKS.md (`suncal render` at default quality).

Written from docs/render.md and docs/geometry.md (and the sensor file's keys), vectorised over
frames x disc samples x the pixels a strip can reach:

- Source: `rings` equal-area annuli x `sectors` cells, one sample at each cell's area-median point
  (radius R sqrt((j + 1/2) / rings), angle (k + 1/2) sectors, odd rings turned by half a sector),
  linear limb darkening, weights normalised to 1. Every sample carries one wavelength: the
  stratified quantiles (k + 1/2)/K of the detected photon spectrum (Planck photon radiance x a
  silicon QE curve, 350-1100 nm), sample j taking quantile (j * stride) mod K, stride the coprime
  nearest above the golden fraction of K. Glass index = BK7 Sellmeier, shifted so the
  photon-weighted band mean equals the sensor's n_glass.
- Each sample direction: the sun vector turned by the sample's offset (exponential map on the
  tangent basis e1 = z x s / |z x s|, e2 = s x e1), into the sensor frame by phi, refracted (Snell,
  tangential part / n), irradiance = weight x cos(incidence) x T_fresnel / T_fresnel(normal).
- The four strips (x strips at x = -+d_x, y strips at y = -+d_y, width x length, shifted by
  -depth h (s_x/s_z, s_y/s_z); depth 1 direct, 3 the ghost at ghost_fraction) against each pixel's
  photosensitive rectangle (active_length x active_height turned by psi, centred at
  rho + tau u + g v with tau = m gamma (+ G on chip 2, the edge pixels shifted by edge_shift away
  from the gap), g = 0 (G_T on chip 2)). A box that spans the pixel across one axis gives the
  rectangle's area times the slab's share of the trapezoid projection (closed form); a box that
  ends inside the pixel is clipped exactly: the area of rectangle n box by Green's theorem, i.e.
  the shoelace sum over the two boundaries' pieces inside the other shape (each edge clipped by
  Liang-Barsky), which is what Sutherland-Hodgman + shoelace computes, in fixed-size arrays.
  x/y crossings subtracted once (inclusion-exclusion). Only pixels whose bounds meet the union of
  a strip's (or crossing's) boxes over the frame's lit rays are evaluated (suncal's culling). The
  per-pixel clipping runs in float32 by default, as suncal's renderer does (`--dtype float64`
  gives the same frames to 3e-7 of a peak; the rays, weights and detector are float64).
- electrons = signal_e x response x (lit / active area + stray_fraction x cos(zeta) x
  (0.75 + 0.25 cos(pi x))), then lambda = gain x electrons + dark_e x dark, ideal = lambda / g +
  bias (float32), noisy = Poisson(lambda) + read noise, / g + bias, rounded, saturated, uint16.
- Fixed patterns: gain = max(0, 1 + prnu z0), dark = max(0, 1 + dsnu z1), z0, z1 Box-Muller
  normals of the two uniform pairs of Philox4x32-10 keyed by serial_seed, counter (2^32-1, m, 0, 0)
  (uniform = ((x >> 8) + 1/2) / 2^24). Philox is implemented here (vectorised over pixels; its
  constants are Salmon et al.'s), so the tables are the same as suncal's up to f32 rounding.
  Noise draws use numpy's Generator (PCG64): statistically the same model, not the same bits.

Where docs/render.md is silent and the Rust code was read to resolve it (nothing else was taken
from it): the QE table (src/render/mod.rs `silicon_qe`: 350 0, 400 .30, 500 .55, 600 .75,
700 .90, 800 1, 900 .85, 1000 .45, 1100 0, linear), the spectrum's 1-nm grid quantiles (bins
centred on whole nm) and the golden-fraction coprime stride (`spectral_samples`,
`coprime_stride`); the disc's tangent basis and exponential map, and that the Fresnel factor uses
the sensor's n_glass rather than the sample's dispersed index (src/cpu/render.rs `disc_ray`); the
stray profile's x = (m + 1/2)/N - 1/2 and that edge_response multiplies the stray light too
(`stray_profile`, `pixel_value`; the edge response stays on with --optics-only); the strips
centred on the slit's mid-length (`lit_area`); the Philox counter layout and Box-Muller in
(`render::pattern`, src/philox.rs).

Not implemented: `diffraction = "fresnel"` (refused) and lab-platform truth (a1_deg..): the truth
must be sun vectors (through the sensor's [boresight] rotation Rx(rx) Ry(ry) Rz(rz)).

Usage: numpy_render.py --sensor SENSOR.toml|manifest.json --truth DATASET/truth.csv --out frames.npy
       [--ideal-out frames_ideal.npy] [--seed 9] [--limit N] [--optics-only] [--noise on|off]
       [--sample-scale 1] [--chunk 1024] [--compare DATASET/frames_ideal.npy]
"""

import argparse
import json
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

DTYPE = np.float32  # the per-pixel clipping, as suncal's f32 renderer (--dtype float64 to check)
DEFAULTS = Path(__file__).resolve().parent.parent / "assets" / "ss411.toml"


# ---------------------------------------------------------------- sensor


def load_sensor(path):
    """The sensor as a dict, sections filled from the embedded default (assets/ss411.toml)."""
    with open(DEFAULTS, "rb") as f:
        base = tomllib.load(f)
    p = Path(path)
    if p.suffix == ".json":
        given = json.loads(p.read_text())
        given = given.get("sensor", given)
    else:
        with open(p, "rb") as f:
            given = tomllib.load(f)
    for k, v in given.items():
        if isinstance(v, dict):
            base.setdefault(k, {}).update(v)
        else:
            base[k] = v
    return base


# ---------------------------------------------------------------- source: disc and spectrum


def n_bk7(um):
    """Schott's BK7 Sellmeier equation."""
    l2 = um * um
    return np.sqrt(
        1.0 + 1.03961212 * l2 / (l2 - 0.00600069867) + 0.231792344 * l2 / (l2 - 0.0200179144)
        + 1.01046945 * l2 / (l2 - 103.560653)
    )


QE_NM = np.array([350.0, 400, 500, 600, 700, 800, 900, 1000, 1100])
QE_VAL = np.array([0.0, 0.30, 0.55, 0.75, 0.90, 1.0, 0.85, 0.45, 0.0])


def detected_spectrum(nm, t_k):
    """Photon radiance of a blackbody (per nm, unnormalised) times the silicon QE."""
    lam = nm * 1e-9
    x = 1.4387769e-2 / (lam * t_k)
    return np.interp(nm, QE_NM, QE_VAL, left=0.0, right=0.0) / (lam**4 * np.expm1(x))


def spectral_samples(t_k, n_glass, count):
    """`count` stratified quantiles of the detected spectrum on 1-nm bins centred on whole nm,
    with the BK7 index shifted to a photon-weighted band mean of n_glass."""
    grid = np.arange(350.0, 1101.0)
    w = detected_spectrum(grid, t_k)
    n_eff = (n_bk7(grid / 1000.0) * w).sum() / w.sum()
    edges = np.concatenate([[0.0], np.cumsum(w)])
    q = (np.arange(count) + 0.5) / count * w.sum()
    i = np.clip(np.searchsorted(edges, q, side="left") - 1, 0, len(w) - 1)
    nm = grid[i] - 0.5 + (q - edges[i]) / np.maximum(w[i], 1e-300)
    return nm, n_glass + n_bk7(nm / 1000.0) - n_eff


def coprime_stride(n):
    s = max(int(n * 0.61803398875), 1)
    while np.gcd(s, n) != 1:
        s += 1
    return s


def disc_samples(src, n_glass, scale):
    """Offsets (a, b) [rad], weights and glass indices of the stratified disc samples."""
    rings, sectors = src["rings"] * scale, src["sectors"] * scale
    radius = 0.5 * np.radians(src["angular_diameter_deg"])
    j, k = np.meshgrid(np.arange(rings), np.arange(sectors), indexing="ij")
    rho = np.sqrt((j + 0.5) / rings)
    th = 2 * np.pi * (k + 0.5 + 0.5 * (j % 2)) / sectors
    a, b = (radius * rho * np.cos(th)).ravel(), (radius * rho * np.sin(th)).ravel()
    mu = np.sqrt(np.maximum(1.0 - rho * rho, 0.0))
    w = (1.0 - src["limb_darkening"] * (1.0 - mu)).ravel()
    n = np.full(a.size, float(n_glass))
    if src["dispersion"] == "bk7":
        _, nq = spectral_samples(src["temperature_k"], n_glass, a.size)
        n = nq[(np.arange(a.size) * coprime_stride(a.size)) % a.size]
    return a, b, w / w.sum(), n


# ---------------------------------------------------------------- fixed patterns (Philox4x32-10)


def philox4x32(c, key):
    """Ten rounds of Philox4x32 on counters c (4 x M uint64 holding u32) under key (2 ints)."""
    M0, M1, W0, W1, MASK = 0xD2511F53, 0xCD9E8D57, 0x9E3779B9, 0xBB67AE85, 0xFFFFFFFF
    c0, c1, c2, c3 = (np.asarray(v, dtype=np.uint64) for v in c)
    k0, k1 = np.uint64(key[0]), np.uint64(key[1])
    for _ in range(10):
        p0, p1 = np.uint64(M0) * c0, np.uint64(M1) * c2
        c0, c1, c2, c3 = (p1 >> np.uint64(32)) ^ c1 ^ k0, p1 & np.uint64(MASK), (p0 >> np.uint64(32)) ^ c3 ^ k1, p0 & np.uint64(MASK)
        k0, k1 = (k0 + np.uint64(W0)) & np.uint64(MASK), (k1 + np.uint64(W1)) & np.uint64(MASK)
    return c0, c1, c2, c3


def fixed_patterns(sensor, optics_only):
    d, n = sensor["detector"], sensor["pixels"]
    if optics_only:
        return np.ones(n), np.ones(n)
    seed = int(d["serial_seed"])
    m = np.arange(n, dtype=np.uint64)
    r = philox4x32((np.full(n, 0xFFFFFFFF), m, np.zeros(n), np.zeros(n)), (seed & 0xFFFFFFFF, seed >> 32))
    u = [(((x >> np.uint64(8)).astype(np.float32) + np.float32(0.5)) * np.float32(1.0 / 16777216.0)) for x in r]

    def z(u0, u1):
        return np.sqrt(np.float32(-2.0) * np.log(u0)) * np.cos(np.float32(2 * np.pi) * u1)

    gain = np.maximum(0.0, 1.0 + d["prnu"] * z(u[0], u[1]).astype(np.float64)) if d["prnu"] else np.ones(n)
    dark = np.maximum(0.0, 1.0 + d["dsnu"] * z(u[2], u[3]).astype(np.float64)) if d["dsnu"] else np.ones(n)
    return gain.astype(np.float32).astype(np.float64), dark.astype(np.float32).astype(np.float64)


# ---------------------------------------------------------------- geometry


class Geometry:
    def __init__(self, s, optics_only):
        self.N = s["pixels"]
        self.chip = self.N // 2
        self.h = s["h"]
        self.dx, self.dy = s["d_x"], s["d_y"]
        self.w, self.L = 0.5 * s["slits"]["width"], 0.5 * s["slits"]["length"]
        self.hl, self.hh = 0.5 * s["pixel"]["active_length"], 0.5 * s["pixel"]["active_height"]
        self.area = 4 * self.hl * self.hh
        psi, phi = s["psi"], s["phi"]
        self.cpsi, self.spsi = float(np.cos(psi)), float(np.sin(psi))
        self.cphi, self.sphi = float(np.cos(phi)), float(np.sin(phi))
        self.n = s["n_glass"]
        d = s["detector"]
        self.ghost = 0.0 if optics_only else d["ghost_fraction"]
        self.stray = 0.0 if optics_only else d["stray_fraction"]
        m = np.arange(self.N)
        chip2 = m >= self.chip
        tau = m * s["pixel_pitch"] + np.where(chip2, s["gap_long"], 0.0)
        edge = (m == self.chip - 1) | (m == self.chip)
        tau = tau + np.where(edge, np.where(chip2, d["edge_shift"], -d["edge_shift"]), 0.0)
        g = np.where(chip2, s["gap_trans"], 0.0)
        self.cx = s["rho_x"] + tau * self.cpsi - g * self.spsi
        self.cy = s["rho_y"] + tau * self.spsi + g * self.cpsi
        self.response = np.where(edge, d["edge_response"], 1.0)
        self.ex = self.hl * abs(self.cpsi) + self.hh * abs(self.spsi)
        self.ey = self.hl * abs(self.spsi) + self.hh * abs(self.cpsi)
        # Rectangle corners relative to the centre, counter-clockwise: (+-hl) u + (+-hh) v.
        u, v = np.array([self.cpsi, self.spsi]), np.array([-self.spsi, self.cpsi])
        self.rect = np.array([a * self.hl * u + b * self.hh * v for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
        x = (m + 0.5) / self.N - 0.5
        self.profile = 0.75 + 0.25 * np.cos(np.pi * x)


def fresnel_t(ci, n):
    st2 = (1.0 - ci * ci) / (n * n)
    ct = np.sqrt(np.maximum(1.0 - st2, 0.0))
    rs = (ci - n * ct) / (ci + n * ct)
    rp = (n * ci - ct) / (n * ci + ct)
    return 1.0 - 0.5 * (rs * rs + rp * rp)


def rays(G, suns, disc):
    """Glass slopes tx, ty (F x R) and irradiance of each disc sample of each unit sun."""
    a, b, w, n = disc
    sx, sy, sz = suns[:, 0:1], suns[:, 1:2], suns[:, 2:3]
    l = np.hypot(sx, sy)
    far = l > 1e-6
    e1x = np.where(far, -sy / np.where(far, l, 1.0), 1.0)
    e1y = np.where(far, sx / np.where(far, l, 1.0), 0.0)
    e2x, e2y, e2z = -sz * e1y, sz * e1x, sx * e1y - sy * e1x
    r = np.hypot(a, b)
    c = np.cos(r)
    k = np.where(r > 0, np.sin(r) / np.where(r > 0, r, 1.0), 1.0)
    dx = sx * c + (a * e1x + b * e2x) * k
    dy = sy * c + (a * e1y + b * e2y) * k
    dz = sz * c + (b * e2z) * k
    ok = dz > 0
    px = (dx * G.cphi + dy * G.sphi) / n
    py = (-dx * G.sphi + dy * G.cphi) / n
    pz = np.sqrt(np.maximum(1.0 - px * px - py * py, 1e-300))
    t0 = fresnel_t(1.0, G.n)
    irr = np.where(ok, w * dz * fresnel_t(np.clip(dz, 0.0, 1.0), G.n) / t0, 0.0)
    return px / pz, py / pz, irr


def slab_share(t0, t1, a, b):
    """Share of a centred rectangle whose projection on the axis is the sum of uniforms of
    half-widths a, b, lying in [t0, t1]: difference of the trapezoid's CDF, which is
    (R(t + a + b) - R(t + a - b) - R(t - a + b) + R(t - a - b)) / 8ab with R(x) = max(x, 0)^2;
    t is clamped to [-(a + b), a + b], where the last term is 0 (and no term is large)."""
    s, d = a + b, a - b
    inv = 1.0 / (8.0 * np.maximum(a * b, np.finfo(a.dtype).tiny))

    def cdf(t):
        t = np.clip(t, -s, s)
        return ((t + s) ** 2 - np.maximum(t + d, 0.0) ** 2 - np.maximum(t - d, 0.0) ** 2) * inv

    return np.maximum(cdf(t1) - cdf(t0), 0.0)


def liang_barsky(ax, ay, px, py, x0, x1, y0, y1):
    """Parameter interval [t0, t1] of a + t p (t in [0, 1]) inside the box; t1 - t0 <= 0 if none."""
    t0 = np.zeros(np.broadcast(ax, px, x0).shape)
    t1 = np.ones_like(t0)
    with np.errstate(divide="ignore", invalid="ignore"):
        for p, q in ((-px, ax - x0), (px, x1 - ax), (-py, ay - y0), (py, y1 - ay)):
            r = q / p
            t0 = np.where(p < 0, np.maximum(t0, r), t0)
            t1 = np.where(p > 0, np.minimum(t1, r), t1)
            t1 = np.where((p == 0) & (q < 0), -1.0, t1)
    return t0, t1


def clip_area(G, b):
    """Area of the pixel rectangle (centred at 0) inside boxes b (M x 4: x0, x1, y0, y1):
    half the sum of cross(A, C) over the rectangle's edges clipped to the box and the box's edges
    clipped to the rectangle (the closed boundary of the intersection, counter-clockwise)."""
    # Clamp the box to just beyond the pixel's bounds: the intersection does not change.
    m = 1e-7
    x0 = np.clip(b[:, 0], -G.ex - m, G.ex + m)
    x1 = np.clip(b[:, 1], -G.ex - m, G.ex + m)
    y0 = np.clip(b[:, 2], -G.ey - m, G.ey + m)
    y1 = np.clip(b[:, 3], -G.ey - m, G.ey + m)
    twice = np.zeros(len(b))
    R = G.rect
    for i in range(4):
        a, c = R[i], R[(i + 1) % 4]
        p = c - a
        t0, t1 = liang_barsky(a[0], a[1], p[0], p[1], x0, x1, y0, y1)
        twice += np.maximum(t1 - t0, 0.0) * (a[0] * p[1] - a[1] * p[0])
    # Box edges in the rectangle's frame (u, v), where it is |u| <= hl, |v| <= hh.
    corners = ((x0, y0), (x1, y0), (x1, y1), (x0, y1))
    for i in range(4):
        (ax, ay), (cx, cy) = corners[i], corners[(i + 1) % 4]
        px, py = cx - ax, cy - ay
        au, av = ax * G.cpsi + ay * G.spsi, -ax * G.spsi + ay * G.cpsi
        pu, pv = px * G.cpsi + py * G.spsi, -px * G.spsi + py * G.cpsi
        t0, t1 = liang_barsky(au, av, pu, pv, -G.hl, G.hl, -G.hh, G.hh)
        twice += np.maximum(t1 - t0, 0.0) * (ax * py - ay * px)
    return 0.5 * np.abs(twice)


def box_area(G, x0, x1, y0, y1):
    """Lit area of the pixel (centred at 0) by boxes (any shape, broadcast): slab closed form where
    the box spans the pixel across one axis, 0 where it misses, exact clipping elsewhere."""
    span_y = (y0 <= -G.ey) & (y1 >= G.ey)
    span_x = (x0 <= -G.ex) & (x1 >= G.ex)
    miss = (x1 < -G.ex) | (x0 > G.ex) | (y1 < -G.ey) | (y0 > G.ey)
    t0 = np.where(span_y, x0, y0)
    t1 = np.where(span_y, x1, y1)
    dt = t0.dtype.type
    ha = np.where(span_y, dt(abs(G.hl * G.cpsi)), dt(abs(G.hl * G.spsi)))
    hb = np.where(span_y, dt(abs(G.hh * G.spsi)), dt(abs(G.hh * G.cpsi)))
    area = dt(G.area) * slab_share(t0, t1, ha, hb)
    area = np.where(miss | ~(span_x | span_y), 0.0, area)
    clip = ~miss & ~span_x & ~span_y
    if clip.any():
        idx = np.nonzero(clip)
        bb = np.stack([np.broadcast_to(v, clip.shape)[idx] for v in (x0, x1, y0, y1)], axis=1)
        area[idx] = clip_area(G, bb)
    return area


def lit_windows(G, bx0, bx1, by0, by1, weight, frame_of, sign, out):
    """Add sign x sum over rays of weight x area(box n pixel) to out (F x N), for every pixel whose
    bounds meet the union of a group's boxes over its lit rays (weight > 0). Boxes (T x R): one
    group per row (a strip or a crossing of one frame at one depth), absolute array coordinates."""
    on = weight > 0
    u0 = np.where(on, bx0, np.inf).min(1)
    u1 = np.where(on, bx1, -np.inf).max(1)
    v0 = np.where(on, by0, np.inf).min(1)
    v1 = np.where(on, by1, -np.inf).max(1)
    meets = (
        (G.cx[None, :] + G.ex >= u0[:, None]) & (G.cx[None, :] - G.ex <= u1[:, None])
        & (G.cy[None, :] + G.ey >= v0[:, None]) & (G.cy[None, :] - G.ey <= v1[:, None])
    )
    act = np.flatnonzero(meets.any(1))
    if act.size == 0:
        return
    meets = meets[act]
    first = meets.argmax(1)
    last = G.N - 1 - meets[:, ::-1].argmax(1)
    K = int((last - first).max()) + 1
    k = first[:, None] + np.arange(K)[None, :]
    valid = k <= last[:, None]
    k = np.minimum(k, G.N - 1)
    cx, cy = G.cx[k][:, :, None], G.cy[k][:, :, None]
    area = box_area(
        G,
        (bx0[act][:, None, :] - cx).astype(DTYPE),
        (bx1[act][:, None, :] - cx).astype(DTYPE),
        (by0[act][:, None, :] - cy).astype(DTYPE),
        (by1[act][:, None, :] - cy).astype(DTYPE),
    )
    lit = np.matmul(area, weight[act][:, :, None].astype(area.dtype))[:, :, 0] * valid
    flat = frame_of[act][:, None] * G.N + k
    out += sign * np.bincount(flat.ravel(), weights=lit.ravel(), minlength=out.size).reshape(out.shape)


def render_optics(G, suns, disc, sig):
    """Expected electrons (F x N) of unit suns (F x 3), before gain pattern and dark charge."""
    F = len(suns)
    front = suns[:, 2] > 0
    tx, ty, irr = rays(G, suns, disc)
    irr = np.where(front[:, None], irr, 0.0)
    lit = np.zeros((F, G.N))
    fid = np.arange(F)
    depths = [(1.0, 1.0)] + ([(3.0, G.ghost)] if G.ghost > 0 else [])
    for depth, gain in depths:
        ox, oy = -depth * G.h * tx, -depth * G.h * ty
        wgt = gain * irr
        xs = [(x + ox - G.w, x + ox + G.w, oy - G.L, oy + G.L) for x in (-G.dx, G.dx)]
        ys = [(ox - G.L, ox + G.L, y + oy - G.w, y + oy + G.w) for y in (-G.dy, G.dy)]
        boxes = xs + ys
        stack = [np.concatenate([bx[j] for bx in boxes]) for j in range(4)]
        lit_windows(G, *stack, np.tile(wgt, (4, 1)), np.tile(fid, 4), 1.0, lit)
        # Crossings: the opening is one, so each x n y box is subtracted once.
        cr = []
        for bx in xs:
            for by in ys:
                cr.append((np.maximum(bx[0], by[0]), np.minimum(bx[1], by[1]), np.maximum(bx[2], by[2]), np.minimum(bx[3], by[3])))
        stack = [np.concatenate([c[j] for c in cr]) for j in range(4)]
        nonempty = (stack[0] < stack[1]) & (stack[2] < stack[3])
        # An empty crossing has weight 0 (left out of the union, adds nothing).
        lit_windows(G, *stack, np.tile(wgt, (4, 1)) * nonempty, np.tile(fid, 4), -1.0, lit)
    stray = G.stray * suns[:, 2:3] * G.profile[None, :]
    e = sig * G.response[None, :] * (lit / G.area + stray)
    return np.where(front[:, None], e, 0.0)


def boresight(s, b):
    rx, ry, rz = b["rx"], b["ry"], b["rz"]
    if rx == ry == rz == 0.0:
        return s
    Rx = np.array([[1, 0, 0], [0, np.cos(rx), -np.sin(rx)], [0, np.sin(rx), np.cos(rx)]])
    Ry = np.array([[np.cos(ry), 0, np.sin(ry)], [0, 1, 0], [-np.sin(ry), 0, np.cos(ry)]])
    Rz = np.array([[np.cos(rz), -np.sin(rz), 0], [np.sin(rz), np.cos(rz), 0], [0, 0, 1]])
    return s @ (Rx @ Ry @ Rz).T


def read_truth(path, limit):
    with open(path) as f:
        head = f.readline().strip().split(",")
    if "s0x" not in head:
        sys.exit("numpy_render: truth must be sun vectors (s0x,s0y,s0z); lab-platform sets are not implemented")
    cols = [head.index(c) for c in ("s0x", "s0y", "s0z")]
    return np.loadtxt(path, delimiter=",", skiprows=1, usecols=cols, max_rows=limit, ndmin=2)


def keep_heap():
    """Ask glibc to keep freed memory instead of returning it to the kernel after every large
    temporary (mmap threshold 32 MiB, no trimming): the chunks' temporaries are 1-10 MB each, and
    unmapping and faulting them in again cost a third of the run (sys time). No-op elsewhere."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, 32 << 20)  # M_MMAP_THRESHOLD
        libc.mallopt(-1, 1 << 30)  # M_TRIM_THRESHOLD
        libc.mallopt(-2, 64 << 20)  # M_TOP_PAD
    except (OSError, AttributeError):
        pass


def main():
    keep_heap()
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sensor", required=True)
    ap.add_argument("--truth", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--ideal-out")
    ap.add_argument("--seed", type=int, default=9)
    ap.add_argument("--limit", type=int)
    ap.add_argument("--optics-only", action="store_true")
    ap.add_argument("--noise", choices=["on", "off"], default="on")
    ap.add_argument("--sample-scale", type=int, help="disc sample multiplier (default: a manifest's, else 1)")
    ap.add_argument("--chunk", type=int, default=1024)
    ap.add_argument("--compare")
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float32",
                    help="precision of the per-pixel clipping (suncal's renderer is float32)")
    a = ap.parse_args()
    global DTYPE
    DTYPE = np.dtype(a.dtype).type
    t_start = time.perf_counter()
    sensor = load_sensor(a.sensor)
    if sensor["slits"].get("diffraction", "none") != "none":
        sys.exit("numpy_render: diffraction = \"fresnel\" is not implemented")
    if a.sample_scale is None:
        a.sample_scale = 1
        if a.sensor.endswith(".json"):
            a.sample_scale = json.loads(Path(a.sensor).read_text()).get("render", {}).get("sample_scale", 1)
    G = Geometry(sensor, a.optics_only)
    d = sensor["detector"]
    disc = disc_samples(sensor["source"], sensor["n_glass"], a.sample_scale)
    gain, dark = fixed_patterns(sensor, a.optics_only)
    dark_e, bias = (0.0, 0.0) if a.optics_only else (d["dark_e"], d["bias_adu"])
    g = d["e_per_adu"]
    full = float((1 << d["adc_bits"]) - 1)
    s0 = boresight(read_truth(a.truth, a.limit), sensor["boresight"])
    norm = np.linalg.norm(s0, axis=1, keepdims=True)
    s0 = s0 / np.where(norm > 0, norm, 1.0)
    n = len(s0)
    rng = np.random.default_rng(a.seed)
    noisy = a.noise == "on"
    ideal = np.empty((n, G.N), dtype=np.float32)
    counts = np.empty((n, G.N), dtype=np.uint16) if noisy else None
    t0 = time.perf_counter()
    for s in range(0, n, a.chunk):
        e = render_optics(G, s0[s : s + a.chunk], disc, d["signal_e"])
        lam = gain * e + dark_e * dark
        ideal[s : s + a.chunk] = lam / g + bias
        if noisy:
            q = rng.poisson(lam).astype(np.float64) if d["shot_noise"] else lam
            if d["read_noise"] and d["read_noise_e"] > 0:
                q = q + d["read_noise_e"] * rng.standard_normal(lam.shape)
            counts[s : s + a.chunk] = np.clip(np.floor(q / g + bias + 0.5), 0, full).astype(np.uint16)
    secs = time.perf_counter() - t0
    if noisy:
        np.save(a.out, counts)
        if a.ideal_out:
            np.save(a.ideal_out, ideal)
    else:
        np.save(a.ideal_out or a.out, ideal)
    total = time.perf_counter() - t_start
    print(
        f"numpy_render: {n} frames, {len(disc[0])} disc samples, render {secs:.3f} s ({n / secs:.0f} frames/s), "
        f"whole script {total:.3f} s",
        file=sys.stderr,
    )
    if a.compare:
        compare(ideal, np.load(a.compare, mmap_mode="r")[:n].astype(np.float64), G)
        theirs = Path(a.compare).with_name("frames.npy")
        if noisy and theirs.exists():
            compare_noise(counts, ideal, np.load(theirs, mmap_mode="r")[:n], full)


def compare(mine, ref, G):
    """|numpy - suncal| relative to each frame's peak height (max - median), and peak positions:
    background-subtracted 5-pixel centroids around suncal's maxima, in both frames."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import numpy_ref

    mine = mine.astype(np.float64)
    d = np.abs(mine - ref)
    base = np.median(ref, axis=1)
    height = ref.max(axis=1) - base
    lit = height > 0
    rel = d[lit] / height[lit, None]
    print(
        f"compare: {lit.sum()} lit frames, |numpy - suncal| / peak height: max {rel.max():.2e}, "
        f"rms {np.sqrt((rel**2).mean()):.2e} (frame {np.flatnonzero(lit)[rel.max(1).argmax()]}); "
        f"absolute max {d.max():.3e} ADU of peaks up to {ref.max():.1f}",
        file=sys.stderr,
    )
    _, _, is_max = numpy_ref.detect(ref)
    f, k = np.nonzero(is_max)
    off = np.arange(-2, 3)
    kk = np.clip(k[:, None] + off, 0, G.N - 1)

    def cen(x):
        y = x[f[:, None], kk] - np.median(x, axis=1)[f][:, None]
        return (y * kk).sum(1) / y.sum(1)

    dp = np.abs(cen(mine) - cen(ref))
    print(
        f"compare: {len(f)} peaks, |centroid numpy - suncal| median {np.median(dp):.2e} px, "
        f"p99 {np.percentile(dp, 99):.2e} px, max {dp.max():.2e} px",
        file=sys.stderr,
    )


def compare_noise(mine, ideal, theirs, full):
    """Noise statistics (the draws differ by design): counts - ideal by bands of the ideal level,
    mean and standard deviation, numpy against suncal (both against the same ideal frames)."""
    lvl = ideal.astype(np.float64).ravel()
    rm = mine.astype(np.float64).ravel() - lvl
    rt = theirs.astype(np.float64).ravel() - lvl
    unsat = lvl < full - 50
    edges = [0, 100, 300, 1000, 2000, full]
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = unsat & (lvl >= lo) & (lvl < hi)
        if sel.sum() < 100:
            continue
        print(
            f"compare noise: ideal {lo:>4}-{hi:<6} {sel.sum():>8} px  numpy mean {rm[sel].mean():+.3f} std {rm[sel].std():.3f}"
            f"   suncal mean {rt[sel].mean():+.3f} std {rt[sel].std():.3f} ADU",
            file=sys.stderr,
        )


if __name__ == "__main__":
    main()
