//! The in-process closed loop (`dfuav-stack sim`): scenario → plant → cascade, one control cycle at
//! a time, logged every cycle, summarised with the paper's metrics. A pure function of the
//! configuration and the seed.

use anyhow::{Context, Result};
use bus::msg::Validate;
use dfuav::Vehicle;
use runfile::SimConfig;

use crate::cascade::Cascade;
use crate::mission::{Mission, Recorder};
pub use crate::result::{SimResult, law_name};
pub use crate::row::{Control, FlightRow};

/// Flies the scenario in-process: the same stages, mission and recorder as the multi-process
/// stack, called in the order the stack's lockstep schedule runs them.
pub fn run(cfg: &SimConfig) -> Result<SimResult> {
    cfg.validate()?;
    let v = Vehicle::new(cfg.vehicle.clone()).context("nominal vehicle")?;
    let mut cascade = Cascade::new(cfg.controller, &v, cfg.schedule_mode(), &cfg.tuning())
        .with_context(|| format!("designing the controllers of the {} scenario", cfg.scenario.name()))?;
    let mut plant = cfg.plant(&v)?;
    let mut mission = Mission::new(cfg, &v)?;
    let mut rec = Recorder::new(cfg, &v)?;
    let t0 = std::time::Instant::now();
    for k in 0..mission.cycles() {
        let r = mission.reference(k)?;
        let m = plant.measure_msg(&r.header);
        let c = cascade
            .step(&m, &r)
            .with_context(|| format!("control cycle {k} (t = {:.2} s)", k as f64 * plant.cycle_s()))?;
        let truth = plant.apply(&c.cmd);
        mission.observe(&m, &r);
        if !rec.record(&r, &c, truth.check().is_ok().then_some(&truth)) {
            break;
        }
    }
    let loop_wall_s = t0.elapsed().as_secs_f64();
    Ok(SimResult { loop_wall_s, ..rec.finish()? })
}
