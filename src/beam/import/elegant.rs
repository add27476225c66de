//! A subset of Elegant's lattice format (`.lte`), read as Cheetah 0.8.4's converter
//! (cheetah/converters/elegant.py) reads it, so that a file means the same in both:
//!
//!     ! comment                      (also `#`)
//!     Q1: QUAD, L=0.3, K1=2.8        (names and types case-insensitive; `&` continues a line)
//!     B1: SBEN, L=1.5, ANGLE=0.35, E1=0, E2=0, HGAP=0.02, FINT=0.5
//!     ARC: LINE=(D1, Q1, 2*D2, -SUB, 3*(D1, Q2))
//!     USE, ARC
//!
//! Types: DRIF/DRIFT/EDRIFT/CSRDRIFT/LSCDRIFT → drift (L); QUAD/QUADRUPOLE/KQUAD → quadrupole
//! (L, K1, TILT); SBEN/SBEND/CSBEND → dipole (L, ANGLE, K1, E1, E2, TILT, HGAP → gap = 2·HGAP,
//! FINT, default 0.5 as Cheetah); RBEN/RBEND → rbend (L, ANGLE, E1, E2, TILT, HGAP, FINT);
//! HKICK/HKIC, VKICK/VKIC (L, KICK) → horizontal/vertical_corrector; KICKER/KICK (L, HKICK,
//! VKICK) → combined_corrector; SEXT/SEXTUPOLE (L, K2, TILT) → sextupole; MARK/MARKER/WATCH →
//! marker; MONI/MONITOR/HMON/VMON (L) → bpm, between two drifts of L/2 (`NAME_predrift`,
//! `NAME_postdrift`) when L > 0, as Cheetah; EMATRIX (L, ORDER = 1, C1..C6, R11..R66, R starting
//! at zero as in Elegant and Cheetah) → custom_transfer_map; SOLE/SOLENOID (L, KS) → solenoid with
//! k = KS/2 (Elegant's KS = B/(Bρ), diffmpc's k = B/(2Bρ); Cheetah's converter drops KS);
//! RFCA/RFCW (L, VOLT, PHASE, FREQ = 500 MHz) → cavity with phase = PHASE − 90° (Elegant's crest
//! is 90°, Cheetah's 0°, as Cheetah's converter). A reversed line `-NAME`
//! reverses the order only (as Cheetah; the elements are not flipped). Values are numbers or
//! quoted RPN expressions of numbers and `+ - * /`. `GROUP` is ignored, as Cheetah does; anything
//! else (other types, parameters, variables, `%` statements) is a config error naming the element
//! and the line, where Cheetah would warn and substitute a drift.

use std::collections::HashMap;

use serde_json::{Map, Value};

use super::{element, too_deep, too_many, Imported, MAX_DEPTH, MAX_ELEMENTS};
use crate::error::{Error, Result};

/// A definition: an element `(type, parameters)` or a line of items.
#[derive(Debug, Clone)]
enum Definition {
    Element {
        name: String,
        type_name: String,
        parameters: Vec<(String, String)>,
        statement: usize,
    },
    Line(Vec<Item>),
}

/// A line item: `[-][N*]NAME` or `[-][N*](items)`.
#[derive(Debug, Clone)]
enum Item {
    Name {
        name: String,
        reversed: bool,
        times: usize,
    },
    Group {
        items: Vec<Item>,
        reversed: bool,
        times: usize,
    },
}

