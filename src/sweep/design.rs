//! Designs: the values of the varied keys at every sweep point, a function of the spec alone
//! (never of sharding, threads or backend). Random designs map uniforms through each key's
//! quantile function: Philox counters for Monte Carlo, Philox-shuffled strata for the Latin
//! hypercube, an Owen-scrambled Sobol sequence (`sobol_burley`) for Saltelli's scheme.

use super::spec::{Design, Dist, Spec};
use crate::philox::{key, philox4x32};
use statrs::distribution::{ContinuousCDF, Normal};

/// Philox stream of the design draws (frame noise uses stream 0 of the same seed).
const DESIGN_STREAM: u32 = 0x5EED_D351;

/// The varied keys' values at every point, `[point][entry]`.
pub fn generate(spec: &Spec) -> Vec<Vec<f64>> {
    let k = spec.vary.len();
    let n = spec.point_count();
    let base: Vec<f64> = spec.vary.iter().map(|v| v.base).collect();
    match spec.design {
        Design::Grid => (0..n)
            .map(|p| {
                // First entry slowest: the index in row-major order over the entries.
                let mut rest = p;
                let mut out = vec![0.0; k];
                for d in (0..k).rev() {
                    let m = spec.vary[d].values.len();
                    out[d] = spec.vary[d].values[rest % m];
                    rest /= m;
                }
                out
            })
            .collect(),
        Design::Oat => {
            let mut out = vec![base.clone()];
            for (d, v) in spec.vary.iter().enumerate() {
                for &x in &v.values {
                    let mut p = base.clone();
                    p[d] = x;
                    out.push(p);
                }
            }
            out
        }
        Design::Random => {
            let key = key(spec.seed);
            (0..n)
                .map(|p| {
                    (0..k)
                        .map(|d| quantile(spec, d, u01(philox4x32([p as u32, d as u32, 0, DESIGN_STREAM], key))))
                        .collect()
                })
                .collect()
        }
        Design::Lhs => {
            let strata: Vec<Vec<usize>> = (0..k).map(|d| shuffle(n, spec.seed, d as u32)).collect();
            let key = key(spec.seed);
            (0..n)
                .map(|p| {
                    (0..k)
                        .map(|d| {
                            let jitter = u01(philox4x32([p as u32, d as u32, 2, DESIGN_STREAM], key));
                            quantile(spec, d, (strata[d][p] as f64 + jitter) / n as f64)
                        })
                        .collect()
                })
                .collect()
        }
        Design::Sobol => saltelli_unit(spec.draws.unwrap_or(0), k, (spec.seed ^ (spec.seed >> 32)) as u32)
            .into_iter()
            .map(|u| u.iter().enumerate().map(|(d, &u)| quantile(spec, d, u)).collect())
            .collect(),
    }
}

/// Saltelli's sample in the unit cube: for each of `base_n` rows of two independent blocks A
/// and B (dimensions `0..k` and `k..2k` of one scrambled Sobol sequence), the points A, then A
/// with column i taken from B for each i, then B: `base_n × (k + 2)` points.
pub fn saltelli_unit(base_n: usize, k: usize, seed: u32) -> Vec<Vec<f64>> {
    let sob = |j: usize, d: usize| (sobol_burley::sample(j as u32, d as u32, seed) as f64).clamp(1e-9, 1.0 - 1e-9);
    let mut out = Vec::with_capacity(base_n * (k + 2));
    for j in 0..base_n {
        let a: Vec<f64> = (0..k).map(|d| sob(j, d)).collect();
        let b: Vec<f64> = (0..k).map(|d| sob(j, k + d)).collect();
        out.push(a.clone());
        for i in 0..k {
            let mut ab = a.clone();
            ab[i] = b[i];
            out.push(ab);
        }
        out.push(b);
    }
    out
}

/// A uniform in (0, 1) with 53 bits from a Philox output.
fn u01(x: [u32; 4]) -> f64 {
    let bits = ((x[0] as u64) << 21) ^ ((x[1] as u64) >> 11);
    ((bits & ((1u64 << 53) - 1)) as f64 + 0.5) * (1.0 / (1u64 << 53) as f64)
}

/// A permutation of `0..n` (Fisher–Yates on Philox draws, stream `d`).
fn shuffle(n: usize, seed: u64, d: u32) -> Vec<usize> {
    let key = key(seed);
    let mut v: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        let r = philox4x32([i as u32, d, 1, DESIGN_STREAM], key);
        let j = (((r[0] as u64) << 32 | r[1] as u64) % (i as u64 + 1)) as usize;
        v.swap(i, j);
    }
    v
}

/// Entry `d`'s value at cumulative probability `u`.
pub fn quantile(spec: &Spec, d: usize, u: f64) -> f64 {
    let v = &spec.vary[d];
    match v.dist {
        Some(dist) => dist_quantile(&dist, &v.values, u),
        None => v.base,
    }
}

