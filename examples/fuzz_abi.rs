//! A structured, seeded fuzzer of the C ABI (issue 14).
//!
//! Each case is a value of [`Case`], built by the `arbitrary` crate from bytes that a seeded
//! SplitMix64 stream produces (so case N of a run is reproducible from its seed alone): a plant
//! config (mutated linear, beamline, the embedded "ipf", a tiny swimmer, raw or truncated bytes),
//! an objective, and a random sequence of `dmpc_*` calls on valid and NULL handles with extreme
//! numbers (±1e308, subnormals, NaN, inf), wrong and huge lengths, and bad enum values, and
//! constraint callbacks that fail, write NaN, inf, 1e308 or nothing.
//!
//! Invariants checked after every call: a non-OK status has a non-empty message and is never
//! `DMPC_ERROR_PANIC`; an OK status leaves the message empty and every output it wrote finite;
//! a failed call leaves its outputs untouched. Abort and hang are caught by the parent: cases run
//! in child processes (batches), each with a per-case time limit, and a child that dies or stalls
//! is reported with the case that was running.
//!
//! Usage: `fuzz_abi [--seconds S] [--seed X] [--jobs J] [--batch N]` (parent), `fuzz_abi --show
//! SEED CASE` prints a case, `fuzz_abi --child SEED FIRST COUNT` runs one batch.

use std::ffi::{c_char, CString};
use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};
use std::ptr::{null, null_mut};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use arbitrary::{Arbitrary, Unstructured};
use serde_json::{json, Value};

use diffmpc::ffi::boundary::{dmpc_last_error_message, last_error};
use diffmpc::ffi::estimator::*;
use diffmpc::ffi::mpc::*;
use diffmpc::ffi::plant::*;
use diffmpc::ffi::status::*;
use diffmpc::fluid::config::{MAX_STEPS_PER_CONTROL_STEP, MAX_WARMUP_STEPS};

/// Bytes per case: enough for a long call sequence; `arbitrary` reads zeros past the end.
const CASE_BYTES: usize = 4096;
/// A case running longer than this is a hang (the slowest legitimate case, a tiny swimmer
/// gradient, takes well under a second).
const CASE_LIMIT: Duration = Duration::from_secs(30);
/// Written to every output buffer before a call, to see that a failed call leaves it alone.
const SENTINEL: f64 = 12345.678;

// ------------------------------------------------------------------------------------------
// Case generation.

/// SplitMix64: the case's bytes from (seed, case index).
fn case_bytes(seed: u64, case: u64) -> Vec<u8> {
    let mut state = seed ^ case.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    let mut out = Vec::with_capacity(CASE_BYTES);
    while out.len() < CASE_BYTES {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        out.extend_from_slice(&(z ^ (z >> 31)).to_le_bytes());
    }
    out
}

fn make_case(seed: u64, case: u64) -> Case {
    let bytes = case_bytes(seed, case);
    let mut u = Unstructured::new(&bytes);
    Case::arbitrary(&mut u).expect("arbitrary never fails on enough bytes")
}

/// A number, biased towards the values that break numerical code.
#[derive(Arbitrary, Debug, Clone, Copy)]
enum Num {
    Small(i16),
    Unit(u8),
    Huge(bool),
    Max(bool),
    Tiny(u8),
    Subnormal(u8),
    Zero,
    NegZero,
    Nan,
    Inf(bool),
    Raw(f64),
}

impl Num {
    fn value(self) -> f64 {
        match self {
            Num::Small(i) => i as f64 / 1000.0,
            Num::Unit(u) => u as f64 / 255.0,
            Num::Huge(neg) => sign(neg) * 1e308,
            Num::Max(neg) => sign(neg) * f64::MAX,
            Num::Tiny(k) => 10f64.powi(-(k as i32 % 300)),
            Num::Subnormal(k) => 5e-324 * (k as f64 + 1.0),
            Num::Zero => 0.0,
            Num::NegZero => -0.0,
            Num::Nan => f64::NAN,
            Num::Inf(neg) => sign(neg) * f64::INFINITY,
            Num::Raw(x) => x,
        }
    }

    /// As JSON: a non-finite number becomes a marker that [`finish_json`] turns into a literal
    /// JSON cannot hold (`1e999`, `NaN`), which the parser must reject.
    fn json(self) -> Value {
        let v = self.value();
        if v.is_finite() {
            json!(v)
        } else if v.is_nan() {
            json!("__NAN__")
        } else if v > 0.0 {
            json!("__INF__")
        } else {
            json!("__NINF__")
        }
    }
}

fn sign(neg: bool) -> f64 {
    if neg {
        -1.0
    } else {
        1.0
    }
}

fn finish_json(v: &Value) -> String {
    v.to_string()
        .replace("\"__NAN__\"", "NaN")
        .replace("\"__INF__\"", "1e999")
        .replace("\"__NINF__\"", "-1e999")
}

/// A count in a config: usually sensible, sometimes absurd.
#[derive(Arbitrary, Debug, Clone, Copy)]
enum Count {
    Typical,
    Zero,
    One,
    Small(u8),
    Pow2(u8),
    Max,
    Just2p53,
}

impl Count {
    /// The value: `typical`, a small one (below `small`), or one past the documented `limit`
    /// (valid-but-huge values would be legitimately slow work, not a bug to find).
    fn json(self, typical: u64, small: u64, limit: u64) -> Value {
        match self {
            Count::Typical => json!(typical),
            Count::Zero => json!(0),
            Count::One => json!(1),
            Count::Small(k) => json!(k as u64 % small.max(1)),
            Count::Pow2(k) => json!((1u64 << (k % 64)).max(limit.saturating_add(1))),
            Count::Max => json!(u64::MAX),
            Count::Just2p53 => json!((1u64 << 53) + 1),
        }
    }
}

#[derive(Arbitrary, Debug)]
enum PlantSpec {
    Linear(LinearSpec),
    Beamline(BeamSpec),
    Ipf(Vec<IpfMutation>),
    Swimmer(SwimmerSpec),
    Default(u8),
    RawBytes(Vec<u8>),
    Truncated { which: u8, keep: u16 },
}

#[derive(Arbitrary, Debug)]
struct LinearSpec {
    nx: u8,
    nu: u8,
    ny: u8,
    entries: Vec<Num>,
    parameters: Vec<(u8, u8, u8)>,
    with_d: bool,
    x0_len_off: bool,
}

#[derive(Arbitrary, Debug)]
struct ElementSpec {
    kind: u8,
    keys: Vec<(u8, Num)>,
}

#[derive(Arbitrary, Debug)]
struct BeamSpec {
    species: u8,
    energy: Num,
    sigmas: [Num; 6],
    elements: Vec<ElementSpec>,
    inputs: Vec<(u8, u8)>,
    parameters: Vec<u8>,
    measurements: Vec<(u8, u8)>,
}

#[derive(Arbitrary, Debug)]
struct IpfMutation {
    element: u8,
    key: u8,
    value: Num,
    delete: bool,
}

#[derive(Arbitrary, Debug)]
struct SwimmerSpec {
    grid: Count,
    markers: Count,
    modes: Count,
    periods: Count,
    warmup: Count,
    threads: Count,
    dt: u8,
    viscosity: Option<Num>,
    advection: u8,
    carreau: bool,
}

const ELEMENT_TYPES: [&str; 16] = [
    "drift",
    "quadrupole",
    "dipole",
    "rbend",
    "horizontal_corrector",
    "vertical_corrector",
    "solenoid",
    "sextupole",
    "marker",
    "screen",
    "bpm",
    "combined_corrector",
    "undulator",
    "aperture",
    "custom_transfer_map",
    "warp_drive",
];
const ELEMENT_KEYS: [&str; 21] = [
    "length",
    "k1",
    "k2",
    "k",
    "angle",
    "e1",
    "e2",
    "fint",
    "fint_exit",
    "gap",
    "tilt",
    "misalignment",
    "horizontal_angle",
    "vertical_angle",
    "period",
    "kx",
    "ky",
    "x_max",
    "map",
    "colour",
    "name",
];
const QUANTITIES: [&str; 11] = [
    "sigma_x", "sigma_y", "sigma_px", "sigma_py", "mu_x", "mu_y", "mu_px", "mu_py", "cov_x_px",
    "cov_y_py", "charm",
];
const BEAM_KEYS: [&str; 7] = [
    "sigma_x",
    "sigma_px",
    "sigma_y",
    "sigma_py",
    "sigma_tau",
    "sigma_p",
    "mu_x",
];

