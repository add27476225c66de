//! Bad beamline configs fail with `Error::Config` naming the element (or list entry) and the key.

use diffmpc::beam::BeamlinePlant;
use diffmpc::plants::plant_from_value;
use diffmpc::{Error, Plant};
use serde_json::{json, Value};

fn good() -> Value {
    json!({
        "kind": "beamline", "species": "proton", "energy_ev": 1038272089.4300001,
        "beam": {"sigma_x": 0.005, "sigma_px": 0.001, "sigma_y": 0.0045, "sigma_py": 0.0009,
                 "sigma_tau": 0.001, "sigma_p": 0.001},
        "elements": [
            {"type": "drift", "name": "D1", "length": 1.0},
            {"type": "quadrupole", "name": "Q1", "length": 0.3, "k1": 2.8},
            {"type": "dipole", "name": "B1", "length": 1.5, "angle": 0.35, "e1": 0.1},
            {"type": "marker", "name": "M"}
        ],
        "inputs": ["Q1.k1"],
        "parameters": ["beam.sigma_x"],
        "measurements": ["M.sigma_x", "M.sigma_y"]
    })
}

/// Builds `config` through the plant registry and returns the config error message.
fn config_error(config: Value) -> String {
    match plant_from_value(&config) {
        Err(Error::Config(message)) => message,
        Err(other) => panic!("expected a config error, got {other:?}"),
        Ok(_) => panic!("expected a config error, the config was accepted"),
    }
}

fn assert_mentions(message: &str, parts: &[&str]) {
    for part in parts {
        assert!(
            message.contains(part),
            "message {message:?} does not mention {part:?}"
        );
    }
}

#[test]
fn the_good_config_builds_through_the_registry() {
    let plant = plant_from_value(&good()).unwrap();
    assert_eq!(plant.kind(), "beamline");
    assert_eq!(plant.dims().nu, 1);
}

#[test]
fn unknown_element_type_names_the_element() {
    let mut c = good();
    c["elements"][1]["type"] = json!("wiggler");
    let m = config_error(c);
    assert_mentions(
        &m,
        &[
            "elements[1] (Q1).type",
            "unknown element type \"wiggler\"",
            "quadrupole",
        ],
    );
}

#[test]
fn unknown_element_key_names_the_element_and_key() {
    let mut c = good();
    c["elements"][1]["k3"] = json!(1.0);
    let m = config_error(c);
    assert_mentions(&m, &["elements[1] (Q1)", "unknown key \"k3\"", "k1"]);
}

#[test]
fn duplicate_names_are_rejected() {
    let mut c = good();
    c["elements"][2]["name"] = json!("Q1");
    let m = config_error(c);
    assert_mentions(
        &m,
        &[
            "elements[2] (Q1).name",
            "duplicate element name \"Q1\"",
            "elements[1]",
        ],
    );
}

#[test]
fn a_path_to_a_missing_element_is_rejected() {
    let mut c = good();
    c["inputs"] = json!(["Q9.k1"]);
    assert_mentions(
        &config_error(c),
        &["inputs[0]", "\"Q9.k1\"", "no element named \"Q9\""],
    );
    let mut c = good();
    c["measurements"] = json!(["M.sigma_x", "DIAG.sigma_y"]);
    assert_mentions(
        &config_error(c),
        &["measurements[1]", "no element named \"DIAG\""],
    );
}

#[test]
fn a_path_to_a_missing_key_is_rejected() {
    let mut c = good();
    c["inputs"] = json!(["Q1.angle"]);
    assert_mentions(
        &config_error(c),
        &[
            "inputs[0]",
            "element Q1",
            "a quadrupole has no key \"angle\"",
            "k1",
        ],
    );
    let mut c = good();
    c["parameters"] = json!(["beam.sigma_z"]);
    assert_mentions(
        &config_error(c),
        &["parameters[0]", "the beam has no key \"sigma_z\""],
    );
    let mut c = good();
    c["inputs"] = json!(["M.length"]);
    assert_mentions(
        &config_error(c),
        &["inputs[0]", "a marker has no numeric keys"],
    );
    let mut c = good();
    c["measurements"] = json!(["M.sigma_z"]);
    assert_mentions(
        &config_error(c),
        &["measurements[0]", "unknown quantity \"sigma_z\""],
    );
    let mut c = good();
    c["inputs"] = json!(["Q1k1"]);
    assert_mentions(&config_error(c), &["inputs[0]", "not a path"]);
}

#[test]
fn a_path_listed_twice_is_rejected() {
    let mut c = good();
    c["parameters"] = json!(["Q1.k1"]);
    assert_mentions(
        &config_error(c),
        &["parameters[0]", "\"Q1.k1\"", "already inputs[0]"],
    );
}

#[test]
fn a_covariance_that_is_not_positive_definite_is_rejected() {
    let mut c = good();
    // |cov_x_px| > sigma_x sigma_px.
    c["beam"]["cov_x_px"] = json!(0.006e-3);
    let m = config_error(c);
    assert_mentions(&m, &["beam", "not positive definite", "cov_x_px"]);
    let mut c = good();
    c["beam"]["sigma_px"] = json!(0.0);
    assert_mentions(&config_error(c), &["beam.sigma_px", "must be > 0"]);
    let mut c = good();
    c["beam"]["sigma_p"] = json!(-1e-3);
    assert_mentions(&config_error(c), &["beam.sigma_p", "must be > 0"]);
    let mut c = good();
    c["beam"]["emittance"] = json!(1e-6);
    assert_mentions(&config_error(c), &["beam", "unknown key \"emittance\""]);
}