/// The quantile function of `dist` (`values`: the choices of [`Dist::Choice`]).
pub fn dist_quantile(dist: &Dist, values: &[f64], u: f64) -> f64 {
    let std = Normal::standard();
    match *dist {
        Dist::Normal { mean, sd, lo, hi } => {
            let (a, b) = (std.cdf((lo - mean) / sd), std.cdf((hi - mean) / sd));
            mean + sd * std.inverse_cdf(a + u * (b - a))
        }
        Dist::Uniform { low, high } => low + u * (high - low),
        Dist::LogUniform { low, high } => (low.ln() + u * (high.ln() - low.ln())).exp(),
        Dist::LogNormal { median, sigma_log } => median * (sigma_log * std.inverse_cdf(u)).exp(),
        Dist::Triangular { low, mode, high } => {
            let f = (mode - low) / (high - low);
            if u < f {
                low + (u * (high - low) * (mode - low)).sqrt()
            } else {
                high - ((1.0 - u) * (high - low) * (high - mode)).sqrt()
            }
        }
        Dist::Choice { n } => values[((u * n as f64) as usize).min(n - 1)],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sweep::spec::{resolve, SpecFile};

    fn spec(text: &str) -> Spec {
        let raw: SpecFile = toml::from_str(text).unwrap();
        resolve(&raw, std::path::Path::new(".")).unwrap()
    }

    const HEAD: &str = "seed = 7\n[points]\ncount = 5\nannuli = 1\nfov_deg = 30\n";

    #[test]
    fn grids_run_first_key_slowest() {
        let s = spec(&format!(
            "{HEAD}[[vary]]\nkey = \"h\"\nvalues = [1e-3, 2e-3]\n[[vary]]\nkey = \"n_glass\"\nvalues = [1.4, 1.5, 1.6]\n"
        ));
        let g = generate(&s);
        assert_eq!(g.len(), 6);
        assert_eq!(g[0], vec![1e-3, 1.4]);
        assert_eq!(g[2], vec![1e-3, 1.6]);
        assert_eq!(g[3], vec![2e-3, 1.4]);
    }

    #[test]
    fn lhs_fills_every_stratum_once() {
        let s = spec(&format!(
            "design = \"lhs\"\ndraws = 50\n{}[[vary]]\nkey = \"h\"\ndist = \"uniform\"\nlow = 1e-3\nhigh = 2e-3\n\
             [[vary]]\nkey = \"n_glass\"\ndist = \"uniform\"\nlow = 1.4\nhigh = 1.6\n",
            &HEAD
        ));
        let g = generate(&s);
        for (d, (lo, hi)) in [(1e-3, 2e-3), (1.4, 1.6)].into_iter().enumerate() {
            let mut seen = vec![0; 50];
            for p in &g {
                seen[(((p[d] - lo) / (hi - lo)) * 50.0) as usize] += 1;
            }
            assert!(seen.iter().all(|&c| c == 1), "entry {d}: {seen:?}");
        }
        assert_eq!(g, generate(&s), "a design is a function of the spec");
    }

    #[test]
    fn monte_carlo_draws_follow_their_distribution() {
        // A truncated normal: the mean and sd of 20000 draws against the closed form
        // (truncation at ±1 sd: sd factor sqrt(1 - 2 phi(1) / (2 Phi(1) - 1))).
        let s = spec(&format!(
            "design = \"random\"\ndraws = 20000\n{HEAD}[[vary]]\nkey = \"h\"\ndist = \"normal\"\nsd = 1e-4\ntruncate_sd = 1\n"
        ));
        let g = generate(&s);
        let n = g.len() as f64;
        let mean = g.iter().map(|p| p[0]).sum::<f64>() / n;
        let sd = (g.iter().map(|p| (p[0] - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
        let std = Normal::standard();
        use statrs::distribution::Continuous;
        let want = 1e-4 * (1.0 - 2.0 * std.pdf(1.0) / (2.0 * std.cdf(1.0) - 1.0)).sqrt();
        assert!((mean - 4e-3).abs() < 4.0 * want / n.sqrt(), "mean {mean}");
        assert!((sd / want - 1.0).abs() < 0.03, "sd {sd} want {want}");
        assert!(g.iter().all(|p| (p[0] - 4e-3).abs() <= 1e-4 * (1.0 + 1e-12)));
    }

    #[test]
    fn quantiles_invert_their_cdfs() {
        let t = Dist::Triangular { low: 0.0, mode: 1.0, high: 4.0 };
        // CDF of the triangle at x = 1 is (mode - low) / (high - low) = 0.25; at 2.5, 1 - 1.5^2/(4*3).
        assert!((dist_quantile(&t, &[], 0.25) - 1.0).abs() < 1e-12);
        assert!((dist_quantile(&t, &[], 1.0 - 2.25 / 12.0) - 2.5).abs() < 1e-12);
        let l = Dist::LogNormal { median: 2.0, sigma_log: 0.5 };
        assert!((dist_quantile(&l, &[], 0.5) - 2.0).abs() < 1e-12);
        assert!((dist_quantile(&l, &[], 0.841_344_746_068_543) - 2.0 * 0.5f64.exp()).abs() < 1e-9);
        let c = Dist::Choice { n: 3 };
        assert_eq!([0.1, 0.5, 0.99].map(|u| dist_quantile(&c, &[7.0, 8.0, 9.0], u)), [7.0, 8.0, 9.0]);
    }

    #[test]
    fn saltelli_points_share_columns() {
        let s = spec(&format!(
            "design = \"sobol\"\ndraws = 4\n{HEAD}[[vary]]\nkey = \"h\"\ndist = \"uniform\"\npm = 1e-4\n\
             [[vary]]\nkey = \"n_glass\"\ndist = \"uniform\"\npm = 0.01\n"
        ));
        let g = generate(&s);
        assert_eq!(g.len(), 16);
        // Group 0: A, AB1 (A with B's h), AB2 (A with B's n), B.
        let (a, ab1, ab2, b) = (&g[0], &g[1], &g[2], &g[3]);
        assert_eq!((ab1[0], ab1[1]), (b[0], a[1]));
        assert_eq!((ab2[0], ab2[1]), (a[0], b[1]));
    }
}
