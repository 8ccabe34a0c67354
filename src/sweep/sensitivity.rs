//! Which varied key drives a result: standardized regression coefficients (any random design)
//! and Sobol indices (Saltelli's design): first order by Saltelli et al. 2010, total effect by
//! Jansen 1999, each with a bootstrap 95% half-width.

use crate::philox::{key, philox4x32};
use nalgebra::{DMatrix, DVector};

/// Standardized regression coefficients of `y` on the columns of `x` (`x[point][entry]`):
/// `b_i sd(x_i) / sd(y)` of the least-squares linear fit, and its R². `None` with fewer points
/// than entries + 2 or a constant `y`. A constant column gets coefficient 0.
pub fn src(x: &[Vec<f64>], y: &[f64]) -> Option<(Vec<f64>, f64)> {
    let (n, k) = (y.len(), x.first().map_or(0, |r| r.len()));
    if n < k + 2 || k == 0 {
        return None;
    }
    let mean = |f: &dyn Fn(usize) -> f64| (0..n).map(f).sum::<f64>() / n as f64;
    let my = mean(&|i| y[i]);
    let sy = (y.iter().map(|v| (v - my).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt();
    if !(sy > 0.0) {
        return None;
    }
    let mut cols = Vec::with_capacity(k);
    let mut sds = Vec::with_capacity(k);
    for d in 0..k {
        let m = mean(&|i| x[i][d]);
        let s = (x.iter().map(|r| (r[d] - m).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt();
        sds.push(s);
        cols.push((0..n).map(|i| if s > 0.0 { (x[i][d] - m) / s } else { 0.0 }).collect::<Vec<_>>());
    }
    let a = DMatrix::from_fn(n, k, |i, d| cols[d][i]);
    let b = DVector::from_fn(n, |i, _| (y[i] - my) / sy);
    let coef = a.clone().svd(true, true).solve(&b, 1e-12).ok()?;
    let fit = &a * &coef;
    let ss_res: f64 = (0..n).map(|i| (b[i] - fit[i]).powi(2)).sum();
    let ss_tot: f64 = b.iter().map(|v| v * v).sum();
    let r2 = 1.0 - ss_res / ss_tot;
    Some(((0..k).map(|d| if sds[d] > 0.0 { coef[d] } else { 0.0 }).collect(), r2))
}

/// First-order and total Sobol indices of one entry, each with a bootstrap 95% half-width.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SobolIndex {
    pub s1: f64,
    pub s1_conf: f64,
    pub st: f64,
    pub st_conf: f64,
}

/// Resamples of the bootstrap.
const BOOTSTRAP: usize = 200;

/// Sobol indices from outputs in Saltelli order (`y.len() = n (k + 2)`, see
/// [`super::design::saltelli_unit`]); groups holding a non-finite output are dropped. `None`
/// with fewer than 2 complete groups or zero variance.
pub fn sobol(y: &[f64], k: usize, seed: u64) -> Option<Vec<SobolIndex>> {
    let groups: Vec<&[f64]> = y.chunks_exact(k + 2).filter(|g| g.iter().all(|v| v.is_finite())).collect();
    if groups.len() < 2 {
        return None;
    }
    let point = |rows: &[usize]| estimates(&groups, rows, k);
    let all: Vec<usize> = (0..groups.len()).collect();
    let est = point(&all)?;
    let key = key(seed ^ 0xB007_5712);
    let mut boot: Vec<Vec<(f64, f64)>> = vec![Vec::with_capacity(BOOTSTRAP); k];
    for b in 0..BOOTSTRAP {
        let rows: Vec<usize> = (0..groups.len())
            .map(|i| (philox4x32([b as u32, i as u32, 0, 0], key)[0] as usize) % groups.len())
            .collect();
        if let Some(e) = point(&rows) {
            for d in 0..k {
                boot[d].push(e[d]);
            }
        }
    }
    let half = |v: Vec<f64>| {
        let mut v = v;
        v.sort_by(f64::total_cmp);
        if v.len() < 10 {
            return f64::NAN;
        }
        let q = |p: f64| v[((p * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)];
        (q(0.975) - q(0.025)) / 2.0
    };
    Some(
        (0..k)
            .map(|d| SobolIndex {
                s1: est[d].0,
                st: est[d].1,
                s1_conf: half(boot[d].iter().map(|e| e.0).collect()),
                st_conf: half(boot[d].iter().map(|e| e.1).collect()),
            })
            .collect(),
    )
}

/// (S1, ST) of every entry over the groups `rows` (with repetition).
fn estimates(groups: &[&[f64]], rows: &[usize], k: usize) -> Option<Vec<(f64, f64)>> {
    let n = rows.len() as f64;
    let (fa, fb) = (|r: usize| groups[r][0], |r: usize| groups[r][k + 1]);
    let mean = rows.iter().map(|&r| fa(r) + fb(r)).sum::<f64>() / (2.0 * n);
    let var = rows.iter().map(|&r| (fa(r) - mean).powi(2) + (fb(r) - mean).powi(2)).sum::<f64>() / (2.0 * n - 1.0);
    if !(var > 0.0) {
        return None;
    }
    Some(
        (0..k)
            .map(|i| {
                let ab = |r: usize| groups[r][1 + i];
                let s1 = rows.iter().map(|&r| fb(r) * (ab(r) - fa(r))).sum::<f64>() / n / var;
                let st = rows.iter().map(|&r| (fa(r) - ab(r)).powi(2)).sum::<f64>() / (2.0 * n) / var;
                (s1, st)
            })
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sweep::design::saltelli_unit;
    use std::f64::consts::PI;

    /// Ishigami & Homma (1990) with a = 7, b = 0.1 on U(-pi, pi)^3: the indices are known in
    /// closed form (Sobol' & Levitan 1999).
    fn ishigami(x: &[f64]) -> f64 {
        x[0].sin() + 7.0 * x[1].sin().powi(2) + 0.1 * x[2].powi(4) * x[0].sin()
    }

    fn ishigami_truth() -> ([f64; 3], [f64; 3]) {
        let (a, b) = (7.0f64, 0.1f64);
        let v1 = 0.5 * (1.0 + b * PI.powi(4) / 5.0).powi(2);
        let v2 = a * a / 8.0;
        let v13 = b * b * PI.powi(8) * (1.0 / 18.0 - 1.0 / 50.0);
        let v = v1 + v2 + v13;
        ([v1 / v, v2 / v, 0.0], [(v1 + v13) / v, v2 / v, v13 / v])
    }

    #[test]
    fn ishigami_indices_are_recovered() {
        let (s1, st) = ishigami_truth();
        // Published values: S1 = 0.3139, 0.4424, 0; ST = 0.5576, 0.4424, 0.2437.
        assert!((s1[0] - 0.3139).abs() < 1e-4 && (st[2] - 0.2437).abs() < 1e-4);
        let u = saltelli_unit(8192, 3, 11);
        let y: Vec<f64> =
            u.iter().map(|p| ishigami(&p.iter().map(|v| -PI + 2.0 * PI * v).collect::<Vec<_>>())).collect();
        let idx = sobol(&y, 3, 1).unwrap();
        for d in 0..3 {
            let e = idx[d];
            assert!((e.s1 - s1[d]).abs() < 0.02, "S1[{d}] = {} want {}", e.s1, s1[d]);
            assert!((e.st - st[d]).abs() < 0.02, "ST[{d}] = {} want {}", e.st, st[d]);
            assert!(e.s1_conf > 0.0 && e.s1_conf < 0.1 && e.st_conf > 0.0 && e.st_conf < 0.1, "{e:?}");
        }
    }

    #[test]
    fn failed_groups_are_dropped_not_counted() {
        let u = saltelli_unit(1024, 3, 5);
        let mut y: Vec<f64> =
            u.iter().map(|p| ishigami(&p.iter().map(|v| -PI + 2.0 * PI * v).collect::<Vec<_>>())).collect();
        let clean = sobol(&y, 3, 1).unwrap();
        y[7] = f64::NAN;
        let holed = sobol(&y, 3, 1).unwrap();
        assert!((clean[1].st - holed[1].st).abs() < 0.02 && holed[1].st.is_finite());
    }

    #[test]
    fn src_of_a_linear_model_is_its_closed_form() {
        // y = 3 x0 - x1 + 0 x2 with x uniform of sds 1/sqrt(12): SRC_i = b_i sd_i / sd_y.
        let u = saltelli_unit(2000, 3, 3);
        let x: Vec<Vec<f64>> = u.iter().step_by(5).cloned().collect();
        let y: Vec<f64> = x.iter().map(|r| 3.0 * r[0] - r[1]).collect();
        let (c, r2) = src(&x, &y).unwrap();
        let sd = 1.0 / 12f64.sqrt();
        let sy = (10.0f64).sqrt() * sd;
        assert!((c[0] - 3.0 * sd / sy).abs() < 0.02 && (c[1] + sd / sy).abs() < 0.02 && c[2].abs() < 0.02, "{c:?}");
        assert!((r2 - 1.0).abs() < 1e-9);
        assert!(src(&x[..3], &y[..3]).is_none(), "too few points");
    }
}
