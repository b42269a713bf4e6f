//! Vehicle parameters: the paper's values, our marked assumptions, TOML loading and validation.
//!
//! [`VehicleParams`] is the *description* (plain data, serde, degrees where a human writes angles);
//! [`Vehicle`] is the validated model built from it once, in SI units and radians, with the
//! derived constants the dynamics need. Every key carries its unit in its name.

use std::fmt;
use std::path::Path;

use nalgebra::Matrix3;
use serde::{Deserialize, Serialize};

/// The airframe, aerodynamics, actuators and ground contact of the DFUAV.
///
/// Defaults are the paper's values `[P]` and our assumptions `[A]`, each with its reason in docs/model.md,
/// "Assumptions" (tags: docs/model.md, "Conventions").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VehicleParams {
    /// [kg] total mass m `[P]`.
    pub mass_kg: f64,
    /// [m/s²] gravitational acceleration g `[P]`.
    pub gravity_m_s2: f64,
    /// [kg·m²] roll inertia about body x `[P]`.
    pub ixx_kg_m2: f64,
    /// [kg·m²] pitch inertia about body y `[P]`.
    pub iyy_kg_m2: f64,
    /// [kg·m²] inertia about the duct axis (body z) `[P]`.
    pub izz_kg_m2: f64,
    /// [kg/m³] air density ρ `[P]`.
    pub air_density_kg_m3: f64,
    /// [-] number of rotor blades b `[P]`.
    pub blade_count: u32,
    /// [kg·m²] inertia of one blade about the rotor axis i_b `[P]`.
    pub blade_inertia_kg_m2: f64,
    /// [m] rotor radius r' `[P]`; must fit inside the duct.
    pub rotor_radius_m: f64,
    /// [m] duct height (chord) h `[P]`.
    pub duct_height_m: f64,
    /// [m²] duct exit area S_duct `[P]`.
    pub duct_area_m2: f64,
    /// [m²] body drag reference area S `[P]`.
    pub body_drag_area_m2: f64,
    /// [-] body drag coefficient along body x `[P]`.
    pub cd_x: f64,
    /// [-] body drag coefficient along body y `[P]`.
    pub cd_y: f64,
    /// [-] body drag coefficient along the duct axis `[P]`.
    pub cd_z: f64,
    /// [m] aileron vane arm below the CG l_a `[P]`.
    pub aileron_arm_m: f64,
    /// [m] elevator vane arm below the CG l_e `[P]`.
    pub elevator_arm_m: f64,
    /// [m] rudder vane moment arm l_r `[P]`.
    pub rudder_arm_m: f64,
    /// [m²] aileron vane area S_a `[P]`.
    pub aileron_area_m2: f64,
    /// [m²] elevator vane area S_e `[P]`.
    pub elevator_area_m2: f64,
    /// [m²] rudder vane area S_r `[P]`.
    pub rudder_area_m2: f64,
    /// [m] height of the ram-drag point above the CG on the duct axis k(α) `[P]`.
    pub ram_arm_m: f64,
    /// [N] thrust at full throttle T_max `[A]`.
    pub max_thrust_n: f64,
    /// [rad/s] rotor speed at full throttle ω_max `[A]`.
    pub max_rotor_speed_rad_s: f64,
    /// [1/rad] vane lift slope C_Lδ `[A]`.
    pub vane_lift_slope_per_rad: f64,
    /// [1/rad] duct (annular wing) lift slope C_Lα below the stall `[A]`.
    pub duct_lift_slope_per_rad: f64,
    /// [deg] stall angle α0 of the duct lift blend `[A]`.
    pub stall_angle_deg: f64,
    /// [-] sharpness M of the stall sigmoid `[A]`.
    pub stall_sharpness: f64,
    /// [-] product e·AR of the induced-drag law C_D = C_L²/(π e AR) `[A]`.
    pub oswald_aspect_product: f64,
    /// [-] multiplier on the ram drag (1 = nominal); the uncertainty model perturbs it `[A]`.
    pub ram_drag_gain: f64,
    /// Actuator limits and dynamics.
    pub actuators: ActuatorParams,
    /// Ground contact.
    pub ground: GroundParams,
}

