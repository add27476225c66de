//! The MPC objective J(y_{0..N-1}, u_{0..N-1}; u_prev) as a weighted sum of terms (SPEC §1,
//! paper eqs. 20–22 and 25). Outputs are first multiplied by `output_scale` (the IPF experiment
//! works in mm while the plant speaks metres); every term sees the scaled outputs ỹ = s ∘ y.
//! References and bounds are written in the plant's own output units (SPEC §2) and scaled the
//! same way when the objective is parsed (r = s ∘ r_plant, b = s ∘ b_plant), so `output_scale`
//! only conditions the loss: it never moves the set point or the limit.
//!
//! - `track`:    (1/N) Σ_k ‖ỹ_k[o] − r‖²            (eq. 20)
//! - `terminal`: ‖ỹ_{N−1}[o] − r‖²
//! - `smooth`:   ‖u_0 − u_prev‖² + Σ_{k≥1} ‖u_k − u_{k−1}‖²   (eq. 21)
//! - `soft_upper` / `soft_lower`: Σ_k ‖max(0, ±(ỹ_k[o] − b))‖²   (eq. 22)
//! - `ratio`:    ∓(1/N) Σ_k ỹ_k[num] / ỹ_k[den]   (eq. 25; minus when maximising)
//! - `custom`:   a callback returning its loss and gradients.
//! - `excitation`: −w log det(F₀ + ε I + Σ_k J_kᵀ R J_k) (or λ_min, trace), J_k = ∂ỹ_k/∂θ along
//!   the plan, F₀ an optional prior information set at run time
//!   ([`Objective::set_excitation_prior`]; 0 by default). It needs the plant and θ̂, so the objective only parses it and the MPC evaluates it
//!   ([`crate::control::excitation`]); here it contributes 0.
//!
//! The paper's generic constraints g(x, u) ≤ 0 (eq. 5e) are not part of J. They form one list,
//! in this order (the order of the multipliers and of [`Evaluation::constraint_values`]):
//! - hard output bounds, the `hard_upper` / `hard_lower` terms: g = ±(ỹ_k[o] − b) at every
//!   stage, in the scaled output units;
//! - linear constraints, the JSON `constraints` array: a_y·y_k + a_u·u_k ≤ upper (and/or
//!   ≥ lower) at each listed stage k, in the plant's own units (y unscaled, like references and
//!   bounds), g = a·z − upper and g = lower − a·z;
//! - constraint callbacks ([`ConstraintFunction`]): m values g(Y, U) over the whole horizon, Y
//!   the plant's unscaled outputs, with their VJP.
//!
//! The MPC enforces them by an augmented Lagrangian, for which the objective adds
//! Σ (ρ/2) [max(0, g + λ/ρ)² − (λ/ρ)²] with the multipliers λ and penalty ρ the MPC sets; its
//! gradient is Σ ρ max(0, g + λ/ρ) ∇g, which a callback supplies as the VJP of g with the
//! cotangent ρ max(0, g + λ/ρ).

use nalgebra::DMatrix;
use serde_json::Value;

use crate::control::excitation::{ExcitationSpec, ExcitationVariant};
use crate::control::mpc::MAX_HORIZON;
use crate::core::config::{f64_array, parse_json, ConfigObject};
use crate::core::snapshot::{malformed, Fingerprint, Reader, Writer};
use crate::error::{Error, Result};
use crate::optim::qp::Constraint;

/// A user-supplied term. `y` are the scaled outputs (N × ny), `u` the plan (N × nu); the term
/// writes its gradients into the zeroed `y_bar` and `u_bar` and returns its loss.
pub trait CustomTerm: Send {
    fn evaluate(
        &mut self,
        y: &[f64],
        u: &[f64],
        horizon: usize,
        y_bar: &mut [f64],
        u_bar: &mut [f64],
    ) -> Result<f64>;
}

/// A user-supplied constraint g(Y, U) ≤ 0 over the whole horizon (paper eq. 5e): `y` are the
/// plant's unscaled outputs (N × ny), `u` the plan (N × nu).
pub trait ConstraintFunction: Send {
    /// m, the number of constraint values (fixed for the constraint's life).
    fn count(&self) -> usize;

    /// Writes g(Y, U) (m values, ≤ 0 where satisfied) into `g`.
    fn value(&mut self, y: &[f64], u: &[f64], horizon: usize, g: &mut [f64]) -> Result<()>;

    /// Given λ (m values), writes ∂(λ·g)/∂Y into `y_bar` and ∂(λ·g)/∂U into `u_bar` (both
    /// zeroed on entry).
    fn vjp(
        &mut self,
        y: &[f64],
        u: &[f64],
        horizon: usize,
        lambda: &[f64],
        y_bar: &mut [f64],
        u_bar: &mut [f64],
    ) -> Result<()>;
}

/// Which stages of the horizon a linear constraint holds at.
#[derive(Debug, Clone, PartialEq)]
enum Stages {
    All,
    Listed(Vec<usize>),
}

/// lower ≤ a_y·y_k + a_u·u_k ≤ upper at the listed stages, in the plant's units.
struct LinearConstraint {
    a_y: Vec<f64>,
    a_u: Vec<f64>,
    lower: Option<f64>,
    upper: Option<f64>,
    stages: Stages,
}

impl LinearConstraint {
    fn sides(&self) -> usize {
        self.lower.is_some() as usize + self.upper.is_some() as usize
    }

    /// No output part: linear in the plan, so a solver over a polytope can hold it exactly.
    fn is_input_only(&self) -> bool {
        self.a_y.iter().all(|a| *a == 0.0)
    }

    fn stage(&self, i: usize) -> usize {
        match &self.stages {
            Stages::All => i,
            Stages::Listed(stages) => stages[i],
        }
    }

    fn stage_count(&self, horizon: usize) -> usize {
        match &self.stages {
            Stages::All => horizon,
            Stages::Listed(k) => k.len(),
        }
    }
}

enum Term {
    Track {
        outputs: Vec<usize>,
        reference: Vec<f64>,
    },
    Terminal {
        outputs: Vec<usize>,
        reference: Vec<f64>,
    },
    Smooth,
    SoftUpper {
        outputs: Vec<usize>,
        bound: Vec<f64>,
    },
    SoftLower {
        outputs: Vec<usize>,
        bound: Vec<f64>,
    },
    Ratio {
        num: usize,
        den: usize,
        maximize: bool,
    },
    Custom(Box<dyn CustomTerm>),
    /// Evaluated by the MPC, which has the plant and θ̂.
    Excitation(ExcitationSpec),
}

/// A hard output constraint sign·(ỹ_k[o] − b) ≤ 0 for every stage k and listed output o.
struct HardConstraint {
    outputs: Vec<usize>,
    bound: Vec<f64>,
    sign: f64,
}

/// Where term number i of the objective lives: hard constraints are kept apart from the
/// weighted terms, so the JSON position needs this map.
#[derive(Debug, Clone, Copy)]
enum Entry {
    Term(usize),
    Constraint(usize),
}

