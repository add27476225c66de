//! The `"kind": "swimmer"` config (SPEC §4), read strictly, with the paper's values as defaults,
//! and every physically or numerically impossible setting rejected with its reason.

use serde_json::Value;

use crate::core::alloc::physical_memory_bytes;
use crate::core::checkpoint::MemoryBudget;
use crate::core::config::{f64_array, ConfigObject};
use crate::error::{Error, Result};

use super::advection::Scheme;
use super::body::Ellipse;
use super::gait::Gait;
use super::grid::Grid;
use super::immersed::STENCIL;
use super::probes::{ProbeConfig, ProbeSampling};
use super::rheology::Rheology;
use super::step::{BodyForce, SolverConfig};

/// Explicit diffusion is stable for Δt·η_max/h² below this (the 2-D 5-point bound).
pub const DIFFUSION_LIMIT: f64 = 0.25;
/// The config-time advective bound on (U + max body speed)·Δt/h: half the explicit limit, since
/// the flow around the body runs faster than either; every step then checks the real Courant
/// number against 1.
pub const ADVECTIVE_CONFIG_LIMIT: f64 = 0.5;

/// The most cells along one side of the grid.
pub const MAX_GRID_SIDE: usize = 8192;
/// The most cells of the grid (4096²: a state of ~400 MB; the paper runs 256²).
pub const MAX_GRID_CELLS: usize = 1 << 24;
/// The most immersed-boundary markers on the body (the paper: 298).
pub const MAX_MARKERS: usize = 100_000;
/// The most gait modes M (nu = 4M; the paper: 6).
pub const MAX_MODES: usize = 1000;
/// The most solver steps in one control step (periods_per_step / (f·dt); the paper: 4000). The
/// adjoint keeps ~2√n of these states, so this also bounds a gradient's memory.
pub const MAX_STEPS_PER_CONTROL_STEP: usize = 10_000_000;
/// The most solver steps of the warm-up.
pub const MAX_WARMUP_STEPS: usize = 1_000_000_000;
/// The most worker threads.
pub const MAX_THREADS: usize = 1024;
/// The largest `checkpoint_memory_mib` (1 TiB): beyond any machine, small enough that the state
/// count it implies cannot overflow.
pub const MAX_CHECKPOINT_MEMORY_MIB: usize = 1 << 20;

/// One theta entry: which rheology parameter, and whether theta is its logarithm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ThetaPath {
    pub index: usize,
    pub log: bool,
}

/// Everything the plant needs, validated.
#[derive(Debug, Clone)]
pub struct SwimmerConfig {
    pub solver: SolverConfig,
    pub rheology: Rheology<f64>,
    pub centre: [f64; 2],
    pub initial_gait: Vec<f64>,
    pub parameters: Vec<ThetaPath>,
    pub parameter_names: Vec<String>,
    pub steps_per_period: usize,
    pub periods_per_step: usize,
    pub measure_periods: usize,
    pub warmup_periods: usize,
    /// Worker threads (0: one per core).
    pub threads: usize,
    /// Whether independent control steps handed over together (an estimator's records) run
    /// side by side on the pool ([`super::batch`]) instead of one after another.
    pub side_by_side_records: bool,
    /// Memory for the states a gradient's checkpointed sweep holds, in MiB (0: automatic,
    /// ≈ 2√n states); see [`SwimmerConfig::memory_budget`].
    pub checkpoint_memory_mib: usize,
    /// Velocity and pressure probes read at the end of each control step or as window means
    /// (after y's powers).
    pub probes: ProbeConfig,
}

fn positive(obj: &ConfigObject, key: &str, v: f64) -> Result<f64> {
    if v > 0.0 {
        Ok(v)
    } else {
        Err(obj.error(key, format!("must be positive, got {v}")))
    }
}