impl PlantSpec {
    /// The config text, or raw bytes for the malformed cases.
    fn config(&self) -> Vec<u8> {
        match self {
            PlantSpec::Linear(s) => finish_json(&s.json()).into_bytes(),
            PlantSpec::Beamline(s) => finish_json(&s.json()).into_bytes(),
            PlantSpec::Ipf(mutations) => finish_json(&ipf_json(mutations)).into_bytes(),
            PlantSpec::Swimmer(s) => finish_json(&s.json()).into_bytes(),
            PlantSpec::Default(_) => vec![],
            PlantSpec::RawBytes(bytes) => bytes.clone(),
            PlantSpec::Truncated { which, keep } => {
                let full = match which % 3 {
                    0 => diffmpc::fluid::SWIMMER_SMALL_CONFIG.to_string(),
                    1 => finish_json(&ipf_json(&[])),
                    _ => LINEAR_BASE.to_string(),
                };
                let mut bytes = full.into_bytes();
                bytes.truncate(*keep as usize % (bytes.len() + 1));
                bytes
            }
        }
    }
}

const LINEAR_BASE: &str = r#"{"kind": "linear", "A": [[0.9, 0.1], [0.0, 0.8]], "B": [[0.0], [0.5]],
 "C": [[1.0, 0.0]], "D": [[0.3]], "x0": [0.1, 0.0], "parameters": ["D.0.0", "C.0.1"]}"#;

impl LinearSpec {
    fn json(&self) -> Value {
        let (nx, nu, ny) = (
            self.nx as usize % 4,
            self.nu as usize % 3 + 1,
            self.ny as usize % 3 + 1,
        );
        let mut k = 0;
        let mut next = || {
            let v = self
                .entries
                .get(k)
                .map_or(json!(0.5 / (k as f64 + 1.0)), |n| n.json());
            k += 1;
            v
        };
        let mut matrix = |rows: usize, cols: usize| -> Value {
            Value::Array(
                (0..rows)
                    .map(|_| Value::Array((0..cols).map(|_| next()).collect()))
                    .collect(),
            )
        };
        let a = matrix(nx, nx);
        let b = matrix(nx, nu);
        let c = matrix(ny, nx);
        let d = matrix(ny, nu);
        let x0_len = if self.x0_len_off { nx + 1 } else { nx };
        let x0: Vec<Value> = (0..x0_len).map(|i| json!(0.1 * i as f64)).collect();
        let parameters: Vec<String> = self
            .parameters
            .iter()
            .take(4)
            .map(|(m, r, c)| {
                let name = ["A", "B", "C", "D", "w", "Q"][*m as usize % 6];
                format!("{name}.{}.{}", r % 4, c % 4)
            })
            .collect();
        let mut config = json!({"kind": "linear", "A": a, "B": b, "C": c, "x0": x0,
            "parameters": parameters});
        if self.with_d {
            config["D"] = d;
        }
        config
    }
}

impl BeamSpec {
    fn json(&self) -> Value {
        let elements: Vec<Value> = self
            .elements
            .iter()
            .take(8)
            .enumerate()
            .map(|(i, e)| {
                let mut element = json!({"type": ELEMENT_TYPES[e.kind as usize % ELEMENT_TYPES.len()],
                    "name": format!("E{i}")});
                for (key, value) in e.keys.iter().take(4) {
                    let key = ELEMENT_KEYS[*key as usize % ELEMENT_KEYS.len()];
                    element[key] = if key == "misalignment" {
                        json!([value.json(), 0.0])
                    } else {
                        value.json()
                    };
                }
                element
            })
            .collect();
        let n = elements.len().max(1);
        let beam: serde_json::Map<String, Value> = BEAM_KEYS[..6]
            .iter()
            .zip(&self.sigmas)
            .map(|(k, v)| (k.to_string(), v.json()))
            .collect();
        let species = match self.species % 4 {
            0 => json!("proton"),
            1 => json!("electron"),
            2 => json!({"mass_ev": self.energy.json(), "charge_e": 1}),
            _ => json!("muon"),
        };
        json!({"kind": "beamline", "species": species,
            "energy_ev": if self.species % 8 < 4 { json!(1e9) } else { self.energy.json() },
            "beam": beam, "elements": elements,
            "inputs": self.inputs.iter().take(4).map(|(e, k)|
                format!("E{}.{}", *e as usize % n, ELEMENT_KEYS[*k as usize % ELEMENT_KEYS.len()]))
                .collect::<Vec<_>>(),
            "parameters": self.parameters.iter().take(3).map(|k|
                format!("beam.{}", BEAM_KEYS[*k as usize % BEAM_KEYS.len()])).collect::<Vec<_>>(),
            "measurements": self.measurements.iter().take(4).map(|(e, q)|
                format!("E{}.{}", *e as usize % n, QUANTITIES[*q as usize % QUANTITIES.len()]))
                .collect::<Vec<_>>()})
    }
}

fn ipf_json(mutations: &[IpfMutation]) -> Value {
    let text = include_str!("../data/ipf/plant.json");
    let mut config: Value = serde_json::from_str(text).expect("the embedded IPF config parses");
    for m in mutations.iter().take(4) {
        let elements = config["elements"].as_array_mut().expect("elements");
        let n = elements.len();
        let element = &mut elements[m.element as usize % n];
        let key = ELEMENT_KEYS[m.key as usize % ELEMENT_KEYS.len()];
        let object = element.as_object_mut().expect("element object");
        if m.delete {
            object.remove(key);
        } else if key != "name" {
            object.insert(key.to_string(), m.value.json());
        }
    }
    config
}

impl SwimmerSpec {
    fn json(&self) -> Value {
        // Tiny and fast by default: 16² (or 24², 32²), 100 solver steps per control step.
        let side = match self.grid {
            Count::Typical | Count::One => json!(16),
            Count::Small(k) => json!([16, 24, 32][k as usize % 3]),
            other => other.json(16, 32, 8192),
        };
        // dt: valid ones keep a period a whole number of steps; then zero, negative, absurd.
        let dt = [
            json!(2e-3),
            json!(1e-3),
            json!(4e-3),
            json!(0.0),
            json!(-1e-3),
            json!(1e-300),
            json!(1e308),
            json!(0.3),
            json!("__NAN__"),
        ][self.dt as usize % 9]
            .clone();
        let h = 0.1;
        let length = |n: &Value| n.as_u64().map_or(json!(1.6), |n| json!(n as f64 * h));
        let rheology = if self.carreau {
            json!({"model": "carreau_yasuda", "eta_0": 2e-3, "eta_inf": 1e-3, "lambda": 1.0,
                "n": 0.5, "a": 2.0})
        } else {
            json!({"model": "newtonian",
                "viscosity": self.viscosity.map_or(json!(2e-3), |v| v.json())})
        };
        let advection = ["upwind", "van_leer", "central", "spectral"][self.advection as usize % 4];
        json!({"kind": "swimmer",
            "grid": {"nx": side, "ny": side, "lx": length(&side), "ly": length(&side)},
            "dt": dt,
            "rheology": rheology,
            "body": {"semi_major": 0.4, "semi_minor": 0.05, "center": [0.8, 0.8],
                "markers": self.markers.json(24, 64, 100_000)},
            "gait": {"frequency": 5.0, "modes": self.modes.json(1, 4, 1000),
                "initial": {"pitch_sin": [0.05], "heave_sin": [0.02]}},
            // Past-the-limit counts must be past the config's limits for every dt: those are in
            // solver steps (periods × steps per period ≥ periods), so a count above the step
            // limit is refused whatever the period. (A warm-up of 10⁷ + 1 periods of 2 steps
            // was valid — 20 M steps of real work — and read as a hang.)
            "periods_per_step": self.periods.json(1, 3, MAX_STEPS_PER_CONTROL_STEP as u64),
            "measure_periods": 1,
            "warmup_periods": self.warmup.json(0, 2, MAX_WARMUP_STEPS as u64),
            "threads": self.threads.json(1, 3, 1024),
            "advection": advection})
    }
}

/// The length passed with an array: honest, off by one, zero, or a NULL pointer with a length.
#[derive(Arbitrary, Debug, Clone, Copy)]
enum Len {
    Exact,
    Exact2,
    Exact3,
    Short,
    Long,
    Empty,
    NullWithLength(u8),
    NullHuge,
}

/// An input array: its length and the values it holds (cycled).
#[derive(Arbitrary, Debug, Clone)]
struct Arr {
    len: Len,
    values: Vec<Num>,
    nominal: bool,
}

#[derive(Arbitrary, Debug)]
enum HorizonPick {
    Small(u8),
    Zero,
    Absurd(u8),
}

#[derive(Arbitrary, Debug)]
struct MpcSpec {
    horizon: HorizonPick,
    solver: u8,
    iterations: u8,
    learning_rate: Num,
    checkpoint_states: u8,
    warm_start: bool,
    time_limit: Option<Num>,
    struct_size: u8,
    objective: ObjectiveSpec,
    null_options: bool,
}

#[derive(Arbitrary, Debug)]
enum ObjectiveSpec {
    Terms(Vec<TermSpec>, Option<Num>),
    RawBytes(Vec<u8>),
    Null,
}

#[derive(Arbitrary, Debug)]
struct TermSpec {
    kind: u8,
    outputs: Option<Vec<u8>>,
    value: Num,
    weight: Option<Num>,
}

