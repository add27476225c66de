//! Identifiability of θ from the estimator's window (issue 12): the Gauss–Newton information
//! matrix of the window's weighted residuals r = √w s (ŷ − y),
//!
//!     F_θ = J_θᵀ J_θ = Σ_k (∂ŷ_k/∂θ)ᵀ s² R (∂ŷ_k/∂θ),      J_θ = ∂r/∂θ,  R = diag(w),
//!
//! and what it says: its eigenvalues (ascending), the condition number λ_max/λ_min, the rank, the
//! asymptotic standard errors √(σ² (F⁻¹)_ii) with σ² = SSR/(m − p) (the same numbers as
//! [`crate::control::estimation::Estimator::standard_errors`]) and the correlation matrix of the
//! covariance σ² F⁻¹. The prior rows of the estimator are left out: they are information from
//! outside the data and would hide an unidentified direction.
//!
//! The matrix is reported for θ itself, and also for the estimator's search variable φ
//! (θ = T(φ) per component): F_φ = D F_θ D with D = diag(dθ_i/dφ_i), whose conditioning is what
//! the Levenberg–Marquardt solver sees.
//!
//! A direction is "not identified" when its eigenvalue is below the noise level of the
//! eigenvalue computation, λ ≤ p · 8ε · λ_max (ε the machine epsilon): then the condition number
//! is +∞ (its reciprocal 0), the standard error of every parameter with a component in that null
//! space is +∞, and their correlations are NaN (undefined). Nothing singular is reported as a
//! large finite number.

use nalgebra::{DMatrix, SymmetricEigen};

/// What the window's information matrix says about θ at one point.
#[derive(Debug, Clone, PartialEq)]
pub struct Diagnostics {
    /// F_θ = J_θᵀ J_θ (ntheta × ntheta), in θ's own units.
    pub information: DMatrix<f64>,
    /// Eigenvalues of F_θ, ascending.
    pub eigenvalues: Vec<f64>,
    /// Unit eigenvectors of F_θ, column j for `eigenvalues[j]` (ntheta × ntheta).
    pub eigenvectors: DMatrix<f64>,
    /// The smallest eigenvalue of F_θ (may be ±1e-16-ish for a singular F).
    pub min_eigenvalue: f64,
    pub max_eigenvalue: f64,
    /// λ_max / λ_min of F_θ; +∞ when F_θ is singular at machine precision.
    pub condition_number: f64,
    /// λ_min / λ_max clipped to [0, 1] (0 when singular): always finite.
    pub reciprocal_condition: f64,
    /// The number of eigenvalues above the singularity threshold.
    pub rank: usize,
    /// σ (F_θ⁻¹)_ii^½ per parameter; +∞ for a parameter in an unidentified direction.
    pub standard_errors: Vec<f64>,
    /// Correlations of the covariance σ² F_θ⁻¹ (ntheta × ntheta, 1 on the diagonal); NaN in the
    /// rows and columns of parameters whose standard error is +∞.
    pub correlation: DMatrix<f64>,
    /// F_φ = D F_θ D in the estimator's search variable.
    pub information_phi: DMatrix<f64>,
    pub eigenvalues_phi: Vec<f64>,
    pub condition_number_phi: f64,
    /// λ_min / λ_max of F_φ in [0, 1] (0 when singular).
    pub reciprocal_condition_phi: f64,
    /// The residuals m in the window (records × ny) and σ² = SSR/(m − p).
    pub residual_count: usize,
    pub sigma2: f64,
}

/// The eigenvalue below which a direction counts as not identified.
fn singular_threshold(max_eigenvalue: f64, p: usize) -> f64 {
    max_eigenvalue.max(0.0) * p as f64 * 8.0 * f64::EPSILON
}

