//! The estimator process: [`EstimatorStage`] in the stack's stage loop (`node::stage`). It wakes
//! on measurement k and steps once reference k (and, in lockstep, command k - 1, the input the
//! filter predicts with) are there.

use anyhow::Result;
use bus::msg;
use bus::port::BusError;
use bus::topic::{self, Topic};
use node::process::Process;
use node::record::Rec;
use node::stage::{self, Commands, Stage};

use crate::stage::EstimatorStage;

/// The estimator with the command fed back to it.
struct Estimator {
    stage: EstimatorStage,
    cmds: Commands,
}

impl Stage for Estimator {
    type Input = msg::Measurement;
    type Output = msg::StateEstimate;
    const INPUT: Topic<msg::Measurement> = topic::MEASUREMENT;
    const OUTPUT: Topic<msg::StateEstimate> = topic::STATE_ESTIMATE;
    const WAKES_ON_REFERENCE: bool = true;

    fn declare(&mut self, rec: &mut Rec) -> Result<()> {
        self.cmds.declare(rec)
    }

    fn drain_side(&mut self, rec: &mut Rec) -> Result<(), BusError> {
        let stage = &mut self.stage;
        self.cmds.drain(rec, |c| stage.on_command(c))
    }

    fn ready(&self, m: &msg::Measurement, realtime: bool) -> bool {
        // Realtime: the command is not waited for; a late one is the plant's deadline miss.
        realtime || self.cmds.follows(m.header.cycle)
    }

    fn step(&mut self, m: &msg::Measurement, r: &msg::Reference) -> Result<(msg::StateEstimate, msg::Status)> {
        let t0 = msg::monotonic_ns();
        let e = self.stage.step(m, r);
        let compute_ns = msg::monotonic_ns().saturating_sub(t0);
        let solved = u32::from(r.header.armed());
        Ok((e, msg::Status { solved, compute_ns, ..msg::Status::running(e.header) }))
    }
}

/// Runs the estimator process with `stage` (designed, and resumed if restarted) until shutdown.
pub fn run(p: &mut Process, stage: EstimatorStage) -> Result<()> {
    stage::run(p, |node| Ok(Estimator { stage, cmds: Commands::new(node)? }))
}