impl SwimmerConfig {
    pub fn from_value(config: &Value) -> Result<SwimmerConfig> {
        let mut top = ConfigObject::new("", config)?;
        let kind = top.required_str("kind")?;
        if kind != "swimmer" {
            return Err(top.error("kind", format!("expected \"swimmer\", got \"{kind}\"")));
        }
        top.str("description")?;

        // Grid.
        let (nx, ny, lx, ly) = match top.object("grid")? {
            Some(mut g) => {
                let nx = g.usize_or("nx", 256)?;
                let ny = g.usize_or("ny", 256)?;
                let lx = g.f64_or("lx", 10.0)?;
                let ly = g.f64_or("ly", 10.0)?;
                let lx = positive(&g, "lx", lx)?;
                let ly = positive(&g, "ly", ly)?;
                for (key, n) in [("nx", nx), ("ny", ny)] {
                    if n < STENCIL {
                        return Err(g.error(
                            key,
                            format!("must be at least {STENCIL} (the immersed-boundary stencil), got {n}"),
                        ));
                    }
                    g.usize_in(key, 256, STENCIL, MAX_GRID_SIDE)?;
                }
                // Both sides are at most MAX_GRID_SIDE here, so the product cannot overflow.
                if nx * ny > MAX_GRID_CELLS {
                    return Err(g.error(
                        "nx",
                        format!(
                            "nx × ny = {nx} × {ny} exceeds the limit of {MAX_GRID_CELLS} cells"
                        ),
                    ));
                }
                g.finish()?;
                (nx, ny, lx, ly)
            }
            None => (256, 256, 10.0, 10.0),
        };
        let (hx, hy) = (lx / nx as f64, ly / ny as f64);
        if (hx - hy).abs() > 1e-12 * hx {
            return Err(Error::Config(format!(
                "grid: cells must be square (lx/nx = ly/ny), got h_x = {hx} m and h_y = {hy} m"
            )));
        }
        let grid = Grid::new(nx, ny, lx, ly);
        let h = grid.h;

        let dt = top.f64_or("dt", 1e-3)?;
        let dt = positive(&top, "dt", dt)?;
        let background_velocity = top.f64_or("background_velocity", 1.0)?;

        // Rheology.
        let rheology = match top.object("rheology")? {
            Some(mut r) => {
                let model = r.str("model")?.unwrap_or("newtonian");
                let rheology = match model {
                    "newtonian" => {
                        let viscosity = r.f64_or("viscosity", 1e-3)?;
                        if viscosity < 0.0 {
                            return Err(r.error(
                                "viscosity",
                                format!("must not be negative, got {viscosity}"),
                            ));
                        }
                        Rheology::Newtonian { viscosity }
                    }
                    "carreau_yasuda" => {
                        let eta_0 = r.required_f64("eta_0")?;
                        let eta_inf = r.required_f64("eta_inf")?;
                        for (key, v) in [("eta_0", eta_0), ("eta_inf", eta_inf)] {
                            if v < 0.0 {
                                return Err(r.error(key, format!("must not be negative, got {v}")));
                            }
                        }
                        let lambda = r.required_f64("lambda")?;
                        let n = r.required_f64("n")?;
                        let a = r.required_f64("a")?;
                        Rheology::CarreauYasuda {
                            eta_0,
                            eta_inf,
                            lambda: positive(&r, "lambda", lambda)?,
                            n: positive(&r, "n", n)?,
                            a: positive(&r, "a", a)?,
                        }
                    }
                    other => {
                        return Err(r.error(
                            "model",
                            format!("unknown model \"{other}\" (newtonian, carreau_yasuda)"),
                        ))
                    }
                };
                r.finish()?;
                rheology
            }
            None => Rheology::Newtonian { viscosity: 1e-3 },
        };
        let diffusion = dt * rheology.max_viscosity() / (h * h);
        if diffusion >= DIFFUSION_LIMIT {
            return Err(Error::Config(format!(
                "dt: explicit diffusion is unstable: dt·η_max/h² = {diffusion:.3e} must stay below \
                 {DIFFUSION_LIMIT} (dt = {dt} s, η_max = {} m²/s, h = {h} m)",
                rheology.max_viscosity()
            )));
        }

        // Body.
        let (semi_major, semi_minor, centre, markers) = match top.object("body")? {
            Some(mut b) => {
                let a = b.f64_or("semi_major", 0.5)?;
                let a = positive(&b, "semi_major", a)?;
                let bb = b.f64_or("semi_minor", 0.06)?;
                let bb = positive(&b, "semi_minor", bb)?;
                let centre = match b.f64_array("center")? {
                    Some(c) if c.len() == 2 => [c[0], c[1]],
                    Some(c) => {
                        return Err(b.error("center", format!("expected 2 values, got {}", c.len())))
                    }
                    None => [3.0, 5.0],
                };
                let markers = b.usize_or("markers", 298)?;
                if markers < 3 {
                    return Err(b.error(
                        "markers",
                        format!("a closed body needs at least 3 markers, got {markers}"),
                    ));
                }
                let markers = b.usize_in("markers", 298, 3, MAX_MARKERS)?;
                b.finish()?;
                (a, bb, centre, markers)
            }
            None => (0.5, 0.06, [3.0, 5.0], 298),
        };
        let reach = semi_major.max(semi_minor);
        if centre[0] - reach < 0.0
            || centre[0] + reach > lx
            || centre[1] - reach < 0.0
            || centre[1] + reach > ly
        {
            return Err(Error::Config(format!(
                "body.center: the body (radius {reach} m around ({}, {})) must lie inside the box [0, {lx}] × [0, {ly}]",
                centre[0], centre[1]
            )));
        }

        // Gait.
        let mut gait = Gait {
            modes: 6,
            frequency: 0.5,
            phase_lag: std::f64::consts::FRAC_PI_2,
            pitch_offset: 0.0,
        };
        let mut initial = [vec![], vec![0.2], vec![], vec![0.25]];
        if let Some(mut g) = top.object("gait")? {
            let f = g.f64_or("frequency", gait.frequency)?;
            gait.frequency = positive(&g, "frequency", f)?;
            gait.modes = g.usize_in("modes", gait.modes, 1, MAX_MODES)?;
            gait.phase_lag = g.f64_or("phase_lag", gait.phase_lag)?;
            gait.pitch_offset = g.f64_or("pitch_offset", gait.pitch_offset)?;
            if let Some(mut i) = g.object("initial")? {
                initial = [vec![], vec![], vec![], vec![]];
                for (k, key) in ["pitch_cos", "pitch_sin", "heave_cos", "heave_sin"]
                    .into_iter()
                    .enumerate()
                {
                    if let Some(v) = i.f64_array(key)? {
                        if v.len() > gait.modes {
                            return Err(i.error(
                                key,
                                format!("has {} coefficients, but modes = {}", v.len(), gait.modes),
                            ));
                        }
                        initial[k] = v;
                    }
                }
                i.finish()?;
            }
            g.finish()?;
        }
        let m = gait.modes;
        let mut initial_gait = vec![0.0; 4 * m];
        for (k, coefficients) in initial.iter().enumerate() {
            if coefficients.len() > m {
                return Err(Error::Config(format!(
                    "gait.initial: more coefficients than modes = {m}"
                )));
            }
            initial_gait[k * m..k * m + coefficients.len()].copy_from_slice(coefficients);
        }
        let per_period = 1.0 / (gait.frequency * dt);
        if per_period.is_nan() || per_period > MAX_STEPS_PER_CONTROL_STEP as f64 {
            return Err(Error::Config(format!(
                "dt: a flapping period of 1/(f·dt) = {per_period:e} solver steps exceeds the limit \
                 of {MAX_STEPS_PER_CONTROL_STEP} steps per control step"
            )));
        }
        let steps_per_period = per_period.round() as usize;
        if steps_per_period == 0 || (per_period - steps_per_period as f64).abs() > 1e-9 * per_period
        {
            return Err(Error::Config(format!(
                "dt: a flapping period (1/f = {} s) must be a whole number of solver steps, got {per_period}",
                1.0 / gait.frequency
            )));
        }

        let periods_per_step = top.usize_in(
            "periods_per_step",
            2,
            1,
            MAX_STEPS_PER_CONTROL_STEP / steps_per_period,
        )?;
        let measure_periods = top.usize_or("measure_periods", 1)?;
        if measure_periods == 0 || measure_periods > periods_per_step {
            return Err(top.error(
                "measure_periods",
                format!("must be between 1 and periods_per_step = {periods_per_step}, got {measure_periods}"),
            ));
        }
        let warmup_periods =
            top.usize_in("warmup_periods", 8, 0, MAX_WARMUP_STEPS / steps_per_period)?;
        let advection = match top.str("advection")? {
            None => Scheme::VanLeer,
            Some(name) => Scheme::parse(name).ok_or_else(|| {
                top.error(
                    "advection",
                    format!("unknown scheme \"{name}\" (upwind, van_leer, central)"),
                )
            })?,
        };
        if let Some(inputs) = top.str("inputs")? {
            if inputs != "gait" {
                return Err(top.error(
                    "inputs",
                    format!("only \"gait\" is supported, got \"{inputs}\""),
                ));
            }
        }
        let names: Vec<String> = match top.str_array("parameters")? {
            Some(list) => list.iter().map(|s| s.to_string()).collect(),
            None => vec!["rheology.log_viscosity".to_string()],
        };
        let mut parameters = Vec::with_capacity(names.len());
        for name in &names {
            let path = parse_theta_path(&rheology, name)?;
            if parameters.iter().any(|p: &ThetaPath| p.index == path.index) {
                return Err(Error::Config(format!(
                    "parameters: \"{name}\" names a parameter already listed"
                )));
            }
            if path.log && rheology.parameters()[path.index] <= 0.0 {
                return Err(Error::Config(format!(
                    "parameters: \"{name}\" needs a positive value, got {}",
                    rheology.parameters()[path.index]
                )));
            }
            parameters.push(path);
        }
        let body_force = match top.object("body_force")? {
            Some(mut f) => {
                let amplitude = f.required_f64("amplitude")?;
                let wavenumber = f.usize_or("wavenumber", 1)?;
                if wavenumber == 0 {
                    return Err(f.error("wavenumber", "must be at least 1"));
                }
                f.finish()?;
                Some(BodyForce {
                    amplitude,
                    wavenumber,
                })
            }
            None => None,
        };
        let sampling = match top.str("probe_sampling")? {
            None => ProbeSampling::End,
            Some(name) => ProbeSampling::parse(name).ok_or_else(|| {
                top.error(
                    "probe_sampling",
                    format!("unknown sampling \"{name}\" (end, mean)"),
                )
            })?,
        };
        let probes = ProbeConfig {
            velocity: probe_points(&mut top, "probes", lx, ly)?,
            pressure: probe_points(&mut top, "pressure_probes", lx, ly)?,
            sampling,
        };
        let threads = top.usize_in("threads", 0, 0, MAX_THREADS)?;
        let side_by_side_records = top.bool_or("side_by_side_records", false)?;
        let checkpoint_memory_mib =
            top.usize_in("checkpoint_memory_mib", 0, 0, MAX_CHECKPOINT_MEMORY_MIB)?;
        // The states are allocated as the sweep needs them, infallibly: a budget the machine
        // cannot hold must be refused here, not end in the OOM killer mid-gradient.
        if let Some(bytes) = physical_memory_bytes() {
            let physical_mib = (bytes >> 20) as usize;
            if checkpoint_memory_mib > physical_mib {
                return Err(top.error(
                    "checkpoint_memory_mib",
                    format!(
                        "{checkpoint_memory_mib} MiB exceeds this machine's physical memory \
                         ({physical_mib} MiB)"
                    ),
                ));
            }
        }
        top.finish()?;

        let courant =
            (background_velocity.abs() + gait.speed_bound(&initial_gait, semi_major)) * dt / h;
        if courant >= ADVECTIVE_CONFIG_LIMIT {
            return Err(Error::Config(format!(
                "dt: advective Courant number (|U| + max body speed)·dt/h = {courant:.3e} must stay below \
                 {ADVECTIVE_CONFIG_LIMIT} (dt = {dt} s, h = {h} m)"
            )));
        }
        Ok(SwimmerConfig {
            solver: SolverConfig {
                grid,
                dt,
                background_velocity,
                advection,
                body: Some(Ellipse::new(semi_major, semi_minor, markers)),
                gait,
                body_force,
            },
            rheology,
            centre,
            initial_gait,
            parameters,
            parameter_names: names,
            steps_per_period,
            periods_per_step,
            measure_periods,
            warmup_periods,
            threads,
            side_by_side_records,
            checkpoint_memory_mib,
            probes,
        })
    }