/// The weighted sum of terms.
pub struct Objective {
    ny: usize,
    nu: usize,
    output_scale: Vec<f64>,
    terms: Vec<(f64, Term)>,
    constraints: Vec<HardConstraint>,
    /// The JSON `constraints`, after the hard output bounds in the constraint list.
    linear_constraints: Vec<LinearConstraint>,
    /// Whether the input-only linear constraints are the solver's (rows of its polytope, see
    /// [`Objective::input_constraint_rows`]) rather than the augmented Lagrangian's: then they
    /// are left out of the constraint list.
    input_constraints_in_polytope: bool,
    /// Constraint callbacks, last in the constraint list, in the order they were added.
    constraint_functions: Vec<Box<dyn ConstraintFunction>>,
    /// What each term index names, in the order of the JSON `terms` array, custom terms after:
    /// the index operators use to move a set point or a weight at run time.
    entries: Vec<Entry>,
    /// Augmented-Lagrangian multipliers, one per (constraint, stage, output), and the penalty ρ.
    multipliers: Vec<f64>,
    penalty: f64,
    /// Scratch: scaled outputs and their cotangent, sized on first use.
    y_scaled: Vec<f64>,
    y_scaled_bar: Vec<f64>,
    custom_y_bar: Vec<f64>,
    custom_u_bar: Vec<f64>,
    /// Scratch for the constraint callbacks' values and cotangents λ̃ = ρ max(0, g + λ/ρ).
    constraint_g: Vec<f64>,
    constraint_lambda: Vec<f64>,
}

/// The value of an objective and its gradients.
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluation {
    /// J plus the augmented-Lagrangian terms of the hard constraints (if any).
    pub loss: f64,
    /// The loss of each term (weighted), in order.
    pub terms: Vec<f64>,
    /// g for every constraint instance (≤ 0 when satisfied), in multiplier order: hard output
    /// bounds, linear constraints, constraint callbacks.
    pub constraint_values: Vec<f64>,
}

fn outputs_list(obj: &mut ConfigObject, ny: usize) -> Result<Vec<usize>> {
    let path = obj.key_path("outputs");
    match obj.value("outputs") {
        None => Err(Error::Config(format!("{path}: required key is missing"))),
        Some(Value::String(s)) if s == "all" => Ok((0..ny).collect()),
        Some(v @ Value::Array(_)) => {
            let indices = f64_array(&path, v)?;
            indices
                .iter()
                .enumerate()
                .map(|(i, &x)| {
                    if x.fract() != 0.0 || x < 0.0 || x as usize >= ny {
                        Err(Error::Config(format!(
                            "{path}[{i}]: output index {x} is out of range (the plant has {ny} outputs)"
                        )))
                    } else {
                        Ok(x as usize)
                    }
                })
                .collect()
        }
        Some(other) => Err(Error::Config(format!(
            "{path}: expected \"all\" or an array of output indices, got {other}"
        ))),
    }
}

/// A number (broadcast) or one value per listed output.
fn per_output(obj: &mut ConfigObject, key: &'static str, count: usize) -> Result<Vec<f64>> {
    let path = obj.key_path(key);
    let v = obj
        .value(key)
        .ok_or_else(|| Error::Config(format!("{path}: required key is missing")))?;
    if let Some(x) = v.as_f64() {
        return Ok(vec![x; count]);
    }
    let values = f64_array(&path, v)?;
    if values.len() != count {
        return Err(Error::Config(format!(
            "{path}: has {} values, expected 1 or {count} (one per output)",
            values.len()
        )));
    }
    Ok(values)
}

/// A per-output `reference`/`bound` written in the plant's output units, converted to the scaled
/// units the terms compare against: the listed output `outputs[j]`'s value times its scale.
fn per_output_scaled(
    obj: &mut ConfigObject,
    key: &'static str,
    outputs: &[usize],
    output_scale: &[f64],
) -> Result<Vec<f64>> {
    let values = per_output(obj, key, outputs.len())?;
    let path = obj.key_path(key);
    // JSON holds no NaN or inf, so a non-finite product is an overflow of the scaling.
    scale_values(&values, outputs, output_scale, key)
        .map_err(|e| Error::Config(format!("{path}: {e}")))
}

fn output_index(obj: &mut ConfigObject, key: &'static str, ny: usize) -> Result<usize> {
    let path = obj.key_path(key);
    let x = obj.required_f64(key)?;
    if x.fract() != 0.0 || x < 0.0 || x as usize >= ny {
        return Err(Error::Config(format!(
            "{path}: output index {x} is out of range (the plant has {ny} outputs)"
        )));
    }
    Ok(x as usize)
}

/// Σ_k ‖max(0, sign·(ỹ_k[o] − b))‖², accumulating w × its gradient into `gs`.
#[allow(clippy::too_many_arguments)]
fn hinge_squared(
    ys: &[f64],
    gs: &mut [f64],
    ny: usize,
    horizon: usize,
    outputs: &[usize],
    bound: &[f64],
    sign: f64,
    w: f64,
) -> f64 {
    let mut loss = 0.0;
    for k in 0..horizon {
        for (&o, &b) in outputs.iter().zip(bound) {
            let excess = sign * (ys[k * ny + o] - b);
            if excess > 0.0 {
                loss += excess * excess;
                gs[k * ny + o] += w * 2.0 * excess * sign;
            }
        }
    }
    loss
}

impl Objective {
    /// An objective with no terms (add them with the builder methods or from JSON).
    pub fn new(ny: usize, nu: usize) -> Self {
        Objective {
            ny,
            nu,
            output_scale: vec![1.0; ny],
            terms: Vec::new(),
            constraints: Vec::new(),
            linear_constraints: Vec::new(),
            input_constraints_in_polytope: false,
            constraint_functions: Vec::new(),
            entries: Vec::new(),
            multipliers: Vec::new(),
            penalty: 0.0,
            y_scaled: Vec::new(),
            y_scaled_bar: Vec::new(),
            custom_y_bar: Vec::new(),
            custom_u_bar: Vec::new(),
            constraint_g: Vec::new(),
            constraint_lambda: Vec::new(),
        }
    }

