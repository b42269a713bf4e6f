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

/// Explicit factors of the true vehicle's parameters (1 = nominal), one per entry of
/// [`PERTURBED`]: what a seeded [`Uncertainty`] draws, or what a campaign sample states in its
/// run file (`[plant.vehicle_factors]`), so the sample re-flies without its sampler.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VehicleFactors {
    /// [-] on `mass_kg`.
    pub mass: f64,
    /// [-] on `ixx_kg_m2` and `iyy_kg_m2` together (the body stays axisymmetric).
    pub transverse_inertia: f64,
    /// [-] on `izz_kg_m2`.
    pub axial_inertia: f64,
    /// [-] on `vane_lift_slope_per_rad`.
    pub vane_lift_slope: f64,
    /// [-] on `duct_lift_slope_per_rad`.
    pub duct_lift_slope: f64,
    /// [-] on `ram_drag_gain`.
    pub ram_drag: f64,
    /// [-] on `cd_x`.
    pub cd_x: f64,
    /// [-] on `cd_y`.
    pub cd_y: f64,
    /// [-] on `cd_z`.
    pub cd_z: f64,
}

impl Default for VehicleFactors {
    fn default() -> Self {
        Self::from_array([1.0; PERTURBED.len()])
    }
}

impl VehicleFactors {
    /// The key of each factor in run files, in [`PERTURBED`] order.
    pub const KEYS: [&'static str; 9] = [
        "mass",
        "transverse_inertia",
        "axial_inertia",
        "vane_lift_slope",
        "duct_lift_slope",
        "ram_drag",
        "cd_x",
        "cd_y",
        "cd_z",
    ];

    /// The factors from an array in [`PERTURBED`] order.
    pub fn from_array(f: [f64; 9]) -> Self {
        Self {
            mass: f[0],
            transverse_inertia: f[1],
            axial_inertia: f[2],
            vane_lift_slope: f[3],
            duct_lift_slope: f[4],
            ram_drag: f[5],
            cd_x: f[6],
            cd_y: f[7],
            cd_z: f[8],
        }
    }

    /// The factors in [`PERTURBED`] order.
    pub fn to_array(&self) -> [f64; 9] {
        [
            self.mass,
            self.transverse_inertia,
            self.axial_inertia,
            self.vane_lift_slope,
            self.duct_lift_slope,
            self.ram_drag,
            self.cd_x,
            self.cd_y,
            self.cd_z,
        ]
    }

    /// `nominal` with every factor applied; each factor must be finite and in [0.1, 1.9], and the
    /// result is validated like any parameter set.
    pub fn apply(&self, nominal: &VehicleParams) -> Result<(VehicleParams, Perturbation), ParamsError> {
        let f = self.to_array();
        let bad: Vec<_> = Self::KEYS
            .iter()
            .zip(f)
            .filter(|(_, v)| !(0.1..=1.9).contains(v))
            .map(|(k, v)| crate::params::FieldError {
                field: format!("vehicle_factors.{k}"),
                value: v,
                allowed: "finite and in [0.1, 1.9] (1 = nominal, 1.3 = +30 %)".into(),
            })
            .collect();
        if !bad.is_empty() {
            return Err(ParamsError::Invalid(bad));
        }
        let mut p = nominal.clone();
        p.mass_kg *= f[0];
        // One factor for both transverse moments: independent factors would break
        // Ixx + Izz >= Iyy (Izz is small).
        p.iyy_kg_m2 *= f[1];
        p.ixx_kg_m2 *= f[1];
        p.izz_kg_m2 *= f[2];
        p.vane_lift_slope_per_rad *= f[3];
        p.duct_lift_slope_per_rad *= f[4];
        p.ram_drag_gain *= f[5];
        p.cd_x *= f[6];
        p.cd_y *= f[7];
        p.cd_z *= f[8];
        p.validate()?;
        Ok((p, Perturbation { factors: PERTURBED.iter().copied().zip(f).collect() }))
    }

    /// The true vehicle.
    pub fn vehicle(&self, nominal: &VehicleParams) -> Result<(Vehicle, Perturbation), ParamsError> {
        let (p, pert) = self.apply(nominal)?;
        Ok((Vehicle::new(p)?, pert))
    }
}

impl Uncertainty {
    /// The factors drawn from the seed: each 1 + ε, ε uniform in [-max, +max], in
    /// [`PERTURBED`] order.
    pub fn factors(&self) -> Result<VehicleFactors, ParamsError> {
        if !(self.max_relative >= 0.0 && self.max_relative <= 0.9) {
            return Err(ParamsError::Invalid(vec![crate::params::FieldError {
                field: "uncertainty.max_relative".into(),
                value: self.max_relative,
                allowed: "finite and in [0, 0.9] (0.3 = ±30 %)".into(),
            }]));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        let mut f = [1.0; PERTURBED.len()];
        for x in &mut f {
            *x = 1.0 + rng.random_range(-self.max_relative..=self.max_relative);
        }
        Ok(VehicleFactors::from_array(f))
    }

    /// Perturbs `nominal`; the result is validated like any parameter set.
    pub fn apply(&self, nominal: &VehicleParams) -> Result<(VehicleParams, Perturbation), ParamsError> {
        self.factors()?.apply(nominal)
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
