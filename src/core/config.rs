//! Strict reading of JSON configs: every key is consumed explicitly, and whatever is left over is an
//! unknown key, reported with the keys that would have been accepted. Messages name the path
//! (`"elements[3] (Q2).k1: expected a number, got a string"`).

use std::collections::BTreeSet;

use serde_json::{Map, Value};

use crate::error::{Error, Result};

/// Parses a JSON document, mapping syntax errors to [`Error::Config`] with line and column.
pub fn parse_json(text: &str) -> Result<Value> {
    serde_json::from_str(text).map_err(|e| Error::Config(format!("malformed JSON: {e}")))
}

fn type_name(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

/// One JSON object being read. Call [`ConfigObject::finish`] after taking every key you know.
pub struct ConfigObject<'a> {
    path: String,
    map: &'a Map<String, Value>,
    known: BTreeSet<&'static str>,
}

impl<'a> ConfigObject<'a> {
    pub fn new(path: &str, value: &'a Value) -> Result<Self> {
        match value {
            Value::Object(map) => Ok(ConfigObject {
                path: path.to_string(),
                map,
                known: BTreeSet::new(),
            }),
            other => Err(Error::Config(format!(
                "{path}: expected an object, got {}",
                type_name(other)
            ))),
        }
    }

    /// The dotted path of a key of this object, for messages.
    pub fn key_path(&self, key: &str) -> String {
        if self.path.is_empty() {
            key.to_string()
        } else {
            format!("{}.{key}", self.path)
        }
    }

    pub fn path(&self) -> &str {
        &self.path
    }

    /// A config error about `key` of this object.
    pub fn error(&self, key: &str, message: impl std::fmt::Display) -> Error {
        Error::Config(format!("{}: {message}", self.key_path(key)))
    }

    pub fn has(&self, key: &str) -> bool {
        self.map.contains_key(key)
    }

