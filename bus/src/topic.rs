//! Topics: typed constants, one table of names for the supervisor and the command line.

use std::marker::PhantomData;

use crate::msg::{
    ActuatorCmd, AttitudeSetpoint, GroundTruth, LAYOUT_VERSION, Measurement, Reference, StateEstimate, Status, Tick,
};

/// A topic carrying messages of type `T`.
#[derive(Debug)]
pub struct Topic<T> {
    /// Short name, e.g. `actuator_cmd`.
    pub name: &'static str,
    _t: PhantomData<fn() -> T>,
}

impl<T> Topic<T> {
    /// A topic named `name`.
    pub const fn new(name: &'static str) -> Self {
        Self { name, _t: PhantomData }
    }

    /// The iceoryx2 service name of this topic in stack `run_id`.
    pub fn service_name(&self, run_id: &str) -> String {
        format!("dfuav/{run_id}/{}/v{LAYOUT_VERSION}", self.name)
    }
}

/// Schedule changes and shutdown (supervisor → all).
pub const TICK: Topic<Tick> = Topic::new("tick");
/// Reference of each cycle; also starts the cycle (supervisor → plant, estimator, mpc-outer, mpc-inner).
pub const REFERENCE: Topic<Reference> = Topic::new("reference");
/// Sensor data (plant → estimator, supervisor).
pub const MEASUREMENT: Topic<Measurement> = Topic::new("measurement");
/// True state after each plant step (plant → supervisor).
pub const GROUND_TRUTH: Topic<GroundTruth> = Topic::new("ground_truth");
/// Estimate (estimator → mpc-outer, mpc-inner).
pub const STATE_ESTIMATE: Topic<StateEstimate> = Topic::new("state_estimate");
/// Attitude setpoint (mpc-outer → mpc-inner).
pub const ATTITUDE_SETPOINT: Topic<AttitudeSetpoint> = Topic::new("attitude_setpoint");
/// Actuator command (mpc-inner → plant).
pub const ACTUATOR_CMD: Topic<ActuatorCmd> = Topic::new("actuator_cmd");

/// Health and cost of every process (all → supervisor).
pub const STATUS: Topic<Status> = Topic::new("status");

/// Raw ping of `dfuav-stack bench`'s baseline (supervisor → pong process; an ActuatorCmd-sized payload).
pub const BENCH_PING: Topic<ActuatorCmd> = Topic::new("bench_ping");
/// Raw pong of the baseline (pong process → supervisor).
pub const BENCH_PONG: Topic<ActuatorCmd> = Topic::new("bench_pong");

/// Every topic name, for listing and validation of user input.
pub const ALL: [&str; 8] = [
    TICK.name,
    REFERENCE.name,
    MEASUREMENT.name,
    GROUND_TRUTH.name,
    STATE_ESTIMATE.name,
    ATTITUDE_SETPOINT.name,
    ACTUATOR_CMD.name,
    STATUS.name,
];

/// Checks a user-given topic name, naming the valid ones.
pub fn check_name(name: &str) -> Result<&'static str, String> {
    ALL.iter()
        .copied()
        .find(|t| *t == name)
        .ok_or_else(|| format!("unknown topic `{name}`: expected one of {}", ALL.join(", ")))
}

/// Checks a run id: it becomes part of a service name.
pub fn check_run_id(run_id: &str) -> Result<(), String> {
    let ok = !run_id.is_empty()
        && run_id.len() <= 64
        && run_id.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
    if ok { Ok(()) } else { Err(format!("run id `{run_id}` is invalid: use 1-64 characters from [A-Za-z0-9_-]")) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn service_names_carry_the_run_id_and_the_layout_version() {
        assert_eq!(ACTUATOR_CMD.service_name("r1"), format!("dfuav/r1/actuator_cmd/v{LAYOUT_VERSION}"));
        assert_eq!(check_name("reference"), Ok("reference"));
        assert!(check_name("thrust").unwrap_err().contains("actuator_cmd"));
        assert!(check_run_id("a/b").is_err() && check_run_id("").is_err() && check_run_id("run-7_x").is_ok());
    }
}
