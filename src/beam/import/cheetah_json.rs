//! Cheetah 0.8.4's lattice JSON (`Segment.to_lattice_json`, cheetah/latticejson.py):
//!
//!     {"version": "cheetah-0.8", "title", "info", "root": "cell",
//!      "elements": {"Q1": ["Quadrupole", {"length": 0.3, "k1": 2.8, ...}], ...},
//!      "lattices": {"cell": ["D1", "seg_a", ...], "seg_a": [...]}}
//!
//! A lattice entry names elements or other lattices (nested segments, flattened in order). Each
//! Cheetah class maps to a diffmpc element type and each of its defining features to a key, or is
//! ignored because it cannot change the first-order moment map (tracking methods, screen pixels,
//! `fringe_at`/`fringe_type`, which only Cheetah's `drift_kick_drift` reads; `gap_exit`, which
//! Cheetah's first-order dipole map does not use: it takes `gap` at both faces). Any other class
//! or feature is a config error naming the element and the line, never skipped.

use serde_json::{Map, Value};

use super::{element, too_deep, too_many, Imported, MAX_DEPTH, MAX_ELEMENTS};
use crate::core::config::parse_json;
use crate::error::{Error, Result};

/// Parses the file's text. Python's `json.dumps` writes `Infinity`, `-Infinity` and `NaN` (an
/// aperture's default x_max = ∞); they become `null` (= absent, the element's default).
pub fn parse(text: &str) -> Result<Value> {
    let mut out = String::with_capacity(text.len());
    let mut in_string = false;
    let mut escaped = false;
    let mut rest = text;
    while let Some(c) = rest.chars().next() {
        if in_string {
            if escaped {
                escaped = false;
            } else if c == '\\' {
                escaped = true;
            } else if c == '"' {
                in_string = false;
            }
        } else if c == '"' {
            in_string = true;
        } else if let Some(token) = ["-Infinity", "Infinity", "NaN"]
            .into_iter()
            .find(|t| rest.starts_with(t))
        {
            out.push_str("null");
            rest = &rest[token.len()..];
            continue;
        }
        out.push(c);
        rest = &rest[c.len_utf8()..];
    }
    parse_json(&out)
}

/// What a Cheetah feature becomes.
#[derive(Clone, Copy)]
enum Feature {
    /// This diffmpc key (a `null` value means absent: the default).
    Key(&'static str),
    /// Read by Cheetah only for particle tracking or plotting: no effect on the moment map.
    Ignored,
}

use Feature::{Ignored, Key};

const TRACKING: (&str, Feature) = ("tracking_method", Ignored);

/// A class's features and what each becomes.
type Features = &'static [(&'static str, Feature)];

/// (Cheetah class, diffmpc type, features).
const CLASSES: &[(&str, &str, Features)] = &[
    ("Drift", "drift", &[("length", Key("length")), TRACKING]),
    (
        "Quadrupole",
        "quadrupole",
        &[
            ("length", Key("length")),
            ("k1", Key("k1")),
            ("misalignment", Key("misalignment")),
            ("tilt", Key("tilt")),
            ("num_steps", Ignored),
            TRACKING,
        ],
    ),
    ("Dipole", "dipole", DIPOLE),
    ("RBend", "rbend", DIPOLE),
    (
        "HorizontalCorrector",
        "horizontal_corrector",
        &[("length", Key("length")), ("angle", Key("angle"))],
    ),
    (
        "VerticalCorrector",
        "vertical_corrector",
        &[("length", Key("length")), ("angle", Key("angle"))],
    ),
    (
        "CombinedCorrector",
        "combined_corrector",
        &[
            ("length", Key("length")),
            ("horizontal_angle", Key("horizontal_angle")),
            ("vertical_angle", Key("vertical_angle")),
        ],
    ),
    (
        "Solenoid",
        "solenoid",
        &[
            ("length", Key("length")),
            ("k", Key("k")),
            ("misalignment", Key("misalignment")),
        ],
    ),
    (
        "Sextupole",
        "sextupole",
        &[
            ("length", Key("length")),
            ("k2", Key("k2")),
            ("misalignment", Key("misalignment")),
            ("tilt", Key("tilt")),
            TRACKING,
        ],
    ),
    (
        "Undulator",
        "undulator",
        &[
            ("length", Key("length")),
            ("period", Key("period")),
            ("kx", Key("kx")),
            ("ky", Key("ky")),
        ],
    ),
    (
        "CustomTransferMap",
        "custom_transfer_map",
        &[
            ("length", Key("length")),
            ("predefined_transfer_map", Key("map")),
        ],
    ),
    (
        "Aperture",
        "aperture",
        &[
            ("x_max", Key("x_max")),
            ("y_max", Key("y_max")),
            ("shape", Key("shape")),
            ("is_active", Key("is_active")),
        ],
    ),
    (
        "Cavity",
        "cavity",
        &[
            ("length", Key("length")),
            ("voltage", Key("voltage")),
            ("phase", Key("phase")),
            ("frequency", Key("frequency")),
            ("cavity_type", Key("cavity_type")),
        ],
    ),
    (
        "TransverseDeflectingCavity",
        "transverse_deflecting_cavity",
        &[
            ("length", Key("length")),
            ("voltage", Key("voltage")),
            ("phase", Key("phase")),
            ("frequency", Key("frequency")),
            ("misalignment", Key("misalignment")),
            ("tilt", Key("tilt")),
            ("num_steps", Key("num_steps")),
            TRACKING,
        ],
    ),
    // Space charge acts on particle beams only: a particle-beam lattice reads it as a kick
    // (beam::particles::config), a moment-beam lattice refuses it with the reason.
    (
        "SpaceChargeKick",
        "space_charge_kick",
        &[
            ("effect_length", Key("effect_length")),
            ("grid_shape", Key("grid_shape")),
            ("grid_extent_x", Key("grid_extent_x")),
            ("grid_extent_y", Key("grid_extent_y")),
            ("grid_extent_tau", Key("grid_extent_tau")),
        ],
    ),
    ("Marker", "marker", &[]),
    ("BPM", "bpm", &[("is_active", Ignored)]),
    (
        "Screen",
        "screen",
        &[
            ("misalignment", Key("misalignment")),
            ("resolution", Ignored),
            ("pixel_size", Ignored),
            ("binning", Ignored),
            ("method", Ignored),
            ("kde_bandwidth", Ignored),
            ("is_blocking", Ignored),
            ("is_active", Ignored),
        ],
    ),
];

