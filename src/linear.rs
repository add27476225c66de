//! The `linear` plant (SPEC §2): x⁺ = A x + B u + w, y = C x + D u, with theta any named entries
//! of A, B, C, D (`"A.0.1"` is row 0, column 1) or of the additive disturbance w (`"w.2"`). The LTI
//! case MPC users know, and the framework's test bed against closed-form answers.

use serde_json::Value;

use crate::core::config::{f64_array, f64_matrix, ConfigObject};
use crate::core::plant::{Dims, Plant};
use crate::error::{Error, Result};

/// Which matrix (or the disturbance vector) a theta entry names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Block {
    A,
    B,
    C,
    D,
    W,
}

#[derive(Debug, Clone, Copy)]
struct Entry {
    block: Block,
    row: usize,
    col: usize,
}

/// Row-major matrices; theta overrides the named entries on every call.
#[derive(Debug, Clone)]
pub struct LinearPlant {
    dims: Dims,
    a: Vec<f64>,
    b: Vec<f64>,
    c: Vec<f64>,
    d: Vec<f64>,
    w: Vec<f64>,
    x0: Vec<f64>,
    u0: Vec<f64>,
    parameters: Vec<Entry>,
    /// The matrices with theta written in, rebuilt per call (a few dozen copies, no allocation).
    scratch: Matrices,
}

#[derive(Debug, Clone, Default)]
struct Matrices {
    a: Vec<f64>,
    b: Vec<f64>,
    c: Vec<f64>,
    d: Vec<f64>,
    w: Vec<f64>,
}

fn flatten(path: &str, m: &[Vec<f64>], rows: usize, cols: usize) -> Result<Vec<f64>> {
    if m.len() != rows || m.iter().any(|r| r.len() != cols) {
        let got_cols = m.first().map_or(0, |r| r.len());
        return Err(Error::Config(format!(
            "{path}: expected {rows}×{cols}, got {}×{got_cols}",
            m.len()
        )));
    }
    Ok(m.iter().flatten().copied().collect())
}