/// Actuator limits, rate limits and first-order lag `[A]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActuatorParams {
    /// [deg] vane deflection limit (symmetric), applied to aileron, elevator and rudder.
    pub vane_limit_deg: f64,
    /// [deg/s] vane deflection rate limit.
    pub vane_rate_limit_deg_s: f64,
    /// [1/s] throttle rate limit.
    pub throttle_rate_limit_per_s: f64,
    /// [s] first-order lag time constant τ of throttle and vanes.
    pub lag_time_constant_s: f64,
}

/// Flat-ground spring-damper contact on the duct lip `[A]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GroundParams {
    /// [m] distance of the duct lip below the CG along body z (the contact ring's plane).
    pub lip_offset_m: f64,
    /// [m] radius of the four landing-gear feet in the lip plane (wider than the duct, as on real
    /// ducted-fan VTOLs: with the duct lip alone, 0.18 m, the vehicle tips over at touchdown drift).
    pub gear_radius_m: f64,
    /// [N/m] normal stiffness of each of the four contact points.
    pub stiffness_n_m: f64,
    /// [N·s/m] normal damping of each contact point.
    pub damping_n_s_m: f64,
    /// [-] Coulomb friction coefficient.
    pub friction_coefficient: f64,
    /// [m/s] slip speed at which friction reaches its Coulomb value (regularisation).
    pub friction_slip_speed_m_s: f64,
}

impl Default for VehicleParams {
    fn default() -> Self {
        Self {
            mass_kg: 4.8,
            gravity_m_s2: 9.81,
            ixx_kg_m2: 0.9,
            iyy_kg_m2: 0.9,
            izz_kg_m2: 0.14,
            air_density_kg_m3: 1.2,
            blade_count: 4,
            blade_inertia_kg_m2: 1e-4,
            rotor_radius_m: 0.17,
            duct_height_m: 0.8,
            duct_area_m2: 0.1,
            body_drag_area_m2: 0.061,
            cd_x: 0.5,
            cd_y: 0.5,
            cd_z: 0.1,
            aileron_arm_m: 0.35,
            elevator_arm_m: 0.35,
            rudder_arm_m: 0.13,
            aileron_area_m2: 0.019,
            elevator_area_m2: 0.019,
            rudder_area_m2: 0.023,
            ram_arm_m: 0.21,
            max_thrust_n: 80.0,
            max_rotor_speed_rad_s: 1000.0,
            vane_lift_slope_per_rad: 6.0,
            duct_lift_slope_per_rad: 5.0,
            stall_angle_deg: 15.0,
            stall_sharpness: 50.0,
            oswald_aspect_product: 2.0,
            ram_drag_gain: 1.0,
            actuators: ActuatorParams::default(),
            ground: GroundParams::default(),
        }
    }
}

impl Default for ActuatorParams {
    fn default() -> Self {
        Self {
            vane_limit_deg: 25.0,
            vane_rate_limit_deg_s: 300.0,
            throttle_rate_limit_per_s: 2.0,
            lag_time_constant_s: 0.02,
        }
    }
}

impl Default for GroundParams {
    fn default() -> Self {
        // Four points share m g with ~1 mm compression; damping ratio ~0.7 on the heave mode.
        Self {
            lip_offset_m: 0.4,
            gear_radius_m: 0.4,
            stiffness_n_m: 12_000.0,
            damping_n_s_m: 170.0,
            friction_coefficient: 0.5,
            friction_slip_speed_m_s: 0.05,
        }
    }
}

/// One invalid parameter: which key, the value found, and what is allowed.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldError {
    /// Dotted TOML key, e.g. `actuators.vane_limit_deg`.
    pub field: String,
    /// The offending value.
    pub value: f64,
    /// The allowed range or rule, written for the user.
    pub allowed: String,
}

impl fmt::Display for FieldError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "`{}` = {} is invalid: must be {}", self.field, self.value, self.allowed)
    }
}