    /// Parses the objective JSON of SPEC §2 for a plant with `ny` outputs and `nu` inputs.
    pub fn from_json(text: &str, ny: usize, nu: usize) -> Result<Objective> {
        let value = parse_json(text)?;
        let mut top = ConfigObject::new("objective", &value)?;
        let mut objective = Objective::new(ny, nu);
        if let Some(v) = top.value("output_scale") {
            let scale = match v.as_f64() {
                Some(s) => vec![s; ny],
                None => f64_array("objective.output_scale", v)?,
            };
            if scale.len() != ny {
                return Err(Error::Config(format!(
                    "objective.output_scale: has {} values, expected 1 or ny = {ny}",
                    scale.len()
                )));
            }
            if scale.iter().any(|s| !s.is_finite() || *s == 0.0) {
                return Err(Error::Config(
                    "objective.output_scale: every scale must be finite and non-zero".into(),
                ));
            }
            objective.output_scale = scale;
        }
        let terms = top.required_value("terms")?;
        let terms = terms.as_array().ok_or_else(|| {
            Error::Config("objective.terms: expected an array of term objects".into())
        })?;
        if terms.is_empty() {
            return Err(Error::Config("objective.terms: is empty".into()));
        }
        // A "weight" on a hard constraint means nothing; reject it rather than ignore it.
        for (i, term) in terms.iter().enumerate() {
            let hard = matches!(
                term.get("type").and_then(|t| t.as_str()),
                Some("hard_upper" | "hard_lower")
            );
            if hard && term.get("weight").is_some() {
                return Err(Error::Config(format!(
                    "objective.terms[{i}].weight: hard constraints take no weight"
                )));
            }
        }
        for (i, term) in terms.iter().enumerate() {
            let path = format!("objective.terms[{i}]");
            let mut obj = ConfigObject::new(&path, term)?;
            let kind = obj.required_str("type")?;
            let weight = obj.f64_or("weight", 1.0)?;
            if weight < 0.0 {
                return Err(obj.error("weight", format!("must be ≥ 0, got {weight}")));
            }
            let term = match kind {
                "track" | "terminal" => {
                    let outputs = outputs_list(&mut obj, ny)?;
                    let reference = per_output_scaled(
                        &mut obj,
                        "reference",
                        &outputs,
                        &objective.output_scale,
                    )?;
                    if kind == "track" {
                        Term::Track { outputs, reference }
                    } else {
                        Term::Terminal { outputs, reference }
                    }
                }
                "smooth" => Term::Smooth,
                "soft_upper" | "soft_lower" => {
                    let outputs = outputs_list(&mut obj, ny)?;
                    let bound =
                        per_output_scaled(&mut obj, "bound", &outputs, &objective.output_scale)?;
                    if kind == "soft_upper" {
                        Term::SoftUpper { outputs, bound }
                    } else {
                        Term::SoftLower { outputs, bound }
                    }
                }
                "hard_upper" | "hard_lower" => {
                    let outputs = outputs_list(&mut obj, ny)?;
                    let bound =
                        per_output_scaled(&mut obj, "bound", &outputs, &objective.output_scale)?;
                    let sign = if kind == "hard_upper" { 1.0 } else { -1.0 };
                    obj.finish()?;
                    objective
                        .entries
                        .push(Entry::Constraint(objective.constraints.len()));
                    objective.constraints.push(HardConstraint {
                        outputs,
                        bound,
                        sign,
                    });
                    continue;
                }
                "ratio" => Term::Ratio {
                    num: output_index(&mut obj, "num", ny)?,
                    den: output_index(&mut obj, "den", ny)?,
                    maximize: obj.bool_or("maximize", true)?,
                },
                "excitation" => Term::Excitation(excitation_spec(&mut obj, ny)?),
                other => {
                    return Err(obj.error(
                        "type",
                        format!(
                            "unknown term type \"{other}\" (known: track, terminal, smooth, \
                             soft_upper, soft_lower, ratio, hard_upper, hard_lower, excitation; \
                             custom terms are added by callback)"
                        ),
                    ))
                }
            };
            obj.finish()?;
            objective.entries.push(Entry::Term(objective.terms.len()));
            objective.terms.push((weight, term));
        }
        if let Some(list) = top.value("constraints") {
            let list = list.as_array().ok_or_else(|| {
                Error::Config(
                    "objective.constraints: expected an array of constraint objects".into(),
                )
            })?;
            for (i, c) in list.iter().enumerate() {
                let constraint =
                    linear_constraint(&format!("objective.constraints[{i}]"), c, ny, nu)?;
                objective.linear_constraints.push(constraint);
            }
        }
        top.finish()?;
        Ok(objective)
    }

    pub fn ny(&self) -> usize {
        self.ny
    }

    pub fn nu(&self) -> usize {
        self.nu
    }

    /// Whether any constraint is left for the augmented Lagrangian: a hard output bound, a
    /// linear constraint with a side (unless the solver holds it in its polytope) or a
    /// constraint callback (the MPC then runs an augmented Lagrangian).
    pub fn has_hard_constraints(&self) -> bool {
        !(self.constraints.is_empty()
            && self.augmented_linear().all(|c| c.sides() == 0)
            && self.constraint_functions.is_empty())
    }

    /// The linear constraints of the augmented Lagrangian's constraint list.
    fn augmented_linear(&self) -> impl Iterator<Item = &LinearConstraint> {
        let in_polytope = self.input_constraints_in_polytope;
        self.linear_constraints
            .iter()
            .filter(move |c| !(in_polytope && c.is_input_only()))
    }

    /// Hands the input-only linear constraints (`a_y` absent or zero: linear in the plan) to the
    /// solver, which holds them as rows of its polytope ([`Objective::input_constraint_rows`]),
    /// or back to the augmented Lagrangian. The MPC sets this once, for the SQP.
    pub fn set_input_constraints_in_polytope(&mut self, in_polytope: bool) {
        self.input_constraints_in_polytope = in_polytope;
    }

    /// Whether the MPC takes the input-only linear constraints into its polytope.
    pub fn input_constraints_in_polytope(&self) -> bool {
        self.input_constraints_in_polytope
    }

    /// The input-only linear constraints as rows a·v ≥ b of a plan v of `horizon` stages
    /// (v_{k·nu + j} = u_k[j]): lower ≤ a_u·u_k becomes a_u·u_k ≥ lower and a_u·u_k ≤ upper
    /// becomes −a_u·u_k ≥ −upper, for each stage the constraint holds at. Empty unless
    /// [`Objective::set_input_constraints_in_polytope`] is on.
    pub fn input_constraint_rows(&self, horizon: usize) -> Vec<Constraint> {
        let nu = self.nu;
        let mut rows = Vec::new();
        if !self.input_constraints_in_polytope {
            return rows;
        }
        for c in self.linear_constraints.iter().filter(|c| c.is_input_only()) {
            for i in 0..c.stage_count(horizon) {
                let k = c.stage(i);
                let terms = |sign: f64| -> Vec<(usize, f64)> {
                    (0..nu)
                        .filter(|&j| c.a_u[j] != 0.0)
                        .map(|j| (k * nu + j, sign * c.a_u[j]))
                        .collect()
                };
                if let Some(lower) = c.lower {
                    rows.push(Constraint::row(terms(1.0), lower));
                }
                if let Some(upper) = c.upper {
                    rows.push(Constraint::row(terms(-1.0), -upper));
                }
            }
        }
        rows
    }

    /// Moves the bounds of JSON linear constraint `index` (its position in the `constraints`
    /// array) at run time, in the plant's units: lower ≤ a_y·y_k + a_u·u_k ≤ upper. An infinite
    /// side (−∞ lower, +∞ upper) is absent; both absent switch the constraint off. NaN, an
    /// inverted pair or an empty side (+∞ lower, −∞ upper) is an error and changes nothing.
    pub fn set_linear_constraint_bounds(
        &mut self,
        index: usize,
        lower: f64,
        upper: f64,
    ) -> Result<()> {
        let count = self.linear_constraints.len();
        let what = format!("bounds of linear constraint {index}");
        let Some(c) = self.linear_constraints.get_mut(index) else {
            return Err(Error::InvalidArgument(format!(
                "linear constraint {index} does not exist (the objective has {count})"
            )));
        };
        let (lower, upper) = linear_bounds(lower, upper).map_err(|e| e.context(&what))?;
        c.lower = lower;
        c.upper = upper;
        Ok(())
    }

    /// The bounds (lower, upper) of JSON linear constraint `index`, ∓∞ where absent.
    pub fn linear_constraint_bounds(&self, index: usize) -> Option<(f64, f64)> {
        self.linear_constraints.get(index).map(|c| {
            (
                c.lower.unwrap_or(f64::NEG_INFINITY),
                c.upper.unwrap_or(f64::INFINITY),
            )
        })
    }

    /// The number of constraint instances over a horizon of `n` stages.
    pub fn constraint_count(&self, n: usize) -> usize {
        let bounds = n * self
            .constraints
            .iter()
            .map(|c| c.outputs.len())
            .sum::<usize>();
        let linear: usize = self
            .augmented_linear()
            .map(|c| c.sides() * c.stage_count(n))
            .sum();
        let callbacks: usize = self.constraint_functions.iter().map(|c| c.count()).sum();
        bounds + linear + callbacks
    }

    /// Fails unless every stage a linear constraint lists lies in a horizon of `n` stages.
    pub fn check_horizon(&self, n: usize) -> Result<()> {
        for (i, c) in self.linear_constraints.iter().enumerate() {
            if let Stages::Listed(stages) = &c.stages {
                if let Some(k) = stages.iter().find(|k| **k >= n) {
                    return Err(Error::InvalidArgument(format!(
                        "objective.constraints[{i}].steps: stage {k} is outside the horizon of \
                         {n} stages (0 … {})",
                        n - 1
                    )));
                }
            }
        }
        Ok(())
    }