const TERM_TYPES: [&str; 10] = [
    "track",
    "terminal",
    "smooth",
    "soft_upper",
    "soft_lower",
    "hard_upper",
    "hard_lower",
    "ratio",
    "excitation",
    "bogus",
];

impl ObjectiveSpec {
    fn text(&self) -> Option<Vec<u8>> {
        match self {
            ObjectiveSpec::Null => None,
            ObjectiveSpec::RawBytes(b) => Some(b.clone()),
            ObjectiveSpec::Terms(terms, scale) => {
                let terms: Vec<Value> = terms
                    .iter()
                    .take(4)
                    .map(|t| {
                        let kind = TERM_TYPES[t.kind as usize % TERM_TYPES.len()];
                        let mut term = json!({"type": kind});
                        let outputs: Vec<u64> = t.outputs.as_ref().map_or(vec![0], |o| {
                            o.iter().take(3).map(|i| *i as u64 % 10).collect()
                        });
                        match kind {
                            "track" | "terminal" => {
                                term["outputs"] = json!(outputs);
                                term["reference"] = json!(vec![t.value.json(); outputs.len()]);
                            }
                            "soft_upper" | "soft_lower" | "hard_upper" | "hard_lower" => {
                                term["outputs"] = if t.outputs.is_none() {
                                    json!("all")
                                } else {
                                    json!(outputs)
                                };
                                term["bound"] = t.value.json();
                            }
                            "ratio" => {
                                term["num"] = json!(outputs.first().copied().unwrap_or(0));
                                term["den"] = json!(outputs.get(1).copied().unwrap_or(1));
                            }
                            _ => {}
                        }
                        if let Some(w) = t.weight {
                            term["weight"] = w.json();
                        }
                        term
                    })
                    .collect();
                let mut objective = json!({"terms": terms});
                if let Some(s) = scale {
                    objective["output_scale"] = s.json();
                }
                Some(finish_json(&objective).into_bytes())
            }
        }
    }
}

#[derive(Arbitrary, Debug)]
struct EstimatorSpec {
    window: u8,
    capacity: Count,
    solver: u8,
    iterations: u8,
    learning_rate: Num,
    output_scale: Num,
    time_limit: Option<Num>,
    struct_size: u8,
}

#[derive(Arbitrary, Debug)]
enum Op {
    CreatePlant(u8, PlantSpec),
    ClonePlant(u8, u8),
    FreePlant(u8),
    Dims(u8),
    Nominal(u8, Len),
    GetState(u8, Len),
    SetState(u8, Arr),
    ResetState(u8),
    Step(u8, Arr, Arr, Len),
    Rollout {
        plant: u8,
        steps: u8,
        x0: Option<Arr>,
        u: Arr,
        theta: Arr,
        y: Len,
        x_final: Option<Len>,
    },
    Gradient {
        plant: u8,
        steps: u8,
        u: Arr,
        theta: Arr,
        y_bar: Arr,
        u_bar: Len,
        theta_bar: Len,
        x0_bar: Len,
    },
    Layout(u8, u8),
    CreateMpc(u8, u8, MpcSpec),
    FreeMpc(u8),
    MpcBounds(u8, Arr, Arr, Option<Arr>),
    MpcRates(u8, Arr),
    /// Adds a constraint callback of the given behaviour with m chosen by the u8 (valid, zero,
    /// just past 2^24, usize::MAX); later solves call it.
    MpcAddConstraint(u8, Hostility, u8),
    /// On a fresh linear plant and controller (one of the three solvers by the u8), adds a constraint callback of
    /// the given behaviour (m = 1 + the second u8 % 4) and solves, so hostile callbacks reach the
    /// augmented Lagrangian whatever the rest of the case made; frees both after.
    ConstrainedSolve(Hostility, u8, u8),
    MpcSetPlan(u8, u8, Arr),
    /// Moves linear constraint `index` (mostly absent: the fuzzed objectives rarely have one)
    /// to [lower, upper], NaN, ±inf and inverted pairs included.
    MpcLinearConstraintBounds(u8, u8, Num, Num),
    /// The plan's information about θ (an excitation term's matrix; an error without one).
    MpcPlanInformation(u8, Option<Arr>, Arr, u8, Arr, Len),
    /// F₀ of objective term `term` (mostly not an excitation term): the fuzzed values as they
    /// are (asymmetric, indefinite, NaN, wrong lengths, NULL), or, with `gram`, AᵀA of them
    /// (symmetric positive semidefinite, the success path); None clears it.
    MpcExcitationPrior(u8, u8, Option<Arr>, bool),
    MpcSolve(u8, Option<Arr>, Arr, Arr, Len),
    MpcPlan(u8, Len),
    MpcPredicted(u8, Len),
    MpcHistory(u8, u8),
    CreateEstimator(u8, u8, EstimatorSpec),
    FreeEstimator(u8),
    EstimatorBounds(u8, Arr, Arr),
    EstimatorPrior(u8, Arr, Num),
    EstimatorWeights(u8, Arr),
    Reparameterize(u8, Vec<u8>, Option<Arr>),
    Push(u8, Option<Arr>, Arr, Arr),
    Estimate(u8, Arr),
    StandardErrors(u8, Arr, Len),
    Information(u8, Arr, Len),
    Diagnostics(u8, Arr, Len, Len, Len),
    StatusString(i32),
    PushMasked(u8, Option<Arr>, Arr, Arr, Vec<u8>),
    /// Saves MPC (`estimator` false) or estimator `from` and restores the blob, as `mutation`
    /// leaves it, into `to` of either kind.
    Snapshot {
        from: u8,
        to: u8,
        estimator: bool,
        into_estimator: bool,
        mutation: BlobMutation,
    },
}

/// How a constraint callback behaves (passed to it as its `user_data`, an integer).
#[derive(Arbitrary, Debug, Clone, Copy)]
enum Hostility {
    /// g_i = u_(i mod nu) − 1 with its exact VJP.
    Honest,
    /// Returns non-zero from both callbacks.
    Fails,
    /// Writes NaN into g.
    NanValue,
    /// Writes +inf into the cotangents.
    InfCotangent,
    /// Writes nothing at all (g as the library left it).
    Silent,
    /// g = 1e308 everywhere (an infeasible, near-overflowing constraint).
    Huge,
}

const HOSTILITIES: [Hostility; 6] = [
    Hostility::Honest,
    Hostility::Fails,
    Hostility::NanValue,
    Hostility::InfCotangent,
    Hostility::Silent,
    Hostility::Huge,
];

fn hostility(user_data: *mut std::ffi::c_void) -> Hostility {
    HOSTILITIES[user_data as usize % HOSTILITIES.len()]
}

unsafe extern "C" fn hostile_constraint(
    _y: *const f64,
    _ny: usize,
    u: *const f64,
    nu: usize,
    _horizon: usize,
    g: *mut f64,
    m: usize,
    user_data: *mut std::ffi::c_void,
) -> std::ffi::c_int {
    let g = unsafe { std::slice::from_raw_parts_mut(g, m) };
    let u = unsafe { std::slice::from_raw_parts(u, nu) };
    match hostility(user_data) {
        Hostility::Fails => return 7,
        Hostility::NanValue => g.fill(f64::NAN),
        Hostility::Huge => g.fill(1e308),
        Hostility::Silent => {}
        Hostility::Honest | Hostility::InfCotangent => {
            for (i, gi) in g.iter_mut().enumerate() {
                *gi = if nu == 0 { -1.0 } else { u[i % nu] - 1.0 };
            }
        }
    }
    0
}

unsafe extern "C" fn hostile_constraint_vjp(
    _y: *const f64,
    ny: usize,
    _u: *const f64,
    nu: usize,
    _horizon: usize,
    lambda: *const f64,
    m: usize,
    y_bar: *mut f64,
    u_bar: *mut f64,
    user_data: *mut std::ffi::c_void,
) -> std::ffi::c_int {
    let lambda = unsafe { std::slice::from_raw_parts(lambda, m) };
    let y_bar = unsafe { std::slice::from_raw_parts_mut(y_bar, ny) };
    let u_bar = unsafe { std::slice::from_raw_parts_mut(u_bar, nu) };
    match hostility(user_data) {
        Hostility::Fails => return 7,
        Hostility::InfCotangent => {
            y_bar.fill(f64::INFINITY);
            u_bar.fill(f64::INFINITY);
        }
        Hostility::Silent => {}
        Hostility::Honest | Hostility::NanValue | Hostility::Huge => {
            if nu > 0 {
                for (i, l) in lambda.iter().enumerate() {
                    u_bar[i % nu] += l;
                }
            }
        }
    }
    0
}

/// What happens to a saved blob before it is restored.
#[derive(Arbitrary, Debug)]
enum BlobMutation {
    Intact,
    Truncate(u16),
    Flip(u16, u8),
    Append(u8),
    Random(Vec<u8>),
}