impl LinearPlant {
    /// Builds the plant from row-major matrices (A: nx×nx, B: nx×nu, C: ny×nx, D: ny×nu) and the
    /// named theta entries.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        a: Vec<f64>,
        b: Vec<f64>,
        c: Vec<f64>,
        d: Vec<f64>,
        nx: usize,
        nu: usize,
        ny: usize,
        parameters: &[&str],
    ) -> Result<Self> {
        let mut plant = LinearPlant {
            dims: Dims {
                nx,
                nu,
                ny,
                ntheta: 0,
            },
            a,
            b,
            c,
            d,
            w: vec![0.0; nx],
            x0: vec![0.0; nx],
            u0: vec![0.0; nu],
            parameters: vec![],
            scratch: Matrices::default(),
        };
        for (name, len) in [
            ("A", nx * nx),
            ("B", nx * nu),
            ("C", ny * nx),
            ("D", ny * nu),
        ] {
            let got = match name {
                "A" => plant.a.len(),
                "B" => plant.b.len(),
                "C" => plant.c.len(),
                _ => plant.d.len(),
            };
            if got != len {
                return Err(Error::Config(format!(
                    "linear: {name} has {got} entries, expected {len}"
                )));
            }
        }
        plant.parameters = parameters
            .iter()
            .map(|p| plant.parse_entry(p))
            .collect::<Result<_>>()?;
        plant.dims.ntheta = plant.parameters.len();
        plant.scratch = Matrices {
            a: plant.a.clone(),
            b: plant.b.clone(),
            c: plant.c.clone(),
            d: plant.d.clone(),
            w: plant.w.clone(),
        };
        Ok(plant)
    }

    /// From the JSON config of SPEC §2.
    pub fn from_config(config: &Value) -> Result<Self> {
        let mut obj = ConfigObject::new("", config)?;
        let kind = obj.required_str("kind")?;
        if kind != "linear" {
            return Err(obj.error("kind", format!("expected \"linear\", got \"{kind}\"")));
        }
        obj.str("description")?;
        let a = f64_matrix("A", obj.required_value("A")?)?;
        let b = f64_matrix("B", obj.required_value("B")?)?;
        let c = f64_matrix("C", obj.required_value("C")?)?;
        let nx = a.len();
        if nx == 0 {
            return Err(Error::Config(
                "A: must have at least one row (nx ≥ 1)".into(),
            ));
        }
        let nu = b.first().map_or(0, |r| r.len());
        let ny = c.len();
        if nu == 0 || ny == 0 {
            return Err(Error::Config(
                "linear: B must have at least one column and C at least one row".into(),
            ));
        }
        let a = flatten("A", &a, nx, nx)?;
        let b = flatten("B", &b, nx, nu)?;
        let c = flatten("C", &c, ny, nx)?;
        let d = match obj.value("D") {
            Some(v) => flatten("D", &f64_matrix("D", v)?, ny, nu)?,
            None => vec![0.0; ny * nu],
        };
        let parameters = obj.str_array("parameters")?.unwrap_or_default();
        let mut plant = LinearPlant::new(a, b, c, d, nx, nu, ny, &parameters)?;
        for (key, len) in [("x0", nx), ("w", nx), ("u0", nu)] {
            let key: &'static str = key;
            if let Some(v) = obj.value(key) {
                let values = f64_array(key, v)?;
                if values.len() != len {
                    return Err(Error::Config(format!(
                        "{key}: has {} values, expected {len}",
                        values.len()
                    )));
                }
                match key {
                    "x0" => plant.x0 = values,
                    "w" => plant.w = values.clone(),
                    _ => plant.u0 = values,
                }
            }
        }
        plant.scratch.w = plant.w.clone();
        obj.finish()?;
        Ok(plant)
    }

    pub fn with_initial_state(mut self, x0: Vec<f64>) -> Self {
        self.x0 = x0;
        self
    }

    fn parse_entry(&self, path: &str) -> Result<Entry> {
        let Dims { nx, nu, ny, .. } = self.dims;
        let bad = |why: String| Error::Config(format!("parameters: \"{path}\": {why}"));
        let parts: Vec<&str> = path.split('.').collect();
        let (block, rows, cols) = match parts[0] {
            "A" => (Block::A, nx, nx),
            "B" => (Block::B, nx, nu),
            "C" => (Block::C, ny, nx),
            "D" => (Block::D, ny, nu),
            "w" => (Block::W, nx, 1),
            other => return Err(bad(format!("unknown block \"{other}\" (A, B, C, D or w)"))),
        };
        let index = |s: &str| {
            s.parse::<usize>()
                .map_err(|_| bad(format!("\"{s}\" is not an index")))
        };
        let (row, col) = match (block, parts.len()) {
            (Block::W, 2) => (index(parts[1])?, 0),
            (Block::W, _) => return Err(bad("expected w.ROW".into())),
            (_, 3) => (index(parts[1])?, index(parts[2])?),
            _ => return Err(bad("expected BLOCK.ROW.COL".into())),
        };
        if row >= rows || col >= cols {
            return Err(bad(format!("index out of range for a {rows}×{cols} block")));
        }
        Ok(Entry { block, row, col })
    }

    fn nominal(&self, e: &Entry) -> f64 {
        let Dims { nx, nu, .. } = self.dims;
        match e.block {
            Block::A => self.a[e.row * nx + e.col],
            Block::B => self.b[e.row * nu + e.col],
            Block::C => self.c[e.row * nx + e.col],
            Block::D => self.d[e.row * nu + e.col],
            Block::W => self.w[e.row],
        }
    }

    /// Writes theta into the scratch matrices.
    fn load_theta(&mut self, theta: &[f64]) {
        let Dims { nx, nu, .. } = self.dims;
        for (e, &value) in self.parameters.iter().zip(theta) {
            match e.block {
                Block::A => self.scratch.a[e.row * nx + e.col] = value,
                Block::B => self.scratch.b[e.row * nu + e.col] = value,
                Block::C => self.scratch.c[e.row * nx + e.col] = value,
                Block::D => self.scratch.d[e.row * nu + e.col] = value,
                Block::W => self.scratch.w[e.row] = value,
            }
        }
    }
}

/// out = M v (+ out when `accumulate`), M row-major rows × cols.
fn mat_vec(m: &[f64], v: &[f64], cols: usize, out: &mut [f64], accumulate: bool) {
    for (i, o) in out.iter_mut().enumerate() {
        let dot: f64 = m[i * cols..(i + 1) * cols]
            .iter()
            .zip(v)
            .map(|(a, b)| a * b)
            .sum();
        *o = if accumulate { *o + dot } else { dot };
    }
}

/// out (+)= Mᵀ v, M row-major rows × cols.
fn mat_t_vec(m: &[f64], v: &[f64], cols: usize, out: &mut [f64], accumulate: bool) {
    if !accumulate {
        out.fill(0.0);
    }
    for (i, vi) in v.iter().enumerate() {
        for (o, mij) in out.iter_mut().zip(&m[i * cols..(i + 1) * cols]) {
            *o += mij * vi;
        }
    }
}