/// The flattened element list of `line` (default: the `USE` line, else the last line defined).
pub fn elements(text: &str, line: Option<&str>) -> Result<Vec<Imported>> {
    let fail = |m: String| Error::Config(format!("Elegant lattice: {m}"));
    let mut definitions: HashMap<String, Definition> = HashMap::new();
    let mut used: Option<String> = None;
    let mut last_line: Option<String> = None;
    for (number, body) in statements(text) {
        let at = |m: String| fail(format!("statement at line {number}: {m}"));
        let upper = body.to_ascii_uppercase();
        if upper == "RETURN" {
            break;
        }
        if let Some(rest) = upper.strip_prefix("USE") {
            if !body.contains(':') && rest.starts_with([' ', ',']) {
                let rest = rest.trim_start_matches([' ', ',']).trim();
                used = Some(unquote(rest).to_string());
                continue;
            }
        }
        if body.starts_with('%') {
            return Err(at("RPN variable statements (%) are not supported".into()));
        }
        let (label, definition) = body.split_once(':').ok_or_else(|| {
            at(format!(
                "expected NAME: TYPE, ... or NAME: LINE=(...), got \"{body}\""
            ))
        })?;
        let label = unquote(label.trim()).to_string();
        let key = label.to_ascii_uppercase();
        if label.is_empty() {
            return Err(at("empty label".into()));
        }
        let definition = definition.trim();
        let parsed = if let Some(items) = line_body(definition) {
            last_line = Some(key.clone());
            Definition::Line(parse_items(items, 0).map_err(|m| at(format!("line {label}: {m}")))?)
        } else {
            let mut parts = split_top(definition, ',').into_iter();
            let type_name = parts.next().unwrap_or_default().trim().to_ascii_lowercase();
            let mut parameters = vec![];
            for part in parts {
                let (k, v) = part.split_once('=').ok_or_else(|| {
                    at(format!(
                        "element {label}: expected PARAMETER=value, got \"{}\"",
                        part.trim()
                    ))
                })?;
                parameters.push((k.trim().to_ascii_lowercase(), v.trim().to_string()));
            }
            Definition::Element {
                name: label.clone(),
                type_name,
                parameters,
                statement: number,
            }
        };
        if definitions.insert(key, parsed).is_some() {
            return Err(at(format!("\"{label}\" is defined twice")));
        }
    }
    let root = match line {
        Some(l) => l.to_ascii_uppercase(),
        None => used
            .or(last_line)
            .ok_or_else(|| fail("no LINE is defined".into()))?,
    };
    match definitions.get(&root) {
        Some(Definition::Line(_)) => {}
        _ => return Err(fail(format!("no line \"{root}\" is defined"))),
    }
    let mut out = vec![];
    let mut stack = vec![];
    expand(
        &Item::Name {
            name: root,
            reversed: false,
            times: 1,
        },
        &definitions,
        &mut stack,
        &mut out,
    )
    .map_err(|e| match e {
        Error::Config(m) => fail(m),
        other => other,
    })?;
    Ok(out)
}

/// Statements with the line number they start on: comments dropped, `&` continuations joined,
/// `;` splitting.
fn statements(text: &str) -> Vec<(usize, String)> {
    let mut out = vec![];
    let mut current = String::new();
    let mut start = 0;
    for (i, raw) in text.lines().enumerate() {
        let line = strip_comment(raw).trim_end();
        if current.is_empty() {
            start = i + 1;
        }
        let (line, continues) = match line.strip_suffix('&') {
            Some(l) => (l, true),
            None => (line, false),
        };
        current.push_str(line);
        current.push(' ');
        if !continues {
            for part in split_top(&current, ';') {
                let part = part.trim();
                if !part.is_empty() {
                    out.push((start, part.to_string()));
                }
            }
            current.clear();
        }
    }
    if !current.trim().is_empty() {
        out.push((start, current.trim().to_string()));
    }
    out
}

fn strip_comment(line: &str) -> &str {
    let mut in_quote = false;
    for (i, c) in line.char_indices() {
        match c {
            '"' => in_quote = !in_quote,
            '!' | '#' if !in_quote => return &line[..i],
            _ => {}
        }
    }
    line
}

/// Splits at `sep` outside quotes and parentheses.
fn split_top(text: &str, sep: char) -> Vec<String> {
    let mut out = vec![];
    let mut depth = 0i32;
    let mut in_quote = false;
    let mut current = String::new();
    for c in text.chars() {
        match c {
            '"' => in_quote = !in_quote,
            '(' if !in_quote => depth += 1,
            ')' if !in_quote => depth -= 1,
            _ => {}
        }
        if c == sep && depth == 0 && !in_quote {
            out.push(std::mem::take(&mut current));
        } else {
            current.push(c);
        }
    }
    out.push(current);
    out
}

fn unquote(s: &str) -> &str {
    s.strip_prefix('"')
        .and_then(|s| s.strip_suffix('"'))
        .unwrap_or(s)
}

/// The inside of `LINE=(...)`, if this is a line definition.
fn line_body(definition: &str) -> Option<&str> {
    let upper = definition.to_ascii_uppercase();
    let rest = upper.strip_prefix("LINE")?.trim_start();
    let rest = rest.strip_prefix('=')?.trim();
    let offset = definition.len() - rest.len();
    let inner = definition[offset..].trim();
    inner.strip_prefix('(')?.strip_suffix(')')
}

