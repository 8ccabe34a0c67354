//! The one-sided Welch t-test of the motion-limit test (eq 4.4–4.9), with the standard
//! Welch–Satterthwaite degrees of freedom (eq 4.5 mixes two variants; see docs/precision.md).

use statrs::distribution::{ContinuousCDF, StudentsT};

/// Sample mean and unbiased variance.
pub fn mean_var(x: &[f64]) -> (f64, f64) {
    let n = x.len() as f64;
    let m = x.iter().sum::<f64>() / n;
    let v = x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    (m, v)
}

/// Result of a one-sided Welch test of `mean(b) > mean(a)`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Welch {
    /// Eq 4.6.
    pub t: f64,
    /// Welch–Satterthwaite degrees of freedom.
    pub dof: f64,
    /// Eq 4.7: `F(t | dof)`, the confidence that `mean(b) > mean(a)`.
    pub confidence: f64,
}

/// `ν = (a + b)² / (a²/(N₀−1) + b²/(N_k−1))` with `a = s₀²/N₀`, `b = s_k²/N_k`.
pub fn welch_dof(v0: f64, n0: usize, vk: f64, nk: usize) -> f64 {
    let (a, b) = (v0 / n0 as f64, vk / nk as f64);
    (a + b).powi(2) / (a * a / (n0 as f64 - 1.0) + b * b / (nk as f64 - 1.0))
}

/// One-sided Welch test that the mean of `b` exceeds the mean of `a`.
pub fn welch_one_sided(a: &[f64], b: &[f64]) -> Welch {
    let ((m0, v0), (mk, vk)) = (mean_var(a), mean_var(b));
    let se = (v0 / a.len() as f64 + vk / b.len() as f64).sqrt();
    let t = (mk - m0) / se;
    let dof = welch_dof(v0, a.len(), vk, b.len());
    let confidence = StudentsT::new(0.0, 1.0, dof).map(|d| d.cdf(t)).unwrap_or(f64::NAN);
    Welch { t, dof, confidence }
}

/// Eq 4.8: the critical t at confidence `c` for `dof` degrees of freedom.
pub fn t_critical(c: f64, dof: f64) -> f64 {
    StudentsT::new(0.0, 1.0, dof).map(|d| d.inverse_cdf(c)).unwrap_or(f64::NAN)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn critical_values_match_tables() {
        // Standard t tables: t(0.95, 10) = 1.812, t(0.975, 20) = 2.086, t(0.99, 5) = 3.365.
        assert!((t_critical(0.95, 10.0) - 1.812_461).abs() < 1e-5);
        assert!((t_critical(0.975, 20.0) - 2.085_963).abs() < 1e-5);
        assert!((t_critical(0.99, 5.0) - 3.364_930).abs() < 1e-5);
    }

    #[test]
    fn welch_matches_a_hand_computation() {
        let a = [19.1, 20.3, 18.7, 21.0, 20.5, 19.8];
        let b = [21.5, 22.1, 20.9, 23.4, 22.0];
        let w = welch_one_sided(&a, &b);
        // By hand: means 19.9 and 21.98; variances 0.764 and 0.857.
        let (ma, va) = (19.9, 0.764);
        let (mb, vb) = (21.98, 0.857);
        let se = (va / 6.0 + vb / 5.0f64).sqrt();
        assert!((w.t - (mb - ma) / se).abs() < 1e-9, "{w:?}");
        let nu = (va / 6.0 + vb / 5.0f64).powi(2) / ((va / 6.0f64).powi(2) / 5.0 + (vb / 5.0f64).powi(2) / 4.0);
        assert!((w.dof - nu).abs() < 1e-9);
        assert!(w.confidence > 0.99 && w.confidence < 1.0);
    }

    #[test]
    fn equal_samples_give_half_confidence() {
        let a = [1.0, 2.0, 3.0, 4.0];
        let w = welch_one_sided(&a, &a);
        assert_eq!(w.t, 0.0);
        assert!((w.confidence - 0.5).abs() < 1e-12);
    }
}
