//! A scalar for the second-order map's construction, either f64 or a forward-mode dual number
//! (value, derivative): the tensor T of [`super::second_order`] is built by one generic function,
//! and dT/d(key) is that function evaluated on a dual seeded in `key` — the chain rule carried
//! through every arithmetic step, exact to rounding (no differencing).

use std::ops::{Add, Div, Mul, Neg, Sub};

use crate::beam::body::{stumpff, stumpff_derivative};

pub(crate) trait Scalar:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
{
    fn constant(v: f64) -> Self;
    /// Multiplication by a plain number.
    fn scale(self, k: f64) -> Self;
    fn sin_cos(self) -> (Self, Self);
    /// Stumpff functions c0..c3 at self (see [`crate::beam::body::stumpff`]).
    fn stumpff4(self) -> [Self; 4];
    /// Value and every derivative exactly zero.
    fn is_exact_zero(&self) -> bool;
    fn sqrt(self) -> Self;
    /// The value (for branches, which follow the value as the forward code does).
    fn value(&self) -> f64;
    fn asin(self) -> Self;
    /// atan2(self, x), the angle of (x, self).
    fn atan2(self, x: Self) -> Self;
    /// sin(x)/x, 1 at 0 (torch's `sinc(x/π)`, Bmad-X's `sinc`).
    fn sinc(self) -> Self;
}

/// sin(x)/x and its derivative (x cos x − sin x)/x², by their Taylor series near 0 where the
/// quotients cancel (below |x| = 1e-3 the series' first omitted terms are < 1e-19).
fn sinc_and_derivative(x: f64) -> (f64, f64) {
    if x.abs() < 1e-3 {
        let x2 = x * x;
        (
            1.0 - x2 / 6.0 * (1.0 - x2 / 20.0),
            -x / 3.0 * (1.0 - x2 / 10.0),
        )
    } else {
        let (s, c) = x.sin_cos();
        (s / x, (x * c - s) / (x * x))
    }
}

impl Scalar for f64 {
    fn constant(v: f64) -> f64 {
        v
    }
    fn scale(self, k: f64) -> f64 {
        self * k
    }
    fn sin_cos(self) -> (f64, f64) {
        f64::sin_cos(self)
    }
    fn stumpff4(self) -> [f64; 4] {
        let c = stumpff(self);
        [c[0], c[1], c[2], c[3]]
    }
    fn is_exact_zero(&self) -> bool {
        *self == 0.0
    }
    fn sqrt(self) -> f64 {
        f64::sqrt(self)
    }
    fn value(&self) -> f64 {
        *self
    }
    fn asin(self) -> f64 {
        f64::asin(self)
    }
    fn atan2(self, x: f64) -> f64 {
        f64::atan2(self, x)
    }
    fn sinc(self) -> f64 {
        sinc_and_derivative(self).0
    }
}

/// v + d ε with ε² = 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Dual {
    pub v: f64,
    pub d: f64,
}

impl Dual {
    pub fn variable(v: f64) -> Dual {
        Dual { v, d: 1.0 }
    }
}

impl Add for Dual {
    type Output = Dual;
    fn add(self, o: Dual) -> Dual {
        Dual {
            v: self.v + o.v,
            d: self.d + o.d,
        }
    }
}

impl Sub for Dual {
    type Output = Dual;
    fn sub(self, o: Dual) -> Dual {
        Dual {
            v: self.v - o.v,
            d: self.d - o.d,
        }
    }
}

impl Mul for Dual {
    type Output = Dual;
    fn mul(self, o: Dual) -> Dual {
        Dual {
            v: self.v * o.v,
            d: self.d * o.v + self.v * o.d,
        }
    }
}

impl Div for Dual {
    type Output = Dual;
    fn div(self, o: Dual) -> Dual {
        let v = self.v / o.v;
        Dual {
            v,
            d: (self.d - v * o.d) / o.v,
        }
    }
}

impl Neg for Dual {
    type Output = Dual;
    fn neg(self) -> Dual {
        Dual {
            v: -self.v,
            d: -self.d,
        }
    }
}

impl Scalar for Dual {
    fn constant(v: f64) -> Dual {
        Dual { v, d: 0.0 }
    }
    fn scale(self, k: f64) -> Dual {
        Dual {
            v: self.v * k,
            d: self.d * k,
        }
    }
    fn sin_cos(self) -> (Dual, Dual) {
        let (s, c) = self.v.sin_cos();
        (
            Dual {
                v: s,
                d: c * self.d,
            },
            Dual {
                v: c,
                d: -s * self.d,
            },
        )
    }
    fn stumpff4(self) -> [Dual; 4] {
        let c = stumpff(self.v);
        let dc = stumpff_derivative(&c);
        std::array::from_fn(|k| Dual {
            v: c[k],
            d: dc[k] * self.d,
        })
    }
    fn is_exact_zero(&self) -> bool {
        self.v == 0.0 && self.d == 0.0
    }
    fn sqrt(self) -> Dual {
        let r = self.v.sqrt();
        Dual {
            v: r,
            d: self.d / (2.0 * r),
        }
    }
    fn value(&self) -> f64 {
        self.v
    }
    fn asin(self) -> Dual {
        Dual {
            v: self.v.asin(),
            d: self.d / (1.0 - self.v * self.v).sqrt(),
        }
    }
    fn atan2(self, x: Dual) -> Dual {
        Dual {
            v: self.v.atan2(x.v),
            d: (x.v * self.d - self.v * x.d) / (x.v * x.v + self.v * self.v),
        }
    }
    fn sinc(self) -> Dual {
        let (v, dv) = sinc_and_derivative(self.v);
        Dual { v, d: dv * self.d }
    }
}
