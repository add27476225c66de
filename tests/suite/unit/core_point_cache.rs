//! Unit tests of `src/core/point_cache.rs` (moved out of the crate: a `#[cfg(test)]` module makes `cargo test`
//! compile the whole library a second time, as its own test harness).

use diffmpc::core::point_cache::*;

#[test]
fn a_committed_point_is_found_by_its_exact_bits_only() {
    let mut cache = PointCache::new(4, 3, || 0usize);
    let e = cache.claim();
    *cache.value_mut(e) = 7;
    cache.commit(e, &[&[1.0, 2.0], &[3.0]]);
    assert_eq!(cache.find(&[&[1.0, 2.0, 3.0]]), Some(e));
    assert_eq!(cache.find(&[&[1.0], &[2.0, 3.0]]), Some(e));
    assert_eq!(*cache.value(e), 7);
    // −0.0 == 0.0 as numbers but not as bits; the next representable value is another point.
    assert_eq!(
        cache.find(&[&[1.0, 2.0, f64::from_bits(3.0f64.to_bits() + 1)]]),
        None
    );
    let z = cache.claim();
    cache.commit(z, &[&[0.0, 0.0, 0.0]]);
    assert_eq!(cache.find(&[&[0.0, -0.0, 0.0]]), None);
    assert_eq!(cache.find(&[&[0.0, 0.0, 0.0]]), Some(z));
}

#[test]
fn entries_are_replaced_round_robin_and_claimed_ones_are_invalid() {
    let mut cache = PointCache::new(2, 1, || ());
    for v in [1.0, 2.0] {
        let e = cache.claim();
        cache.commit(e, &[&[v]]);
    }
    // Claiming the third point's entry drops the oldest (1.0) before anything is written.
    let e = cache.claim();
    assert_eq!(cache.find(&[&[1.0]]), None);
    assert!(cache.find(&[&[2.0]]).is_some());
    cache.commit(e, &[&[3.0]]);
    assert!(cache.holds(e, &[&[3.0]]));
    cache.clear();
    assert_eq!(cache.find(&[&[3.0]]), None);
}

#[test]
fn an_empty_key_matches_once_committed() {
    let mut cache = PointCache::new(1, 0, || ());
    assert_eq!(cache.find(&[]), None);
    let e = cache.claim();
    cache.commit(e, &[&[]]);
    assert_eq!(cache.find(&[&[]]), Some(e));
}
