//! The mpc-inner process: [`InnerStage`] in the stack's stage loop (`node::stage`). It wakes on
//! setpoint k and steps once reference k and estimate k are there.

use anyhow::Result;
use bus::msg;
use bus::port::{BusError, Subscriber};
use bus::topic::{self, Topic};
use node::process::Process;
use node::record::Rec;
use node::stage::{self, Stage};

use crate::stage::{InnerStage, StageError};

/// The attitude loop with the estimate it also takes.
struct Inner {
    stage: InnerStage,
    estimates: Subscriber<msg::StateEstimate>,
    estimate: Option<msg::StateEstimate>,
    channel: Option<flightrec::Channel<msg::StateEstimate>>,
}

impl Stage for Inner {
    type Input = msg::AttitudeSetpoint;
    type Output = msg::ActuatorCmd;
    const INPUT: Topic<msg::AttitudeSetpoint> = topic::ATTITUDE_SETPOINT;
    const OUTPUT: Topic<msg::ActuatorCmd> = topic::ACTUATOR_CMD;

    fn declare(&mut self, rec: &mut Rec) -> Result<()> {
        self.channel = rec.channel("in", &topic::STATE_ESTIMATE)?;
        Ok(())
    }

    fn drain_side(&mut self, _rec: &mut Rec) -> Result<(), BusError> {
        let estimate = &mut self.estimate;
        self.estimates.drain(|e| *estimate = Some(*e)).map(|_| ())
    }

    fn record_side(&self, rec: &mut Rec) {
        if let Some(e) = &self.estimate {
            rec.put(self.channel, e);
        }
    }

    fn ready(&self, sp: &msg::AttitudeSetpoint, _realtime: bool) -> bool {
        self.estimate.is_some_and(|e| e.header.cycle == sp.header.cycle)
    }

    const TAKES_APPLIED: bool = true;

    fn on_applied(&mut self, applied: &[f64; 4]) {
        self.stage.on_applied(applied);
    }

    fn refuses(&self, err: &anyhow::Error) -> bool {
        matches!(err.downcast_ref::<StageError>(), Some(StageError::NotFinite(_)))
    }

    fn step(&mut self, sp: &msg::AttitudeSetpoint, r: &msg::Reference) -> Result<(msg::ActuatorCmd, msg::Status)> {
        let Some(e) = self.estimate else { anyhow::bail!("cycle {}: no estimate", sp.header.cycle) };
        Ok(self.stage.step(&e, sp, r)?)
    }

    fn consumed(&mut self) {
        self.estimate = None;
    }
}

/// Runs the mpc-inner process with `stage` until shutdown.
pub fn run(p: &mut Process, stage: InnerStage) -> Result<()> {
    stage::run(p, |node| {
        Ok(Inner { stage, estimates: node.quiet_subscriber(&topic::STATE_ESTIMATE)?, estimate: None, channel: None })
    })
}
