//! The plant process: the true vehicle of a run on the stack's topics. In lockstep it steps when
//! the command of a cycle comes and measures when the next reference (and that command) are
//! there; under the realtime schedule it is the clock of the stack ([`realtime`]).

use std::time::Duration;

use anyhow::{Context, Result, bail};
use bus::msg::{self, Source};
use bus::port::{Waiter, Wake};
use bus::topic;
use node::clock::sim_time_ns;
use node::inject::{Topic, pause};
use node::process::{
    FirstError, Process, connect_and_warm_up, event_loop, is_fallback, parent_alive, say_warmed, shutdown_requested,
};
use node::record::Rec;
use node::resume::Resume;
use node::rt::sleep_until;

use crate::{Plant, PlantConfig};

/// The recorder channels of the plant, declared and started: the commands it applies, the
/// measurements and ground truths it publishes.
type Channels = (
    Option<flightrec::Channel<msg::ActuatorCmd>>,
    Option<flightrec::Channel<msg::Measurement>>,
    Option<flightrec::Channel<msg::GroundTruth>>,
);

fn channels(p: &mut Process) -> Result<Channels> {
    let c = (
        p.rec.channel("in", &topic::ACTUATOR_CMD)?,
        p.rec.channel("out", &topic::MEASUREMENT)?,
        p.rec.channel("out", &topic::GROUND_TRUTH)?,
    );
    p.rec.start()?;
    Ok(c)
}

/// The plant's truth as it goes out: a state that is not valid (the simulated vehicle diverged)
/// is replaced by a placeholder that validates (origin, identity attitude, at rest), flagged
/// [`msg::flags::DIVERGED`]: the supervisor ends the flight on the flag, never on a refused
/// message, which could be anybody's.
pub fn flag_divergence(mut t: msg::GroundTruth) -> msg::GroundTruth {
    use bus::msg::Validate;
    if t.check().is_err() {
        t.pos_ned_m = [0.0; 3];
        t.vel_body_m_s = [0.0; 3];
        t.att_ned_from_body_wxyz = [1.0, 0.0, 0.0, 0.0];
        t.omega_body_rad_s = [0.0; 3];
        t.header.flags |= msg::flags::DIVERGED;
    }
    t
}

/// The plant in lockstep: `plant` until the shutdown tick, a termination signal, or the
/// supervisor's death.
pub fn lockstep(p: &mut Process, mut plant: Plant) -> Result<()> {
    let node = p.node;
    let refs = node.subscriber(&topic::REFERENCE)?;
    let cmds = node.subscriber(&topic::ACTUATOR_CMD)?;
    let mut meas = node.publisher(&topic::MEASUREMENT)?;
    let mut truth = node.publisher(&topic::GROUND_TRUTH)?;
    let (rec_cmd, rec_meas, rec_truth) = channels(p)?;
    connect_and_warm_up(node, &mut meas, &topic::MEASUREMENT, Source::Plant)?;
    connect_and_warm_up(node, &mut truth, &topic::GROUND_TRUTH, Source::Plant)?;
    p.announce()?;
    let waiter = Waiter::new()?;
    let _attached = (waiter.attach(&p.ticks)?, waiter.attach(&refs)?, waiter.attach(&cmds)?);
    let mut err = FirstError::default();
    let (mut pending, mut applied) = (None::<msg::Reference>, None::<u64>);
    let (ticks, inject, rec, status, role) = (&p.ticks, p.inject, &mut p.rec, &mut p.status, p.role);
    let mut warmed = false;
    event_loop(&waiter, p.parent, || {
        let stop = shutdown_requested(ticks)?;
        // The command of cycle k ends it: step. The reference of cycle k + 1 (it may come early,
        // the supervisor pipelines) starts the next: measure, once command k is applied.
        cmds.drain(|c| {
            let received = msg::monotonic_ns();
            rec.put(rec_cmd, c);
            let mut t = plant.apply(c);
            t.cmd_received_ns = received;
            rec.put(rec_truth, &t);
            applied = Some(c.header.cycle);
            pause(inject.transport_delay(Topic::GroundTruth));
            err.keep(truth.send(flag_divergence(t)));
        })?;
        refs.drain(|r| pending = Some(*r))?;
        if let Some(r) = pending {
            let k = r.header.cycle;
            if (k == 0 && applied.is_none()) || (k > 0 && applied == Some(k - 1)) {
                let m = plant.measure_msg(&r.header);
                rec.put(rec_meas, &m);
                pause(inject.transport_delay(Topic::Measurement));
                err.keep(meas.send(m));
                pending = None;
            }
        }
        err.check()?;
        say_warmed(ticks, status, role, &mut warmed)?;
        Ok(stop)
    })
}