#[test]
fn zero_negative_or_sub_rest_mass_energies_are_rejected() {
    for bad in [0.0, -1e8] {
        let mut c = good();
        c["energy_ev"] = json!(bad);
        assert_mentions(&config_error(c), &["energy_ev", "must be > 0"]);
    }
    let mut c = good();
    c["energy_ev"] = json!(5e8);
    assert_mentions(
        &config_error(c),
        &["energy_ev", "not above the rest energy"],
    );
    for bad in [0.0, -1.0] {
        let mut c = good();
        c.as_object_mut().unwrap().remove("energy_ev");
        c["kinetic_energy_ev"] = json!(bad);
        assert_mentions(&config_error(c), &["kinetic_energy_ev", "must be > 0"]);
    }
    let mut c = good();
    c["kinetic_energy_ev"] = json!(1e8);
    assert_mentions(&config_error(c), &["energy_ev", "exactly one"]);
    let mut c = good();
    c.as_object_mut().unwrap().remove("energy_ev");
    assert_mentions(&config_error(c), &["energy_ev", "required"]);
}

#[test]
fn bad_species_are_rejected() {
    let mut c = good();
    c["species"] = json!("muon");
    assert_mentions(&config_error(c), &["species", "unknown species \"muon\""]);
    let mut c = good();
    c["species"] = json!({"mass_ev": -1.0, "charge_e": 1.0});
    assert_mentions(&config_error(c), &["species.mass_ev", "must be > 0"]);
    let mut c = good();
    c["species"] = json!({"mass_ev": 1e9, "charge": 1.0});
    assert_mentions(&config_error(c), &["species", "charge_e"]);
}

#[test]
fn impossible_element_values_name_the_element_and_key() {
    let mut c = good();
    c["elements"][0]["length"] = json!(-1.0);
    assert_mentions(
        &config_error(c),
        &["elements[0] (D1).length", "must be ≥ 0"],
    );
    let mut c = good();
    c["elements"][2]["length"] = json!(0.0);
    assert_mentions(
        &config_error(c),
        &["elements[2] (B1).length", "path length > 0"],
    );
    let mut c = good();
    c["elements"][2]["e1"] = json!(1.6);
    assert_mentions(&config_error(c), &["elements[2] (B1).e1", "(−π/2, π/2)"]);
    let mut c = good();
    c["elements"][1]["misalignment"] = json!([1e-3]);
    assert_mentions(
        &config_error(c),
        &["elements[1] (Q1).misalignment", "[dx, dy]"],
    );
    let mut c = good();
    c["elements"][1]["k1"] = json!("strong");
    assert_mentions(
        &config_error(c),
        &["elements[1] (Q1).k1", "expected a number"],
    );
    let mut c = good();
    c["elements"][3]["name"] = json!("beam");
    assert_mentions(&config_error(c), &["elements[3] (beam).name"]);
}

#[test]
fn unknown_top_level_keys_and_missing_lists_are_rejected() {
    let mut c = good();
    c["horizon"] = json!(5);
    assert_mentions(&config_error(c), &["top level", "unknown key \"horizon\""]);
    let mut c = good();
    c["inputs"] = json!([]);
    assert_mentions(&config_error(c), &["inputs", "at least one input"]);
    let mut c = good();
    c["measurements"] = json!([]);
    assert_mentions(
        &config_error(c),
        &["measurements", "at least one measurement"],
    );
}

#[test]
fn runtime_values_that_break_the_beam_are_invalid_arguments_naming_the_path() {
    let mut plant = BeamlinePlant::from_config(&good()).unwrap();
    let mut y = [0.0; 2];
    match plant.step(&[], &[2.8], &[-0.001], &mut [], &mut y) {
        Err(Error::InvalidArgument(m)) => assert_mentions(&m, &["theta[0]", "beam.sigma_x"]),
        other => panic!("{other:?}"),
    }
    let mut c = good();
    c["parameters"] = json!(["beam.cov_x_px"]);
    let mut plant = BeamlinePlant::from_config(&c).unwrap();
    match plant.step(&[], &[2.8], &[1e-5], &mut [], &mut y) {
        Err(Error::InvalidArgument(m)) => {
            assert_mentions(&m, &["not positive definite", "cov_x_px"])
        }
        other => panic!("{other:?}"),
    }
    let mut c = good();
    c["inputs"] = json!(["B1.length"]);
    let mut plant = BeamlinePlant::from_config(&c).unwrap();
    match plant.step(&[], &[0.0], &[0.005], &mut [], &mut y) {
        Err(Error::InvalidArgument(m)) => assert_mentions(&m, &["B1.length", "path length > 0"]),
        other => panic!("{other:?}"),
    }
    // And a good call after a failed one still works.
    plant.step(&[], &[1.5], &[0.005], &mut [], &mut y).unwrap();
}
