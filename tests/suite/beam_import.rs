//! Lattice import (`"lattice"` in a beamline config): Cheetah 0.8.4's lattice JSON and an Elegant
//! subset, against Cheetah itself and against the hand-written IPF config.
//!
//! Fixtures (tests/data/beam/, made by scripts/fixtures/cheetah_elements.py with Cheetah 0.8.4):
//! `ipf_cheetah_lattice.json` (the IPF line as nested Cheetah segments, written by
//! `Segment.to_lattice_json`), `zoo_cheetah_lattice.json` + `zoo_reference.json` (every class
//! the moment plant reads, with a repeated and a nested segment, and Cheetah's ParameterBeam
//! moments after every element), `ipf.lte` (hand-written) + `ipf_elegant_reference.json`
//! (Cheetah's `Segment.from_elegant` of it, tracked).

use diffmpc::beam::element::Element;
use diffmpc::beam::optics::Key;
use diffmpc::beam::{BeamlinePlant, Lattice};
use diffmpc::core::config::parse_json;
use diffmpc::Plant;
use serde_json::{json, Value};

fn path(relative: &str) -> String {
    format!("{}/{relative}", env!("CARGO_MANIFEST_DIR"))
}

fn read(relative: &str) -> Value {
    let p = path(relative);
    parse_json(&std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{p}: {e}"))).unwrap()
}

fn vector(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

/// The IPF config with its element list replaced by an imported lattice.
fn ipf_with(lattice: Value) -> Value {
    let mut config = read("data/ipf/plant.json");
    config.as_object_mut().unwrap().remove("elements");
    config["lattice"] = lattice;
    config
}

fn eval(plant: &mut BeamlinePlant, u: &[f64], theta: &[f64]) -> Vec<f64> {
    let mut y = vec![0.0; plant.dims().ny];
    plant.step(&[], u, theta, &mut [], &mut y).unwrap();
    y
}

/// The imported IPF plant gives the hand-written plant's sizes (≤ 1e-13 relative: the same maps
/// in the same order, so in practice bit-identical) and Cheetah's (≤ 1e-12, the bound of
/// tests/suite/beam_cheetah.rs) at the six cases of tests/data/ipf/cheetah_reference.json.
fn assert_same_as_ipf(imported: &Value, what: &str) {
    let mut ours = BeamlinePlant::from_config(imported).unwrap();
    let mut direct = BeamlinePlant::from_config(&read("data/ipf/plant.json")).unwrap();
    let reference = read("tests/data/ipf/cheetah_reference.json");
    let mut worst: f64 = 0.0;
    for case in reference["cases"].as_array().unwrap() {
        let (u, theta) = (vector(&case["u"]), vector(&case["theta"]));
        let a = eval(&mut ours, &u, &theta);
        let b = eval(&mut direct, &u, &theta);
        let cheetah = vector(&case["y"]);
        for i in 0..a.len() {
            let err = (a[i] - b[i]).abs() / b[i].abs();
            worst = worst.max(err);
            assert!(
                err <= 1e-13,
                "{what}: y[{i}] imported {} vs config {}",
                a[i],
                b[i]
            );
            assert!(
                (a[i] - cheetah[i]).abs() <= 1e-12 * cheetah[i].abs(),
                "{what}: y[{i}] {} vs Cheetah {}",
                a[i],
                cheetah[i]
            );
        }
    }
    eprintln!("{what}: worst relative difference to the hand-written config {worst:e}");
}

#[test]
fn the_ipf_line_written_by_cheetah_imports_to_the_same_sizes() {
    let config = ipf_with(json!({
        "format": "cheetah_json",
        "file": path("tests/data/beam/ipf_cheetah_lattice.json"),
    }));
    assert_same_as_ipf(&config, "Cheetah lattice JSON");
    // Same element names in the same order as the hand-written list, out of nested segments.
    let imported = Lattice::from_config(&config).unwrap();
    let direct = Lattice::from_config(&read("data/ipf/plant.json")).unwrap();
    let names = |l: &Lattice| {
        l.elements
            .iter()
            .map(|e| e.name.clone())
            .collect::<Vec<_>>()
    };
    assert_eq!(names(&imported), names(&direct));
    // Cheetah writes fringe_integral_exit explicitly, so an imported dipole's fint_exit is its
    // own value (as in Cheetah, where it is a separate tensor) rather than following fint; the
    // maps are the same.
    for (a, b) in imported.elements.iter().zip(&direct.elements) {
        assert_eq!(a.element.type_name(), b.element.type_name());
        assert_eq!(
            a.element.optics().map(&imported.rel),
            b.element.optics().map(&direct.rel),
            "{}",
            a.name
        );
    }
}

#[test]
fn an_inline_cheetah_document_equals_the_file() {
    let file = path("tests/data/beam/ipf_cheetah_lattice.json");
    let document = parse_json(&std::fs::read_to_string(&file).unwrap()).unwrap();
    let inline = Lattice::from_config(&ipf_with(
        json!({"format": "cheetah_json", "json": document}),
    ))
    .unwrap();
    let from_file =
        Lattice::from_config(&ipf_with(json!({"format": "cheetah_json", "file": file}))).unwrap();
    assert_eq!(inline, from_file);
}

#[test]
fn the_ipf_line_in_elegant_format_imports_to_the_same_sizes() {
    let config = ipf_with(json!({"format": "elegant", "file": path("tests/data/beam/ipf.lte")}));
    assert_same_as_ipf(&config, "Elegant");
    // And Cheetah's own reading of the same file, at the nominal settings.
    let reference = read("tests/data/beam/ipf_elegant_reference.json");
    let mut plant = BeamlinePlant::from_config(&config).unwrap();
    let (u, theta) = (plant.nominal_input(), plant.nominal_theta());
    let y = eval(&mut plant, &u, &theta);
    for (k, diag) in ["diag_a", "diag_b", "diag_c", "diag_d"].iter().enumerate() {
        for (j, q) in ["sigma_x", "sigma_y"].iter().enumerate() {
            let theirs = reference["diagnostics"][diag][q].as_f64().unwrap();
            let ours = y[2 * k + j];
            assert!(
                (ours - theirs).abs() <= 1e-12 * theirs,
                "{diag}.{q}: ours {ours} vs Cheetah's from_elegant {theirs}"
            );
        }
    }
}

const QUANTITIES: [&str; 10] = [
    "sigma_x", "sigma_px", "sigma_y", "sigma_py", "mu_x", "mu_px", "mu_y", "mu_py", "cov_x_px",
    "cov_y_py",
];

#[test]
fn every_supported_cheetah_class_matches_cheetahs_moments_after_every_element() {
    let reference = read("tests/data/beam/zoo_reference.json");
    let after = reference["after"].as_array().unwrap();
    let mut measurements = vec![];
    for entry in after {
        for q in QUANTITIES {
            measurements.push(format!("{}.{q}", entry["name"].as_str().unwrap()));
        }
    }
    let config = json!({
        "kind": "beamline",
        "species": reference["species"],
        "energy_ev": reference["energy_ev"],
        "beam": reference["beam"],
        "lattice": {"format": "cheetah_json", "file": path("tests/data/beam/zoo_cheetah_lattice.json")},
        "inputs": ["UND.kx", "CC.vertical_angle", "QT#2.k1"],
        "measurements": measurements,
    });
    let mut plant = BeamlinePlant::from_config(&config).unwrap();
    assert!(
        !plant.planes_decoupled(),
        "the zoo has a tilt, a solenoid and a coupled map"
    );
    let (u, theta) = (plant.nominal_input(), plant.nominal_theta());
    let y = eval(&mut plant, &u, &theta);
    // Per quantity, 1e-12 of its largest magnitude along the line (centroids pass through zero).
    let mut worst: f64 = 0.0;
    for (j, q) in QUANTITIES.iter().enumerate() {
        let scale = after
            .iter()
            .map(|e| e[q].as_f64().unwrap().abs())
            .fold(0.0, f64::max);
        for (k, entry) in after.iter().enumerate() {
            let theirs = entry[q].as_f64().unwrap();
            let ours = y[QUANTITIES.len() * k + j];
            let err = (ours - theirs).abs() / scale;
            worst = worst.max(err);
            assert!(
                err <= 1e-12,
                "after {} ({}): {q} ours {ours} vs Cheetah {theirs}",
                entry["name"],
                entry["class"]
            );
        }
    }
    eprintln!("zoo: worst scaled difference to Cheetah {worst:e}");
}

fn lattice_of(lattice: Value) -> Result<Lattice, String> {
    let config = json!({
        "kind": "beamline", "species": "electron", "energy_ev": 1e8,
        "beam": {"sigma_x": 1e-3, "sigma_px": 1e-4, "sigma_y": 1e-3, "sigma_py": 1e-4,
                 "sigma_tau": 1e-4, "sigma_p": 1e-3},
        "lattice": lattice,
        "inputs": ["Q1.k1"],
        "measurements": ["Q1.sigma_x"],
    });
    Lattice::from_config(&config).map_err(|e| e.to_string())
}

fn elegant(text: &str) -> Result<Lattice, String> {
    lattice_of(json!({"format": "elegant", "text": text}))
}

fn names(l: &Lattice) -> Vec<&str> {
    l.elements.iter().map(|e| e.name.as_str()).collect()
}

#[test]
fn elegant_lines_nest_repeat_reverse_and_rename_repeated_elements() {
    let l = elegant(
        "! a comment\n\
         d1: drift, l=0.5   ! trailing comment\n\
         Q1: QUAD, L=0.2, &\n   K1=\"3 2 /\"\n\
         q2: quad, l=0.2, k1=-1.5, tilt=0.1, group=\"arc\"\n\
         M1: MONI, L=0.4\n\
         S: SOLE, L=0.3, KS=1.2\n\
         K: KICKER, L=0.1, HKICK=1e-3, VKICK=-2e-3\n\
         H: HKICK, KICK=1e-4\n\
         SUB: LINE=(q2, d1, M1)\n\
         OTHER: LINE=(d1)\n\
         ALL: LINE=(Q1, 2*d1, -SUB, 2*(S, K), H)\n\
         USE, ALL\n",
    )
    .unwrap();
    assert_eq!(
        names(&l),
        [
            "Q1",
            "d1",
            "d1#2",
            "M1_postdrift",
            "M1",
            "M1_predrift",
            "d1#3",
            "q2",
            "S",
            "K",
            "S#2",
            "K#2",
            "H"
        ]
    );
    let get = |name: &str, key: Key| {
        l.elements[l.element_index(name).unwrap()]
            .element
            .optics()
            .get(key)
    };
    assert_eq!(get("Q1", Key::K1), 1.5);
    assert_eq!(get("q2", Key::Tilt), 0.1);
    assert_eq!(get("M1_predrift", Key::Length), 0.2);
    assert_eq!(get("S", Key::K), 0.6, "k = KS/2");
    assert_eq!(get("K", Key::VerticalAngle), -2e-3);
    let m1 = &l.elements[l.element_index("M1").unwrap()].element;
    assert_eq!(m1.type_name(), "bpm");
    assert!(matches!(
        l.elements[l.element_index("K").unwrap()].element,
        Element::CombinedCorrector(_)
    ));
    // Without USE the last line is taken; "line" picks another.
    let text = "Q1: QUAD, L=0.1\nA: LINE=(Q1)\nB: LINE=(Q1, Q1)\n";
    assert_eq!(elegant(text).unwrap().elements.len(), 2);
    let picked = lattice_of(json!({"format": "elegant", "text": text, "line": "a"})).unwrap();
    assert_eq!(picked.elements.len(), 1);
}

#[test]
fn an_elegant_ematrix_is_a_custom_transfer_map() {
    let text = "Q1: QUAD, L=0.1\n\
                E: EMATRIX, L=0.5, ORDER=1, C1=1e-4, R11=1, R12=0.5, R21=-0.1, R22=1, R33=1, &\n\
                R34=0.4, R44=1, R55=1, R56=-0.2, R66=1\n\
                A: LINE=(Q1, E)\n";
    let l = elegant(text).unwrap();
    let e = &l.elements[1].element;
    assert_eq!(e.type_name(), "custom_transfer_map");
    let r = e.optics().map(&l.rel);
    assert_eq!(
        (r[(0, 1)], r[(0, 6)], r[(4, 5)], r[(6, 6)]),
        (0.5, 1e-4, -0.2, 1.0)
    );
    // Elegant's R starts at zero: without R66 the p row is not e_p, which the plant refuses.
    let e = elegant("Q1: QUAD, L=0.1\nE: EMATRIX, R11=1\nA: LINE=(Q1, E)\n").unwrap_err();
    assert!(e.contains("row 5"), "{e}");
}

#[test]
fn hostile_lattices_are_config_errors_not_crashes() {
    // Nesting deeper than the limit (a stack overflow would abort the process).
    let mut text = String::from("Q1: QUAD, L=0.1\nL0: LINE=(Q1)\n");
    for i in 1..=300 {
        text.push_str(&format!("L{i}: LINE=(L{})\n", i - 1));
    }
    let e = elegant(&text).unwrap_err();
    assert!(e.contains("levels deep"), "{e}");
    let parens = format!(
        "Q1: QUAD, L=0.1\nA: LINE=({}Q1{})\n",
        "(".repeat(300),
        ")".repeat(300)
    );
    let e = elegant(&parens).unwrap_err();
    assert!(e.contains("levels deep"), "{e}");
    // Repetition to billions of elements.
    let e = elegant("Q1: QUAD, L=0.1\nA: LINE=(1000*(1000*(1000*Q1)))\n").unwrap_err();
    assert!(e.contains("more than 100000 elements"), "{e}");
    // Not a regular file.
    let e = lattice_of(json!({"format": "elegant", "file": "/dev/zero"})).unwrap_err();
    assert!(e.contains("not a regular file"), "{e}");
    let e = lattice_of(json!({"format": "elegant", "file": "/no/such/file.lte"})).unwrap_err();
    assert!(e.contains("cannot read"), "{e}");
}

#[test]
fn unsupported_elegant_input_is_a_config_error_naming_the_element_and_the_line() {
    let e = elegant("Q1: QUAD, L=0.1\nW: WIGGLER, L=1\nL1: LINE=(Q1, W)\n").unwrap_err();
    assert!(
        e.contains("WIGGLER") && e.contains("element W") && e.contains("line L1"),
        "{e}"
    );
    let e = elegant("Q1: QUAD, L=0.1\nC: RFCA, L=1, VOLT=1e6, CHANGE_P0=1\nL1: LINE=(Q1, C)\n")
        .unwrap_err();
    assert!(e.contains("element C") && e.contains("CHANGE_P0"), "{e}");
    let e = elegant("Q1: QUAD, L=0.1, K2=3\nL1: LINE=(Q1)\n").unwrap_err();
    assert!(e.contains("K2") && e.contains("Q1"), "{e}");
    let e = elegant("Q1: QUAD, L=0.1\nL1: LINE=(Q1, NOPE)\n").unwrap_err();
    assert!(e.contains("NOPE") && e.contains("L1"), "{e}");
    let e = elegant("Q1: QUAD, L=0.1\nA: LINE=(Q1, B)\nB: LINE=(A)\nUSE, A\n").unwrap_err();
    assert!(e.contains("contains itself"), "{e}");
    let e = elegant("Q1: QUAD, L=\"1 sin\"\nA: LINE=(Q1)\n").unwrap_err();
    assert!(e.contains("sin"), "{e}");
}

fn cheetah_doc(elements: Value, lattices: Value) -> Value {
    json!({"version": "cheetah-0.8", "title": "t", "info": "", "root": "cell",
           "elements": elements, "lattices": lattices})
}

#[test]
fn unsupported_cheetah_input_is_a_config_error_naming_the_element_and_the_line() {
    let q = json!(["Quadrupole", {"length": 0.1, "k1": 1.0, "metadata": {}}]);
    let doc = cheetah_doc(
        json!({"Q1": q, "C1": ["TransverseDeflectingCavity", {"length": 1.0, "voltage": 1e6,
               "phase": 0.0, "frequency": 1.3e9}]}),
        json!({"cell": ["Q1", "sub"], "sub": ["C1"]}),
    );
    let e = lattice_of(json!({"format": "cheetah_json", "json": doc})).unwrap_err();
    assert!(
        e.contains("cell > sub") && e.contains("C1") && e.contains("particle beams"),
        "{e}"
    );
    let doc = cheetah_doc(
        json!({"Q1": q, "X": ["Wiggler", {}]}),
        json!({"cell": ["Q1", "X"]}),
    );
    let e = lattice_of(json!({"format": "cheetah_json", "json": doc})).unwrap_err();
    assert!(e.contains("Wiggler") && e.contains("element X"), "{e}");
    let doc = cheetah_doc(
        json!({"Q1": ["Quadrupole", {"length": 0.1, "k1": 1.0, "k7": 2.0}]}),
        json!({"cell": ["Q1"]}),
    );
    let e = lattice_of(json!({"format": "cheetah_json", "json": doc})).unwrap_err();
    assert!(e.contains("k7") && e.contains("Q1"), "{e}");
    let doc = cheetah_doc(json!({"Q1": q}), json!({"cell": ["Q1", "cell"]}));
    let e = lattice_of(json!({"format": "cheetah_json", "json": doc})).unwrap_err();
    assert!(e.contains("contains itself"), "{e}");
}

#[test]
fn python_infinities_in_a_cheetah_file_mean_the_default() {
    let doc = diffmpc::beam::import::cheetah_json::parse(
        r#"{"root": "cell", "elements": {"Q1": ["Quadrupole", {"length": 0.1, "k1": 1.0}],
            "A": ["Aperture", {"x_max": Infinity, "y_max": -Infinity, "shape": "rectangular",
                  "is_active": true, "metadata": {"note": "Infinity stays in strings"}}]},
            "lattices": {"cell": ["Q1", "A"]}}"#,
    )
    .unwrap();
    assert_eq!(
        doc["elements"]["A"][1]["metadata"]["note"],
        "Infinity stays in strings"
    );
    let l = lattice_of(json!({"format": "cheetah_json", "json": doc})).unwrap();
    assert_eq!(l.elements[1].element.type_name(), "aperture");
}

#[test]
fn a_config_gives_elements_or_a_lattice_not_both() {
    let mut config = read("data/ipf/plant.json");
    config["lattice"] = json!({"format": "elegant", "text": "A: LINE=()"});
    let e = Lattice::from_config(&config).unwrap_err().to_string();
    assert!(e.contains("not both"), "{e}");
}