/// Why a parameter set could not be loaded or validated.
#[derive(Debug, thiserror::Error)]
pub enum ParamsError {
    /// The file could not be read.
    #[error("cannot read vehicle parameters from {path}: {source}")]
    Io {
        /// The path that was tried.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The TOML did not parse or named an unknown key.
    #[error("vehicle parameters in {origin} are not valid TOML for this model: {source}")]
    Toml {
        /// File path or `<string>`.
        origin: String,
        /// The parser's message (names the key and line).
        source: toml::de::Error,
    },
    /// One or more values out of range; all of them are listed.
    #[error("{} invalid vehicle parameter(s):\n  {}", .0.len(), join(.0))]
    Invalid(Vec<FieldError>),
}

fn join(errs: &[FieldError]) -> String {
    errs.iter().map(|e| e.to_string()).collect::<Vec<_>>().join("\n  ")
}

/// Collects range violations; each check is written so that NaN fails it.
struct Checker(Vec<FieldError>);

impl Checker {
    fn range(&mut self, field: &str, v: f64, lo: f64, hi: f64) {
        // `lo < v && v <= hi` is false for NaN and for ±Inf outside the range.
        if !(v > lo && v <= hi) {
            self.0.push(FieldError {
                field: field.to_owned(),
                value: v,
                allowed: format!("finite and in ({lo}, {hi}]"),
            });
        }
    }
    fn rule(&mut self, ok: bool, field: &str, v: f64, rule: String) {
        if !ok {
            self.0.push(FieldError { field: field.to_owned(), value: v, allowed: rule });
        }
    }
}

impl VehicleParams {
    /// Parses TOML (unknown keys rejected; missing keys take the defaults) and validates.
    pub fn from_toml_str(text: &str) -> Result<Self, ParamsError> {
        Self::parse(text, "<string>")
    }

