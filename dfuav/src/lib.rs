//! # dfuav: the ducted-fan VTOL UAV of Manzoor, Xia, Zhai & Ma (2020)
//!
//! Parameters ([`VehicleParams`] → validated [`Vehicle`]), nonlinear 6-DOF dynamics with actuator
//! lag and ground contact integrated by fixed-step RK4 ([`Vehicle::step`]), trim from hover to
//! cruise ([`trim`]), Jacobian linearisation, exact ZOH discretisation and controllability
//! ([`linear`]), Dryden turbulence and wind ([`wind`]), parametric uncertainty ([`uncertainty`]),
//! delay lines ([`DelayLine`]) and the paper's tail-sitter angles ([`TailSitterAngles`]).
//!
//! SI units and radians everywhere; NED inertial frame; body z along the duct axis (down in hover).
//!
//! ```
//! use dfuav::{Vehicle, trim::{trim_mode, FlightMode}, linear::linearise};
//! let v = Vehicle::nominal();
//! let hover = trim_mode(&v, FlightMode::Hover).unwrap();
//! assert!((hover.inputs.throttle * v.params().max_thrust_n - v.weight_n()).abs() < 1e-9);
//! let model = linearise(&v, &hover);
//! assert!(model.controllability().is_controllable());
//! ```
#![warn(missing_docs)]

pub mod angles;
pub mod delay;
pub mod dynamics;
pub mod feedforward;
pub mod linear;
pub mod loops;
pub mod params;
pub mod schedule;
pub mod state;
pub mod trajectory;
pub mod trim;
pub mod uncertainty;
pub mod wind;

pub use angles::TailSitterAngles;
pub use delay::DelayLine;
pub use dynamics::{Loads, PLANT_DT_S, PlantState, Wrench};
pub use params::{ActuatorParams, GroundParams, ParamsError, Vehicle, VehicleParams};
pub use state::{Inputs, Measurement, State, Wind};