    /// Adds a constraint callback g(Y, U) ≤ 0 (m = `function.count()` ≥ 1 values), last in the
    /// constraint list.
    pub fn add_constraint(&mut self, function: Box<dyn ConstraintFunction>) -> Result<()> {
        let m = function.count();
        if m == 0 || m > MAX_CONSTRAINT_VALUES {
            return Err(Error::InvalidArgument(format!(
                "a constraint callback must have 1 ≤ m ≤ {MAX_CONSTRAINT_VALUES} values, got {m}"
            )));
        }
        self.constraint_functions.push(function);
        Ok(())
    }

    /// Sets the augmented-Lagrangian multipliers (one per constraint instance, ≥ 0) and ρ > 0.
    pub fn set_augmented_lagrangian(&mut self, multipliers: &[f64], penalty: f64) {
        self.multipliers.clear();
        self.multipliers.extend_from_slice(multipliers);
        self.penalty = penalty;
    }

    /// The objective's per-output scale s (ny values).
    pub fn output_scale(&self) -> &[f64] {
        &self.output_scale
    }

    /// The excitation terms their schedules have on: (position in [`Evaluation::terms`],
    /// weight, configuration).
    pub fn excitation_terms(&self) -> Vec<(usize, f64, ExcitationSpec)> {
        self.terms
            .iter()
            .enumerate()
            .filter_map(|(j, (w, t))| match t {
                Term::Excitation(spec) if spec.active => Some((j, *w, spec.clone())),
                _ => None,
            })
            .collect()
    }

    /// Whether any excitation term has an `active_below_min_eig` schedule.
    pub fn has_excitation_schedule(&self) -> bool {
        self.terms.iter().any(
            |(_, t)| matches!(t, Term::Excitation(spec) if spec.active_below_min_eig.is_some()),
        )
    }

    /// Applies the excitation terms' schedules: each scheduled term is on while `min_eigenvalue`
    /// (the estimator's smallest information eigenvalue, e.g. `Diagnostics::min_eigenvalue`;
    /// 0 while it cannot be computed yet) is below its `active_below_min_eig`.
    pub fn schedule_excitation(&mut self, min_eigenvalue: f64) {
        for (_, t) in self.terms.iter_mut() {
            if let Term::Excitation(spec) = t {
                if let Some(v) = spec.active_below_min_eig {
                    spec.active = min_eigenvalue.is_nan() || min_eigenvalue < v;
                }
            }
        }
    }

    /// Sets (`Some`) or clears (`None`) the prior information F₀ of the excitation term at
    /// position `term` (indexed as [`Objective::set_term_weight`]): the term then scores
    /// F₀ + ε I + Σ_k J_kᵀ R J_k, so log det rewards the directions F₀ lacks. F₀ is typically the
    /// estimator's window information at θ̂ (`Estimator::information`, or
    /// `Diagnostics::information`), refreshed after every update; it must be in the units of
    /// Σ JᵀRJ (the objective's output scale and `output_weights`), which the estimator's
    /// information is when both use the same output scale and R = its output weights. Square,
    /// finite, symmetric to 1e-10 of its largest entry (stored symmetrised) and positive
    /// semidefinite to the same tolerance; its size is checked against ntheta when the term is
    /// evaluated.
    pub fn set_excitation_prior(
        &mut self,
        term: usize,
        prior: Option<&DMatrix<f64>>,
    ) -> Result<()> {
        let j = self.excitation_index(term)?;
        let prior = prior.map(checked_prior).transpose()?;
        if let Term::Excitation(spec) = &mut self.terms[j].1 {
            spec.prior = prior;
        }
        Ok(())
    }

    /// The prior information F₀ of the excitation term at position `term` (None: no prior).
    pub fn excitation_prior(&self, term: usize) -> Result<Option<&DMatrix<f64>>> {
        let j = self.excitation_index(term)?;
        match &self.terms[j].1 {
            Term::Excitation(spec) => Ok(spec.prior.as_ref()),
            _ => unreachable!("excitation_index returns excitation terms"),
        }
    }

    /// The position in `terms` of the excitation term that the caller indexes as `term`.
    fn excitation_index(&self, term: usize) -> Result<usize> {
        match self.entry(term)? {
            Entry::Term(j) if matches!(self.terms[j].1, Term::Excitation(_)) => Ok(j),
            _ => Err(Error::InvalidArgument(format!(
                "objective term {term} is not an excitation term: it takes no prior information"
            ))),
        }
    }

    /// Adds a custom term with a weight.
    pub fn add_custom(&mut self, weight: f64, term: Box<dyn CustomTerm>) -> Result<()> {
        if !(weight.is_finite() && weight >= 0.0) {
            return Err(Error::InvalidArgument(format!(
                "custom term weight must be finite and ≥ 0, got {weight}"
            )));
        }
        self.entries.push(Entry::Term(self.terms.len()));
        self.terms.push((weight, Term::Custom(term)));
        Ok(())
    }

    /// The number of terms that [`Objective::set_reference`] and friends index: the JSON `terms`
    /// (hard constraints included) in order, then the custom terms in the order they were added.
    pub fn term_count(&self) -> usize {
        self.entries.len()
    }

    fn entry(&self, term: usize) -> Result<Entry> {
        self.entries.get(term).copied().ok_or_else(|| {
            Error::InvalidArgument(format!(
                "objective term {term} does not exist (the objective has {} terms)",
                self.entries.len()
            ))
        })
    }

    /// Moves the set point of a `track` or `terminal` term at run time (paper eq. 4), in the
    /// plant's output units like the JSON `reference`: either one value per listed output, or
    /// a trajectory r_{t..t+N−1} of `horizon` × outputs values, stage by stage (a `terminal`
    /// term reads its last stage). Nothing else about the objective changes.
    pub fn set_reference(&mut self, term: usize, values: &[f64], horizon: usize) -> Result<()> {
        let Entry::Term(j) = self.entry(term)? else {
            return Err(Error::InvalidArgument(format!(
                "objective term {term} is a hard constraint: it has a bound, not a reference"
            )));
        };
        let (outputs, reference) = match &mut self.terms[j].1 {
            Term::Track { outputs, reference } | Term::Terminal { outputs, reference } => {
                (outputs, reference)
            }
            _ => {
                return Err(Error::InvalidArgument(format!(
                    "objective term {term} is not a track or terminal term: it has no reference"
                )))
            }
        };
        let count = outputs.len();
        let trajectory = horizon.checked_mul(count);
        if values.len() != count && Some(values.len()) != trajectory {
            return Err(Error::LengthMismatch(format!(
                "reference of objective term {term}: has {} values, expected {count} (one per \
                 output) or {} (horizon {horizon} × {count} outputs)",
                values.len(),
                trajectory.map_or("more than addressable".into(), |n| n.to_string())
            )));
        }
        let scaled = scale_values(values, outputs, &self.output_scale, "reference")?;
        *reference = scaled;
        Ok(())
    }

    /// Moves the bound of a `soft_upper`/`soft_lower` term or a hard constraint at run time: one
    /// value per listed output, in the plant's output units like the JSON `bound`.
    pub fn set_bound(&mut self, term: usize, values: &[f64]) -> Result<()> {
        let output_scale = &self.output_scale;
        let (outputs, bound) = match self.entry(term)? {
            Entry::Constraint(j) => {
                let c = &mut self.constraints[j];
                (&c.outputs, &mut c.bound)
            }
            Entry::Term(j) => match &mut self.terms[j].1 {
                Term::SoftUpper { outputs, bound } | Term::SoftLower { outputs, bound } => {
                    (&*outputs, bound)
                }
                _ => {
                    return Err(Error::InvalidArgument(format!(
                        "objective term {term} is not a soft or hard output bound"
                    )))
                }
            },
        };
        if values.len() != outputs.len() {
            return Err(Error::LengthMismatch(format!(
                "bound of objective term {term}: has {} values, expected {} (one per output)",
                values.len(),
                outputs.len()
            )));
        }
        *bound = scale_values(values, outputs, output_scale, "bound")?;
        Ok(())
    }