    /// Reads, parses and validates a TOML file.
    pub fn from_toml_file(path: impl AsRef<Path>) -> Result<Self, ParamsError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path)
            .map_err(|source| ParamsError::Io { path: path.display().to_string(), source })?;
        Self::parse(&text, &path.display().to_string())
    }

    fn parse(text: &str, origin: &str) -> Result<Self, ParamsError> {
        let p: Self = toml::from_str(text).map_err(|source| ParamsError::Toml { origin: origin.to_owned(), source })?;
        p.validate()?;
        Ok(p)
    }

    /// Checks every value; reports all problems at once.
    pub fn validate(&self) -> Result<(), ParamsError> {
        let mut c = Checker(Vec::new());
        c.range("mass_kg", self.mass_kg, 0.0, 1000.0);
        c.range("gravity_m_s2", self.gravity_m_s2, 0.0, 100.0);
        let before_inertia = c.0.len();
        c.range("ixx_kg_m2", self.ixx_kg_m2, 0.0, 1000.0);
        c.range("iyy_kg_m2", self.iyy_kg_m2, 0.0, 1000.0);
        c.range("izz_kg_m2", self.izz_kg_m2, 0.0, 1000.0);
        let (ix, iy, iz) = (self.ixx_kg_m2, self.iyy_kg_m2, self.izz_kg_m2);
        let inertia_in_range = c.0.len() == before_inertia;
        c.rule(
            !inertia_in_range || ix + iy >= iz && iy + iz >= ix && iz + ix >= iy,
            "izz_kg_m2",
            iz,
            format!(
                "a physical inertia: each principal moment at most the sum of the other two (ixx = {ix}, iyy = {iy})"
            ),
        );
        c.range("air_density_kg_m3", self.air_density_kg_m3, 0.0, 10.0);
        let blades = f64::from(self.blade_count);
        c.range("blade_count", blades, 0.0, 64.0);
        c.range("blade_inertia_kg_m2", self.blade_inertia_kg_m2, 0.0, 1.0);
        c.range("duct_height_m", self.duct_height_m, 0.0, 10.0);
        c.range("duct_area_m2", self.duct_area_m2, 0.0, 10.0);
        let duct_radius = (self.duct_area_m2 / std::f64::consts::PI).sqrt();
        c.range("rotor_radius_m", self.rotor_radius_m, 0.0, 10.0);
        c.rule(
            self.rotor_radius_m <= duct_radius,
            "rotor_radius_m",
            self.rotor_radius_m,
            format!("at most the duct radius sqrt(duct_area_m2/pi) = {duct_radius:.4} m"),
        );
        c.range("body_drag_area_m2", self.body_drag_area_m2, 0.0, 10.0);
        c.range("cd_x", self.cd_x, 0.0, 10.0);
        c.range("cd_y", self.cd_y, 0.0, 10.0);
        c.range("cd_z", self.cd_z, 0.0, 10.0);
        c.range("aileron_arm_m", self.aileron_arm_m, 0.0, 10.0);
        c.range("elevator_arm_m", self.elevator_arm_m, 0.0, 10.0);
        c.range("rudder_arm_m", self.rudder_arm_m, 0.0, 10.0);
        c.range("aileron_area_m2", self.aileron_area_m2, 0.0, 10.0);
        c.range("elevator_area_m2", self.elevator_area_m2, 0.0, 10.0);
        c.range("rudder_area_m2", self.rudder_area_m2, 0.0, 10.0);
        c.range("ram_arm_m", self.ram_arm_m, 0.0, 10.0);
        c.range("max_thrust_n", self.max_thrust_n, 0.0, 1.0e5);
        c.rule(
            self.max_thrust_n > self.mass_kg * self.gravity_m_s2,
            "max_thrust_n",
            self.max_thrust_n,
            format!(
                "greater than the weight m g = {:.3} N, or the vehicle cannot hover",
                self.mass_kg * self.gravity_m_s2
            ),
        );
        c.range("max_rotor_speed_rad_s", self.max_rotor_speed_rad_s, 0.0, 1.0e5);
        c.range("vane_lift_slope_per_rad", self.vane_lift_slope_per_rad, 0.0, 20.0);
        c.range("duct_lift_slope_per_rad", self.duct_lift_slope_per_rad, 0.0, 20.0);
        c.range("stall_angle_deg", self.stall_angle_deg, 0.0, 90.0);
        c.range("stall_sharpness", self.stall_sharpness, 0.0, 1000.0);
        c.range("oswald_aspect_product", self.oswald_aspect_product, 0.0, 100.0);
        c.range("ram_drag_gain", self.ram_drag_gain, 0.0, 10.0);
        let a = &self.actuators;
        c.range("actuators.vane_limit_deg", a.vane_limit_deg, 0.0, 45.0);
        c.range("actuators.vane_rate_limit_deg_s", a.vane_rate_limit_deg_s, 0.0, 10_000.0);
        c.range("actuators.throttle_rate_limit_per_s", a.throttle_rate_limit_per_s, 0.0, 1000.0);
        c.range("actuators.lag_time_constant_s", a.lag_time_constant_s, 0.001, 1.0);
        let g = &self.ground;
        c.range("ground.lip_offset_m", g.lip_offset_m, 0.0, 10.0);
        c.range("ground.gear_radius_m", g.gear_radius_m, 0.0, 10.0);
        c.range("ground.stiffness_n_m", g.stiffness_n_m, 0.0, 1.0e7);
        c.range("ground.damping_n_s_m", g.damping_n_s_m, 0.0, 1.0e6);
        c.range("ground.friction_coefficient", g.friction_coefficient, 0.0, 5.0);
        c.range("ground.friction_slip_speed_m_s", g.friction_slip_speed_m_s, 0.0, 10.0);
        if c.0.is_empty() { Ok(()) } else { Err(ParamsError::Invalid(c.0)) }
    }
}

/// The validated vehicle model: parameters plus the derived constants, SI units and radians.
#[derive(Debug, Clone, PartialEq)]
pub struct Vehicle {
    params: VehicleParams,
    /// [kg·m²] inertia matrix J (principal axes = body axes).
    pub inertia: Matrix3<f64>,
    /// [1/(kg·m²)] J⁻¹.
    pub inertia_inv: Matrix3<f64>,
    /// [m] duct radius r_duct = sqrt(S_duct / π).
    pub duct_radius_m: f64,
    /// [m²] annular-wing reference area S_lift = h · 2 r_duct.
    pub lift_area_m2: f64,
    /// [rad] vane deflection limit.
    pub vane_limit_rad: f64,
    /// [rad/s] vane rate limit.
    pub vane_rate_limit_rad_s: f64,
    /// [rad] stall angle α0.
    pub stall_angle_rad: f64,
}

