//! Particle loss at an [`Aperture`], as Cheetah 0.8.4's `Aperture.track`: a particle outside the
//! opening keeps its coordinates but its survival probability is multiplied by 0, so every
//! statistic (weighted by survival, [`super::statistics`]) is over the survivors.
//!
//! Cheetah's tests, exactly: rectangular survives iff −x_max < x < x_max and −y_max < y < y_max
//! (strict); elliptical iff x²/x_max² + y²/y_max² ≤ 1. An inactive aperture passes everything.
//!
//! **Not differentiable at the boundary.** The survival set is a step function of the
//! coordinates: derivatives (the tracker's VJP/JVP) treat it as fixed at the evaluated point —
//! exact wherever no particle sits on the edge, which moves by sets of measure zero — and the
//! limits `x_max`, `y_max` are not differentiable keys.

use super::statistics::survivor_weights_usable;
use super::Particle;
use crate::beam::aperture::{Aperture, ApertureShape};

/// Whether a particle passes the aperture.
pub fn survives(aperture: &Aperture, p: &Particle) -> bool {
    if !aperture.is_active {
        return true;
    }
    let (x, y) = (p[0], p[2]);
    match aperture.shape {
        ApertureShape::Rectangular => {
            x > -aperture.x_max && x < aperture.x_max && y > -aperture.y_max && y < aperture.y_max
        }
        ApertureShape::Elliptical => {
            x * x / (aperture.x_max * aperture.x_max) + y * y / (aperture.y_max * aperture.y_max)
                <= 1.0
        }
    }
}

/// Sets the survival of every particle outside the aperture to 0. Errors (naming nothing: the
/// caller names the element) when fewer than two particles' worth of weight survive, where the
/// unbiased covariance is undefined (Cheetah would return NaN).
pub fn apply_aperture(
    aperture: &Aperture,
    particles: &[Particle],
    survival: &mut [f64],
) -> Result<(), String> {
    for (p, w) in particles.iter().zip(survival.iter_mut()) {
        if !survives(aperture, p) {
            *w = 0.0;
        }
    }
    if !survivor_weights_usable(survival) {
        let left = survival.iter().filter(|w| **w > 0.0).count();
        return Err(format!(
            "the aperture leaves {left} of {} particles: statistics need at least two survivors",
            particles.len()
        ));
    }
    Ok(())
}
