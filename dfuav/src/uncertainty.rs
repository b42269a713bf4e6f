//! Parametric uncertainty: seeded relative perturbations of mass, inertia and aerodynamic coefficients.
//!
//! The true (plant) vehicle gets each listed parameter scaled by (1 + ε), ε uniform in
//! [-max, +max], drawn once per run from the seed; the controllers keep the nominal model.
//! Ixx and Iyy share one factor (the vehicle is axisymmetric about the duct axis).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::params::{ParamsError, Vehicle, VehicleParams};

/// The perturbed parameters, in the order the random draws are made.
pub const PERTURBED: [&str; 9] = [
    "mass_kg",
    "ixx_kg_m2=iyy_kg_m2",
    "izz_kg_m2",
    "vane_lift_slope_per_rad",
    "duct_lift_slope_per_rad",
    "ram_drag_gain",
    "cd_x",
    "cd_y",
    "cd_z",
];

/// How much to perturb, and with which seed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Uncertainty {
    /// [-] largest relative change, e.g. 0.3 for ±30 %; in [0, 0.9].
    pub max_relative: f64,
    /// Seed of the draws.
    pub seed: u64,
}

/// The factors applied, for the run record.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Perturbation {
    /// (parameter, factor 1 + ε) pairs, in [`PERTURBED`] order.
    pub factors: Vec<(&'static str, f64)>,
}

impl Uncertainty {
    /// Perturbs `nominal`; the result is validated like any parameter set.
    pub fn apply(&self, nominal: &VehicleParams) -> Result<(VehicleParams, Perturbation), ParamsError> {
        if !(self.max_relative >= 0.0 && self.max_relative <= 0.9) {
            return Err(ParamsError::Invalid(vec![crate::params::FieldError {
                field: "uncertainty.max_relative".into(),
                value: self.max_relative,
                allowed: "finite and in [0, 0.9] (0.3 = ±30 %)".into(),
            }]));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        let mut p = nominal.clone();
        let mut factors = Vec::with_capacity(PERTURBED.len());
        for name in PERTURBED {
            let f = 1.0 + rng.random_range(-self.max_relative..=self.max_relative);
            let slot = match name {
                "mass_kg" => &mut p.mass_kg,
                "ixx_kg_m2=iyy_kg_m2" => {
                    // One factor for both transverse moments: the body stays axisymmetric, and
                    // independent factors would break Ixx + Izz >= Iyy (Izz is small).
                    p.iyy_kg_m2 *= f;
                    &mut p.ixx_kg_m2
                }
                "izz_kg_m2" => &mut p.izz_kg_m2,
                "vane_lift_slope_per_rad" => &mut p.vane_lift_slope_per_rad,
                "duct_lift_slope_per_rad" => &mut p.duct_lift_slope_per_rad,
                "ram_drag_gain" => &mut p.ram_drag_gain,
                "cd_x" => &mut p.cd_x,
                "cd_y" => &mut p.cd_y,
                _ => &mut p.cd_z,
            };
            *slot *= f;
            factors.push((name, f));
        }
        p.validate()?;
        Ok((p, Perturbation { factors }))
    }

    /// The perturbed vehicle.
    pub fn vehicle(&self, nominal: &VehicleParams) -> Result<(Vehicle, Perturbation), ParamsError> {
        let (p, pert) = self.apply(nominal)?;
        Ok((Vehicle::new(p)?, pert))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_gives_the_same_parameters_all_within_bounds() {
        let nominal = VehicleParams::default();
        let u = Uncertainty { max_relative: 0.3, seed: 42 };
        let (a, fa) = u.apply(&nominal).unwrap();
        let (b, _) = u.apply(&nominal).unwrap();
        assert_eq!(a, b);
        for (_, f) in &fa.factors {
            assert!((0.7..=1.3).contains(f), "factor {f}");
        }
        let (c, _) = Uncertainty { seed: 43, ..u }.apply(&nominal).unwrap();
        assert_ne!(a, c);
        // Everything not listed is untouched.
        assert_eq!(a.max_thrust_n, nominal.max_thrust_n);
        assert_eq!(a.actuators, nominal.actuators);
    }

    #[test]
    fn the_draws_span_the_bounds_over_many_seeds() {
        let nominal = VehicleParams::default();
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for seed in 0..200 {
            let (p, _) = Uncertainty { max_relative: 0.3, seed }.apply(&nominal).unwrap();
            let f = p.mass_kg / nominal.mass_kg;
            lo = lo.min(f);
            hi = hi.max(f);
        }
        assert!(lo < 0.72 && hi > 1.28, "mass factors span [{lo}, {hi}]");
    }

    #[test]
    fn an_out_of_range_magnitude_is_rejected_by_name() {
        let err = Uncertainty { max_relative: 1.5, seed: 0 }.apply(&VehicleParams::default()).unwrap_err();
        assert!(err.to_string().contains("uncertainty.max_relative"), "{err}");
    }
}