fn parse_items(text: &str, depth: usize) -> std::result::Result<Vec<Item>, String> {
    if depth >= MAX_DEPTH {
        return Err(format!(
            "parentheses nested more than {MAX_DEPTH} levels deep"
        ));
    }
    let mut items = vec![];
    for raw in split_top(text, ',') {
        let mut s = raw.trim();
        if s.is_empty() {
            return Err("empty item".into());
        }
        let reversed = if let Some(r) = s.strip_prefix('-') {
            s = r.trim();
            true
        } else {
            false
        };
        let mut times = 1;
        if let Some((count, rest)) = s.split_once('*') {
            if !count.trim().starts_with('(') {
                times = count
                    .trim()
                    .parse::<usize>()
                    .map_err(|_| format!("bad repetition count in \"{}\"", raw.trim()))?;
                s = rest.trim();
            }
        }
        let item = if let Some(inner) = s.strip_prefix('(').and_then(|s| s.strip_suffix(')')) {
            Item::Group {
                items: parse_items(inner, depth + 1)?,
                reversed,
                times,
            }
        } else {
            Item::Name {
                name: unquote(s).to_ascii_uppercase(),
                reversed,
                times,
            }
        };
        items.push(item);
    }
    Ok(items)
}

fn expand(
    item: &Item,
    definitions: &HashMap<String, Definition>,
    stack: &mut Vec<String>,
    out: &mut Vec<Imported>,
) -> Result<()> {
    fn at(stack: &[String]) -> String {
        if stack.is_empty() {
            "top".to_string()
        } else {
            stack.join(" > ")
        }
    }
    let (times, reversed) = match item {
        Item::Name {
            times, reversed, ..
        }
        | Item::Group {
            times, reversed, ..
        } => (*times, *reversed),
    };
    if stack.len() >= MAX_DEPTH {
        return Err(too_deep(&at(stack)));
    }
    for _ in 0..times {
        if out.len() >= MAX_ELEMENTS {
            return Err(too_many(&at(stack)));
        }
        let mut part = vec![];
        match item {
            Item::Group { items, .. } => {
                for i in items {
                    expand(i, definitions, stack, &mut part)?;
                    if part.len() > MAX_ELEMENTS {
                        return Err(too_many(&at(stack)));
                    }
                }
            }
            Item::Name { name, .. } => match definitions.get(name) {
                None => {
                    return Err(Error::Config(format!(
                        "line {}: \"{name}\" is not defined",
                        at(stack)
                    )))
                }
                Some(Definition::Line(items)) => {
                    if stack.contains(name) {
                        return Err(Error::Config(format!(
                            "line {}: contains itself through \"{name}\"",
                            at(stack)
                        )));
                    }
                    stack.push(name.clone());
                    for i in items {
                        expand(i, definitions, stack, &mut part)?;
                        if part.len() > MAX_ELEMENTS {
                            return Err(too_many(&at(stack)));
                        }
                    }
                    stack.pop();
                }
                Some(Definition::Element {
                    name,
                    type_name,
                    parameters,
                    statement,
                }) => {
                    let origin = format!(
                        "line {}: element {name} (statement at line {statement})",
                        at(stack)
                    );
                    convert(name, type_name, parameters, &origin, &mut part)?;
                }
            },
        }
        if reversed {
            part.reverse();
        }
        out.extend(part);
        if out.len() > MAX_ELEMENTS {
            return Err(too_many(&at(stack)));
        }
    }
    Ok(())
}

/// Elegant type → (diffmpc type, [(parameter, diffmpc key, scale)]).
type Parameters = &'static [(&'static str, &'static str, f64)];

const DRIFT: Parameters = &[("l", "length", 1.0)];
const QUAD: Parameters = &[
    ("l", "length", 1.0),
    ("k1", "k1", 1.0),
    ("tilt", "tilt", 1.0),
];
const SBEND: Parameters = &[
    ("l", "length", 1.0),
    ("angle", "angle", 1.0),
    ("k1", "k1", 1.0),
    ("e1", "e1", 1.0),
    ("e2", "e2", 1.0),
    ("tilt", "tilt", 1.0),
    ("hgap", "gap", 2.0),
    ("fint", "fint", 1.0),
];
const RBEND: Parameters = &[
    ("l", "length", 1.0),
    ("angle", "angle", 1.0),
    ("e1", "e1", 1.0),
    ("e2", "e2", 1.0),
    ("tilt", "tilt", 1.0),
    ("hgap", "gap", 2.0),
    ("fint", "fint", 1.0),
];
const KICK: Parameters = &[("l", "length", 1.0), ("kick", "angle", 1.0)];
const KICKER: Parameters = &[
    ("l", "length", 1.0),
    ("hkick", "horizontal_angle", 1.0),
    ("vkick", "vertical_angle", 1.0),
];
const SEXT: Parameters = &[
    ("l", "length", 1.0),
    ("k2", "k2", 1.0),
    ("tilt", "tilt", 1.0),
];
const SOLE: Parameters = &[("l", "length", 1.0), ("ks", "k", 0.5)];
const NONE: Parameters = &[];

