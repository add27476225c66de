//! The gait (paper eqs. 23–24, REFERENCE_SCHEME.md §3):
//!
//!     h(t) = Σ_m α_m cos(mωt) + β_m sin(mωt)
//!     ψ(t) = ψ0 + δψ + Σ_m a_m cos(mωt + ζ) + b_m sin(mωt + ζ),     ω = 2πf
//!
//! with the input u = [a_1..a_M, b_1..b_M, α_1..α_M, β_1..β_M] and δψ the continuity offset the
//! plant carries across gait switches. The solver needs ψ, ψ̇ and ḣ (exact time derivatives);
//! the heave itself is integrated into the body centre by the solver step. The adjoint maps
//! cotangents of (ψ, ψ̇, ḣ) at a time t to the coefficients, δψ and t.

use super::real::Real;

/// The known gait parameters (phi).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gait {
    pub modes: usize,
    /// Flapping frequency f (Hz).
    pub frequency: f64,
    /// ζ (rad).
    pub phase_lag: f64,
    /// ψ0 (rad).
    pub pitch_offset: f64,
}

/// ψ, ψ̇, ḣ at one instant.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Kinematics<T> {
    pub pitch: T,
    pub pitch_rate: T,
    pub heave_rate: T,
}

impl Gait {
    pub fn omega(&self) -> f64 {
        2.0 * std::f64::consts::PI * self.frequency
    }

    pub fn inputs(&self) -> usize {
        4 * self.modes
    }

    /// ψ, ψ̇, ḣ at t for coefficients `u` (4M) and offset δψ.
    pub fn kinematics<T: Real>(&self, u: &[T], offset: T, t: T) -> Kinematics<T> {
        let m_count = self.modes;
        let (a, b, alpha, beta) = (
            &u[..m_count],
            &u[m_count..2 * m_count],
            &u[2 * m_count..3 * m_count],
            &u[3 * m_count..],
        );
        let mut k = Kinematics {
            pitch: offset + self.pitch_offset,
            pitch_rate: T::cst(0.0),
            heave_rate: T::cst(0.0),
        };
        for m in 0..m_count {
            let w = self.omega() * (m + 1) as f64;
            let phase = t * w;
            let pitch_phase = phase + self.phase_lag;
            let (sp, cp) = (pitch_phase.sin(), pitch_phase.cos());
            let (sh, ch) = (phase.sin(), phase.cos());
            k.pitch += a[m] * cp + b[m] * sp;
            k.pitch_rate += (b[m] * cp - a[m] * sp) * w;
            k.heave_rate += (beta[m] * ch - alpha[m] * sh) * w;
        }
        k
    }

    /// ψ at t (without δψ), and its partials in u (written to `d_u`) and t.
    pub fn pitch_partials(&self, u: &[f64], t: f64, d_u: &mut [f64]) -> (f64, f64) {
        d_u.fill(0.0);
        let bar = Kinematics {
            pitch: 1.0,
            pitch_rate: 0.0,
            heave_rate: 0.0,
        };
        let k = self.kinematics(u, 0.0, t);
        let (_, dt) = self.kinematics_vjp(u, t, &bar, d_u);
        (k.pitch, dt)
    }

    /// Adjoint of [`Gait::kinematics`]: ū += ∂/∂u, returns (δψ̄, t̄).
    pub fn kinematics_vjp(
        &self,
        u: &[f64],
        t: f64,
        bar: &Kinematics<f64>,
        u_bar: &mut [f64],
    ) -> (f64, f64) {
        let m_count = self.modes;
        let mut t_bar = 0.0;
        for m in 0..m_count {
            let w = self.omega() * (m + 1) as f64;
            let phase = t * w;
            let (sp, cp) = (phase + self.phase_lag).sin_cos();
            let (sh, ch) = phase.sin_cos();
            let (a, b, alpha, beta) =
                (u[m], u[m_count + m], u[2 * m_count + m], u[3 * m_count + m]);
            u_bar[m] += bar.pitch * cp - bar.pitch_rate * w * sp;
            u_bar[m_count + m] += bar.pitch * sp + bar.pitch_rate * w * cp;
            u_bar[2 * m_count + m] += -bar.heave_rate * w * sh;
            u_bar[3 * m_count + m] += bar.heave_rate * w * ch;
            // d/dt: ψ̇, ψ̈ and ḧ.
            t_bar += bar.pitch * (b * cp - a * sp) * w
                + bar.pitch_rate * (-b * sp - a * cp) * w * w
                + bar.heave_rate * (-beta * sh - alpha * ch) * w * w;
        }
        (bar.pitch, t_bar)
    }

    /// The largest body speed the gait can reach at the markers: max|ḣ| + max|ψ̇|·a ≤ bound.
    pub fn speed_bound(&self, u: &[f64], semi_major: f64) -> f64 {
        let m_count = self.modes;
        let mut heave = 0.0;
        let mut pitch = 0.0;
        for m in 0..m_count {
            let w = self.omega() * (m + 1) as f64;
            pitch += w * u[m].hypot(u[m_count + m]);
            heave += w * u[2 * m_count + m].hypot(u[3 * m_count + m]);
        }
        heave + pitch * semi_major
    }
}
