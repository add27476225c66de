//! Particle species and the relativistic factors of the reference particle (CONVENTIONS §2).
//!
//! Energies are *total* energies in eV. Only the mass enters linear optics (k1 and bend angles are
//! geometric, already divided by Bρ), through γ = E/m and β = √(1 − 1/γ²).

use crate::core::config::ConfigObject;
use crate::error::{Error, Result};

/// Proton rest energy, CODATA 2022 (938.27208943 MeV, as Cheetah 0.8.4 gets it from scipy 1.17).
pub const PROTON_MASS_EV: f64 = 938_272_089.430_000_1;
/// Electron rest energy, CODATA 2022 (0.51099895069 MeV).
pub const ELECTRON_MASS_EV: f64 = 510_998.950_69;

/// A particle species: rest energy and charge.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Species {
    pub mass_ev: f64,
    /// Charge in units of the elementary charge. Not used by the linear optics (see module doc).
    pub charge_e: f64,
}

impl Species {
    pub const PROTON: Species = Species {
        mass_ev: PROTON_MASS_EV,
        charge_e: 1.0,
    };
    pub const ELECTRON: Species = Species {
        mass_ev: ELECTRON_MASS_EV,
        charge_e: -1.0,
    };

    /// Reads `"species"` of the top-level config: `"proton"`, `"electron"` or
    /// `{"mass_ev": m, "charge_e": q}`.
    pub fn from_config(top: &mut ConfigObject) -> Result<Species> {
        let value = top.required_value("species")?;
        match value {
            serde_json::Value::String(name) => match name.as_str() {
                "proton" => Ok(Species::PROTON),
                "electron" => Ok(Species::ELECTRON),
                other => Err(top.error(
                    "species",
                    format!(
                        "unknown species \"{other}\" (known: proton, electron, or {{\"mass_ev\", \"charge_e\"}})"
                    ),
                )),
            },
            serde_json::Value::Object(_) => {
                let mut obj = ConfigObject::new(&top.key_path("species"), value)?;
                let mass_ev = obj.required_f64("mass_ev")?;
                let charge_e = obj.required_f64("charge_e")?;
                if mass_ev <= 0.0 {
                    return Err(obj.error("mass_ev", format!("must be > 0, got {mass_ev}")));
                }
                if charge_e == 0.0 {
                    return Err(obj.error(
                        "charge_e",
                        "must be non-zero (a neutral beam is not steered by magnets)",
                    ));
                }
                obj.finish()?;
                Ok(Species { mass_ev, charge_e })
            }
            other => Err(top.error(
                "species",
                format!("expected a string or an object, got {other}"),
            )),
        }
    }
}

/// The relativistic factors of the reference particle, computed exactly as Cheetah's
/// `compute_relativistic_factors` (γ = E/m, 1/γ², β = √(1 − 1/γ²)).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Relativistic {
    /// Total energy, eV.
    pub energy_ev: f64,
    pub gamma: f64,
    pub igamma2: f64,
    pub beta: f64,
    /// The species' rest energy (eV) and charge (e): a cavity's energy gain is charge × voltage,
    /// and the energy it hands downstream needs the mass for its γ.
    pub mass_ev: f64,
    pub charge_e: f64,
}

/// d(γ, 1/γ², β)/dE at one energy: how a map that reads the relativistic factors moves when a
/// cavity upstream changes the reference energy (`Optics::map_energy_derivative`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnergyTangent {
    pub gamma: f64,
    pub igamma2: f64,
    pub beta: f64,
}

impl Relativistic {
    /// From a total energy above the rest energy.
    pub fn new(energy_ev: f64, species: &Species) -> Result<Relativistic> {
        if energy_ev.is_nan() || energy_ev <= species.mass_ev {
            return Err(Error::InvalidArgument(format!(
                "total energy {energy_ev} eV is not above the rest energy {} eV",
                species.mass_ev
            )));
        }
        let gamma = energy_ev / species.mass_ev;
        let igamma2 = 1.0 / (gamma * gamma);
        let beta = (1.0 - igamma2).sqrt();
        Ok(Relativistic {
            energy_ev,
            gamma,
            igamma2,
            beta,
            mass_ev: species.mass_ev,
            charge_e: species.charge_e,
        })
    }

    /// The species of these factors.
    pub fn species(&self) -> Species {
        Species {
            mass_ev: self.mass_ev,
            charge_e: self.charge_e,
        }
    }

    /// dγ/dE = 1/m, d(1/γ²)/dE = −2/(γ³ m), dβ/dE = 1/(β γ³ m).
    pub fn energy_tangent(&self) -> EnergyTangent {
        let d_gamma = 1.0 / self.mass_ev;
        let d_igamma2 = -2.0 * self.igamma2 / self.gamma * d_gamma;
        EnergyTangent {
            gamma: d_gamma,
            igamma2: d_igamma2,
            beta: -0.5 * d_igamma2 / self.beta,
        }
    }

    /// Reads exactly one of `energy_ev` (total) or `kinetic_energy_ev` from the top-level config.
    pub fn from_config(top: &mut ConfigObject, species: &Species) -> Result<Relativistic> {
        let total = top.f64("energy_ev")?;
        let kinetic = top.f64("kinetic_energy_ev")?;
        let (key, energy_ev) = match (total, kinetic) {
            (Some(_), Some(_)) => {
                return Err(top.error(
                    "energy_ev",
                    "give exactly one of energy_ev (total) and kinetic_energy_ev, not both",
                ))
            }
            (None, None) => {
                return Err(top.error(
                    "energy_ev",
                    "required key is missing (or give kinetic_energy_ev)",
                ))
            }
            (Some(e), None) => {
                if e <= 0.0 {
                    return Err(top.error("energy_ev", format!("must be > 0, got {e}")));
                }
                ("energy_ev", e)
            }
            (None, Some(k)) => {
                if k <= 0.0 {
                    return Err(top.error(
                        "kinetic_energy_ev",
                        format!("must be > 0 (a beam at rest has no optics), got {k}"),
                    ));
                }
                // One float64 addition, as CONVENTIONS §8 says.
                ("kinetic_energy_ev", k + species.mass_ev)
            }
        };
        Relativistic::new(energy_ev, species).map_err(|_| {
            top.error(
                key,
                format!(
                    "total energy {energy_ev} eV is not above the rest energy {} eV",
                    species.mass_ev
                ),
            )
        })
    }

    /// β²γ², the factor of the drift's R56 = −L/(β²γ²).
    pub fn beta2_gamma2(&self) -> f64 {
        self.beta * self.beta * self.gamma * self.gamma
    }
}