#[derive(Debug)]
struct Case {
    ops: Vec<Op>,
}

impl<'a> Arbitrary<'a> for Case {
    /// 1 to 24 calls. (A derived `Vec` takes its length from the data's size and, on random
    /// bytes, is mostly one or two calls long.)
    fn arbitrary(u: &mut Unstructured<'a>) -> arbitrary::Result<Case> {
        let n = u.int_in_range(1..=24)?;
        let ops = (0..n)
            .map(|_| Op::arbitrary(u))
            .collect::<arbitrary::Result<_>>()?;
        Ok(Case { ops })
    }
}

// ------------------------------------------------------------------------------------------
// Running a case.

const SLOTS: usize = 3;

struct World {
    plants: [*mut DmpcPlant; SLOTS],
    mpcs: [*mut DmpcMpc; SLOTS],
    estimators: [*mut DmpcEstimator; SLOTS],
    violations: Vec<String>,
    calls: usize,
}

impl Drop for World {
    fn drop(&mut self) {
        unsafe {
            for m in self.mpcs {
                dmpc_mpc_free(m);
            }
            for e in self.estimators {
                dmpc_estimator_free(e);
            }
            for p in self.plants {
                dmpc_plant_free(p);
            }
        }
    }
}

/// A caller-side array: a real buffer of an honest length, or NULL with a claimed length.
struct Buffer {
    data: Vec<f64>,
    null_len: Option<usize>,
}

impl Buffer {
    fn ptr(&self) -> *const f64 {
        if self.null_len.is_some() {
            null()
        } else if self.data.is_empty() {
            // (NULL, 0) is the empty array; a dangling non-NULL pointer with length 0 is legal too.
            null()
        } else {
            self.data.as_ptr()
        }
    }
    fn mut_ptr(&mut self) -> *mut f64 {
        self.ptr() as *mut f64
    }
    fn len(&self) -> usize {
        self.null_len.unwrap_or(self.data.len())
    }
}

fn length(len: Len, expected: usize) -> (usize, Option<usize>) {
    match len {
        Len::Exact => (expected, None),
        Len::Exact2 => (expected, None),
        Len::Exact3 => (expected, None),
        Len::Short => (expected.saturating_sub(1), None),
        Len::Long => (expected + 1, None),
        Len::Empty => (0, None),
        Len::NullWithLength(k) => (0, Some(k as usize + 1)),
        Len::NullHuge => (0, Some(usize::MAX / 4)),
    }
}

fn input(arr: &Arr, expected: usize, nominal: &[f64]) -> Buffer {
    let (n, null_len) = length(arr.len, expected);
    let data = (0..n)
        .map(|i| {
            if arr.nominal && i < nominal.len() {
                nominal[i]
            } else if arr.values.is_empty() {
                0.1 * (i as f64 + 1.0)
            } else {
                arr.values[i % arr.values.len()].value()
            }
        })
        .collect();
    Buffer { data, null_len }
}

fn output(len: Len, expected: usize) -> Buffer {
    let (n, null_len) = length(len, expected);
    Buffer {
        data: vec![SENTINEL; n],
        null_len,
    }
}

fn message() -> String {
    let n = unsafe { dmpc_last_error_message(null_mut(), 0) };
    let mut buf = vec![0u8; n + 1];
    unsafe { dmpc_last_error_message(buf.as_mut_ptr().cast::<c_char>(), buf.len()) };
    let text = last_error();
    assert_eq!(text.len(), n);
    text
}

impl World {
    fn new() -> World {
        World {
            plants: [null_mut(); SLOTS],
            mpcs: [null_mut(); SLOTS],
            estimators: [null_mut(); SLOTS],
            violations: vec![],
            calls: 0,
        }
    }

    /// Checks the invariants of one call that wrote `outputs` (each only on success).
    fn check(&mut self, call: &str, status: DmpcStatus, outputs: &[&Buffer]) {
        self.calls += 1;
        let text = message();
        if status == DmpcStatus::DMPC_OK {
            if !text.is_empty() {
                self.violations
                    .push(format!("{call}: OK but the message is {text:?}"));
            }
            for out in outputs {
                if out.null_len.is_none() {
                    if let Some(i) = out.data.iter().position(|v| !v.is_finite()) {
                        self.violations.push(format!(
                            "{call}: OK with a non-finite output ({}[{i}] of {})",
                            out.data[i],
                            out.data.len()
                        ));
                    }
                }
            }
        } else {
            if text.is_empty() {
                self.violations
                    .push(format!("{call}: {status:?} without a message"));
            }
            if status == DmpcStatus::DMPC_ERROR_PANIC {
                self.violations.push(format!("{call}: panic: {text}"));
            }
            for out in outputs {
                if out.data.iter().any(|v| v.to_bits() != SENTINEL.to_bits()) {
                    self.violations
                        .push(format!("{call}: failed ({status:?}) but wrote an output"));
                }
            }
        }
    }

    fn dims(&self, slot: usize) -> DmpcDims {
        let mut d = DmpcDims::default();
        if unsafe { dmpc_plant_dims(self.plants[slot], &mut d) } != DmpcStatus::DMPC_OK {
            return DmpcDims::default();
        }
        d
    }

    fn nominal(&self, slot: usize, dims: DmpcDims) -> (Vec<f64>, Vec<f64>) {
        let mut u = vec![0.0; dims.nu];
        let mut theta = vec![0.0; dims.ntheta];
        unsafe {
            dmpc_plant_nominal_input(self.plants[slot], u.as_mut_ptr(), u.len());
            dmpc_plant_nominal_theta(self.plants[slot], theta.as_mut_ptr(), theta.len());
        }
        (u, theta)
    }

    fn state(&self, slot: usize, dims: DmpcDims) -> Vec<f64> {
        let mut x = vec![0.0; dims.nx];
        unsafe { dmpc_plant_get_state(self.plants[slot], x.as_mut_ptr(), x.len()) };
        x
    }