    /// The raw value of `key`, marking it known.
    pub fn value(&mut self, key: &'static str) -> Option<&'a Value> {
        self.known.insert(key);
        self.map.get(key)
    }

    pub fn required_value(&mut self, key: &'static str) -> Result<&'a Value> {
        self.value(key)
            .ok_or_else(|| self.error(key, "required key is missing"))
    }

    pub fn f64(&mut self, key: &'static str) -> Result<Option<f64>> {
        match self.value(key) {
            None => Ok(None),
            Some(v) => self.as_f64(key, v).map(Some),
        }
    }

    pub fn required_f64(&mut self, key: &'static str) -> Result<f64> {
        let v = self.required_value(key)?;
        self.as_f64(key, v)
    }

    pub fn f64_or(&mut self, key: &'static str, default: f64) -> Result<f64> {
        Ok(self.f64(key)?.unwrap_or(default))
    }

    fn as_f64(&self, key: &str, v: &Value) -> Result<f64> {
        let x = v
            .as_f64()
            .ok_or_else(|| self.error(key, format!("expected a number, got {}", type_name(v))))?;
        if !x.is_finite() {
            return Err(self.error(key, "must be finite"));
        }
        Ok(x)
    }

    pub fn usize(&mut self, key: &'static str) -> Result<Option<usize>> {
        match self.value(key) {
            None => Ok(None),
            Some(v) => v.as_u64().map(|n| Some(n as usize)).ok_or_else(|| {
                self.error(key, format!("expected a non-negative integer, got {v}"))
            }),
        }
    }

    pub fn usize_or(&mut self, key: &'static str, default: usize) -> Result<usize> {
        Ok(self.usize(key)?.unwrap_or(default))
    }

    /// A count in `[min, max]` (`default` when absent). Counts size buffers, so every one a
    /// config can set has a documented ceiling: an absurd value is a config error, never an
    /// allocation that aborts the process.
    pub fn usize_in(
        &mut self,
        key: &'static str,
        default: usize,
        min: usize,
        max: usize,
    ) -> Result<usize> {
        let n = self.usize_or(key, default)?;
        if n < min || n > max {
            return Err(self.error(key, format!("must be between {min} and {max}, got {n}")));
        }
        Ok(n)
    }

    pub fn bool_or(&mut self, key: &'static str, default: bool) -> Result<bool> {
        match self.value(key) {
            None => Ok(default),
            Some(Value::Bool(b)) => Ok(*b),
            Some(v) => Err(self.error(key, format!("expected a boolean, got {}", type_name(v)))),
        }
    }

    pub fn str(&mut self, key: &'static str) -> Result<Option<&'a str>> {
        match self.value(key) {
            None => Ok(None),
            Some(Value::String(s)) => Ok(Some(s.as_str())),
            Some(v) => Err(self.error(key, format!("expected a string, got {}", type_name(v)))),
        }
    }

    pub fn required_str(&mut self, key: &'static str) -> Result<&'a str> {
        self.str(key)?
            .ok_or_else(|| self.error(key, "required key is missing"))
    }

    /// An array of finite numbers.
    pub fn f64_array(&mut self, key: &'static str) -> Result<Option<Vec<f64>>> {
        match self.value(key) {
            None => Ok(None),
            Some(v) => f64_array(&self.key_path(key), v).map(Some),
        }
    }

    /// An array of strings.
    pub fn str_array(&mut self, key: &'static str) -> Result<Option<Vec<&'a str>>> {
        match self.value(key) {
            None => Ok(None),
            Some(Value::Array(items)) => items
                .iter()
                .enumerate()
                .map(|(i, item)| {
                    item.as_str().ok_or_else(|| {
                        self.error(
                            key,
                            format!("[{i}]: expected a string, got {}", type_name(item)),
                        )
                    })
                })
                .collect::<Result<Vec<_>>>()
                .map(Some),
            Some(v) => Err(self.error(key, format!("expected an array, got {}", type_name(v)))),
        }
    }

    /// A nested object, to be read (and finished) on its own.
    pub fn object(&mut self, key: &'static str) -> Result<Option<ConfigObject<'a>>> {
        let path = self.key_path(key);
        match self.value(key) {
            None => Ok(None),
            Some(v) => ConfigObject::new(&path, v).map(Some),
        }
    }

    /// Fails on any key that was not taken, listing the accepted ones.
    pub fn finish(self) -> Result<()> {
        let unknown: Vec<&String> = self
            .map
            .keys()
            .filter(|k| !self.known.contains(k.as_str()))
            .collect();
        if let Some(first) = unknown.first() {
            let known: Vec<&str> = self.known.iter().copied().collect();
            let at = if self.path.is_empty() {
                "top level".to_string()
            } else {
                self.path.clone()
            };
            return Err(Error::Config(format!(
                "{at}: unknown key \"{first}\" (known keys: {})",
                known.join(", ")
            )));
        }
        Ok(())
    }
}

/// An array of finite numbers at `path`.
pub fn f64_array(path: &str, v: &Value) -> Result<Vec<f64>> {
    let items = v
        .as_array()
        .ok_or_else(|| Error::Config(format!("{path}: expected an array, got {}", type_name(v))))?;
    items
        .iter()
        .enumerate()
        .map(|(i, item)| match item.as_f64() {
            Some(x) if x.is_finite() => Ok(x),
            _ => Err(Error::Config(format!(
                "{path}[{i}]: expected a finite number, got {item}"
            ))),
        })
        .collect()
}

/// A rectangular matrix given as an array of rows.
pub fn f64_matrix(path: &str, v: &Value) -> Result<Vec<Vec<f64>>> {
    let rows = v.as_array().ok_or_else(|| {
        Error::Config(format!(
            "{path}: expected an array of rows, got {}",
            type_name(v)
        ))
    })?;
    let matrix: Vec<Vec<f64>> = rows
        .iter()
        .enumerate()
        .map(|(i, row)| f64_array(&format!("{path}[{i}]"), row))
        .collect::<Result<_>>()?;
    if let Some(first) = matrix.first() {
        if let Some((i, row)) = matrix
            .iter()
            .enumerate()
            .find(|(_, r)| r.len() != first.len())
        {
            return Err(Error::Config(format!(
                "{path}[{i}]: row has {} entries, row 0 has {}",
                row.len(),
                first.len()
            )));
        }
    }
    Ok(matrix)
}