/// The plant under the realtime schedule: it paces itself with absolute sleeps on CLOCK_MONOTONIC at
/// `rate_hz`; the command of cycle k is due at the boundary t₀ + (k+1)/rate. One that is not there
/// is not waited for: the last valid command is held over the cycle (flag HELD) and the miss
/// counted; a late one is dropped. With no miss the flight equals lockstep's bit for bit (the plant
/// steps cycle k with command k either way).
///
/// Two publishers may command a cycle: the attitude loop, and the supervisor's fallback (flag
/// FALLBACK) while it holds the vehicle. A fallback command wins; once the plant has applied one,
/// it waits for the next up to the deadline (then takes the loop's, which is how the supervisor
/// hands control back: it stops sending). GroundTruth flags STAGE_CMD when the loop's command was
/// there in time, FALLBACK when the fallback's was applied.
///
/// `plant` is built from `cfg`; `resume` (a restart): the flight goes on from the supervisor's
/// last ground truth, at its cycle.
pub fn realtime(
    p: &mut Process,
    mut plant: Plant,
    cfg: &PlantConfig,
    rate_hz: f64,
    resume: Option<Resume>,
) -> Result<()> {
    if !(rate_hz.is_finite() && (1.0..=20_000.0).contains(&rate_hz)) {
        bail!("--rate {rate_hz} Hz is invalid: use 1 to 20000 Hz");
    }
    let _ = nix::sys::prctl::set_timerslack(1); // 1 ns: wake as close to the boundary as the kernel can
    let node = p.node;
    let refs = node.subscriber(&topic::REFERENCE)?;
    let cmds = node.subscriber(&topic::ACTUATOR_CMD)?;
    let mut meas = node.publisher(&topic::MEASUREMENT)?;
    let mut truth = node.publisher(&topic::GROUND_TRUTH)?;
    let (rec_cmd, rec_meas, rec_truth) = channels(p)?;
    let ts_s = p.ts_s;
    let k0 = resume.as_ref().map_or(0, |r| r.cycle);
    if let Some(r) = &resume {
        let (Some(x), Some(u)) = (r.state, r.actuators) else { bail!("the plant's resume file has no state") };
        let mut gt = msg::GroundTruth::default();
        gt.pos_ned_m.copy_from_slice(&x[0..3]);
        gt.vel_body_m_s.copy_from_slice(&x[3..6]);
        gt.att_ned_from_body_wxyz.copy_from_slice(&x[6..10]);
        gt.omega_body_rad_s.copy_from_slice(&x[10..13]);
        let u = dfuav::Inputs::from_vector(&nalgebra::Vector4::from(u));
        plant = Plant::new(cfg, gt.state(), u).context("resuming the plant")?;
        plant.resume_at(k0 as f64 * ts_s);
    }
    connect_and_warm_up(node, &mut meas, &topic::MEASUREMENT, Source::Plant)?;
    connect_and_warm_up(node, &mut truth, &topic::GROUND_TRUTH, Source::Plant)?;
    p.announce()?;
    let waiter = Waiter::new()?;
    let _attached = (waiter.attach(&p.ticks)?, waiter.attach(&refs)?, waiter.attach(&cmds)?);
    let (ticks, inject, parent) = (&p.ticks, p.inject, p.parent);
    // The flight starts (or goes on) with the first reference. Every subscriber the waiter
    // wakes on is drained each wake (one left with a notification would make the wait return at
    // once: the plant would spin at the top SCHED_FIFO priority and starve its core). Before the
    // first reference the commands are the warm-ups, absorbed, or (a restart) commands of cycles
    // before the plant's, which it counts as late as the flight would.
    let (mut first, mut warmed, mut late) = (None, false, 0u64);
    while first.is_none() {
        if waiter.wait(Duration::from_millis(50))? == Wake::Terminate || shutdown_requested(ticks)? {
            return Ok(());
        }
        if !parent_alive(parent) {
            bail!("the supervisor (pid {parent}) is gone");
        }
        cmds.drain(|_| late += 1)?;
        refs.drain(|r| first = first.or(Some(r.header)))?;
        say_warmed(ticks, &mut p.status, p.role, &mut warmed)?;
    }
    let header = |k: u64| msg::Header {
        cycle: k,
        sim_time_ns: sim_time_ns(k, ts_s),
        source: Source::Plant as u32,
        ..Default::default()
    };
    let period_ns = (1e9 / rate_hz).round() as u64;
    let t0 = msg::monotonic_ns();
    let u0 = plant.state().actuators;
    let mut last = msg::ActuatorCmd {
        throttle: u0.throttle,
        aileron_rad: u0.aileron_rad,
        elevator_rad: u0.elevator_rad,
        rudder_rad: u0.rudder_rad,
        ..Default::default()
    };
    let (mut misses, mut fallback) = (0u64, false);
    let measure = |plant: &mut Plant,
                   faults: &mut node::faults::Injector,
                   k: u64,
                   meas: &mut bus::port::Publisher<msg::Measurement>| {
        let t_s = k as f64 * ts_s;
        let injected = faults.acts_at(t_s) || inject.transport_delay(Topic::Measurement).is_some();
        if let Some(d) = faults.stall(t_s) {
            std::thread::sleep(d);
        }
        let mut m = plant.measure_msg(&header(k));
        if injected {
            m.header.flags |= msg::flags::INJECTED;
        }
        pause(inject.transport_delay(Topic::Measurement));
        faults.send(t_s, m, meas)?;
        Ok::<_, bus::port::BusError>(m)
    };
    let (faults, rec) = (&mut p.faults, &mut p.rec);
    // The ground truth and the measurement of a boundary are recorded once the next command is
    // in (or its deadline passed): off the path from the boundary to the estimator's step, which
    // on a shared core waits for the plant to block.
    let mut unrecorded = (None, Some(measure(&mut plant, faults, k0, &mut meas)?));
    let flush = |rec: &mut Rec, unrecorded: &mut (Option<msg::GroundTruth>, Option<msg::Measurement>)| {
        if let Some(t) = unrecorded.0.take() {
            rec.put(rec_truth, &t);
        }
        if let Some(m) = unrecorded.1.take() {
            rec.put(rec_meas, &m);
        }
    };
    for k in k0.. {
        let deadline = t0 + (k - k0 + 1) * period_ns;
        let (mut stage_cmd, mut fallback_cmd) = (None, None);
        loop {
            let now = msg::monotonic_ns();
            // Under the fallback the loop's command is still waited for (up to the deadline): that
            // it is there in time is what hands control back.
            if stage_cmd.is_some() && (fallback_cmd.is_some() || !fallback) || now >= deadline {
                break;
            }
            if waiter.wait(Duration::from_nanos(deadline - now))? == Wake::Terminate || shutdown_requested(ticks)? {
                flush(rec, &mut unrecorded);
                return Ok(());
            }
            refs.drain(|_| {})?;
            cmds.drain(|c| match c.header.cycle {
                c_k if c_k == k && is_fallback(c) => {
                    fallback_cmd = Some((*c, msg::monotonic_ns()));
                }
                c_k if c_k == k => stage_cmd = Some((*c, msg::monotonic_ns())),
                c_k if c_k < k => late += 1,
                _ => {}
            })?;
        }
        let got = fallback_cmd.or(stage_cmd);
        flush(rec, &mut unrecorded);
        if got.is_some() {
            sleep_until(deadline);
        }
        let lateness_ns = msg::monotonic_ns().saturating_sub(deadline);
        let cpu_at_wake = node::rt::thread_cpu_ns();
        let (cmd, received) = match got {
            Some((c, r)) => (c, r),
            None => {
                misses += 1;
                (last, 0)
            }
        };
        if faults.mismatch(k as f64 * ts_s) {
            let u = dfuav::uncertainty::Uncertainty { max_relative: 0.3, seed: cfg.seed.wrapping_add(1) };
            plant.switch_truth(&u, &cfg.vehicle).context("the mismatch fault's vehicle")?;
            tracing::info!("cycle {k}: mismatch fault: the true vehicle is now a 30 % perturbation");
        }
        rec.put(rec_cmd, &cmd);
        let mut t = plant.apply(&cmd);
        t.header = header(k);
        if got.is_none() {
            t.header.flags |= msg::flags::HELD;
        }
        fallback = fallback_cmd.is_some();
        if fallback {
            t.header.flags |= msg::flags::FALLBACK;
        }
        if stage_cmd.is_some() {
            t.header.flags |= msg::flags::STAGE_CMD;
        }
        t.cmd_received_ns = received;
        t.lateness_ns = lateness_ns;
        t.deadline_misses = misses;
        t.deadline_ns = deadline;
        t.step_cpu_ns = node::rt::thread_cpu_ns().saturating_sub(cpu_at_wake);
        pause(inject.transport_delay(Topic::GroundTruth));
        truth.send(flag_divergence(t))?;
        last = cmd;
        unrecorded = (Some(t), Some(measure(&mut plant, faults, k + 1, &mut meas)?));
        if !parent_alive(parent) {
            flush(rec, &mut unrecorded);
            bail!("the supervisor (pid {parent}) is gone ({late} late commands dropped)");
        }
    }
    Ok(())
}