    /// Changes the weight of a weighted term at run time (finite, ≥ 0; 0 switches it off).
    pub fn set_term_weight(&mut self, term: usize, weight: f64) -> Result<()> {
        if !(weight.is_finite() && weight >= 0.0) {
            return Err(Error::InvalidArgument(format!(
                "weight of objective term {term} must be finite and ≥ 0, got {weight}"
            )));
        }
        match self.entry(term)? {
            Entry::Term(j) => {
                self.terms[j].0 = weight;
                Ok(())
            }
            Entry::Constraint(_) => Err(Error::InvalidArgument(format!(
                "objective term {term} is a hard constraint: it takes no weight"
            ))),
        }
    }

    /// J and its gradients: `y_bar` (N × ny, w.r.t. the unscaled plant outputs) and `u_bar`
    /// (N × nu, the direct dependence through `smooth` and custom terms) are overwritten.
    pub fn evaluate(
        &mut self,
        y: &[f64],
        u: &[f64],
        u_prev: &[f64],
        y_bar: &mut [f64],
        u_bar: &mut [f64],
    ) -> Result<Evaluation> {
        let (ny, nu) = (self.ny, self.nu);
        let horizon = y.len() / ny;
        let inv_n = 1.0 / horizon as f64;
        self.y_scaled.clear();
        self.y_scaled.extend(
            y.iter()
                .enumerate()
                .map(|(i, v)| v * self.output_scale[i % ny]),
        );
        self.y_scaled_bar.clear();
        self.y_scaled_bar.resize(y.len(), 0.0);
        u_bar.fill(0.0);
        let ys = &self.y_scaled;
        let gs = &mut self.y_scaled_bar;
        let mut term_losses = Vec::with_capacity(self.terms.len());
        for (weight, term) in self.terms.iter_mut() {
            let w = *weight;
            let mut loss = 0.0;
            match term {
                Term::Track { outputs, reference } => {
                    check_reference_length(reference.len(), outputs.len(), horizon)?;
                    for k in 0..horizon {
                        let r_k = stage_reference(reference, outputs.len(), k);
                        for (&o, &r) in outputs.iter().zip(r_k) {
                            let e = ys[k * ny + o] - r;
                            loss += inv_n * e * e;
                            gs[k * ny + o] += w * 2.0 * inv_n * e;
                        }
                    }
                }
                Term::Terminal { outputs, reference } => {
                    check_reference_length(reference.len(), outputs.len(), horizon)?;
                    let k = horizon - 1;
                    let r_k = stage_reference(reference, outputs.len(), k);
                    for (&o, &r) in outputs.iter().zip(r_k) {
                        let e = ys[k * ny + o] - r;
                        loss += e * e;
                        gs[k * ny + o] += w * 2.0 * e;
                    }
                }
                Term::Smooth => {
                    for k in 0..horizon {
                        for j in 0..nu {
                            let prev = if k == 0 {
                                u_prev[j]
                            } else {
                                u[(k - 1) * nu + j]
                            };
                            let d = u[k * nu + j] - prev;
                            loss += d * d;
                            u_bar[k * nu + j] += w * 2.0 * d;
                            if k > 0 {
                                u_bar[(k - 1) * nu + j] -= w * 2.0 * d;
                            }
                        }
                    }
                }
                Term::SoftUpper { outputs, bound } => {
                    loss = hinge_squared(ys, gs, ny, horizon, outputs, bound, 1.0, w);
                }
                Term::SoftLower { outputs, bound } => {
                    loss = hinge_squared(ys, gs, ny, horizon, outputs, bound, -1.0, w);
                }
                Term::Ratio { num, den, maximize } => {
                    let sign = if *maximize { -1.0 } else { 1.0 };
                    for k in 0..horizon {
                        let (a, b) = (ys[k * ny + *num], ys[k * ny + *den]);
                        if b == 0.0 {
                            return Err(Error::Numerical(format!(
                                "ratio term: output {den} is zero at stage {k}"
                            )));
                        }
                        loss += sign * inv_n * a / b;
                        gs[k * ny + *num] += w * sign * inv_n / b;
                        gs[k * ny + *den] -= w * sign * inv_n * a / (b * b);
                    }
                }
                // The MPC adds it (it needs the plant); see `excitation_terms`.
                Term::Excitation(_) => {}
                Term::Custom(custom) => {
                    self.custom_y_bar.clear();
                    self.custom_y_bar.resize(y.len(), 0.0);
                    self.custom_u_bar.clear();
                    self.custom_u_bar.resize(u.len(), 0.0);
                    loss = custom
                        .evaluate(
                            ys,
                            u,
                            horizon,
                            &mut self.custom_y_bar,
                            &mut self.custom_u_bar,
                        )
                        .map_err(|e| e.context("custom objective term"))?;
                    if !loss.is_finite() {
                        return Err(Error::Numerical(format!(
                            "custom objective term returned a non-finite loss ({loss})"
                        )));
                    }
                    for (g, c) in gs.iter_mut().zip(&self.custom_y_bar) {
                        *g += w * c;
                    }
                    for (g, c) in u_bar.iter_mut().zip(&self.custom_u_bar) {
                        *g += w * c;
                    }
                }
            }
            term_losses.push(w * loss);
        }
        for (i, (yb, g)) in y_bar.iter_mut().zip(gs.iter()).enumerate() {
            *yb = g * self.output_scale[i % ny];
        }
        let mut constraints = ConstraintPass {
            values: Vec::with_capacity(self.constraint_count(horizon)),
            multipliers: &self.multipliers,
            penalty: self.penalty,
            augmented: 0.0,
        };
        for c in &self.constraints {
            for k in 0..horizon {
                for (&o, &b) in c.outputs.iter().zip(&c.bound) {
                    let w = constraints.push(c.sign * (ys[k * ny + o] - b));
                    y_bar[k * ny + o] += w * c.sign * self.output_scale[o];
                }
            }
        }
        let in_polytope = self.input_constraints_in_polytope;
        for c in &self.linear_constraints {
            if in_polytope && c.is_input_only() {
                continue;
            }
            for k in 0..c.stage_count(horizon) {
                let k = c.stage(k);
                if k >= horizon {
                    return Err(Error::InvalidArgument(format!(
                        "a linear constraint holds at stage {k}, outside the horizon of {horizon} \
                         stages"
                    )));
                }
                let (y_k, u_k) = (&y[k * ny..(k + 1) * ny], &u[k * nu..(k + 1) * nu]);
                let z = dot(&c.a_y, y_k) + dot(&c.a_u, u_k);
                for (bound, sign) in [(c.upper, 1.0), (c.lower, -1.0)] {
                    let Some(bound) = bound else { continue };
                    let w = sign * constraints.push(sign * (z - bound));
                    if w != 0.0 {
                        for (yb, a) in y_bar[k * ny..(k + 1) * ny].iter_mut().zip(&c.a_y) {
                            *yb += w * a;
                        }
                        for (ub, a) in u_bar[k * nu..(k + 1) * nu].iter_mut().zip(&c.a_u) {
                            *ub += w * a;
                        }
                    }
                }
            }
        }
        for (index, function) in self.constraint_functions.iter_mut().enumerate() {
            let what = || format!("constraint callback {index}");
            let m = function.count();
            let g = &mut self.constraint_g;
            g.clear();
            g.resize(m, f64::NAN);
            function
                .value(y, u, horizon, g)
                .map_err(|e| e.context(&what()))?;
            if let Some(i) = g.iter().position(|v| !v.is_finite()) {
                return Err(Error::NonFinite(format!(
                    "{}: g[{i}] is {} (written non-finite, or not written at all)",
                    what(),
                    g[i]
                )));
            }
            self.constraint_lambda.clear();
            for &gi in g.iter() {
                let w = constraints.push(gi);
                self.constraint_lambda.push(w);
            }
            if self.constraint_lambda.iter().all(|w| *w == 0.0) {
                continue;
            }
            // λ̃ = ρ max(0, g + λ/ρ) overflows for a finite but huge g: say so here, rather than
            // let the callback's VJP be blamed for the infinite cotangent it was handed.
            if let Some(i) = self.constraint_lambda.iter().position(|w| !w.is_finite()) {
                return Err(Error::NonFinite(format!(
                    "{}: the augmented-Lagrangian weight of g[{i}] = {} overflows (ρ = {}): \
                     the constraint value is too large to penalise",
                    what(),
                    g[i],
                    constraints.penalty
                )));
            }
            self.custom_y_bar.clear();
            self.custom_y_bar.resize(y.len(), 0.0);
            self.custom_u_bar.clear();
            self.custom_u_bar.resize(u.len(), 0.0);
            function
                .vjp(
                    y,
                    u,
                    horizon,
                    &self.constraint_lambda,
                    &mut self.custom_y_bar,
                    &mut self.custom_u_bar,
                )
                .map_err(|e| e.context(&what()))?;
            for (name, values) in [("y_bar", &self.custom_y_bar), ("u_bar", &self.custom_u_bar)] {
                if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                    return Err(Error::NonFinite(format!(
                        "{} VJP: {name}[{i}] is {}",
                        what(),
                        values[i]
                    )));
                }
            }
            for (yb, c) in y_bar.iter_mut().zip(&self.custom_y_bar) {
                *yb += c;
            }
            for (ub, c) in u_bar.iter_mut().zip(&self.custom_u_bar) {
                *ub += c;
            }
        }
        let augmented = constraints.augmented;
        let constraint_values = constraints.values;
        Ok(Evaluation {
            loss: term_losses.iter().sum::<f64>() + augmented,
            terms: term_losses,
            constraint_values,
        })
    }
}

