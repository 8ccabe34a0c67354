//! Calibration field points spread evenly over the field of view (thesis §2.4.3, eq 2.35–2.39).

use crate::sensor::geometry::sun_from_angles;
use thiserror::Error;

/// One field point: a unit sun vector and where it lies.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldPoint {
    pub id: usize,
    pub s0: [f64; 3],
    /// Off-boresight angle \[rad\].
    pub zeta: f64,
    /// Azimuth from +x toward +y \[rad\].
    pub azimuth: f64,
    /// 0 for the centre sample, else the annulus number 1..=m.
    pub annulus: usize,
}

/// Bad generator settings.
#[derive(Debug, Error, PartialEq)]
pub enum FieldPointError {
    #[error("--points must be at least 1 (the centre sample), got {0}")]
    Points(usize),
    #[error("--annuli must be at least 1, got {0}")]
    Annuli(usize),
    #[error("--fov-deg must be in (0, 90), got {0}")]
    Fov(f64),
    #[error("{points} points cannot fill {annuli} annuli with at least one point each")]
    TooFew { points: usize, annuli: usize },
    #[error("--points {0} is beyond the {MAX_POINTS} field points one set may hold")]
    TooMany(usize),
}

/// Most field points of one set (about 0.6 GB of points; a million-point set is 200 MB of truth).
pub const MAX_POINTS: usize = 10_000_000;

/// Ribbon width of eq 2.37: a half-width cap round the centre plus `m` ribbons reach `zeta_max`.
pub fn ribbon_width(zeta_max: f64, annuli: usize) -> f64 {
    zeta_max / (0.5 + annuli as f64)
}

/// How many of the `points - 1` off-centre points each annulus gets (eq 2.39), by largest
/// remainder so they add up exactly. Eq 2.39 divides by the whole cap (centre included); the
/// centre's share goes to its single sample, the rest is shared in proportion to ribbon area.
pub fn annulus_counts(points: usize, annuli: usize, zeta_max: f64) -> Vec<usize> {
    let w = ribbon_width(zeta_max, annuli);
    let areas: Vec<f64> = (1..=annuli)
        .map(|i| ((i as f64 - 0.5) * w).cos() - ((i as f64 + 0.5) * w).cos()) // eq 2.38 / 2pi
        .collect();
    let total: f64 = areas.iter().sum();
    let n = points - 1;
    let exact: Vec<f64> = areas.iter().map(|a| a / total * n as f64).collect();
    let mut counts: Vec<usize> = exact.iter().map(|x| x.floor() as usize).collect();
    let mut order: Vec<usize> = (0..annuli).collect();
    order.sort_by(|&a, &b| (exact[b] - exact[b].floor()).total_cmp(&(exact[a] - exact[a].floor())));
    let short = n - counts.iter().sum::<usize>();
    for &i in order.iter().take(short) {
        counts[i] += 1;
    }
    counts
}

/// The annulus generator: `points` field points in total (one at the centre), `annuli` rings out
/// to `zeta_max`. Points sit on each ribbon's mid angle `i * w`, evenly spaced in azimuth, each
/// ring turned by half a step against the previous one so rings do not line up radially.
pub fn annulus_points(points: usize, annuli: usize, zeta_max: f64) -> Result<Vec<FieldPoint>, FieldPointError> {
    if points < 1 {
        return Err(FieldPointError::Points(points));
    }
    if annuli < 1 {
        return Err(FieldPointError::Annuli(annuli));
    }
    if points > MAX_POINTS {
        return Err(FieldPointError::TooMany(points));
    }
    if annuli >= points {
        return Err(FieldPointError::TooFew { points, annuli });
    }
    if !(zeta_max > 0.0 && zeta_max < std::f64::consts::FRAC_PI_2) {
        return Err(FieldPointError::Fov(zeta_max.to_degrees()));
    }
    let counts = annulus_counts(points, annuli, zeta_max);
    if counts.contains(&0) {
        return Err(FieldPointError::TooFew { points, annuli });
    }
    let w = ribbon_width(zeta_max, annuli);
    let mut out = vec![FieldPoint { id: 0, s0: [0.0, 0.0, 1.0], zeta: 0.0, azimuth: 0.0, annulus: 0 }];
    for (i, &n) in counts.iter().enumerate() {
        let zeta = (i + 1) as f64 * w;
        let step = std::f64::consts::TAU / n as f64;
        let offset = if i % 2 == 1 { 0.5 * step } else { 0.0 };
        for k in 0..n {
            let azimuth = offset + k as f64 * step;
            out.push(FieldPoint { id: out.len(), s0: sun_from_angles(zeta, azimuth), zeta, azimuth, annulus: i + 1 });
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_follow_ribbon_areas_and_sum_to_total() {
        let zmax = 70f64.to_radians();
        for (m_tot, m) in [(400, 10), (800, 12), (37, 3), (2, 1)] {
            let c = annulus_counts(m_tot, m, zmax);
            assert_eq!(c.iter().sum::<usize>() + 1, m_tot);
            // Eq 2.39 up to rounding: each count within 1 of its area share of the off-centre points.
            let w = ribbon_width(zmax, m);
            let cap = (0.5 * w).cos() - zmax.cos();
            for (i, &n) in c.iter().enumerate() {
                let share = (((i as f64 + 0.5) * w).cos() - ((i as f64 + 1.5) * w).cos()) / cap;
                assert!((n as f64 - share * (m_tot - 1) as f64).abs() < 1.0);
            }
        }
    }

    #[test]
    fn ribbons_reach_zeta_max() {
        // Eq 2.36: half a ribbon plus m ribbons.
        let w = ribbon_width(1.0, 7);
        assert!((0.5 * w + 7.0 * w - 1.0).abs() < 1e-15);
    }

    #[test]
    fn points_are_unit_and_inside_the_field() {
        let pts = annulus_points(400, 10, 70f64.to_radians()).unwrap();
        assert_eq!(pts.len(), 400);
        for (k, p) in pts.iter().enumerate() {
            assert_eq!(p.id, k);
            let n = (p.s0[0].powi(2) + p.s0[1].powi(2) + p.s0[2].powi(2)).sqrt();
            assert!((n - 1.0).abs() < 1e-15);
            assert!(p.zeta < 70f64.to_radians());
        }
    }

    #[test]
    fn bad_settings_are_errors() {
        assert_eq!(annulus_points(0, 3, 1.0), Err(FieldPointError::Points(0)));
        assert_eq!(annulus_points(10, 0, 1.0), Err(FieldPointError::Annuli(0)));
        assert!(matches!(annulus_points(10, 3, 2.0), Err(FieldPointError::Fov(_))));
        assert!(matches!(annulus_points(3, 5, 1.0), Err(FieldPointError::TooFew { .. })));
    }
}
