//! Single-peak Gaussian fits (eq 3.1–3.3, with the squares eq 3.3 drops): amplitude, centre and
//! width of one peak by Levenberg–Marquardt, optionally over a constant background.

/// A fitted peak `A exp(-(k - centre)^2 / (2 sigma^2)) + background`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GaussFit {
    pub amplitude: f64,
    pub centre: f64,
    pub sigma: f64,
    pub background: f64,
    /// Root-mean-square residual over the window.
    pub rms: f64,
    pub iterations: u32,
}

/// Fit pixels `lo..=hi` of `frame` (pixel centres at integer k). With `with_background` a constant
/// is fitted too; else the model is eq 3.1 exactly. `None` when the window is too short or the
/// fit diverges.
pub fn fit_gaussian(frame: &[f64], lo: usize, hi: usize, with_background: bool) -> Option<GaussFit> {
    if hi >= frame.len() || hi < lo + 3 {
        return None;
    }
    let ks: Vec<f64> = (lo..=hi).map(|k| k as f64).collect();
    let ys = &frame[lo..=hi];
    let bg0 = if with_background { ys.iter().cloned().fold(f64::INFINITY, f64::min) } else { 0.0 };
    // Moments give the start: centroid and second moment above the background.
    let w: Vec<f64> = ys.iter().map(|y| (y - bg0).max(0.0)).collect();
    let sw: f64 = w.iter().sum();
    if sw.is_nan() || sw <= 0.0 {
        return None;
    }
    let c0 = ks.iter().zip(&w).map(|(k, w)| k * w).sum::<f64>() / sw;
    let v0 = ks.iter().zip(&w).map(|(k, w)| (k - c0).powi(2) * w).sum::<f64>() / sw;
    let np = if with_background { 4 } else { 3 };
    let mut p = [w.iter().cloned().fold(0.0, f64::max), c0, v0.sqrt().max(0.3), bg0];
    let cost = |p: &[f64; 4]| -> f64 { ks.iter().zip(ys).map(|(k, y)| (model(p, *k) - y).powi(2)).sum() };
    let mut c = cost(&p);
    let mut lambda = 1e-3;
    let mut it = 0;
    while it < 200 {
        it += 1;
        let mut jtj = [[0.0f64; 4]; 4];
        let mut jtr = [0.0f64; 4];
        for (k, y) in ks.iter().zip(ys) {
            let g = grad(&p, *k);
            let r = y - model(&p, *k);
            for a in 0..np {
                jtr[a] += g[a] * r;
                for b in 0..np {
                    jtj[a][b] += g[a] * g[b];
                }
            }
        }
        let mut improved = false;
        while lambda < 1e12 {
            let mut m = jtj;
            for (a, row) in m.iter_mut().enumerate().take(np) {
                row[a] *= 1.0 + lambda;
            }
            let Some(step) = solve(&m, &jtr, np) else { break };
            let mut q = p;
            for a in 0..np {
                q[a] += step[a];
            }
            q[2] = q[2].abs();
            let cq = cost(&q);
            if cq.is_finite() && cq <= c {
                let rel = (c - cq) / c.max(1e-300);
                p = q;
                c = cq;
                lambda = (lambda * 0.3).max(1e-12);
                improved = true;
                if rel < 1e-14 || step.iter().take(np).all(|s| s.abs() < 1e-12) {
                    it = 1000;
                }
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    let ok = p.iter().all(|v| v.is_finite()) && p[2] > 0.0 && p[1] >= lo as f64 - 1.0 && p[1] <= hi as f64 + 1.0;
    ok.then(|| GaussFit {
        amplitude: p[0],
        centre: p[1],
        sigma: p[2],
        background: if with_background { p[3] } else { 0.0 },
        rms: (c / ks.len() as f64).sqrt(),
        iterations: it.min(200),
    })
}

fn model(p: &[f64; 4], k: f64) -> f64 {
    p[0] * (-(k - p[1]).powi(2) / (2.0 * p[2] * p[2])).exp() + p[3]
}

fn grad(p: &[f64; 4], k: f64) -> [f64; 4] {
    let d = k - p[1];
    let e = (-(d * d) / (2.0 * p[2] * p[2])).exp();
    [e, p[0] * e * d / (p[2] * p[2]), p[0] * e * d * d / p[2].powi(3), 1.0]
}

/// Solve the leading `n × n` system by Gaussian elimination with partial pivoting.
fn solve(m: &[[f64; 4]; 4], b: &[f64; 4], n: usize) -> Option<[f64; 4]> {
    let mut a = *m;
    let mut x = *b;
    for col in 0..n {
        let piv = (col..n).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[piv][col].abs() < 1e-300 {
            return None;
        }
        a.swap(col, piv);
        x.swap(col, piv);
        let pivot_row = a[col];
        for r in col + 1..n {
            let f = a[r][col] / pivot_row[col];
            for (arc, &pc) in a[r].iter_mut().zip(&pivot_row).take(n).skip(col) {
                *arc -= f * pc;
            }
            x[r] -= f * x[col];
        }
    }
    for r in (0..n).rev() {
        let s: f64 = (r + 1..n).map(|c| a[r][c] * x[c]).sum();
        x[r] = (x[r] - s) / a[r][r];
    }
    Some(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_a_sampled_gaussian_exactly() {
        for (c, s) in [(20.3, 1.15), (20.0, 0.8), (19.7, 2.5)] {
            let f: Vec<f64> = (0..40).map(|k| 1000.0 * (-(k as f64 - c).powi(2) / (2.0 * s * s)).exp() + 7.0).collect();
            let g = fit_gaussian(&f, 12, 28, true).unwrap();
            assert!((g.centre - c).abs() < 1e-8 && (g.sigma - s).abs() < 1e-8, "{g:?}");
            assert!((g.amplitude - 1000.0).abs() < 1e-5 && (g.background - 7.0).abs() < 1e-5);
        }
    }

    #[test]
    fn too_short_or_empty_windows_fail() {
        let f = vec![0.0; 10];
        assert!(fit_gaussian(&f, 2, 4, false).is_none());
        assert!(fit_gaussian(&f, 2, 8, false).is_none());
    }
}
