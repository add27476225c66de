//! Lattices from other codes as a beamline config's element list (docs/config.md, `"lattice"`):
//! [`cheetah_json`] reads what Cheetah 0.8.4's `Segment.to_lattice_json` writes (nested segments
//! included), [`elegant`] a subset of Elegant's `.lte` format. Both translate into the element
//! objects of a `"kind": "beamline"` config, which are then read exactly like hand-written ones
//! (same keys, same checks), each labelled with where it came from for messages.
//!
//! Element names must be unique for `ELEMENT.key` paths, but lines reuse elements (a drift `D1`
//! ten times): the first occurrence keeps its name, the k-th (k ≥ 2) is `NAME#k`. Each
//! occurrence is its own element: a path names one occurrence.

pub mod cheetah_json;
pub mod elegant;

use std::collections::HashMap;

use serde_json::{Map, Value};

use crate::core::config::ConfigObject;
use crate::error::{Error, Result};

/// Limits that keep a hostile file a config error rather than a stack overflow or an exhausted
/// memory (the C boundary must not abort): nesting of lines/segments/parentheses, elements after
/// flattening, and the size of a lattice file.
pub const MAX_DEPTH: usize = 200;
pub const MAX_ELEMENTS: usize = 100_000;
pub const MAX_FILE_BYTES: u64 = 64 << 20;

/// One element object of a beamline config and a label saying where it came from.
#[derive(Debug, Clone, PartialEq)]
pub struct Imported {
    pub config: Value,
    pub origin: String,
}

/// Builds an element object `{"name", "type", keys...}`.
pub(crate) fn element(name: &str, type_name: &str, keys: Map<String, Value>) -> Value {
    let mut object = Map::new();
    object.insert("name".into(), Value::String(name.into()));
    object.insert("type".into(), Value::String(type_name.into()));
    object.extend(keys);
    Value::Object(object)
}

/// Renames repeated occurrences `NAME#2`, `NAME#3`, ... (see the module doc).
pub(crate) fn make_names_unique(items: &mut [Imported]) -> Result<()> {
    let mut count: HashMap<String, usize> = HashMap::new();
    let originals: Vec<String> = items
        .iter()
        .map(|i| i.config["name"].as_str().unwrap_or_default().to_string())
        .collect();
    for (item, name) in items.iter_mut().zip(&originals) {
        let n = count.entry(name.clone()).or_insert(0);
        *n += 1;
        if *n > 1 {
            let renamed = format!("{name}#{n}");
            if originals.contains(&renamed) {
                return Err(Error::Config(format!(
                    "{}: the lattice uses \"{name}\" {n} times and also has an element named \
                     \"{renamed}\", the name its occurrence {n} would get",
                    item.origin
                )));
            }
            item.config["name"] = Value::String(renamed);
        }
    }
    Ok(())
}

/// The elements of a config's `"lattice"` object: `{"format": "cheetah_json" | "elegant",
/// exactly one of "file" (a path, relative to the working directory), "json" (Cheetah's lattice
/// JSON inline) or "text" (Elegant's text inline), and optionally "line"}`.
pub fn read(obj: &mut ConfigObject) -> Result<Vec<Imported>> {
    let format = obj.required_str("format")?;
    let file = obj.str("file")?;
    let line = obj.str("line")?;
    let mut items = match format {
        "cheetah_json" => {
            let inline = obj.value("json");
            let document = match (file, inline) {
                (Some(path), None) => cheetah_json::parse(&read_file(obj, path)?)
                    .map_err(|e| obj.error("file", format!("{path}: {e}")))?,
                (None, Some(v)) => v.clone(),
                _ => return Err(obj.error("file", "give exactly one of \"file\" and \"json\"")),
            };
            cheetah_json::elements(&document, line).map_err(|e| prefix(obj, e))?
        }
        "elegant" => {
            let inline = obj.str("text")?;
            let text = match (file, inline) {
                (Some(path), None) => read_file(obj, path)?,
                (None, Some(t)) => t.to_string(),
                _ => return Err(obj.error("file", "give exactly one of \"file\" and \"text\"")),
            };
            elegant::elements(&text, line).map_err(|e| prefix(obj, e))?
        }
        other => {
            return Err(obj.error(
                "format",
                format!("expected \"cheetah_json\" or \"elegant\", got \"{other}\""),
            ))
        }
    };
    make_names_unique(&mut items)?;
    Ok(items)
}

/// A regular file of at most [`MAX_FILE_BYTES`] (not a device or a pipe, which could hang).
fn read_file(obj: &ConfigObject, path: &str) -> Result<String> {
    let fail = |m: String| obj.error("file", format!("cannot read {path}: {m}"));
    let meta = std::fs::metadata(path).map_err(|e| fail(e.to_string()))?;
    if !meta.is_file() {
        return Err(fail("not a regular file".into()));
    }
    if meta.len() > MAX_FILE_BYTES {
        return Err(fail(format!(
            "{} bytes, more than the {MAX_FILE_BYTES} a lattice file may have",
            meta.len()
        )));
    }
    std::fs::read_to_string(path).map_err(|e| fail(e.to_string()))
}

/// The error for a lattice that flattens to more than [`MAX_ELEMENTS`].
pub(crate) fn too_many(at: &str) -> Error {
    Error::Config(format!(
        "line {at}: the lattice flattens to more than {MAX_ELEMENTS} elements"
    ))
}

/// The error for nesting deeper than [`MAX_DEPTH`].
pub(crate) fn too_deep(at: &str) -> Error {
    Error::Config(format!(
        "line {at}: nested more than {MAX_DEPTH} levels deep"
    ))
}

fn prefix(obj: &ConfigObject, e: Error) -> Error {
    match e {
        Error::Config(m) => Error::Config(format!("{}: {m}", obj.path())),
        other => other,
    }
}