/// Symmetric eigen decomposition with eigenvalues ascending (columns of the vectors alike), by
/// faer's self-adjoint solver; should its QR iteration not converge (not seen on the p × p
/// information matrices), nalgebra's Jacobi-free symmetric solver answers instead.
pub fn sorted_eigen(matrix: &DMatrix<f64>) -> (Vec<f64>, DMatrix<f64>) {
    let p = matrix.nrows();
    let (values, vectors): (Vec<f64>, DMatrix<f64>) =
        match faer::Mat::from_fn(p, p, |i, j| matrix[(i, j)]).self_adjoint_eigen(faer::Side::Lower)
        {
            Ok(eigen) => (
                (0..p).map(|j| eigen.S()[j]).collect(),
                DMatrix::from_fn(p, p, |i, j| eigen.U()[(i, j)]),
            ),
            Err(_) => {
                let eigen = SymmetricEigen::new(matrix.clone());
                (
                    eigen.eigenvalues.iter().copied().collect(),
                    eigen.eigenvectors,
                )
            }
        };
    let mut order: Vec<usize> = (0..p).collect();
    order.sort_by(|&a, &b| values[a].total_cmp(&values[b]));
    let sorted = order.iter().map(|&j| values[j]).collect();
    let sorted_vectors = DMatrix::from_fn(p, p, |i, j| vectors[(i, order[j])]);
    (sorted, sorted_vectors)
}

/// λ_max/λ_min, +∞ when λ_min is at or below the singularity threshold (or λ_max ≤ 0).
pub fn condition_number(eigenvalues: &[f64]) -> f64 {
    let (lo, hi) = (eigenvalues[0], eigenvalues[eigenvalues.len() - 1]);
    if hi <= 0.0 || lo <= singular_threshold(hi, eigenvalues.len()) {
        f64::INFINITY
    } else {
        hi / lo
    }
}

/// λ_min/λ_max in [0, 1]: 0 exactly when [`condition_number`] is +∞.
pub fn reciprocal_condition(eigenvalues: &[f64]) -> f64 {
    let c = condition_number(eigenvalues);
    if c.is_finite() {
        (1.0 / c).clamp(0.0, 1.0)
    } else {
        0.0
    }
}

/// The diagnostics of a residual Jacobian `jac_theta` (m × p, w.r.t. θ) with sum of squared
/// residuals `ssr` (m > p), and dθ/dφ per component for the φ report.
pub fn diagnose(jac_theta: &DMatrix<f64>, ssr: f64, dtheta_dphi: &[f64]) -> Diagnostics {
    let (m, p) = jac_theta.shape();
    let information = jac_theta.transpose() * jac_theta;
    let (eigenvalues, eigenvectors) = sorted_eigen(&information);
    let (min_eigenvalue, max_eigenvalue) = (eigenvalues[0], eigenvalues[p - 1]);
    let threshold = singular_threshold(max_eigenvalue, p);
    let identified: Vec<bool> = eigenvalues
        .iter()
        .map(|&l| max_eigenvalue > 0.0 && l > threshold)
        .collect();
    let rank = identified.iter().filter(|&&b| b).count();
    let sigma2 = ssr / (m - p) as f64;
    // Pseudo-inverse over the identified directions; a parameter with weight in the null space
    // has no finite variance. The weight test is relative to its unit eigenvector entries.
    let mut covariance = DMatrix::<f64>::zeros(p, p);
    for (j, &l) in eigenvalues.iter().enumerate() {
        if identified[j] {
            let v = eigenvectors.column(j);
            covariance += v * v.transpose() * (sigma2 / l);
        }
    }
    let unidentified: Vec<bool> = (0..p)
        .map(|i| (0..p).any(|j| !identified[j] && eigenvectors[(i, j)].abs() > 1e-8))
        .collect();
    let standard_errors: Vec<f64> = (0..p)
        .map(|i| {
            if unidentified[i] {
                f64::INFINITY
            } else {
                covariance[(i, i)].max(0.0).sqrt()
            }
        })
        .collect();
    let correlation = DMatrix::from_fn(p, p, |i, j| {
        if unidentified[i] || unidentified[j] {
            f64::NAN
        } else if i == j {
            1.0
        } else {
            covariance[(i, j)] / (covariance[(i, i)] * covariance[(j, j)]).sqrt()
        }
    });
    let information_phi = DMatrix::from_fn(p, p, |i, j| {
        dtheta_dphi[i] * information[(i, j)] * dtheta_dphi[j]
    });
    let (eigenvalues_phi, _) = sorted_eigen(&information_phi);
    Diagnostics {
        condition_number: condition_number(&eigenvalues),
        reciprocal_condition: reciprocal_condition(&eigenvalues),
        condition_number_phi: condition_number(&eigenvalues_phi),
        reciprocal_condition_phi: reciprocal_condition(&eigenvalues_phi),
        information,
        eigenvalues,
        eigenvectors,
        min_eigenvalue,
        max_eigenvalue,
        rank,
        standard_errors,
        correlation,
        information_phi,
        eigenvalues_phi,
        residual_count: m,
        sigma2,
    }
}