/// `"excitation"`: `variant` ("log_det" default, "min_eig", "trace"), `epsilon` (> 0, default
/// 1e-6), `output_weights` (a number or ny values ≥ 0, default 1: R on the scaled outputs),
/// `active_below_min_eig` (optional, ≥ 0: the weight schedule).
fn excitation_spec(obj: &mut ConfigObject, ny: usize) -> Result<ExcitationSpec> {
    let variant = match obj.str("variant")? {
        None => ExcitationVariant::LogDet,
        Some(name) => ExcitationVariant::from_name(name).map_err(|_| {
            obj.error(
                "variant",
                format!("unknown variant \"{name}\" (known: log_det, min_eig, trace)"),
            )
        })?,
    };
    let epsilon = obj.f64_or("epsilon", 1e-6)?;
    if !(epsilon.is_finite() && epsilon > 0.0) {
        return Err(obj.error("epsilon", format!("must be finite and > 0, got {epsilon}")));
    }
    let output_weights = if obj.has("output_weights") {
        per_output(obj, "output_weights", ny)?
    } else {
        vec![1.0; ny]
    };
    if let Some(o) = output_weights
        .iter()
        .position(|w| !(w.is_finite() && *w >= 0.0))
    {
        return Err(obj.error(
            "output_weights",
            format!(
                "output {o}: must be finite and ≥ 0, got {}",
                output_weights[o]
            ),
        ));
    }
    let active_below_min_eig = obj.f64("active_below_min_eig")?;
    if let Some(v) = active_below_min_eig {
        if !(v.is_finite() && v >= 0.0) {
            return Err(obj.error(
                "active_below_min_eig",
                format!("must be finite and ≥ 0, got {v}"),
            ));
        }
    }
    Ok(ExcitationSpec {
        variant,
        epsilon,
        output_weights,
        active_below_min_eig,
        active: true,
        prior: None,
    })
}

/// F₀ validated for [`Objective::set_excitation_prior`] (and a snapshot restore): square,
/// finite, symmetric and positive semidefinite to 1e-10 of its largest entry (a JᵀJ formed in
/// floating point may miss exact symmetry, or have a rank-deficient direction at −1e-16 ‖F‖,
/// by rounding); returned symmetrised so that the Cholesky factorisation sees one matrix.
fn checked_prior(prior: &DMatrix<f64>) -> Result<DMatrix<f64>> {
    let (r, c) = prior.shape();
    if r != c || r == 0 {
        return Err(Error::LengthMismatch(format!(
            "excitation prior information must be a non-empty square matrix, got {r}×{c}"
        )));
    }
    if let Some(i) = prior.iter().position(|a| !a.is_finite()) {
        return Err(Error::InvalidArgument(format!(
            "excitation prior information entry [{}][{}] is {} (must be finite)",
            i % r,
            i / r,
            prior[i]
        )));
    }
    let tolerance = 1e-10 * prior.amax();
    let asymmetry = (prior - prior.transpose()).amax();
    if asymmetry > tolerance {
        return Err(Error::InvalidArgument(format!(
            "excitation prior information must be symmetric: max |F₀ − F₀ᵀ| = {asymmetry:e} \
             (tolerance {tolerance:e})"
        )));
    }
    let symmetric = (prior + prior.transpose()) * 0.5;
    let min_eigenvalue = symmetric.symmetric_eigenvalues().min();
    if min_eigenvalue < -tolerance {
        return Err(Error::InvalidArgument(format!(
            "excitation prior information must be positive semidefinite: smallest eigenvalue \
             {min_eigenvalue:e} (tolerance −{tolerance:e})"
        )));
    }
    Ok(symmetric)
}

/// Plant-unit values for the listed outputs, in the scaled units the terms compare against.
fn scale_values(
    values: &[f64],
    outputs: &[usize],
    output_scale: &[f64],
    what: &str,
) -> Result<Vec<f64>> {
    values
        .iter()
        .enumerate()
        .map(|(i, &v)| {
            let o = outputs[i % outputs.len()];
            let scaled = v * output_scale[o];
            if !scaled.is_finite() {
                return Err(Error::NonFinite(format!(
                    "{what}[{i}] = {v} (times output_scale {}) is not finite",
                    output_scale[o]
                )));
            }
            Ok(scaled)
        })
        .collect()
}

/// A reference is one value per output, or one row per stage of the horizon.
fn check_reference_length(len: usize, outputs: usize, horizon: usize) -> Result<()> {
    if len == outputs || Some(len) == horizon.checked_mul(outputs) {
        Ok(())
    } else {
        Err(Error::InvalidArgument(format!(
            "a reference trajectory of {} stages was set, but the horizon is {horizon}",
            len / outputs.max(1)
        )))
    }
}

/// The reference values of stage k (the same every stage for a constant reference).
fn stage_reference(reference: &[f64], outputs: usize, k: usize) -> &[f64] {
    if reference.len() == outputs {
        reference
    } else {
        &reference[k * outputs..(k + 1) * outputs]
    }
}