const TYPES: &[(&[&str], &str, Parameters)] = &[
    (
        &[
            "drif", "drift", "edrift", "csrdrift", "csrdrif", "lscdrift", "lscdrif",
        ],
        "drift",
        DRIFT,
    ),
    (&["quad", "quadrupole", "kquad"], "quadrupole", QUAD),
    (&["sben", "sbend", "csbend", "csben"], "dipole", SBEND),
    (&["rben", "rbend"], "rbend", RBEND),
    (&["hkick", "hkic"], "horizontal_corrector", KICK),
    (&["vkick", "vkic"], "vertical_corrector", KICK),
    (&["kicker", "kick"], "combined_corrector", KICKER),
    (&["sext", "sextupole"], "sextupole", SEXT),
    (&["mark", "marker"], "marker", NONE),
    (&["sole", "solenoid"], "solenoid", SOLE),
];

fn convert(
    name: &str,
    type_name: &str,
    parameters: &[(String, String)],
    origin: &str,
    out: &mut Vec<Imported>,
) -> Result<()> {
    let fail = |m: String| Error::Config(format!("{origin}: {m}"));
    // GROUP only labels elements for Elegant's own bookkeeping (Cheetah ignores it too).
    let parameters: Vec<(String, String)> = parameters
        .iter()
        .filter(|(p, _)| p != "group")
        .cloned()
        .collect();
    let parameters = parameters.as_slice();
    let push = |out: &mut Vec<Imported>, config: Value| {
        out.push(Imported {
            config,
            origin: origin.to_string(),
        })
    };
    if ["rfca", "rfcw"].contains(&type_name) {
        // As Cheetah's converter: Elegant's phase is 90° on crest (energy gain V sin φ for an
        // electron), Cheetah's 0° (gain −q V cos φ), so phase = PHASE − 90; VOLT in V; FREQ
        // defaults to 500 MHz; a standing-wave cavity.
        let mut keys = Map::new();
        keys.insert("frequency".into(), Value::from(500e6));
        keys.insert("phase".into(), Value::from(-90.0));
        for (p, v) in parameters {
            let x = value(v).map_err(|m| fail(format!("{}: {m}", p.to_uppercase())))?;
            let (key, x) = match p.as_str() {
                "l" => ("length", x),
                "volt" => ("voltage", x),
                "phase" => ("phase", x - 90.0),
                "freq" => ("frequency", x),
                _ => {
                    return Err(fail(format!(
                        "{} parameter \"{}\" is not understood (understood: L, VOLT, PHASE, FREQ)",
                        type_name.to_uppercase(),
                        p.to_uppercase()
                    )))
                }
            };
            keys.insert(key.into(), Value::from(x));
        }
        push(out, element(name, "cavity", keys));
        return Ok(());
    }
    if type_name == "watch" {
        // WATCH writes particle files in Elegant; here (as in Cheetah) it is a marker.
        if let Some((p, _)) = parameters.iter().find(|(p, _)| p != "filename") {
            return Err(fail(format!(
                "WATCH parameter \"{}\" is not understood",
                p.to_uppercase()
            )));
        }
        push(out, element(name, "marker", Map::new()));
        return Ok(());
    }
    if type_name == "ematrix" {
        // As Cheetah: R starts at zero (Elegant's convention), Rij and Ci fill it, R[6][6] = 1.
        let mut r = [[0.0f64; 7]; 7];
        r[6][6] = 1.0;
        let mut keys = Map::new();
        for (p, v) in parameters {
            let x = value(v).map_err(|m| fail(format!("{}: {m}", p.to_uppercase())))?;
            let digit = |c: Option<char>| {
                c.and_then(|c| c.to_digit(10))
                    .filter(|d| (1..=6).contains(d))
            };
            let mut chars = p.chars();
            match (
                chars.next(),
                digit(chars.next()),
                digit(chars.next()),
                chars.next(),
            ) {
                (Some('l'), None, None, None) if p == "l" => {
                    keys.insert("length".into(), Value::from(x));
                }
                (Some('o'), ..) if p == "order" => {
                    if x != 1.0 {
                        return Err(fail(format!(
                            "EMATRIX ORDER={x}: only first order is supported"
                        )));
                    }
                }
                (Some('r'), Some(i), Some(j), None) => r[i as usize - 1][j as usize - 1] = x,
                (Some('c'), Some(i), None, None) => r[i as usize - 1][6] = x,
                _ => {
                    return Err(fail(format!(
                        "EMATRIX parameter \"{}\" is not understood (understood: L, ORDER, \
                         C1..C6, R11..R66)",
                        p.to_uppercase()
                    )))
                }
            }
        }
        keys.insert("map".into(), serde_json::json!(r));
        push(out, element(name, "custom_transfer_map", keys));
        return Ok(());
    }
    if ["moni", "monitor", "hmon", "vmon"].contains(&type_name) {
        let mut length = 0.0;
        for (p, v) in parameters {
            if p != "l" {
                return Err(fail(format!(
                    "{} parameter \"{}\" is not understood (understood: L)",
                    type_name.to_uppercase(),
                    p.to_uppercase()
                )));
            }
            length = value(v).map_err(|m| fail(format!("L: {m}")))?;
        }
        if length != 0.0 {
            let drift = |suffix: &str| {
                let mut keys = Map::new();
                keys.insert("length".into(), Value::from(length / 2.0));
                element(&format!("{name}_{suffix}"), "drift", keys)
            };
            push(out, drift("predrift"));
            push(out, element(name, "bpm", Map::new()));
            push(out, drift("postdrift"));
        } else {
            push(out, element(name, "bpm", Map::new()));
        }
        return Ok(());
    }
    let Some((_, ours, table)) = TYPES
        .iter()
        .find(|(names, _, _)| names.contains(&type_name))
    else {
        return Err(fail(format!(
            "Elegant type \"{}\" is not supported (supported: DRIF, QUAD, SBEN/CSBEND, RBEN, \
             HKICK, VKICK, KICKER, SEXT, MARK, WATCH, MONI, SOLE, EMATRIX, RFCA/RFCW)",
            type_name.to_uppercase()
        )));
    };
    let mut keys = Map::new();
    if *ours == "dipole" {
        // Elegant's and Cheetah's default fringe integral.
        keys.insert("fint".into(), Value::from(0.5));
    }
    for (p, v) in parameters {
        let Some((_, key, scale)) = table.iter().find(|(q, _, _)| q == p) else {
            let known: Vec<String> = table.iter().map(|(q, _, _)| q.to_uppercase()).collect();
            return Err(fail(format!(
                "{} parameter \"{}\" is not understood (understood: {})",
                type_name.to_uppercase(),
                p.to_uppercase(),
                known.join(", ")
            )));
        };
        let x = value(v).map_err(|m| fail(format!("{}: {m}", p.to_uppercase())))?;
        keys.insert((*key).to_string(), Value::from(x * scale));
    }
    push(out, element(name, ours, keys));
    Ok(())
}

/// A number, or a quoted RPN expression of numbers and + − × ÷.
fn value(text: &str) -> std::result::Result<f64, String> {
    let text = text.trim();
    if let Ok(x) = text.parse::<f64>() {
        return Ok(x);
    }
    let Some(inner) = text.strip_prefix('"').and_then(|t| t.strip_suffix('"')) else {
        return Err(format!("\"{text}\" is not a number"));
    };
    let mut stack: Vec<f64> = vec![];
    for token in inner.split_whitespace() {
        if let Ok(x) = token.parse::<f64>() {
            stack.push(x);
            continue;
        }
        let (Some(b), Some(a)) = (stack.pop(), stack.pop()) else {
            return Err(format!("RPN \"{inner}\": \"{token}\" needs two operands"));
        };
        stack.push(match token {
            "+" => a + b,
            "-" => a - b,
            "*" => a * b,
            "/" => a / b,
            other => {
                return Err(format!(
                    "RPN \"{inner}\": \"{other}\" is not supported (numbers and + - * / only)"
                ))
            }
        });
    }
    match stack.as_slice() {
        [x] => Ok(*x),
        _ => Err(format!("RPN \"{inner}\" does not reduce to one number")),
    }
}