    /// The gradient's checkpoint budget: `checkpoint_memory_mib` divided by one solver state
    /// (three fields; 1.5 MiB at 256²), at least 3 states, or automatic (≈ 2√n) for 0. More
    /// states than ≈ 2√n buy shorter segments, so fewer of the n steps are recomputed: at 256²
    /// with 4 000 steps, 768 MiB (512 states) recomputes 3 500 steps where automatic (129
    /// states) recomputes 3 920.
    pub fn memory_budget(&self) -> MemoryBudget {
        if self.checkpoint_memory_mib == 0 {
            return MemoryBudget::Auto;
        }
        let state_bytes = 3 * self.solver.grid.cells() * std::mem::size_of::<f64>();
        let states = self.checkpoint_memory_mib * (1 << 20) / state_bytes;
        MemoryBudget::States(states.max(3))
    }
}

/// The most probes of one kind: far more sensors than any flow experiment has, small enough that
/// their readings can never exhaust memory.
pub const MAX_PROBES: usize = 100_000;

/// `"probes"` / `"pressure_probes"`: a list of [x, y] points in metres inside the box
/// [0, lx) × [0, ly).
fn probe_points(
    top: &mut ConfigObject,
    key: &'static str,
    lx: f64,
    ly: f64,
) -> Result<Vec<[f64; 2]>> {
    let path = top.key_path(key);
    let Some(value) = top.value(key) else {
        return Ok(Vec::new());
    };
    let list = value.as_array().ok_or_else(|| {
        Error::Config(format!(
            "{path}: expected an array of [x, y] points in metres"
        ))
    })?;
    if list.len() > MAX_PROBES {
        return Err(Error::Config(format!(
            "{path}: {} points, at most {MAX_PROBES} are allowed",
            list.len()
        )));
    }
    list.iter()
        .enumerate()
        .map(|(k, point)| {
            let at = format!("{path}[{k}]");
            let xy = f64_array(&at, point)?;
            match xy[..] {
                [x, y] if (0.0..lx).contains(&x) && (0.0..ly).contains(&y) => Ok([x, y]),
                [x, y] => Err(Error::Config(format!(
                    "{at}: ({x}, {y}) m lies outside the box [0, {lx}) × [0, {ly})"
                ))),
                _ => Err(Error::Config(format!(
                    "{at}: expected [x, y], got {} values",
                    xy.len()
                ))),
            }
        })
        .collect()
}

fn parse_theta_path(rheology: &Rheology<f64>, name: &str) -> Result<ThetaPath> {
    let known = rheology.parameter_names();
    let list = || {
        known
            .iter()
            .flat_map(|k| [format!("rheology.{k}"), format!("rheology.log_{k}")])
            .collect::<Vec<_>>()
            .join(", ")
    };
    let rest = name.strip_prefix("rheology.").ok_or_else(|| {
        Error::Config(format!(
            "parameters: unknown path \"{name}\" (known: {})",
            list()
        ))
    })?;
    let (log, base) = match rest.strip_prefix("log_") {
        Some(b) => (true, b),
        None => (false, rest),
    };
    let index = known.iter().position(|k| *k == base).ok_or_else(|| {
        Error::Config(format!(
            "parameters: unknown path \"{name}\" for this model (known: {})",
            list()
        ))
    })?;
    Ok(ThetaPath { index, log })
}
