//! Screen images of a particle beam, as Cheetah's `Screen(method="histogram")`: the (x, y) of each
//! particle (the screen's misalignment subtracted) binned on the pixel grid, weighted by
//! |charge| × survival probability; image rows are y, columns x (Cheetah's `reading`, shape
//! (height, width)).
//!
//! **Not differentiable in the particles:** a bin count is piecewise constant in the coordinates
//! (zero derivative almost everywhere, undefined on bin edges). Differentiate the sizes,
//! centroids and emittances of [`super::statistics`] instead. (Cheetah's differentiable
//! `"cloud-in-cell"` and `"kde"` images are not implemented here.)

use super::ParticleBeam;
use crate::error::{Error, Result};

/// A screen's camera, in Cheetah's parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Screen {
    /// (width, height) in pixels, before binning.
    pub resolution: [usize; 2],
    /// (horizontal, vertical) pixel size, m.
    pub pixel_size_m: [f64; 2],
    /// Pixels merged per side (effective resolution = resolution / binning).
    pub binning: usize,
    /// (dx, dy), m, subtracted from the particles' (x, y).
    pub misalignment_m: [f64; 2],
}

impl Screen {
    /// (width, height) of the image.
    pub fn effective_resolution(&self) -> [usize; 2] {
        [
            self.resolution[0] / self.binning,
            self.resolution[1] / self.binning,
        ]
    }

    /// Bin edges along axis 0 (x) or 1 (y): n + 1 evenly spaced values over ±resolution·pixel/2.
    pub fn bin_edges(&self, axis: usize) -> Vec<f64> {
        let n = self.effective_resolution()[axis];
        let half = self.resolution[axis] as f64 * self.pixel_size_m[axis] / 2.0;
        (0..=n)
            .map(|i| -half + 2.0 * half * i as f64 / n as f64)
            .collect()
    }

    /// The image, row-major (height × width): rows are y bins from −y to +y, columns x bins.
    pub fn histogram(&self, beam: &ParticleBeam) -> Result<Vec<f64>> {
        if self.binning == 0 || self.effective_resolution().contains(&0) {
            return Err(Error::InvalidArgument(format!(
                "screen: resolution {:?} with binning {} leaves no pixel",
                self.resolution, self.binning
            )));
        }
        if self
            .pixel_size_m
            .iter()
            .any(|p| !p.is_finite() || *p <= 0.0)
        {
            return Err(Error::InvalidArgument(format!(
                "screen: pixel sizes must be finite and > 0, got {:?}",
                self.pixel_size_m
            )));
        }
        let [width, height] = self.effective_resolution();
        let edges = [self.bin_edges(0), self.bin_edges(1)];
        let mut image = vec![0.0; width * height];
        for ((p, q), w) in beam
            .particles
            .iter()
            .zip(&beam.charges_c)
            .zip(&beam.survival)
        {
            let ix = bin(&edges[0], p[0] - self.misalignment_m[0]);
            let iy = bin(&edges[1], p[2] - self.misalignment_m[1]);
            if let (Some(ix), Some(iy)) = (ix, iy) {
                image[iy * width + ix] += q.abs() * w;
            }
        }
        Ok(image)
    }
}

/// The bin of v: edges[i] ≤ v < edges[i + 1], the last bin closed on the right (torch.histogramdd);
/// None outside.
fn bin(edges: &[f64], v: f64) -> Option<usize> {
    let n = edges.len() - 1;
    if !(v >= edges[0] && v <= edges[n]) {
        return None;
    }
    let i = edges.partition_point(|e| *e <= v);
    Some(i.saturating_sub(1).min(n - 1))
}
