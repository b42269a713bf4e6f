//! The mpc-outer process: [`OuterStage`] in the stack's stage loop (`node::stage`). It wakes on
//! estimate k and steps once reference k (and, in lockstep, command k - 1, whose vane target the
//! position loop uses) are there.

use anyhow::Result;
use bus::msg;
use bus::port::BusError;
use bus::topic::{self, Topic};
use node::process::Process;
use node::record::Rec;
use node::stage::{self, Commands, Stage};

use crate::stage::{OuterStage, StageError};

/// The position loop with the command fed back to it.
struct Outer {
    stage: OuterStage,
    cmds: Commands,
}

impl Stage for Outer {
    type Input = msg::StateEstimate;
    type Output = msg::AttitudeSetpoint;
    const INPUT: Topic<msg::StateEstimate> = topic::STATE_ESTIMATE;
    const OUTPUT: Topic<msg::AttitudeSetpoint> = topic::ATTITUDE_SETPOINT;

    fn declare(&mut self, rec: &mut Rec) -> Result<()> {
        self.cmds.declare(rec)
    }

    fn drain_side(&mut self, rec: &mut Rec) -> Result<(), BusError> {
        let stage = &mut self.stage;
        self.cmds.drain(rec, |c| stage.on_command(c))
    }

    fn ready(&self, e: &msg::StateEstimate, realtime: bool) -> bool {
        realtime || self.cmds.follows(e.header.cycle)
    }

    const TAKES_APPLIED: bool = true;

    fn on_applied(&mut self, applied: &[f64; 4]) {
        self.stage.on_applied(applied);
    }

    fn refuses(&self, err: &anyhow::Error) -> bool {
        matches!(err.downcast_ref::<StageError>(), Some(StageError::NotFinite(_)))
    }

    fn step(&mut self, e: &msg::StateEstimate, r: &msg::Reference) -> Result<(msg::AttitudeSetpoint, msg::Status)> {
        Ok(self.stage.step(e, r)?)
    }
}

/// Runs the mpc-outer process with `stage` until shutdown.
pub fn run(p: &mut Process, stage: OuterStage) -> Result<()> {
    stage::run(p, |node| Ok(Outer { stage, cmds: Commands::new(node)? }))
}
