//! The contract every element type meets, apart from the element enum that dispatches to them
//! (so an element file depends on this one only): its numeric keys, its 7×7 affine first-order map
//! R (CONVENTIONS §3, §8), and dR/d(key) for every key. The map's reverse-mode rule follows from
//! the derivative: for a cotangent R̄ of the map, key̅ = ⟨R̄, dR/d(key)⟩ (Frobenius), and the
//! forward rule Ṙ = Σ keẏ dR/d(key).

use super::species::Relativistic;
use super::Map7;
use crate::core::config::ConfigObject;
use crate::error::Result;

/// The key enum, its list and its config spelling from one table (order = `Key::ALL` order).
macro_rules! keys {
    ($($key:ident => $name:literal),* $(,)?) => {
        /// A numeric element key, as it is spelled in configs and paths (`"Q3.k1"`).
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum Key {
            $($key),*
        }

        impl Key {
            pub const ALL: [Key; [$($name),*].len()] = [$(Key::$key),*];

            pub fn name(self) -> &'static str {
                match self {
                    $(Key::$key => $name),*
                }
            }
        }
    };
}

keys! {
    Length => "length",
    K1 => "k1",
    Angle => "angle",
    E1 => "e1",
    E2 => "e2",
    Fint => "fint",
    FintExit => "fint_exit",
    Gap => "gap",
    Tilt => "tilt",
    MisalignmentX => "misalignment_x",
    MisalignmentY => "misalignment_y",
    K => "k",
    K2 => "k2",
    HorizontalAngle => "horizontal_angle",
    VerticalAngle => "vertical_angle",
    Period => "period",
    Kx => "kx",
    Ky => "ky",
    Voltage => "voltage",
    Phase => "phase",
    Frequency => "frequency",
}

impl Key {
    pub fn from_name(name: &str) -> Option<Key> {
        Key::ALL.into_iter().find(|k| k.name() == name)
    }
}

/// `keys`, `get` and `set` of an [`Optics`] impl from one table, so the three cannot drift
/// apart. Each row is `Key => field`, `Key => field[index]`, or `Key => (getter, setter)` for a
/// key stored in another form (the dipole's `fint_exit`, which follows `fint` until set); the
/// rows' order is the order of [`Optics::keys`].
macro_rules! key_table {
    ($what:literal {}) => {
        fn keys(&self) -> &'static [$crate::beam::optics::Key] {
            &[]
        }
        fn get(&self, key: $crate::beam::optics::Key) -> f64 {
            unreachable!("a {} has no key {}", $what, key.name())
        }
        fn set(&mut self, key: $crate::beam::optics::Key, _value: f64) {
            unreachable!("a {} has no key {}", $what, key.name())
        }
    };
    ($what:literal { $($key:ident => $place:tt $([$index:literal])?),* $(,)? }) => {
        fn keys(&self) -> &'static [$crate::beam::optics::Key] {
            &[$($crate::beam::optics::Key::$key),*]
        }
        fn get(&self, key: $crate::beam::optics::Key) -> f64 {
            match key {
                $($crate::beam::optics::Key::$key => key_table!(@get self, $place $([$index])?),)*
                #[allow(unreachable_patterns)]
                other => unreachable!("a {} has no key {}", $what, other.name()),
            }
        }
        fn set(&mut self, key: $crate::beam::optics::Key, value: f64) {
            match key {
                $($crate::beam::optics::Key::$key => key_table!(@set self, value, $place $([$index])?),)*
                #[allow(unreachable_patterns)]
                other => unreachable!("a {} has no key {}", $what, other.name()),
            }
        }
    };
    (@get $this:ident, ($get:ident, $set:ident)) => { $this.$get() };
    (@get $this:ident, $field:ident $([$index:literal])?) => { $this.$field $([$index])? };
    (@set $this:ident, $value:ident, ($get:ident, $set:ident)) => { $this.$set($value) };
    (@set $this:ident, $value:ident, $field:ident $([$index:literal])?) => {
        $this.$field $([$index])? = $value
    };
}
pub(crate) use key_table;

/// The optics of one element type. `set` takes values the caller has checked to be finite;
/// [`Optics::validate`] then says whether the element can be evaluated.
pub trait Optics {
    /// The numeric keys this element type accepts, in a fixed order.
    fn keys(&self) -> &'static [Key];
    fn get(&self, key: Key) -> f64;
    fn set(&mut self, key: Key, value: f64);
    /// The first-order map R (mu' = R mu, cov' = R cov Rᵀ).
    fn map(&self, rel: &Relativistic) -> Map7;
    /// dR/d(key) at the current values.
    fn map_derivative(&self, rel: &Relativistic, key: Key) -> Map7;
    /// ∂²R/∂a∂b at the current values, where the element type has it hand-derived; `None`
    /// otherwise. The beamline's second-order rule (`Plant::step_jvp_vjp`) needs it only for
    /// the elements whose keys the tangent moves, and reports the rest as unsupported.
    fn map_second_derivative(&self, _rel: &Relativistic, _a: Key, _b: Key) -> Option<Map7> {
        None
    }
    /// dR/dE: how the map moves with the reference energy at its entrance, which a cavity
    /// upstream changes (through γ, 1/γ², β: [`Relativistic::energy_tangent`]).
    fn map_energy_derivative(&self, rel: &Relativistic) -> Map7;
    /// Whether the element changes the reference energy (a cavity): the plant then carries the
    /// energy element to element ([`super::tracking`]) instead of its fixed-energy planes.
    fn changes_energy(&self) -> bool {
        false
    }
    /// Whether R, or dR/dk for any k in `variable`, can mix the (x, px, p) and (y, py) planes.
    fn couples_planes(&self, variable: &[Key]) -> bool;
    /// Ok, or the key whose value makes the map undefined and why.
    fn validate(&self) -> std::result::Result<(), (Key, String)> {
        Ok(())
    }

    /// Forward rule: Ṙ along the key directions `dots` (pairs key, keẏ).
    fn map_jvp(&self, rel: &Relativistic, dots: &[(Key, f64)]) -> Map7 {
        dots.iter().fold(Map7::zeros(), |acc, &(key, dot)| {
            acc + self.map_derivative(rel, key) * dot
        })
    }

    /// Reverse rule: key̅ = ⟨R̄, dR/d(key)⟩.
    fn map_vjp(&self, rel: &Relativistic, r_bar: &Map7, key: Key) -> f64 {
        r_bar.dot(&self.map_derivative(rel, key))
    }
}

/// `length` (default 0, must be ≥ 0).
pub(crate) fn read_length(obj: &mut ConfigObject) -> Result<f64> {
    let length = obj.f64_or("length", 0.0)?;
    if length < 0.0 {
        return Err(obj.error("length", format!("must be ≥ 0, got {length}")));
    }
    Ok(length)
}

/// `misalignment` `[dx, dy]` in m (default [0, 0]).
pub(crate) fn read_misalignment(obj: &mut ConfigObject) -> Result<[f64; 2]> {
    match obj.f64_array("misalignment")? {
        None => Ok([0.0, 0.0]),
        Some(v) if v.len() == 2 => Ok([v[0], v[1]]),
        Some(v) => Err(obj.error(
            "misalignment",
            format!("expected [dx, dy] (2 numbers), got {} numbers", v.len()),
        )),
    }
}