impl Plant for LinearPlant {
    fn kind(&self) -> &'static str {
        "linear"
    }

    fn dims(&self) -> Dims {
        self.dims
    }

    fn nominal_input(&self) -> Vec<f64> {
        self.u0.clone()
    }

    fn nominal_theta(&self) -> Vec<f64> {
        self.parameters.iter().map(|e| self.nominal(e)).collect()
    }

    fn initial_state(&mut self) -> Result<Vec<f64>> {
        Ok(self.x0.clone())
    }

    fn step(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        x_next: &mut [f64],
        y: &mut [f64],
    ) -> Result<()> {
        self.load_theta(theta);
        let Dims { nx, nu, .. } = self.dims;
        let m = &self.scratch;
        x_next.copy_from_slice(&m.w);
        mat_vec(&m.a, x, nx, x_next, true);
        mat_vec(&m.b, u, nu, x_next, true);
        mat_vec(&m.c, x, nx, y, false);
        mat_vec(&m.d, u, nu, y, true);
        Ok(())
    }

    fn step_vjp(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        x_next_bar: &[f64],
        y_bar: &[f64],
        x_bar: &mut [f64],
        u_bar: &mut [f64],
        theta_bar: &mut [f64],
    ) -> Result<()> {
        self.load_theta(theta);
        let Dims { nx, nu, .. } = self.dims;
        let m = &self.scratch;
        mat_t_vec(&m.a, x_next_bar, nx, x_bar, false);
        mat_t_vec(&m.c, y_bar, nx, x_bar, true);
        mat_t_vec(&m.b, x_next_bar, nu, u_bar, false);
        mat_t_vec(&m.d, y_bar, nu, u_bar, true);
        for (bar, e) in theta_bar.iter_mut().zip(&self.parameters) {
            *bar = match e.block {
                Block::A => x_next_bar[e.row] * x[e.col],
                Block::B => x_next_bar[e.row] * u[e.col],
                Block::C => y_bar[e.row] * x[e.col],
                Block::D => y_bar[e.row] * u[e.col],
                Block::W => x_next_bar[e.row],
            };
        }
        Ok(())
    }

    fn step_jvp(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        x_dot: &[f64],
        u_dot: &[f64],
        theta_dot: &[f64],
        x_next_dot: &mut [f64],
        y_dot: &mut [f64],
    ) -> Result<()> {
        self.load_theta(theta);
        let Dims { nx, nu, .. } = self.dims;
        let m = &self.scratch;
        mat_vec(&m.a, x_dot, nx, x_next_dot, false);
        mat_vec(&m.b, u_dot, nu, x_next_dot, true);
        mat_vec(&m.c, x_dot, nx, y_dot, false);
        mat_vec(&m.d, u_dot, nu, y_dot, true);
        for (td, e) in theta_dot.iter().zip(&self.parameters) {
            match e.block {
                Block::A => x_next_dot[e.row] += td * x[e.col],
                Block::B => x_next_dot[e.row] += td * u[e.col],
                Block::C => y_dot[e.row] += td * x[e.col],
                Block::D => y_dot[e.row] += td * u[e.col],
                Block::W => x_next_dot[e.row] += td,
            }
        }
        Ok(())
    }

    /// The JVP is A ẋ + B u̇ + Σ_j θ̇_j E_j(x, u) with E_j the unit entry θ_j names (times x or
    /// u), so ⟨c, JVP⟩ depends on x and u through the θ̇_j E_j terms and on θ through the
    /// entries of A, B, C, D multiplying ẋ and u̇.
    fn step_jvp_vjp(
        &mut self,
        _x: &[f64],
        _u: &[f64],
        _theta: &[f64],
        x_dot: &[f64],
        u_dot: &[f64],
        theta_dot: &[f64],
        x_next_dot_bar: &[f64],
        y_dot_bar: &[f64],
        x_bar: &mut [f64],
        u_bar: &mut [f64],
        theta_bar: &mut [f64],
    ) -> Result<()> {
        x_bar.fill(0.0);
        u_bar.fill(0.0);
        for ((bar, e), td) in theta_bar.iter_mut().zip(&self.parameters).zip(theta_dot) {
            let (r, c) = (e.row, e.col);
            *bar = match e.block {
                Block::A => {
                    x_bar[c] += x_next_dot_bar[r] * td;
                    x_next_dot_bar[r] * x_dot[c]
                }
                Block::B => {
                    u_bar[c] += x_next_dot_bar[r] * td;
                    x_next_dot_bar[r] * u_dot[c]
                }
                Block::C => {
                    x_bar[c] += y_dot_bar[r] * td;
                    y_dot_bar[r] * x_dot[c]
                }
                Block::D => {
                    u_bar[c] += y_dot_bar[r] * td;
                    y_dot_bar[r] * u_dot[c]
                }
                Block::W => 0.0,
            };
        }
        Ok(())
    }

    fn clone_box(&self) -> Box<dyn Plant> {
        Box::new(self.clone())
    }

    fn state_layout(&self) -> String {
        format!("x[0..{}]: the LTI state vector", self.dims.nx)
    }
}