/// The run-time values of an objective read back from a snapshot, checked against its
/// structure and not yet applied (so a failed restore changes nothing).
pub(crate) struct ObjectiveState {
    weights: Vec<f64>,
    /// One per term: its reference or bound (empty for terms that have neither).
    values: Vec<Vec<f64>>,
    constraint_bounds: Vec<Vec<f64>>,
    multipliers: Vec<f64>,
    penalty: f64,
    /// Whether each excitation term's schedule has it on, in term order.
    excitation_active: Vec<bool>,
    /// Each excitation term's prior information F₀ (validated), in term order.
    excitation_priors: Vec<Option<DMatrix<f64>>>,
    /// (lower, upper) of each JSON linear constraint, None where absent.
    linear_bounds: Vec<(Option<f64>, Option<f64>)>,
}

/// Save/restore (see [`crate::core::snapshot`]): the structure (term kinds, listed outputs,
/// output scale) goes into the fingerprint; what operators change at run time (weights,
/// references, bounds) and the augmented-Lagrangian state go into the payload. A custom term's
/// own state lives in the caller's callback and is not saved.
impl Objective {
    pub(crate) fn fingerprint(&self, fp: &mut Fingerprint) {
        fp.usize(self.ny).usize(self.nu).f64s(&self.output_scale);
        fp.usize(self.entries.len());
        for entry in &self.entries {
            match *entry {
                Entry::Term(j) => {
                    fp.str("term");
                    match &self.terms[j].1 {
                        Term::Track { outputs, .. } => fp.str("track").usizes(outputs),
                        Term::Terminal { outputs, .. } => fp.str("terminal").usizes(outputs),
                        Term::Smooth => fp.str("smooth"),
                        Term::SoftUpper { outputs, .. } => fp.str("soft_upper").usizes(outputs),
                        Term::SoftLower { outputs, .. } => fp.str("soft_lower").usizes(outputs),
                        Term::Ratio { num, den, maximize } => fp
                            .str("ratio")
                            .usize(*num)
                            .usize(*den)
                            .usize(usize::from(*maximize)),
                        Term::Custom(_) => fp.str("custom"),
                        Term::Excitation(spec) => fp
                            .str("excitation")
                            .str(&format!("{:?}", spec.variant))
                            .f64(spec.epsilon)
                            .f64s(&spec.output_weights)
                            .f64(spec.active_below_min_eig.unwrap_or(f64::NAN)),
                    };
                }
                Entry::Constraint(j) => {
                    let c = &self.constraints[j];
                    fp.str("hard").f64(c.sign).usizes(&c.outputs);
                }
            }
        }
        // The JSON linear constraints' rows and stages are structure; their bounds move at run
        // time (saved in the payload). The callbacks are counted with their sizes (their
        // functions live in the caller).
        fp.usize(self.linear_constraints.len());
        fp.usize(usize::from(self.input_constraints_in_polytope));
        for c in &self.linear_constraints {
            fp.str("linear").f64s(&c.a_y).f64s(&c.a_u);
            match &c.stages {
                Stages::All => fp.str("all"),
                Stages::Listed(k) => fp.str("listed").usizes(k),
            };
        }
        fp.usize(self.constraint_functions.len());
        for f in &self.constraint_functions {
            fp.usize(f.count());
        }
    }

    pub(crate) fn save_state(&self, w: &mut Writer) {
        w.usize(self.terms.len());
        for (weight, term) in &self.terms {
            w.f64(*weight);
            w.f64s(term_values(term).map_or(&[][..], |(_, v)| v));
        }
        w.usize(self.constraints.len());
        for c in &self.constraints {
            w.f64s(&c.bound);
        }
        w.f64s(&self.multipliers);
        w.f64(self.penalty);
        w.bools(&self.excitation_active());
        w.usize(self.linear_constraints.len());
        for i in 0..self.linear_constraints.len() {
            let (lower, upper) = self.linear_constraint_bounds(i).expect("index in range");
            w.f64s(&[lower, upper]);
        }
        // F₀ of each excitation term: its p² entries (column-major), none for no prior.
        let priors = self.excitation_priors();
        w.usize(priors.len());
        for prior in priors {
            w.f64s(prior.map_or(&[][..], |f| f.as_slice()));
        }
    }

    /// The prior information of every excitation term, in term order.
    fn excitation_priors(&self) -> Vec<Option<&DMatrix<f64>>> {
        self.terms
            .iter()
            .filter_map(|(_, t)| match t {
                Term::Excitation(spec) => Some(spec.prior.as_ref()),
                _ => None,
            })
            .collect()
    }

    /// The schedule state of every excitation term, in term order.
    fn excitation_active(&self) -> Vec<bool> {
        self.terms
            .iter()
            .filter_map(|(_, t)| match t {
                Term::Excitation(spec) => Some(spec.active),
                _ => None,
            })
            .collect()
    }

    pub(crate) fn read_state(&self, r: &mut Reader) -> Result<ObjectiveState> {
        let n = r.usize("objective: term count")?;
        if n != self.terms.len() {
            return Err(malformed(format!(
                "objective: {n} terms, the objective has {}",
                self.terms.len()
            )));
        }
        let mut weights = Vec::with_capacity(n);
        let mut values = Vec::with_capacity(n);
        for (j, (_, term)) in self.terms.iter().enumerate() {
            let weight = r.f64("objective: term weight")?;
            if !(weight.is_finite() && weight >= 0.0) {
                return Err(malformed(format!("objective: term {j} weight {weight}")));
            }
            let v = r.f64s("objective: term values")?;
            let ok = match term_values(term) {
                None => v.is_empty(),
                Some((count, _)) => {
                    let reference = matches!(term, Term::Track { .. } | Term::Terminal { .. });
                    (v.len() == count || (reference && count > 0 && v.len() % count == 0))
                        && v.iter().all(|x| x.is_finite())
                }
            };
            if !ok {
                return Err(malformed(format!(
                    "objective: term {j} has {} reference/bound values that do not fit it",
                    v.len()
                )));
            }
            weights.push(weight);
            values.push(v);
        }
        let m = r.usize("objective: constraint count")?;
        if m != self.constraints.len() {
            return Err(malformed(format!(
                "objective: {m} hard constraints, the objective has {}",
                self.constraints.len()
            )));
        }
        let mut constraint_bounds = Vec::with_capacity(m);
        for (j, c) in self.constraints.iter().enumerate() {
            let b = r.f64s_of("objective: constraint bound", c.outputs.len())?;
            if b.iter().any(|x| !x.is_finite()) {
                return Err(malformed(format!("objective: constraint {j} bound")));
            }
            constraint_bounds.push(b);
        }
        let multipliers = r.f64s("objective: multipliers")?;
        let penalty = r.f64("objective: penalty")?;
        if multipliers.iter().any(|x| !x.is_finite()) || !(penalty.is_finite() && penalty >= 0.0) {
            return Err(malformed("objective: augmented-Lagrangian state".into()));
        }
        let excitation_active = r.bools("objective: excitation schedule")?;
        if excitation_active.len() != self.excitation_active().len() {
            return Err(malformed(format!(
                "objective: {} excitation terms, the objective has {}",
                excitation_active.len(),
                self.excitation_active().len()
            )));
        }
        let l = r.usize("objective: linear constraint count")?;
        if l != self.linear_constraints.len() {
            return Err(malformed(format!(
                "objective: {l} linear constraints, the objective has {}",
                self.linear_constraints.len()
            )));
        }
        let mut linear_bounds_state = Vec::with_capacity(l);
        for j in 0..l {
            let b = r.f64s_of("objective: linear constraint bounds", 2)?;
            let bounds = linear_bounds(b[0], b[1])
                .map_err(|e| malformed(format!("objective: linear constraint {j}: {e}")))?;
            linear_bounds_state.push(bounds);
        }
        let count = r.usize("objective: excitation prior count")?;
        if count != excitation_active.len() {
            return Err(malformed(format!(
                "objective: {count} excitation priors, the objective has {} excitation terms",
                excitation_active.len()
            )));
        }
        let mut excitation_priors = Vec::with_capacity(count);
        for j in 0..count {
            let v = r.f64s("objective: excitation prior")?;
            if v.is_empty() {
                excitation_priors.push(None);
                continue;
            }
            let p = (v.len() as f64).sqrt().round() as usize;
            if p * p != v.len() {
                return Err(malformed(format!(
                    "objective: excitation prior {j} has {} values, not a square",
                    v.len()
                )));
            }
            let prior = checked_prior(&DMatrix::from_vec(p, p, v))
                .map_err(|e| malformed(format!("objective: excitation prior {j}: {e}")))?;
            excitation_priors.push(Some(prior));
        }
        Ok(ObjectiveState {
            weights,
            values,
            constraint_bounds,
            multipliers,
            penalty,
            excitation_active,
            excitation_priors,
            linear_bounds: linear_bounds_state,
        })
    }