const DIPOLE: Features = &[
    ("length", Key("length")),
    ("angle", Key("angle")),
    ("k1", Key("k1")),
    ("dipole_e1", Key("e1")),
    ("dipole_e2", Key("e2")),
    ("rbend_e1", Key("e1")),
    ("rbend_e2", Key("e2")),
    ("tilt", Key("tilt")),
    ("gap", Key("gap")),
    ("gap_exit", Ignored),
    ("fringe_integral", Key("fint")),
    ("fringe_integral_exit", Key("fint_exit")),
    ("fringe_at", Ignored),
    ("fringe_type", Ignored),
    TRACKING,
];

/// The flattened element list of lattice `line` (default: the document's `root`).
pub fn elements(document: &Value, line: Option<&str>) -> Result<Vec<Imported>> {
    let fail = |m: String| Error::Config(format!("Cheetah lattice JSON: {m}"));
    let top = document
        .as_object()
        .ok_or_else(|| fail("expected an object".into()))?;
    let table = |key: &str| -> Result<&Map<String, Value>> {
        top.get(key)
            .and_then(Value::as_object)
            .ok_or_else(|| fail(format!("\"{key}\" must be an object")))
    };
    let element_table = table("elements")?;
    let lattices = table("lattices")?;
    let root = match line {
        Some(l) => l,
        None => top
            .get("root")
            .and_then(Value::as_str)
            .ok_or_else(|| fail("\"root\" must name a lattice (or give \"line\")".into()))?,
    };
    if !lattices.contains_key(root) {
        let known: Vec<&str> = lattices.keys().map(String::as_str).collect();
        return Err(fail(format!(
            "no lattice \"{root}\" (lattices: {})",
            known.join(", ")
        )));
    }
    let mut out = vec![];
    let mut stack = vec![root.to_string()];
    flatten(root, element_table, lattices, &mut stack, &mut out).map_err(|e| match e {
        Error::Config(m) => fail(m),
        other => other,
    })?;
    Ok(out)
}

fn flatten(
    name: &str,
    element_table: &Map<String, Value>,
    lattices: &Map<String, Value>,
    stack: &mut Vec<String>,
    out: &mut Vec<Imported>,
) -> Result<()> {
    let at = stack.join(" > ");
    let members = lattices[name]
        .as_array()
        .ok_or_else(|| Error::Config(format!("line {at}: expected an array of names")))?;
    for member in members {
        let member = member
            .as_str()
            .ok_or_else(|| Error::Config(format!("line {at}: {member} is not a name")))?;
        if lattices.contains_key(member) {
            if stack.iter().any(|s| s == member) {
                return Err(Error::Config(format!(
                    "line {at}: contains itself through \"{member}\""
                )));
            }
            if stack.len() >= MAX_DEPTH {
                return Err(too_deep(&at));
            }
            stack.push(member.to_string());
            flatten(member, element_table, lattices, stack, out)?;
            stack.pop();
        } else if let Some(entry) = element_table.get(member) {
            if out.len() >= MAX_ELEMENTS {
                return Err(too_many(&at));
            }
            let origin = format!("line {at}: element {member}");
            out.push(Imported {
                config: convert(member, entry, &origin)?,
                origin,
            });
        } else {
            return Err(Error::Config(format!(
                "line {at}: \"{member}\" is neither an element nor a lattice"
            )));
        }
    }
    Ok(())
}

/// One `[class, {features}]` entry as a diffmpc element object.
fn convert(name: &str, entry: &Value, origin: &str) -> Result<Value> {
    let fail = |m: String| Error::Config(format!("{origin}: {m}"));
    let (class, features) = match entry.as_array().map(Vec::as_slice) {
        Some([Value::String(class), Value::Object(features)]) => (class.as_str(), features),
        _ => return Err(fail("expected [class, {features}]".into())),
    };
    let Some((_, type_name, table)) = CLASSES.iter().find(|(c, _, _)| *c == class) else {
        let known: Vec<&str> = CLASSES.iter().map(|(c, _, _)| *c).collect();
        return Err(fail(format!(
            "Cheetah class \"{class}\" is not supported (supported: {})",
            known.join(", ")
        )));
    };
    let mut keys = Map::new();
    for (feature, value) in features {
        if feature == "metadata" {
            continue;
        }
        match table.iter().find(|(f, _)| f == feature) {
            Some((_, Key(key))) => {
                if !value.is_null() {
                    keys.insert((*key).to_string(), value.clone());
                }
            }
            Some((_, Ignored)) => {}
            None => {
                let known: Vec<&str> = table.iter().map(|(f, _)| *f).collect();
                return Err(fail(format!(
                    "{class} feature \"{feature}\" is not understood (understood: {})",
                    known.join(", ")
                )));
            }
        }
    }
    Ok(element(name, type_name, keys))
}
