//! A value with its exact gradient with respect to N inputs (forward mode, ε_i ε_j = 0): the
//! cavity's coefficients (Cheetah's `_cavity_rmatrix` entries and its `track` corrections) are
//! long closed forms in (E, L, V, φ, f) and the beam's τ/p moments; written once over a `Jet`
//! their gradients are the chain rule carried through every operation of the very expression that
//! runs, exact to rounding, and the propagation's reverse and forward rules read them
//! ([`super::cavity`]). Every elementary rule below is its textbook derivative.

use std::ops::{Add, Div, Mul, Neg, Sub};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Jet<const N: usize> {
    pub v: f64,
    pub g: [f64; N],
}

impl<const N: usize> Jet<N> {
    pub fn constant(v: f64) -> Self {
        Jet { v, g: [0.0; N] }
    }

    /// Input number `i` of the N.
    pub fn variable(v: f64, i: usize) -> Self {
        let mut g = [0.0; N];
        g[i] = 1.0;
        Jet { v, g }
    }

    /// f(self) with f(v) = `value`, f'(v) = `slope`.
    fn chain(self, value: f64, slope: f64) -> Self {
        let mut g = self.g;
        for x in g.iter_mut() {
            *x *= slope;
        }
        Jet { v: value, g }
    }

    pub fn sqrt(self) -> Self {
        let s = self.v.sqrt();
        self.chain(s, 0.5 / s)
    }

    pub fn sin(self) -> Self {
        self.chain(self.v.sin(), self.v.cos())
    }

    pub fn cos(self) -> Self {
        self.chain(self.v.cos(), -self.v.sin())
    }

    pub fn tan(self) -> Self {
        let t = self.v.tan();
        self.chain(t, 1.0 + t * t)
    }

    pub fn recip(self) -> Self {
        self.chain(1.0 / self.v, -1.0 / (self.v * self.v))
    }

    pub fn square(self) -> Self {
        self * self
    }

    pub fn powi(self, n: i32) -> Self {
        self.chain(self.v.powi(n), f64::from(n) * self.v.powi(n - 1))
    }

    /// log(1 + x)/x with its limit 1 at 0 and derivative (1/(1 + x) − f)/x (limit −1/2), as
    /// Cheetah's `log1pdiv` and its autograd rule.
    pub fn log1pdiv(self) -> Self {
        let x = self.v;
        if x == 0.0 {
            return self.chain(1.0, -0.5);
        }
        let f = x.ln_1p() / x;
        self.chain(f, (1.0 / (1.0 + x) - f) / x)
    }

    /// sin(x)/x (torch's `sinc(x/π)`), 1 at 0, derivative (x cos x − sin x)/x².
    pub fn sinc(self) -> Self {
        let x = self.v;
        if x == 0.0 {
            return self.chain(1.0, 0.0);
        }
        let (s, c) = x.sin_cos();
        self.chain(s / x, (x * c - s) / (x * x))
    }
}

impl<const N: usize> Add for Jet<N> {
    type Output = Self;
    fn add(self, o: Self) -> Self {
        let mut g = self.g;
        for (a, b) in g.iter_mut().zip(o.g) {
            *a += b;
        }
        Jet { v: self.v + o.v, g }
    }
}

impl<const N: usize> Sub for Jet<N> {
    type Output = Self;
    fn sub(self, o: Self) -> Self {
        let mut g = self.g;
        for (a, b) in g.iter_mut().zip(o.g) {
            *a -= b;
        }
        Jet { v: self.v - o.v, g }
    }
}

impl<const N: usize> Mul for Jet<N> {
    type Output = Self;
    fn mul(self, o: Self) -> Self {
        let mut g = [0.0; N];
        for (i, x) in g.iter_mut().enumerate() {
            *x = self.g[i] * o.v + self.v * o.g[i];
        }
        Jet { v: self.v * o.v, g }
    }
}

impl<const N: usize> Div for Jet<N> {
    type Output = Self;
    fn div(self, o: Self) -> Self {
        let v = self.v / o.v;
        let mut g = [0.0; N];
        for (i, x) in g.iter_mut().enumerate() {
            *x = (self.g[i] - v * o.g[i]) / o.v;
        }
        Jet { v, g }
    }
}

impl<const N: usize> Neg for Jet<N> {
    type Output = Self;
    fn neg(self) -> Self {
        self.chain(-self.v, -1.0)
    }
}

impl<const N: usize> Add<f64> for Jet<N> {
    type Output = Self;
    fn add(self, o: f64) -> Self {
        Jet {
            v: self.v + o,
            g: self.g,
        }
    }
}

impl<const N: usize> Sub<f64> for Jet<N> {
    type Output = Self;
    fn sub(self, o: f64) -> Self {
        Jet {
            v: self.v - o,
            g: self.g,
        }
    }
}

impl<const N: usize> Mul<f64> for Jet<N> {
    type Output = Self;
    fn mul(self, o: f64) -> Self {
        self.chain(self.v * o, o)
    }
}

impl<const N: usize> Div<f64> for Jet<N> {
    type Output = Self;
    fn div(self, o: f64) -> Self {
        self.chain(self.v / o, 1.0 / o)
    }
}

impl<const N: usize> Add<Jet<N>> for f64 {
    type Output = Jet<N>;
    fn add(self, o: Jet<N>) -> Jet<N> {
        o + self
    }
}

impl<const N: usize> Sub<Jet<N>> for f64 {
    type Output = Jet<N>;
    fn sub(self, o: Jet<N>) -> Jet<N> {
        -o + self
    }
}

impl<const N: usize> Mul<Jet<N>> for f64 {
    type Output = Jet<N>;
    fn mul(self, o: Jet<N>) -> Jet<N> {
        o * self
    }
}

impl<const N: usize> Div<Jet<N>> for f64 {
    type Output = Jet<N>;
    fn div(self, o: Jet<N>) -> Jet<N> {
        Jet::constant(self) / o
    }
}