    fn run(&mut self, op: &Op) {
        let slot = |k: &u8| *k as usize % SLOTS;
        match op {
            Op::CreatePlant(k, spec) => {
                let k = slot(k);
                let mut p = null_mut();
                let status = match spec {
                    PlantSpec::Default(which) => {
                        // "swimmer" (256²) and "swimmer-small" (64²) are left out: seconds per
                        // call, too slow per case; the tiny swimmer configs cover that plant.
                        let name = ["ipf", "swimmer-large", "", "IPF "][*which as usize % 4];
                        let name = CString::new(name).unwrap();
                        unsafe { dmpc_plant_create_default(name.as_ptr(), &mut p) }
                    }
                    other => {
                        let mut bytes = other.config();
                        bytes.retain(|b| *b != 0);
                        let text = CString::new(bytes).unwrap();
                        unsafe { dmpc_plant_create(text.as_ptr(), &mut p) }
                    }
                };
                self.check("dmpc_plant_create", status, &[]);
                if status == DmpcStatus::DMPC_OK {
                    unsafe { dmpc_plant_free(self.plants[k]) };
                    self.plants[k] = p;
                } else if !p.is_null() {
                    self.violations
                        .push("dmpc_plant_create: failed but *out is not NULL".into());
                }
            }
            Op::ClonePlant(a, b) => {
                let (a, b) = (slot(a), slot(b));
                let mut p = null_mut();
                let status = unsafe { dmpc_plant_clone(self.plants[a], &mut p) };
                self.check("dmpc_plant_clone", status, &[]);
                if status == DmpcStatus::DMPC_OK {
                    unsafe { dmpc_plant_free(self.plants[b]) };
                    self.plants[b] = p;
                }
            }
            Op::FreePlant(k) => {
                let k = slot(k);
                unsafe { dmpc_plant_free(self.plants[k]) };
                self.plants[k] = null_mut();
            }
            Op::Dims(k) => {
                let mut d = DmpcDims::default();
                let status = unsafe { dmpc_plant_dims(self.plants[slot(k)], &mut d) };
                self.check("dmpc_plant_dims", status, &[]);
            }
            Op::Nominal(k, len) => {
                let k = slot(k);
                let d = self.dims(k);
                let mut u = output(*len, d.nu);
                let status =
                    unsafe { dmpc_plant_nominal_input(self.plants[k], u.mut_ptr(), u.len()) };
                self.check("dmpc_plant_nominal_input", status, &[&u]);
                let mut t = output(*len, d.ntheta);
                let status =
                    unsafe { dmpc_plant_nominal_theta(self.plants[k], t.mut_ptr(), t.len()) };
                self.check("dmpc_plant_nominal_theta", status, &[&t]);
            }
            Op::GetState(k, len) => {
                let k = slot(k);
                let d = self.dims(k);
                let mut x = output(*len, d.nx);
                let status = unsafe { dmpc_plant_get_state(self.plants[k], x.mut_ptr(), x.len()) };
                self.check("dmpc_plant_get_state", status, &[&x]);
            }
            Op::SetState(k, arr) => {
                let k = slot(k);
                let d = self.dims(k);
                let current = self.state(k, d);
                let x = input(arr, d.nx, &current);
                let status = unsafe { dmpc_plant_set_state(self.plants[k], x.ptr(), x.len()) };
                self.check("dmpc_plant_set_state", status, &[]);
            }
            Op::ResetState(k) => {
                let status = unsafe { dmpc_plant_reset_state(self.plants[slot(k)]) };
                self.check("dmpc_plant_reset_state", status, &[]);
            }
            Op::Step(k, u, theta, y) => {
                let k = slot(k);
                let d = self.dims(k);
                let (u0, t0) = self.nominal(k, d);
                let (u, theta) = (input(u, d.nu, &u0), input(theta, d.ntheta, &t0));
                let mut y = output(*y, d.ny);
                let status = unsafe {
                    dmpc_plant_step(
                        self.plants[k],
                        u.ptr(),
                        u.len(),
                        theta.ptr(),
                        theta.len(),
                        y.mut_ptr(),
                        y.len(),
                    )
                };
                self.check("dmpc_plant_step", status, &[&y]);
            }
            Op::Rollout {
                plant,
                steps,
                x0,
                u,
                theta,
                y,
                x_final,
            } => {
                let k = slot(plant);
                let d = self.dims(k);
                let steps = *steps as usize % 12 + 1;
                let (u0, t0) = self.nominal(k, d);
                let u0: Vec<f64> = (0..steps).flat_map(|_| u0.iter().copied()).collect();
                let x_start = self.state(k, d);
                let x0 = x0.as_ref().map(|a| input(a, d.nx, &x_start));
                let (u, theta) = (input(u, steps * d.nu, &u0), input(theta, d.ntheta, &t0));
                let mut y = output(*y, steps * d.ny);
                let mut xf = x_final.map_or(
                    Buffer {
                        data: vec![],
                        null_len: None,
                    },
                    |l| output(l, d.nx),
                );
                let status = unsafe {
                    dmpc_rollout(
                        self.plants[k],
                        x0.as_ref().map_or(null(), |b| b.ptr()),
                        x0.as_ref().map_or(0, |b| b.len()),
                        u.ptr(),
                        u.len(),
                        theta.ptr(),
                        theta.len(),
                        y.mut_ptr(),
                        y.len(),
                        xf.mut_ptr(),
                        xf.len(),
                    )
                };
                self.check("dmpc_rollout", status, &[&y, &xf]);
            }
            Op::Gradient {
                plant,
                steps,
                u,
                theta,
                y_bar,
                u_bar,
                theta_bar,
                x0_bar,
            } => {
                let k = slot(plant);
                let d = self.dims(k);
                let steps = *steps as usize % 12 + 1;
                let (u0, t0) = self.nominal(k, d);
                let u0: Vec<f64> = (0..steps).flat_map(|_| u0.iter().copied()).collect();
                let (u, theta) = (input(u, steps * d.nu, &u0), input(theta, d.ntheta, &t0));
                let y_bar = input(y_bar, steps * d.ny, &[]);
                let mut ub = output(*u_bar, steps * d.nu);
                let mut tb = output(*theta_bar, d.ntheta);
                let mut xb = output(*x0_bar, d.nx);
                let status = unsafe {
                    dmpc_gradient(
                        self.plants[k],
                        null(),
                        0,
                        u.ptr(),
                        u.len(),
                        theta.ptr(),
                        theta.len(),
                        y_bar.ptr(),
                        y_bar.len(),
                        null(),
                        0,
                        ub.mut_ptr(),
                        ub.len(),
                        tb.mut_ptr(),
                        tb.len(),
                        xb.mut_ptr(),
                        xb.len(),
                    )
                };
                self.check("dmpc_gradient", status, &[&ub, &tb, &xb]);
            }
            Op::Layout(k, len) => {
                let mut buf = vec![0 as c_char; *len as usize];
                let mut n = 0usize;
                let ptr = if buf.is_empty() {
                    null_mut()
                } else {
                    buf.as_mut_ptr()
                };
                let status = unsafe {
                    dmpc_plant_state_layout(self.plants[slot(k)], ptr, buf.len(), &mut n)
                };
                self.check("dmpc_plant_state_layout", status, &[]);
            }
            Op::CreateMpc(pk, mk, spec) => self.create_mpc(slot(pk), slot(mk), spec),
            Op::FreeMpc(k) => {
                let k = slot(k);
                unsafe { dmpc_mpc_free(self.mpcs[k]) };
                self.mpcs[k] = null_mut();
            }
            Op::MpcBounds(k, lo, hi, rate) => {
                let k = slot(k);
                let nu = self.plant_nu_for_mpc();
                let (lo, hi) = (input(lo, nu, &[]), input(hi, nu, &[]));
                let rate = rate.as_ref().map(|r| input(r, nu, &[]));
                let status = unsafe {
                    dmpc_mpc_set_bounds(
                        self.mpcs[k],
                        lo.ptr(),
                        hi.ptr(),
                        lo.len(),
                        rate.as_ref().map_or(null(), |r| r.ptr()),
                        rate.as_ref().map_or(0, |r| r.len()),
                    )
                };
                self.check("dmpc_mpc_set_bounds", status, &[]);
            }
            Op::MpcAddConstraint(k, behaviour, m) => {
                let m = match m % 5 {
                    0 => 0,
                    1 => 1,
                    2 => 3,
                    3 => (1 << 24) + 1,
                    _ => usize::MAX,
                };
                let code = HOSTILITIES
                    .iter()
                    .position(|h| std::mem::discriminant(h) == std::mem::discriminant(behaviour))
                    .expect("every behaviour is listed");
                let status = unsafe {
                    dmpc_mpc_add_constraint(
                        self.mpcs[slot(k)],
                        Some(hostile_constraint),
                        Some(hostile_constraint_vjp),
                        m,
                        code as *mut std::ffi::c_void,
                    )
                };
                self.check("dmpc_mpc_add_constraint", status, &[]);
            }
            Op::ConstrainedSolve(behaviour, m, solver) => {
                self.constrained_solve(*behaviour, 1 + *m as usize % 4, *solver as u32 % 3)
            }
            Op::MpcRates(k, rates) => {
                let rates = input(rates, self.plant_nu_for_mpc(), &[]);
                let status = unsafe {
                    dmpc_mpc_set_learning_rates(self.mpcs[slot(k)], rates.ptr(), rates.len())
                };
                self.check("dmpc_mpc_set_learning_rates", status, &[]);
            }
            Op::MpcLinearConstraintBounds(k, index, lower, upper) => {
                let status = unsafe {
                    dmpc_mpc_set_linear_constraint_bounds(
                        self.mpcs[slot(k)],
                        *index as usize % 4,
                        lower.value(),
                        upper.value(),
                    )
                };
                self.check("dmpc_mpc_set_linear_constraint_bounds", status, &[]);
            }
            Op::MpcPlanInformation(k, x, theta, horizon, plan, out) => {
                let d = self.dims(0);
                let (u0, t0) = self.nominal(0, d);
                let x_now = self.state(0, d);
                let x = x.as_ref().map(|a| input(a, d.nx, &x_now));
                let theta = input(theta, d.ntheta, &t0);
                let steps = *horizon as usize % 6 + 1;
                let nominal_plan: Vec<f64> = (0..steps).flat_map(|_| u0.iter().copied()).collect();
                let plan = input(plan, d.nu * steps, &nominal_plan);
                let mut info = output(*out, d.ntheta * d.ntheta);
                let status = unsafe {
                    dmpc_mpc_plan_information(
                        self.mpcs[slot(k)],
                        x.as_ref().map_or(null(), |b| b.ptr()),
                        x.as_ref().map_or(0, |b| b.len()),
                        theta.ptr(),
                        theta.len(),
                        plan.ptr(),
                        plan.len(),
                        info.mut_ptr(),
                        info.len(),
                    )
                };
                self.check("dmpc_mpc_plan_information", status, &[&info]);
            }
            Op::MpcExcitationPrior(k, term, prior, gram) => {
                let p = self.dims(0).ntheta;
                let prior = prior.as_ref().map(|a| {
                    let mut b = input(a, p * p, &[]);
                    if *gram && b.null_len.is_none() && b.data.len() == p * p {
                        let a = b.data.clone();
                        for i in 0..p {
                            for j in 0..p {
                                b.data[i * p + j] =
                                    (0..p).map(|r| a[r * p + i] * a[r * p + j]).sum();
                            }
                        }
                    }
                    b
                });
                let status = unsafe {
                    dmpc_mpc_set_excitation_prior(
                        self.mpcs[slot(k)],
                        *term as usize % 6,
                        prior.as_ref().map_or(null(), |b| b.ptr()),
                        prior.as_ref().map_or(0, |b| b.len()),
                    )
                };
                self.check("dmpc_mpc_set_excitation_prior", status, &[]);
            }
            Op::MpcSetPlan(k, horizon, plan) => {
                let k = slot(k);
                let plan = input(
                    plan,
                    self.plant_nu_for_mpc() * (*horizon as usize % 6 + 1),
                    &[],
                );
                let status = unsafe { dmpc_mpc_set_plan(self.mpcs[k], plan.ptr(), plan.len()) };
                self.check("dmpc_mpc_set_plan", status, &[]);
            }
            Op::MpcSolve(k, x, theta, u_prev, out) => {
                let k = slot(k);
                // The controller was made from plant slot 0's kind (see create_mpc): use its
                // current dims and state as the natural lengths.
                let d = self.dims(0);
                let (u0, t0) = self.nominal(0, d);
                let x_now = self.state(0, d);
                let x = x.as_ref().map(|a| input(a, d.nx, &x_now));
                let (theta, u_prev) = (input(theta, d.ntheta, &t0), input(u_prev, d.nu, &u0));
                let mut u_apply = output(*out, d.nu);
                let mut info = DmpcSolveInfo {
                    struct_size: std::mem::size_of::<DmpcSolveInfo>(),
                    status: DmpcSolveStatus::DMPC_SOLVE_CONVERGED,
                    iterations: 0,
                    loss_evaluations: 0,
                    gradient_evaluations: 0,
                    final_loss: 0.0,
                    optimality: 0.0,
                    solve_time_s: 0.0,
                    max_constraint_violation: 0.0,
                };
                let status = unsafe {
                    dmpc_mpc_solve(
                        self.mpcs[k],
                        x.as_ref().map_or(null(), |b| b.ptr()),
                        x.as_ref().map_or(0, |b| b.len()),
                        theta.ptr(),
                        theta.len(),
                        u_prev.ptr(),
                        u_prev.len(),
                        u_apply.mut_ptr(),
                        u_apply.len(),
                        &mut info,
                    )
                };
                self.check("dmpc_mpc_solve", status, &[&u_apply]);
            }
            Op::MpcPlan(k, len) => {
                let k = slot(k);
                let d = self.dims(0);
                let mut plan = output(*len, d.nu * 3);
                let status = unsafe { dmpc_mpc_plan(self.mpcs[k], plan.mut_ptr(), plan.len()) };
                self.check("dmpc_mpc_plan", status, &[&plan]);
            }
            Op::MpcPredicted(k, len) => {
                let k = slot(k);
                let d = self.dims(0);
                let mut outputs = output(*len, d.ny * 3);
                let status = unsafe {
                    dmpc_mpc_predicted_outputs(self.mpcs[k], outputs.mut_ptr(), outputs.len())
                };
                self.check("dmpc_mpc_predicted_outputs", status, &[&outputs]);
            }
            Op::MpcHistory(k, len) => {
                let mut buf = output(Len::Exact, *len as usize % 8);
                let mut n = 0usize;
                let status = unsafe {
                    dmpc_mpc_loss_history(self.mpcs[slot(k)], buf.mut_ptr(), buf.len(), &mut n)
                };
                self.check("dmpc_mpc_loss_history", status, &[]);
            }
            Op::CreateEstimator(pk, ek, spec) => self.create_estimator(slot(pk), slot(ek), spec),
            Op::FreeEstimator(k) => {
                let k = slot(k);
                unsafe { dmpc_estimator_free(self.estimators[k]) };
                self.estimators[k] = null_mut();
            }
            Op::EstimatorBounds(k, lo, hi) => {
                let n = self.dims(0).ntheta;
                let (lo, hi) = (input(lo, n, &[]), input(hi, n, &[]));
                let status = unsafe {
                    dmpc_estimator_set_bounds(
                        self.estimators[slot(k)],
                        lo.ptr(),
                        hi.ptr(),
                        lo.len(),
                    )
                };
                self.check("dmpc_estimator_set_bounds", status, &[]);
            }
            Op::EstimatorPrior(k, bar, lambda) => {
                let bar = input(bar, self.dims(0).ntheta, &[]);
                let status = unsafe {
                    dmpc_estimator_set_prior(
                        self.estimators[slot(k)],
                        bar.ptr(),
                        bar.len(),
                        lambda.value(),
                    )
                };
                self.check("dmpc_estimator_set_prior", status, &[]);
            }
            Op::EstimatorWeights(k, w) => {
                let w = input(w, self.dims(0).ny, &[]);
                let status = unsafe {
                    dmpc_estimator_set_output_weights(self.estimators[slot(k)], w.ptr(), w.len())
                };
                self.check("dmpc_estimator_set_output_weights", status, &[]);
            }
            Op::Reparameterize(k, kinds, scales) => {
                let kinds: Vec<u32> = kinds.iter().take(6).map(|k| *k as u32 % 4).collect();
                let scales = scales.as_ref().map(|s| input(s, kinds.len(), &[]));
                let status = unsafe {
                    dmpc_estimator_set_reparameterization(
                        self.estimators[slot(k)],
                        if kinds.is_empty() {
                            null()
                        } else {
                            kinds.as_ptr()
                        },
                        kinds.len(),
                        scales.as_ref().map_or(null(), |s| s.ptr()),
                        scales.as_ref().map_or(0, |s| s.len()),
                    )
                };
                self.check("dmpc_estimator_set_reparameterization", status, &[]);
            }
            Op::Push(k, x, u, y) => {
                let d = self.dims(0);
                let (u0, _) = self.nominal(0, d);
                let x_now = self.state(0, d);
                let x = x.as_ref().map(|a| input(a, d.nx, &x_now));
                let (u, y) = (input(u, d.nu, &u0), input(y, d.ny, &[]));
                let status = unsafe {
                    dmpc_estimator_push(
                        self.estimators[slot(k)],
                        x.as_ref().map_or(null(), |b| b.ptr()),
                        x.as_ref().map_or(0, |b| b.len()),
                        u.ptr(),
                        u.len(),
                        y.ptr(),
                        y.len(),
                    )
                };
                self.check("dmpc_estimator_push", status, &[]);
            }
            Op::Estimate(k, theta) => {
                let d = self.dims(0);
                let (_, t0) = self.nominal(0, d);
                let mut theta = input(theta, d.ntheta, &t0);
                let before = theta.data.clone();
                let status = unsafe {
                    dmpc_estimate_theta(
                        self.estimators[slot(k)],
                        theta.mut_ptr(),
                        theta.len(),
                        null_mut(),
                    )
                };
                // theta is in/out: on failure it must keep the caller's guess.
                self.check("dmpc_estimate_theta", status, &[]);
                if status == DmpcStatus::DMPC_OK {
                    if theta.data.iter().any(|v| !v.is_finite()) {
                        self.violations
                            .push("dmpc_estimate_theta: OK with a non-finite estimate".into());
                    }
                } else if theta
                    .data
                    .iter()
                    .zip(&before)
                    .any(|(a, b)| a.to_bits() != b.to_bits())
                {
                    self.violations
                        .push("dmpc_estimate_theta: failed but changed theta".into());
                }
            }
            Op::StandardErrors(k, theta, se) => {
                let d = self.dims(0);
                let (_, t0) = self.nominal(0, d);
                let theta = input(theta, d.ntheta, &t0);
                let mut se = output(*se, d.ntheta);
                let status = unsafe {
                    dmpc_estimator_standard_errors(
                        self.estimators[slot(k)],
                        theta.ptr(),
                        theta.len(),
                        se.mut_ptr(),
                        se.len(),
                    )
                };
                self.check("dmpc_estimator_standard_errors", status, &[&se]);
            }
            Op::PushMasked(k, x, u, y, mask) => {
                let d = self.dims(0);
                let (u0, _) = self.nominal(0, d);
                let x_now = self.state(0, d);
                let x = x.as_ref().map(|a| input(a, d.nx, &x_now));
                let (u, y) = (input(u, d.nu, &u0), input(y, d.ny, &[]));
                let mask: Vec<u8> = mask.iter().take(d.ny + 1).copied().collect();
                let status = unsafe {
                    dmpc_estimator_push_masked(
                        self.estimators[slot(k)],
                        x.as_ref().map_or(null(), |b| b.ptr()),
                        x.as_ref().map_or(0, |b| b.len()),
                        u.ptr(),
                        u.len(),
                        y.ptr(),
                        y.len(),
                        if mask.is_empty() {
                            null()
                        } else {
                            mask.as_ptr()
                        },
                        mask.len(),
                    )
                };
                self.check("dmpc_estimator_push_masked", status, &[]);
            }
            Op::Snapshot {
                from,
                to,
                estimator,
                into_estimator,
                mutation,
            } => self.snapshot(slot(from), slot(to), *estimator, *into_estimator, mutation),
            Op::Information(k, theta, info) => {
                let d = self.dims(0);
                let (_, t0) = self.nominal(0, d);
                let theta = input(theta, d.ntheta, &t0);
                let mut info = output(*info, d.ntheta * d.ntheta);
                let status = unsafe {
                    dmpc_estimator_information(
                        self.estimators[slot(k)],
                        theta.ptr(),
                        theta.len(),
                        info.mut_ptr(),
                        info.len(),
                    )
                };
                self.check("dmpc_estimator_information", status, &[&info]);
            }
            Op::Diagnostics(k, theta, eig, se, corr) => {
                let d = self.dims(0);
                let (_, t0) = self.nominal(0, d);
                let theta = input(theta, d.ntheta, &t0);
                let mut eig = output(*eig, d.ntheta);
                let mut se = output(*se, d.ntheta);
                let mut corr = output(*corr, d.ntheta * d.ntheta);
                let mut out = DmpcIdentifiability {
                    struct_size: std::mem::size_of::<DmpcIdentifiability>(),
                    ntheta: 0,
                    rank: 0,
                    residual_count: 0,
                    min_eigenvalue: SENTINEL,
                    max_eigenvalue: SENTINEL,
                    reciprocal_condition: SENTINEL,
                    reciprocal_condition_phi: SENTINEL,
                    sigma2: SENTINEL,
                };
                let status = unsafe {
                    dmpc_estimator_diagnostics(
                        self.estimators[slot(k)],
                        theta.ptr(),
                        theta.len(),
                        &mut out,
                        eig.mut_ptr(),
                        eig.len(),
                        se.mut_ptr(),
                        se.len(),
                        corr.mut_ptr(),
                        corr.len(),
                    )
                };
                let scalars = Buffer {
                    data: vec![
                        out.min_eigenvalue,
                        out.max_eigenvalue,
                        out.reciprocal_condition,
                        out.reciprocal_condition_phi,
                        out.sigma2,
                    ],
                    null_len: None,
                };
                // On failure the struct must be untouched (its doubles stay SENTINEL).
                self.check(
                    "dmpc_estimator_diagnostics",
                    status,
                    &[&eig, &se, &corr, &scalars],
                );
            }
            Op::StatusString(code) => {
                let name = unsafe { std::ffi::CStr::from_ptr(dmpc_status_string(*code)) };
                if name.to_bytes().is_empty() {
                    self.violations
                        .push(format!("dmpc_status_string({code}) is empty"));
                }
            }
        }
    }

