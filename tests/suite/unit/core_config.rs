//! Unit tests of `src/core/config.rs` (moved out of the crate: a `#[cfg(test)]` module makes `cargo test`
//! compile the whole library a second time, as its own test harness).

use diffmpc::core::config::*;
#[allow(unused_imports)]
use diffmpc::error::{Error, Result};
#[allow(unused_imports)]
use serde_json::{Map, Value};
#[allow(unused_imports)]
use std::collections::BTreeSet;

#[test]
fn unknown_key_is_named_with_the_known_ones() {
    let v = parse_json(r#"{"length": 1.0, "lenght": 2.0}"#).unwrap();
    let mut obj = ConfigObject::new("elements[0] (D1)", &v).unwrap();
    assert_eq!(obj.required_f64("length").unwrap(), 1.0);
    let err = obj.finish().unwrap_err().to_string();
    assert!(
        err.contains("elements[0] (D1): unknown key \"lenght\""),
        "{err}"
    );
    assert!(err.contains("known keys: length"), "{err}");
}

#[test]
fn wrong_type_names_the_key_and_the_type() {
    let v = parse_json(r#"{"k1": "strong"}"#).unwrap();
    let mut obj = ConfigObject::new("Q1", &v).unwrap();
    let err = obj.required_f64("k1").unwrap_err().to_string();
    assert!(
        err.contains("Q1.k1: expected a number, got a string"),
        "{err}"
    );
}

#[test]
fn malformed_json_reports_the_position() {
    let err = parse_json("{\"a\": ").unwrap_err().to_string();
    assert!(
        err.contains("malformed JSON") && err.contains("line 1"),
        "{err}"
    );
}