    pub(crate) fn apply_state(&mut self, state: ObjectiveState) {
        for ((slot, weight), values) in self.terms.iter_mut().zip(state.weights).zip(state.values) {
            slot.0 = weight;
            match &mut slot.1 {
                Term::Track { reference, .. } | Term::Terminal { reference, .. } => {
                    *reference = values
                }
                Term::SoftUpper { bound, .. } | Term::SoftLower { bound, .. } => *bound = values,
                Term::Smooth | Term::Ratio { .. } | Term::Custom(_) | Term::Excitation(_) => {}
            }
        }
        let mut active = state.excitation_active.into_iter();
        let mut priors = state.excitation_priors.into_iter();
        for (_, term) in &mut self.terms {
            if let Term::Excitation(spec) = term {
                spec.active = active.next().unwrap_or(spec.active);
                spec.prior = priors.next().unwrap_or(None);
            }
        }
        for (c, b) in self.constraints.iter_mut().zip(state.constraint_bounds) {
            c.bound = b;
        }
        for (c, (lower, upper)) in self.linear_constraints.iter_mut().zip(state.linear_bounds) {
            c.lower = lower;
            c.upper = upper;
        }
        self.multipliers = state.multipliers;
        self.penalty = state.penalty;
    }
}

/// A term's listed-output count and its reference or bound, if it has one.
fn term_values(term: &Term) -> Option<(usize, &[f64])> {
    match term {
        Term::Track { outputs, reference } | Term::Terminal { outputs, reference } => {
            Some((outputs.len(), reference))
        }
        Term::SoftUpper { outputs, bound } | Term::SoftLower { outputs, bound } => {
            Some((outputs.len(), bound))
        }
        Term::Smooth | Term::Ratio { .. } | Term::Custom(_) | Term::Excitation(_) => None,
    }
}

/// The most values one constraint callback may have (its buffers are allocated per controller).
pub const MAX_CONSTRAINT_VALUES: usize = 1 << 24;

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Collects g over the constraint list and the augmented-Lagrangian terms.
struct ConstraintPass<'a> {
    values: Vec<f64>,
    multipliers: &'a [f64],
    penalty: f64,
    augmented: f64,
}

impl ConstraintPass<'_> {
    /// Records the next constraint value g and returns the weight of ∇g in the augmented
    /// Lagrangian's gradient, ρ max(0, g + λ/ρ) (0 when no penalty is set).
    fn push(&mut self, g: f64) -> f64 {
        let index = self.values.len();
        self.values.push(g);
        if self.penalty <= 0.0 {
            return 0.0;
        }
        let rho = self.penalty;
        let lambda = self.multipliers.get(index).copied().unwrap_or(0.0);
        let shifted = (g + lambda / rho).max(0.0);
        self.augmented += 0.5 * rho * (shifted * shifted - (lambda / rho).powi(2));
        rho * shifted
    }
}

/// A linear constraint's run-time bounds: ∓∞ absent, NaN, an inverted pair and an empty side
/// refused.
fn linear_bounds(lower: f64, upper: f64) -> Result<(Option<f64>, Option<f64>)> {
    if lower.is_nan() || upper.is_nan() {
        return Err(Error::NonFinite(format!(
            "lower = {lower}, upper = {upper}: NaN is not a bound (±inf leaves a side out)"
        )));
    }
    if lower == f64::INFINITY || upper == f64::NEG_INFINITY {
        return Err(Error::InvalidArgument(format!(
            "lower = {lower}, upper = {upper}: no value satisfies this side"
        )));
    }
    if lower > upper {
        return Err(Error::InvalidArgument(format!(
            "lower = {lower} is above upper = {upper}"
        )));
    }
    Ok((
        Some(lower).filter(|v| v.is_finite()),
        Some(upper).filter(|v| v.is_finite()),
    ))
}

/// One entry of the JSON `constraints` array: `{"a_y": [ny], "a_u": [nu], "upper": v,
/// "lower": v, "steps": "all" | [k, ...]}` (a_y or a_u may be left out: zeros; at least one of
/// upper and lower; plant units).
fn linear_constraint(path: &str, value: &Value, ny: usize, nu: usize) -> Result<LinearConstraint> {
    let mut obj = ConfigObject::new(path, value)?;
    let mut coefficients = |key: &'static str, n: usize, what: &str| -> Result<Vec<f64>> {
        let key_path = obj.key_path(key);
        match obj.f64_array(key)? {
            None => Ok(vec![0.0; n]),
            Some(a) if a.len() == n => Ok(a),
            Some(a) => Err(Error::Config(format!(
                "{key_path}: has {} values, expected {n} (one per {what})",
                a.len()
            ))),
        }
    };
    let a_y = coefficients("a_y", ny, "plant output")?;
    let a_u = coefficients("a_u", nu, "plant input")?;
    if a_y.iter().chain(&a_u).all(|a| *a == 0.0) {
        return Err(Error::Config(format!(
            "{path}: a_y and a_u are all zero (or missing): the constraint constrains nothing"
        )));
    }
    let upper = obj.f64("upper")?;
    let lower = obj.f64("lower")?;
    match (lower, upper) {
        (None, None) => {
            return Err(Error::Config(format!(
                "{path}: needs \"upper\", \"lower\" or both"
            )))
        }
        (Some(l), Some(u)) if l > u => {
            return Err(Error::Config(format!(
                "{path}: lower = {l} is above upper = {u}"
            )))
        }
        _ => {}
    }
    let steps_path = obj.key_path("steps");
    let stages = match obj.value("steps") {
        None => Stages::All,
        Some(Value::String(s)) if s == "all" => Stages::All,
        Some(v @ Value::Array(_)) => {
            let steps = f64_array(&steps_path, v)?;
            if steps.is_empty() {
                return Err(Error::Config(format!("{steps_path}: is empty")));
            }
            let mut stages = Vec::with_capacity(steps.len());
            for (i, &k) in steps.iter().enumerate() {
                if k.fract() != 0.0 || k < 0.0 || k > MAX_HORIZON as f64 {
                    return Err(Error::Config(format!(
                        "{steps_path}[{i}]: {k} is not a stage index (0 ≤ k < horizon)"
                    )));
                }
                let k = k as usize;
                if stages.contains(&k) {
                    return Err(Error::Config(format!(
                        "{steps_path}[{i}]: stage {k} is listed twice"
                    )));
                }
                stages.push(k);
            }
            Stages::Listed(stages)
        }
        Some(other) => {
            return Err(Error::Config(format!(
                "{steps_path}: expected \"all\" or an array of stage indices, got {other}"
            )))
        }
    };
    obj.finish()?;
    Ok(LinearConstraint {
        a_y,
        a_u,
        lower,
        upper,
        stages,
    })
}
