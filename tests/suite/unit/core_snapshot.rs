//! Unit tests of `src/core/snapshot.rs` (moved out of the crate: a `#[cfg(test)]` module makes `cargo test`
//! compile the whole library a second time, as its own test harness).

#[allow(unused_imports)]
use diffmpc::core::plant::Plant;
use diffmpc::core::snapshot::*;
#[allow(unused_imports)]
use diffmpc::error::{Error, Result};

fn sample() -> Vec<u8> {
    let mut w = Writer::new();
    w.f64s(&[1.0, -0.0, f64::NAN, 1e-300]);
    w.bool(true);
    w.bools(&[true, false]);
    w.usize(7);
    w.seal(SnapshotKind::Mpc, 11, 22)
}

#[test]
fn a_sealed_payload_reads_back_bit_for_bit() {
    let blob = sample();
    let mut r = open(&blob, SnapshotKind::Mpc, 11, 22).unwrap();
    let v = r.f64s("v").unwrap();
    let bits: Vec<u64> = v.iter().map(|x| x.to_bits()).collect();
    let want: Vec<u64> = [1.0, -0.0, f64::NAN, 1e-300]
        .iter()
        .map(|x: &f64| x.to_bits())
        .collect();
    assert_eq!(bits, want);
    assert!(r.bool("b").unwrap());
    assert_eq!(r.bools("m").unwrap(), vec![true, false]);
    assert_eq!(r.usize("n").unwrap(), 7);
    r.finish().unwrap();
}

#[test]
fn every_flipped_bit_and_every_truncation_is_refused() {
    let blob = sample();
    for i in 0..blob.len() {
        for bit in 0..8 {
            let mut bad = blob.clone();
            bad[i] ^= 1 << bit;
            assert!(
                open(&bad, SnapshotKind::Mpc, 11, 22).is_err(),
                "byte {i} bit {bit}"
            );
        }
    }
    for n in 0..blob.len() {
        assert!(
            open(&blob[..n], SnapshotKind::Mpc, 11, 22).is_err(),
            "{n} bytes"
        );
    }
}

#[test]
fn other_kinds_and_fingerprints_are_foreign() {
    let blob = sample();
    for (kind, p, s) in [
        (SnapshotKind::Estimator, 11, 22),
        (SnapshotKind::Mpc, 12, 22),
        (SnapshotKind::Mpc, 11, 23),
    ] {
        let e = open(&blob, kind, p, s).err().unwrap().to_string();
        assert!(e.contains("foreign"), "{e}");
    }
}

#[test]
fn a_length_beyond_the_payload_is_refused_before_allocating() {
    let mut w = Writer::new();
    w.u64(u64::MAX);
    let blob = w.seal(SnapshotKind::Mhe, 0, 0);
    let mut r = open(&blob, SnapshotKind::Mhe, 0, 0).unwrap();
    assert!(r.f64s("huge").is_err());
}