impl Vehicle {
    /// Validates `params` and derives the model constants.
    pub fn new(params: VehicleParams) -> Result<Self, ParamsError> {
        params.validate()?;
        let inertia =
            Matrix3::from_diagonal(&nalgebra::Vector3::new(params.ixx_kg_m2, params.iyy_kg_m2, params.izz_kg_m2));
        let inertia_inv = Matrix3::from_diagonal(&nalgebra::Vector3::new(
            1.0 / params.ixx_kg_m2,
            1.0 / params.iyy_kg_m2,
            1.0 / params.izz_kg_m2,
        ));
        let duct_radius_m = (params.duct_area_m2 / std::f64::consts::PI).sqrt();
        Ok(Self {
            inertia,
            inertia_inv,
            duct_radius_m,
            lift_area_m2: params.duct_height_m * 2.0 * duct_radius_m,
            vane_limit_rad: params.actuators.vane_limit_deg.to_radians(),
            vane_rate_limit_rad_s: params.actuators.vane_rate_limit_deg_s.to_radians(),
            stall_angle_rad: params.stall_angle_deg.to_radians(),
            params,
        })
    }

    /// The nominal DFUAV of the paper.
    pub fn nominal() -> Self {
        Self::new(VehicleParams::default()).expect("the default parameters are valid")
    }

    /// The parameters this model was built from.
    pub fn params(&self) -> &VehicleParams {
        &self.params
    }

    /// [N] weight m g.
    pub fn weight_n(&self) -> f64 {
        self.params.mass_kg * self.params.gravity_m_s2
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn invalid_fields(text: &str) -> Vec<String> {
        match VehicleParams::from_toml_str(text) {
            Err(ParamsError::Invalid(errs)) => errs.into_iter().map(|e| e.field).collect(),
            other => panic!("expected an Invalid error, got {other:?}"),
        }
    }

    #[test]
    fn defaults_are_valid_and_an_empty_file_gives_the_defaults() {
        assert_eq!(VehicleParams::from_toml_str("").unwrap(), VehicleParams::default());
        let v = Vehicle::nominal();
        assert!((v.lift_area_m2 - 0.2854).abs() < 1e-3, "S_lift = {}", v.lift_area_m2);
    }

    #[test]
    fn negative_mass_is_rejected_naming_the_field_and_value() {
        let err = VehicleParams::from_toml_str("mass_kg = -4.8").unwrap_err().to_string();
        assert!(err.contains("`mass_kg` = -4.8"), "{err}");
        assert!(err.contains("(0, 1000]"), "{err}");
    }

    #[test]
    fn nan_and_infinity_are_rejected() {
        assert_eq!(invalid_fields("cd_x = nan"), vec!["cd_x"]);
        assert_eq!(invalid_fields("ixx_kg_m2 = inf"), vec!["ixx_kg_m2"]);
    }

    #[test]
    fn unknown_field_is_rejected_by_name() {
        let err = VehicleParams::from_toml_str("mass_kgs = 4.8").unwrap_err().to_string();
        assert!(err.contains("mass_kgs"), "{err}");
        let err = VehicleParams::from_toml_str("[actuators]\nvane_limit = 20.0").unwrap_err().to_string();
        assert!(err.contains("vane_limit"), "{err}");
    }

    #[test]
    fn out_of_range_deflection_limits_are_rejected() {
        assert_eq!(invalid_fields("[actuators]\nvane_limit_deg = 60.0"), vec!["actuators.vane_limit_deg"]);
        assert_eq!(invalid_fields("[actuators]\nvane_limit_deg = 0.0"), vec!["actuators.vane_limit_deg"]);
        assert_eq!(
            invalid_fields("[actuators]\nvane_rate_limit_deg_s = -1.0"),
            vec!["actuators.vane_rate_limit_deg_s"]
        );
    }

    #[test]
    fn every_problem_is_reported_at_once() {
        let f = invalid_fields("mass_kg = 0.0\ncd_z = -1.0\nizz_kg_m2 = 5.0");
        assert!(f.contains(&"mass_kg".to_owned()));
        assert!(f.contains(&"cd_z".to_owned()));
        assert!(f.contains(&"izz_kg_m2".to_owned()), "{f:?}");
    }

    #[test]
    fn a_thrust_below_the_weight_is_rejected() {
        assert_eq!(invalid_fields("max_thrust_n = 40.0"), vec!["max_thrust_n"]);
    }

    #[test]
    fn a_missing_file_names_the_path() {
        let err = VehicleParams::from_toml_file("/nonexistent/vehicle.toml").unwrap_err().to_string();
        assert!(err.contains("/nonexistent/vehicle.toml"), "{err}");
    }
}
