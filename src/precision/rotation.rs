//! Best rotation between two sets of directions (thesis eq 4.10–4.19, corrected): Horn's /
//! Besl–McKay's quaternion, cross-checked against the SVD (Kabsch) solution.
//!
//! Decisions: the objective is the mean of SQUARED distances (eq 4.10 slip); the lower-right
//! block of Q is `Σ + Σᵀ − tr(Σ) I` (eq 4.15 slip); and because the vectors are directions, the
//! rotation is about the origin with no translation, so Σ is the plain cross-correlation
//! `(1/N) Σ p xᵀ` (eq 4.13 subtracts the means, which belongs to a rigid motion with translation).

use nalgebra::{Matrix3, Matrix4, Quaternion, Rotation3, UnitQuaternion, Vector3};

/// Cross-correlation `(1/N) Σ p_i x_iᵀ` (eq 4.13 without the mean terms, see module doc).
pub fn cross_correlation(p: &[[f64; 3]], x: &[[f64; 3]]) -> Matrix3<f64> {
    let mut s = Matrix3::zeros();
    for (a, b) in p.iter().zip(x) {
        s += Vector3::from(*a) * Vector3::from(*b).transpose();
    }
    s / p.len().max(1) as f64
}

/// Eq 4.14/4.15 (corrected): Q, whose top eigenvector is the best rotation's quaternion.
pub fn horn_matrix(sigma: &Matrix3<f64>) -> Matrix4<f64> {
    let a = sigma - sigma.transpose();
    let delta = Vector3::new(a[(1, 2)], a[(2, 0)], a[(0, 1)]);
    let tr = sigma.trace();
    let block = sigma + sigma.transpose() - Matrix3::identity() * tr;
    let mut q = Matrix4::zeros();
    q[(0, 0)] = tr;
    for i in 0..3 {
        q[(0, i + 1)] = delta[i];
        q[(i + 1, 0)] = delta[i];
        for j in 0..3 {
            q[(i + 1, j + 1)] = block[(i, j)];
        }
    }
    q
}

/// The rotation R minimising `Σ |x_i − R p_i|²`, from the quaternion of eq 4.15.
pub fn best_rotation_quaternion(p: &[[f64; 3]], x: &[[f64; 3]]) -> Rotation3<f64> {
    let q = horn_matrix(&cross_correlation(p, x));
    let eig = q.symmetric_eigen();
    let k = eig.eigenvalues.imax();
    let v = eig.eigenvectors.column(k);
    let uq = UnitQuaternion::from_quaternion(Quaternion::new(v[0], v[1], v[2], v[3]));
    uq.to_rotation_matrix()
}

/// The same rotation by SVD (Kabsch): `H = Σ p xᵀ = U S Vᵀ`, `R = V diag(1, 1, det(V Uᵀ)) Uᵀ`.
pub fn best_rotation_svd(p: &[[f64; 3]], x: &[[f64; 3]]) -> Rotation3<f64> {
    let h = cross_correlation(p, x);
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u.expect("u requested"), svd.v_t.expect("v_t requested"));
    let d = (vt.transpose() * u.transpose()).determinant().signum();
    let r = vt.transpose() * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    Rotation3::from_matrix_unchecked(r)
}

/// Eq 4.18 corrected: `R = cos φ I + (1 − cos φ) a aᵀ + sin φ [a]×` (right-handed rotation by φ
/// about the unit axis a).
pub fn rodrigues(axis: [f64; 3], phi: f64) -> Matrix3<f64> {
    let a = Vector3::from(axis).normalize();
    let k = Matrix3::new(0.0, -a[2], a[1], a[2], 0.0, -a[0], -a[1], a[0], 0.0);
    Matrix3::identity() * phi.cos() + a * a.transpose() * (1.0 - phi.cos()) + k * phi.sin()
}

/// Apply a rotation to a direction.
pub fn rotate(r: &Rotation3<f64>, v: [f64; 3]) -> [f64; 3] {
    let w = r * Vector3::from(v);
    [w[0], w[1], w[2]]
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random_unit(rng: &mut rand_chacha::ChaCha8Rng) -> [f64; 3] {
        let v = Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
        let v = v.normalize();
        [v[0], v[1], v[2]]
    }

    #[test]
    fn quaternion_matches_svd_on_noisy_rotations() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        for _ in 0..200 {
            let truth = Rotation3::from_axis_angle(
                &nalgebra::Unit::new_normalize(Vector3::from(random_unit(&mut rng))),
                rng.random_range(0.0..3.0),
            );
            let p: Vec<[f64; 3]> = (0..20).map(|_| random_unit(&mut rng)).collect();
            let x: Vec<[f64; 3]> = p
                .iter()
                .map(|v| {
                    let w = rotate(&truth, *v);
                    [w[0] + 0.01 * rng.random_range(-1.0..1.0), w[1] + 0.01 * rng.random_range(-1.0..1.0), w[2]]
                })
                .collect();
            let (a, b) = (best_rotation_quaternion(&p, &x), best_rotation_svd(&p, &x));
            assert!((a.matrix() - b.matrix()).abs().max() < 1e-12, "{a} vs {b}");
        }
    }

    #[test]
    fn exact_rotation_is_recovered() {
        let truth = Rotation3::from_euler_angles(0.1, -0.2, 0.3);
        let p: Vec<[f64; 3]> = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.6, 0.8], [0.3, 0.3, 0.9]].to_vec();
        let x: Vec<[f64; 3]> = p.iter().map(|v| rotate(&truth, *v)).collect();
        let r = best_rotation_quaternion(&p, &x);
        assert!((r.matrix() - truth.matrix()).abs().max() < 1e-13);
    }

    #[test]
    fn rodrigues_matches_a_known_rotation() {
        // +90° about +z takes +x to +y.
        let r = rodrigues([0.0, 0.0, 1.0], std::f64::consts::FRAC_PI_2);
        let y = r * Vector3::new(1.0, 0.0, 0.0);
        assert!((y - Vector3::new(0.0, 1.0, 0.0)).norm() < 1e-15);
        let na = Rotation3::from_axis_angle(&Vector3::x_axis(), 0.7);
        assert!((rodrigues([1.0, 0.0, 0.0], 0.7) - na.matrix()).abs().max() < 1e-15);
    }
}