    /// A saved blob (size query, then the copy), or None when the save failed.
    fn save(&mut self, k: usize, estimator: bool) -> Option<Vec<u8>> {
        let (mut n, mut written) = (0usize, 0usize);
        let (e, m) = (self.estimators[k], self.mpcs[k]);
        let call = |buf: *mut u8, cap: usize, out: *mut usize| unsafe {
            if estimator {
                dmpc_estimator_save(e, buf, cap, out)
            } else {
                dmpc_mpc_save(m, buf, cap, out)
            }
        };
        let status = call(null_mut(), 0, &mut n);
        let name = if estimator {
            "dmpc_estimator_save"
        } else {
            "dmpc_mpc_save"
        };
        self.check(name, status, &[]);
        if status != DmpcStatus::DMPC_OK {
            return None;
        }
        let mut blob = vec![0u8; n];
        let status = call(blob.as_mut_ptr(), n, &mut written);
        self.check(name, status, &[]);
        if status != DmpcStatus::DMPC_OK || written != n {
            self.violations.push(format!(
                "{name}: the size query said {n}, the save gave {status:?}, {written}"
            ));
            return None;
        }
        Some(blob)
    }

    fn snapshot(
        &mut self,
        from: usize,
        to: usize,
        estimator: bool,
        into_estimator: bool,
        mutation: &BlobMutation,
    ) {
        let Some(mut blob) = self.save(from, estimator) else {
            return;
        };
        let intact = match mutation {
            BlobMutation::Intact => true,
            BlobMutation::Truncate(k) => {
                blob.truncate(*k as usize % blob.len().max(1));
                false
            }
            BlobMutation::Flip(i, bit) => {
                let i = *i as usize % blob.len().max(1);
                if let Some(b) = blob.get_mut(i) {
                    *b ^= 1 << (bit % 8);
                }
                blob.is_empty()
            }
            BlobMutation::Append(b) => {
                blob.push(*b);
                false
            }
            BlobMutation::Random(bytes) => {
                blob = bytes.clone();
                false
            }
        };
        let before = self.save(to, into_estimator);
        let name = if into_estimator {
            "dmpc_estimator_restore"
        } else {
            "dmpc_mpc_restore"
        };
        let status = unsafe {
            if into_estimator {
                dmpc_estimator_restore(self.estimators[to], blob.as_ptr(), blob.len())
            } else {
                dmpc_mpc_restore(self.mpcs[to], blob.as_ptr(), blob.len())
            }
        };
        self.check(name, status, &[]);
        let same_object = from == to && estimator == into_estimator;
        if status == DmpcStatus::DMPC_OK && !intact {
            self.violations
                .push(format!("{name}: a {mutation:?} blob was accepted"));
        }
        if status != DmpcStatus::DMPC_OK {
            if same_object && intact {
                self.violations.push(format!(
                    "{name}: its own intact blob was refused: {}",
                    message()
                ));
            }
            if self.save(to, into_estimator) != before {
                self.violations
                    .push(format!("{name}: a refused restore changed the object"));
            }
        }
    }

    fn plant_nu_for_mpc(&self) -> usize {
        self.dims(0).nu
    }

    fn constrained_solve(&mut self, behaviour: Hostility, m: usize, solver: u32) {
        let config = CString::new(LINEAR_BASE).unwrap();
        let mut plant = null_mut();
        let status = unsafe { dmpc_plant_create(config.as_ptr(), &mut plant) };
        self.check("dmpc_plant_create", status, &[]);
        let mut o = std::mem::MaybeUninit::<DmpcMpcOptions>::uninit();
        unsafe { dmpc_mpc_options_default(o.as_mut_ptr()) };
        let mut o = unsafe { o.assume_init() };
        o.horizon = 3;
        o.solver = solver;
        o.max_iterations = 8;
        o.max_outer_iterations = 3;
        let objective =
            CString::new(r#"{"terms": [{"type": "track", "outputs": [0], "reference": [0.5]}]}"#)
                .unwrap();
        let mut mpc = null_mut();
        let status = unsafe { dmpc_mpc_create(plant, &o, objective.as_ptr(), &mut mpc) };
        self.check("dmpc_mpc_create", status, &[]);
        let code = HOSTILITIES
            .iter()
            .position(|h| std::mem::discriminant(h) == std::mem::discriminant(&behaviour))
            .expect("every behaviour is listed");
        let status = unsafe {
            dmpc_mpc_add_constraint(
                mpc,
                Some(hostile_constraint),
                Some(hostile_constraint_vjp),
                m,
                code as *mut std::ffi::c_void,
            )
        };
        self.check("dmpc_mpc_add_constraint", status, &[]);
        let (x, theta, u_prev) = ([0.1, 0.0], [0.3, 0.0], [0.0]);
        let mut u_apply = output(Len::Exact, 1);
        let mut info = DmpcSolveInfo {
            struct_size: std::mem::size_of::<DmpcSolveInfo>(),
            status: DmpcSolveStatus::DMPC_SOLVE_CONVERGED,
            iterations: 0,
            loss_evaluations: 0,
            gradient_evaluations: 0,
            final_loss: 0.0,
            optimality: 0.0,
            solve_time_s: 0.0,
            max_constraint_violation: 0.0,
        };
        let status = unsafe {
            dmpc_mpc_solve(
                mpc,
                x.as_ptr(),
                x.len(),
                theta.as_ptr(),
                theta.len(),
                u_prev.as_ptr(),
                u_prev.len(),
                u_apply.mut_ptr(),
                u_apply.len(),
                &mut info,
            )
        };
        self.check("dmpc_mpc_solve", status, &[&u_apply]);
        unsafe {
            dmpc_mpc_free(mpc);
            dmpc_plant_free(plant);
        }
    }

    fn create_mpc(&mut self, pk: usize, mk: usize, spec: &MpcSpec) {
        let mut o = std::mem::MaybeUninit::<DmpcMpcOptions>::uninit();
        unsafe { dmpc_mpc_options_default(o.as_mut_ptr()) };
        let mut o = unsafe { o.assume_init() };
        o.horizon = match spec.horizon {
            HorizonPick::Small(h) => h as usize % 6 + 1,
            HorizonPick::Zero => 0,
            HorizonPick::Absurd(k) => {
                [1usize << 40, usize::MAX, 1_000_001, 1 << 62][k as usize % 4]
            }
        };
        o.solver = spec.solver as u32 % 4;
        // Bounded work per case: absurd iteration counts would be a legitimate, slow solve.
        o.max_iterations = spec.iterations as usize % 12;
        o.learning_rate = spec.learning_rate.value();
        o.checkpoint_states = spec.checkpoint_states as usize % 6;
        o.warm_start = spec.warm_start as u32;
        o.max_outer_iterations = 3;
        if let Some(t) = spec.time_limit {
            o.time_limit_s = t.value();
        }
        o.struct_size = match spec.struct_size % 8 {
            0 => std::mem::offset_of!(DmpcMpcOptions, time_limit_s),
            1 => o.struct_size + 8,
            2 => spec.struct_size as usize,
            _ => o.struct_size,
        };
        let text = spec.objective.text().map(|mut b| {
            b.retain(|c| *c != 0);
            CString::new(b).unwrap()
        });
        let mut m = null_mut();
        let status = unsafe {
            dmpc_mpc_create(
                self.plants[pk],
                if spec.null_options { null() } else { &o },
                text.as_ref().map_or(null(), |t| t.as_ptr()),
                &mut m,
            )
        };
        self.check("dmpc_mpc_create", status, &[]);
        if status == DmpcStatus::DMPC_OK {
            if pk != 0 || spec.null_options {
                // Keep the rule "controllers come from plant slot 0" (solve uses its dims):
                // others are created and freed at once.
                unsafe { dmpc_mpc_free(m) };
            } else {
                unsafe { dmpc_mpc_free(self.mpcs[mk]) };
                self.mpcs[mk] = m;
            }
        }
    }

    fn create_estimator(&mut self, pk: usize, ek: usize, spec: &EstimatorSpec) {
        let mut o = std::mem::MaybeUninit::<DmpcEstimatorOptions>::uninit();
        unsafe { dmpc_estimator_options_default(o.as_mut_ptr()) };
        let mut o = unsafe { o.assume_init() };
        o.window = spec.window as usize % 5;
        o.capacity = match spec.capacity {
            Count::Typical => 8,
            c => c.json(8, 16, 10_000_000).as_u64().unwrap_or(8) as usize,
        };
        o.solver = spec.solver as u32 % 4;
        o.max_iterations = spec.iterations as usize % 12;
        o.learning_rate = spec.learning_rate.value();
        o.output_scale = spec.output_scale.value();
        if let Some(t) = spec.time_limit {
            o.time_limit_s = t.value();
        }
        o.struct_size = match spec.struct_size % 8 {
            0 => std::mem::offset_of!(DmpcEstimatorOptions, time_limit_s),
            1 => o.struct_size + 8,
            2 => spec.struct_size as usize,
            _ => o.struct_size,
        };
        let mut e = null_mut();
        let status = unsafe { dmpc_estimator_create(self.plants[pk], &o, &mut e) };
        self.check("dmpc_estimator_create", status, &[]);
        if status == DmpcStatus::DMPC_OK {
            if pk != 0 {
                unsafe { dmpc_estimator_free(e) };
            } else {
                unsafe { dmpc_estimator_free(self.estimators[ek]) };
                self.estimators[ek] = e;
            }
        }
    }
}

/// Runs one case in this process; returns its violations.
fn run_case(case: &Case) -> (Vec<String>, usize) {
    let mut world = World::new();
    for op in case.ops.iter().take(24) {
        world.run(op);
    }
    (std::mem::take(&mut world.violations), world.calls)
}

// ------------------------------------------------------------------------------------------
// Driver: batches in child processes, so an abort or a hang is a reported failure.

fn child(seed: u64, first: u64, count: u64) {
    let stdout = std::io::stdout();
    for case in first..first + count {
        {
            let mut out = stdout.lock();
            writeln!(out, "start {case}").unwrap();
            out.flush().unwrap();
        }
        let (violations, calls) = run_case(&make_case(seed, case));
        let mut out = stdout.lock();
        for v in violations {
            writeln!(out, "violation {case} {}", v.replace('\n', " ")).unwrap();
        }
        writeln!(out, "done {case} {calls}").unwrap();
        out.flush().unwrap();
    }
}

struct Totals {
    cases: u64,
    calls: u64,
    violations: Vec<(u64, String)>,
    crashes: Vec<(u64, String)>,
}

/// Runs cases `first..first+count` in a child; returns the next case to run.
fn batch(exe: &std::path::Path, seed: u64, first: u64, count: u64, totals: &mut Totals) -> u64 {
    let mut child = Command::new(exe)
        .args([
            "--child",
            &seed.to_string(),
            &first.to_string(),
            &count.to_string(),
        ])
        .env("RUST_BACKTRACE", "0")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn the fuzz child");
    let stdout = child.stdout.take().unwrap();
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(|l| l.ok()) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let err_thread = std::thread::spawn(move || {
        let mut text = String::new();
        for line in BufReader::new(stderr).lines().map_while(|l| l.ok()) {
            if text.len() < 4000 {
                text.push_str(&line);
                text.push('\n');
            }
        }
        text
    });
    let mut running: Option<u64> = None;
    let mut started = Instant::now();
    let mut next = first + count;
    loop {
        match rx.recv_timeout(Duration::from_millis(200)) {
            Ok(line) => {
                let mut words = line.splitn(3, ' ');
                let (what, case) = (words.next().unwrap_or(""), words.next().unwrap_or("0"));
                let case: u64 = case.parse().unwrap_or(0);
                match what {
                    "start" => {
                        running = Some(case);
                        started = Instant::now();
                    }
                    "violation" => totals
                        .violations
                        .push((case, words.next().unwrap_or("").to_string())),
                    "done" => {
                        running = None;
                        totals.cases += 1;
                        totals.calls += words.next().and_then(|n| n.parse().ok()).unwrap_or(0);
                    }
                    _ => {}
                }
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {
                if let Some(case) = running {
                    if started.elapsed() > CASE_LIMIT {
                        let _ = child.kill();
                        let _ = child.wait();
                        totals
                            .crashes
                            .push((case, format!("hang: no answer within {CASE_LIMIT:?}")));
                        totals.cases += 1;
                        next = case + 1;
                        break;
                    }
                }
            }
            Err(mpsc::RecvTimeoutError::Disconnected) => {
                let status = child.wait().expect("wait for the fuzz child");
                if let Some(case) = running {
                    let stderr = err_thread.join().unwrap_or_default();
                    totals
                        .crashes
                        .push((case, format!("child died ({status}): {}", stderr.trim())));
                    totals.cases += 1;
                    next = case + 1;
                } else if !status.success() {
                    totals
                        .crashes
                        .push((first, format!("child failed ({status})")));
                }
                break;
            }
        }
    }
    next
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let arg = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .map(|v| {
                v.parse::<u64>()
                    .unwrap_or_else(|_| panic!("{name} takes a number"))
            })
    };
    if args.get(1).map(String::as_str) == Some("--child") {
        let n = |i: usize| args[i].parse::<u64>().expect("--child SEED FIRST COUNT");
        child(n(2), n(3), n(4));
        return;
    }
    if args.get(1).map(String::as_str) == Some("--show") {
        let n = |i: usize| args[i].parse::<u64>().expect("--show SEED CASE");
        let case = make_case(n(2), n(3));
        println!("{case:#?}");
        let (violations, calls) = run_case(&case);
        println!("{calls} calls, violations: {violations:#?}");
        return;
    }
    let seconds = arg("--seconds").unwrap_or(120);
    let seed = arg("--seed").unwrap_or(0x5eed);
    let jobs = arg("--jobs").unwrap_or(1).max(1);
    let batch_size = arg("--batch").unwrap_or(500);
    let exe = std::env::current_exe().expect("own path");
    let deadline = Instant::now() + Duration::from_secs(seconds);
    let t0 = Instant::now();
    // Each job owns an interleaved range of case numbers, so runs are reproducible by seed.
    let (tx, rx) = mpsc::channel();
    for job in 0..jobs {
        let (tx, exe) = (tx.clone(), exe.clone());
        std::thread::spawn(move || {
            let mut totals = Totals {
                cases: 0,
                calls: 0,
                violations: vec![],
                crashes: vec![],
            };
            let mut next = job * (1 << 40);
            while Instant::now() < deadline {
                next = batch(&exe, seed, next, batch_size, &mut totals);
            }
            tx.send(totals).unwrap();
        });
    }
    drop(tx);
    let mut all = Totals {
        cases: 0,
        calls: 0,
        violations: vec![],
        crashes: vec![],
    };
    for t in rx {
        all.cases += t.cases;
        all.calls += t.calls;
        all.violations.extend(t.violations);
        all.crashes.extend(t.crashes);
    }
    println!(
        "fuzz_abi: seed {seed}, {} cases, {} calls in {:.1} s ({jobs} jobs): {} violations, {} \
         crashes/hangs",
        all.cases,
        all.calls,
        t0.elapsed().as_secs_f64(),
        all.violations.len(),
        all.crashes.len()
    );
    for (case, v) in all.violations.iter().take(50) {
        println!("  VIOLATION case {case}: {v}   (replay: fuzz_abi --show {seed} {case})");
    }
    for (case, c) in all.crashes.iter().take(50) {
        println!("  CRASH case {case}: {c}   (replay: fuzz_abi --show {seed} {case})");
    }
    if !all.violations.is_empty() || !all.crashes.is_empty() {
        std::process::exit(1);
    }
}
