//! Detection and recovery under the realtime schedule (docs/faults.md, "Detection and recovery"), and the fault
//! plan's process faults.
//!
//! - Hold: the plant holds the last valid command over a missed deadline (the plant does it).
//! - Fallback: after `fallback_after_misses` consecutive misses, a dead process, or a stage sitting
//!   on a valid input for `heartbeat_ms`, the supervisor flies the [`LqrHold`] on the plant's
//!   measurement; the plant takes its commands over the loop's. A plant silent for `heartbeat_ms`
//!   is restarted without it (the fallback acts through the plant).
//! - Restart: a dead process, or a stage sitting on its input for `heartbeat_ms` (stopped,
//!   stalled), is killed (when alive) and started again after a backoff (`backoff_ms` doubled per
//!   restart of that process, at most `max_restarts`). Misses alone restart nothing: a live stage
//!   whose output was lost, refused or late is flown around by the fallback. A restarted
//!   estimator resumes with the latest disturbance estimate (and mass estimate and mass design,
//!   `cascade.estimator.mass_adaptation`), a restarted plant from the last
//!   ground truth at the next cycle; the loops start from the next estimate they receive.
//! - Release: once nothing is restarting and the attitude loop's own command has been there in
//!   time for `release_after_cycles` cycles in a row, the supervisor stops sending the fallback.
//!
//! Every transition is an [`Event`] (events.csv) and each fault of the plan a [`FaultRecord`]
//! (summary.json `faults`), with its detection and recovery times in wall-clock ms from its start.
//!
//! The ladder reads its time from a [`Clock`] and acts on the processes through a
//! [`ProcessTable`]: the stack gives it the [`SystemClock`] and its `Children`, the unit tests a
//! [`ManualClock`] and a recording table, so each rung and timer is tested in simulated time.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Result;
use bus::msg;
use dfuav::Vehicle;
use runfile::recovery::RecoveryConfig;
use serde::Serialize;

use crate::fallback::LqrHold;
use node::clock::{Clock, SystemClock};
use node::faults::{Fault, FaultKind};
use node::resume::Resume;
use node::role::Role;
use runfile::SimConfig;

/// The processes of the stack as the ladder acts on them (`stack::Children` in a run).
pub trait ProcessTable {
    /// Sends `sig` to `role`'s process; returns its pid.
    fn signal(&mut self, role: Role, sig: nix::sys::signal::Signal) -> Option<i32>;
    /// Sends `sig` to `role`'s process if it is still the one of `pid` (not restarted since).
    fn signal_pid(&mut self, role: Role, pid: i32, sig: nix::sys::signal::Signal) -> bool;
    /// `role`'s process has exited: its status, reported once per process.
    fn exited(&mut self, role: Role) -> Option<String>;
    /// Kills `role`'s process if it still runs and starts it again with `--resume resume`.
    fn respawn(&mut self, role: Role, resume: &Path) -> Result<()>;
}

/// One transition of the run (events.csv).
#[derive(Debug, Clone, Serialize)]
pub struct Event {
    /// [ms] wall clock since the first cycle.
    pub wall_ms: f64,
    /// The cycle the supervisor was at.
    pub cycle: u64,
    /// fault, detected, fallback, restart, up, release, recovered, gave-up.
    pub event: &'static str,
    /// The process concerned.
    pub target: String,
    /// Why, in words.
    pub detail: String,
}

/// A fault of the plan and how the stack took it (summary.json `faults`; the type is the summary's).
pub use flight::summary::FaultRecord;

/// What detected a fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Signal {
    Died,
    Misses,
    Silent,
    Gap,
    Reject,
    Late,
}

impl Signal {
    fn name(self) -> &'static str {
        match self {
            Self::Died => "process exit",
            Self::Misses => "consecutive deadline misses",
            Self::Silent => "heartbeat lost",
            Self::Gap => "sequence gap",
            Self::Reject => "payload rejected",
            Self::Late => "late command",
        }
    }

    fn detects(self, k: FaultKind) -> bool {
        match self {
            Self::Died => k == FaultKind::Kill,
            // A killed process is late and then silent before its exit can be reaped: its exit
            // is reported only once the kernel has torn the process down, which took over
            // 100 ms on a loaded machine (the fault matrix, kill:estimator: the restart was
            // scheduled on silence before the exit was seen).
            Self::Misses | Self::Silent => {
                matches!(k, FaultKind::Stop | FaultKind::Stall | FaultKind::Delay | FaultKind::Kill)
            }
            Self::Gap => k == FaultKind::Drop,
            Self::Reject => k == FaultKind::Corrupt,
            Self::Late => matches!(k, FaultKind::Delay | FaultKind::Stall | FaultKind::Stop),
        }
    }
}

struct Planned {
    fault: Fault,
    started: Option<Instant>,
    /// (stop) the process SIGSTOP went to, until SIGCONT.
    stopped: Option<i32>,
    detected: Option<(Instant, Signal)>,
    recovered: Option<Instant>,
}

#[derive(Default, Clone, Copy)]
struct Proc {
    restarts: u32,
    due: Option<Instant>,
    starting: bool,
    /// When the restarted process was started (while `starting`).
    started_at: Option<Instant>,
    gave_up: bool,
}

/// The supervisor's detection and recovery state for one realtime run, on clock `C`.
pub struct Recovery<C: Clock = SystemClock> {
    clock: C,
    cfg: RecoveryConfig,
    ts_s: f64,
    period: Duration,
    t0: Instant,
    hold: LqrHold,
    plan: Vec<Planned>,
    /// Events so far.
    pub events: Vec<Event>,
    procs: [Proc; 4],
    held_streak: u32,
    /// "Cannot engage" was said, and not since a valid measurement came (said once, not per wake).
    cannot_engage_said: bool,
    /// When the current streak of misses began.
    streak_began: Instant,
    stage_streak: u32,
    /// When the current streak of the loop's commands in time began.
    streak_start: Instant,
    last_out: [Option<u64>; 4],
    /// Latest cycle of a valid measurement, estimate and setpoint seen (the stages' inputs).
    last_input: [Option<u64>; 3],
    /// Per process: the oldest input it has not answered yet (its cycle, its publish time [ns]).
    waiting: [Option<(u64, u64)>; 4],
    last_meas: Option<msg::Measurement>,
    last_plant_at: Instant,
    last_truth: Option<msg::GroundTruth>,
    /// (cycle, origin) of the latest measurements, by cycle modulo 8.
    origins: [(u64, u64); 8],
    last_d: Option<[f64; 6]>,
    /// [kg] the latest estimate's mass and design mass.
    last_mass: Option<[f64; 2]>,
    /// [-] the throttle floor of the latest valid setpoint (the position loop's box, which the
    /// fallback keeps to).
    throttle_floor: f64,
    cycle: u64,
    resume_dir: PathBuf,
    /// Cycles the fallback commanded.
    pub fallback_cycles: u64,
    /// Times the fallback engaged.
    pub fallback_engagements: u64,
    /// Processes restarted.
    pub restarts: u64,
    /// Cycles whose command came later than `late_fraction` of the period.
    pub late_cycles: u64,
}

fn index(role: Role) -> usize {
    match role {
        Role::Plant => 0,
        Role::Estimator => 1,
        Role::MpcOuter => 2,
        Role::MpcInner => 3,
    }
}

fn role_of_source(source: u32) -> Option<Role> {
    Role::ALL.into_iter().find(|r| r.source() as u32 == source)
}

impl Recovery<SystemClock> {
    /// The policy and the fault plan of `cfg`, the fallback designed for its operating points;
    /// `rate_hz` is the realtime rate, `out` the run directory (resume files go to `out/restarts`).
    pub fn new(cfg: &SimConfig, v: &Vehicle, rate_hz: f64, out: &Path) -> Result<Self> {
        Self::with_clock(cfg, v, rate_hz, out, SystemClock)
    }
}

impl<C: Clock> Recovery<C> {
    /// [`Recovery::new`] on `clock`.
    pub fn with_clock(cfg: &SimConfig, v: &Vehicle, rate_hz: f64, out: &Path, clock: C) -> Result<Self> {
        let schedule = dfuav::schedule::Schedule::on_grid(v, cfg.schedule_mode(), &cfg.cascade.points)?;
        let ts_s = cfg.cascade.inner.ts_s;
        let bounds = crate::fallback::CommandBounds::of(v, &cfg.cascade.outer, ts_s);
        let hold = LqrHold::design(v, schedule.level_points(), ts_s, bounds)?;
        let now = clock.now();
        Ok(Self {
            clock,
            cfg: cfg.recovery.clone(),
            ts_s,
            period: Duration::from_secs_f64(1.0 / rate_hz),
            t0: now,
            hold,
            plan: cfg
                .fault
                .iter()
                .cloned()
                .map(|fault| Planned { fault, started: None, stopped: None, detected: None, recovered: None })
                .collect(),
            events: Vec::new(),
            procs: [Proc::default(); 4],
            held_streak: 0,
            cannot_engage_said: false,
            streak_began: now,
            stage_streak: 0,
            streak_start: now,
            last_out: [None; 4],
            last_input: [None; 3],
            waiting: [None; 4],
            last_meas: None,
            last_plant_at: now,
            last_truth: None,
            origins: [(u64::MAX, 0); 8],
            last_d: None,
            last_mass: None,
            throttle_floor: 0.0,
            cycle: 0,
            resume_dir: out.join("restarts"),
            fallback_cycles: 0,
            fallback_engagements: 0,
            restarts: 0,
            late_cycles: 0,
        })
    }

    /// The clock the ladder reads.
    pub fn clock(&self) -> &C {
        &self.clock
    }

    /// The flight starts now (wall-clock origin of the events).
    pub fn start(&mut self) {
        self.t0 = self.clock.now();
        self.last_plant_at = self.t0;
    }

    fn event(&mut self, event: &'static str, target: &str, detail: String) {
        let wall_ms = self.clock.now().duration_since(self.t0).as_secs_f64() * 1e3;
        tracing::info!("[{wall_ms:9.1} ms] cycle {}: {event} {target}: {detail}", self.cycle);
        self.events.push(Event { wall_ms, cycle: self.cycle, event, target: target.to_owned(), detail });
    }

    /// A fault the supervisor injected (kill, stop) acting on [from_ns, to_ns] (CLOCK_MONOTONIC):
    /// started by `to_ns` and not yet recovered from at `from_ns` (the loop flying again in time).
    /// Its entry in the plan ([`Recovery::describe_fault`] says it in words).
    pub fn fault_acting(&self, from_ns: u64, to_ns: u64) -> Option<usize> {
        let (now, now_ns) = (self.clock.now(), self.clock.monotonic_ns());
        let ns = |t: Instant| now_ns.saturating_sub(now.saturating_duration_since(t).as_nanos() as u64);
        self.plan.iter().position(|p| {
            p.fault.kind.by_supervisor()
                && p.started.is_some_and(|s| ns(s) <= to_ns && p.recovered.map_or(u64::MAX, ns) >= from_ns)
        })
    }

    /// Entry `i` of the fault plan, in words (a miss's evidence).
    pub fn describe_fault(&self, i: usize) -> String {
        self.plan.get(i).map_or_else(
            || format!("entry {i} of the fault plan"),
            |p| {
                format!(
                    "the plan's {} of {} at {} s, until the loop flew again",
                    p.fault.kind.name(),
                    p.fault.target.name(),
                    p.fault.at
                )
            },
        )
    }

    /// True while the fallback flies.
    pub fn in_fallback(&self) -> bool {
        self.hold.engaged()
    }

    fn engage(&mut self, why: &str) {
        if self.hold.engaged() {
            return;
        }
        let t = self.cycle as f64 * self.ts_s;
        match self.last_meas {
            Some(m) if self.hold.engage(&m, t) => {
                self.fallback_engagements += 1;
                self.stage_streak = 0;
                self.event("fallback", "supervisor", format!("LQR hold engaged: {why}"));
            }
            _ if self.cannot_engage_said => {}
            _ => {
                self.cannot_engage_said = true;
                self.event("fallback", "supervisor", format!("cannot engage (no valid measurement yet): {why}"));
            }
        }
    }

    fn detect(&mut self, signal: Signal, target: Option<&str>, now: Instant) {
        // The earliest started, undetected fault this signal can detect, on `target` first.
        let pick = |p: &Planned, on_target: bool| {
            p.started.is_some()
                && p.detected.is_none()
                && signal.detects(p.fault.kind)
                && (!on_target || target == Some(p.fault.target.name()))
        };
        let i = self.plan.iter().position(|p| pick(p, true)).or_else(|| self.plan.iter().position(|p| pick(p, false)));
        if let Some(i) = i {
            // Recovery is counted from good cycles after the detection.
            self.stage_streak = 0;
            self.plan[i].detected = Some((now, signal));
            let p = &self.plan[i];
            let (kind, tgt) = (p.fault.kind.name(), p.fault.target.name());
            let ms = p.started.map_or(0.0, |s| now.duration_since(s).as_secs_f64() * 1e3);
            self.event("detected", tgt, format!("{kind} fault detected by {} after {ms:.1} ms", signal.name()));
        }
    }

    fn schedule_restart(&mut self, role: Role, why: &str) {
        let i = index(role);
        let p = &mut self.procs[i];
        if p.due.is_some() || p.starting || p.gave_up {
            return;
        }
        if p.restarts >= self.cfg.max_restarts {
            p.gave_up = true;
            let n = p.restarts;
            self.event("gave-up", role.name(), format!("{n} restarts used ({why}); the fallback flies on"));
            return;
        }
        let backoff = Duration::from_millis(self.cfg.backoff_ms.saturating_mul(1 << p.restarts.min(16)));
        p.due = Some(self.clock.now() + backoff);
        self.event("restart", role.name(), format!("scheduled in {} ms: {why}", backoff.as_millis()));
    }

    /// A valid measurement of cycle `m.header.cycle` arrived: starts the plan's faults that are due,
    /// and returns the fallback's command for it while the fallback flies
    /// ([`Recovery::observe_measurement`], then [`Recovery::fallback_command`]).
    pub fn on_measurement(
        &mut self,
        m: &msg::Measurement,
        follow: Option<&msg::PreviewPoint>,
        children: &mut (impl ProcessTable + ?Sized),
    ) -> Option<msg::ActuatorCmd> {
        self.observe_measurement(m, children);
        self.fallback_command(m, follow)
    }

    /// The fallback's command for measurement `m` while it flies (`None` otherwise): from the
    /// command the plant applied in the latest truth, at the loops' rates, within their box
    /// (bumpless). The stack asks once the truths of the wake are in: the plant publishes its
    /// truth of cycle k - 1 before its measurement of k.
    pub fn fallback_command(
        &self,
        m: &msg::Measurement,
        follow: Option<&msg::PreviewPoint>,
    ) -> Option<msg::ActuatorCmd> {
        let t = m.header.cycle as f64 * self.ts_s;
        let applied = self.last_truth.as_ref().map(|t| &t.applied);
        self.hold.command(m, t, follow, applied, self.throttle_floor)
    }

    /// The bookkeeping of a valid measurement: its cycle, the plant's heartbeat, the faults due.
    pub fn observe_measurement(&mut self, m: &msg::Measurement, children: &mut (impl ProcessTable + ?Sized)) {
        let now = self.clock.now();
        self.cycle = self.cycle.max(m.header.cycle);
        self.last_meas = Some(*m);
        self.cannot_engage_said = false;
        self.last_plant_at = now;
        self.origins[(m.header.cycle % 8) as usize] = (m.header.cycle, m.header.origin_ns);
        self.input(0, m.header.cycle, m.header.publish_ns);
        self.begin_due(m.header.cycle, children);
        if self.hold.engaged() {
            self.fallback_cycles += 1;
        }
    }

    /// Starts the plan's faults due by cycle `cycle` (the supervisor sends the signals).
    fn begin_due(&mut self, cycle: u64, children: &mut (impl ProcessTable + ?Sized)) {
        let now = self.clock.now();
        let t = cycle as f64 * self.ts_s;
        for i in 0..self.plan.len() {
            let p = &self.plan[i];
            let due = p.started.is_none() && t >= p.fault.at;
            let cont = p.stopped.is_some() && t >= p.fault.at + p.fault.duration;
            if !(due || cont) {
                continue; // (the common case: nothing cloned, nothing allocated)
            }
            let (kind, role, end) = (p.fault.kind, p.fault.target, p.fault.at + p.fault.duration);
            let target = role.name();
            if due {
                self.plan[i].started = Some(now);
                let what = match kind {
                    FaultKind::Kill => {
                        children.signal(role, nix::sys::signal::Signal::SIGKILL);
                        "SIGKILL sent".to_owned()
                    }
                    FaultKind::Stop => {
                        self.plan[i].stopped = children.signal(role, nix::sys::signal::Signal::SIGSTOP);
                        "SIGSTOP sent".to_owned()
                    }
                    k => format!("{} window opens (injected by {target})", k.name()),
                };
                self.event("fault", target, what);
            }
            if let Some(pid) = self.plan[i].stopped.filter(|_| t >= end) {
                self.plan[i].stopped = None;
                if children.signal_pid(role, pid, nix::sys::signal::Signal::SIGCONT) {
                    self.event("fault", target, "SIGCONT sent".into());
                } else {
                    self.event("fault", target, "SIGCONT not sent: the process was restarted".into());
                }
            }
        }
    }

    /// The latest estimate (what a restarted estimator resumes from).
    pub fn on_estimate(&mut self, e: &msg::StateEstimate) {
        self.last_d = Some(e.d);
        if e.header.armed() {
            // A disarmed estimate carries no mass (zeros).
            self.last_mass = Some([e.mass_kg, e.design_mass_kg]);
        }
        self.input(1, e.header.cycle, e.header.publish_ns);
    }

    /// A valid attitude setpoint (mpc-inner's input).
    pub fn on_setpoint(&mut self, s: &msg::AttitudeSetpoint) {
        self.throttle_floor = s.throttle_floor;
        self.input(2, s.header.cycle, s.header.publish_ns);
    }

    fn input(&mut self, i: usize, cycle: u64, published_ns: u64) {
        self.last_input[i] = Some(self.last_input[i].map_or(cycle, |c| c.max(cycle)));
        // Stage i + 1 owes an answer to this input from now on (unless it owes one already).
        let s = i + 1;
        if self.waiting[s].is_none() && self.last_out[s].is_none_or(|c| c < cycle) {
            self.waiting[s] = Some((cycle, published_ns));
        }
    }

    /// The plant's truth of a cycle: counts misses and loop commands in time; engages the
    /// fallback on a streak of misses, naming the stage behind.
    pub fn on_truth(&mut self, t: &msg::GroundTruth, children: &mut (impl ProcessTable + ?Sized)) {
        // The plant measures cycle k + 1 right after its truth of k (valid or not).
        self.begin_due(t.header.cycle + 1, children);
        self.last_truth = Some(*t);
        self.last_plant_at = self.clock.now();
        if t.header.flags & msg::flags::HELD != 0 {
            if self.held_streak == 0 {
                // The plant held from the boundary before this one: the outage began a period earlier.
                let now = self.clock.now();
                self.streak_began = now.checked_sub(self.period).unwrap_or(now);
            }
            self.held_streak += 1;
            self.stage_streak = 0;
            self.detect(Signal::Late, None, self.clock.now());
        } else {
            self.held_streak = 0;
            if t.cmd_received_ns > 0 && t.header.flags & msg::flags::FALLBACK == 0 {
                let (c, origin) = self.origins[(t.header.cycle % 8) as usize];
                if c == t.header.cycle {
                    let e2e = t.cmd_received_ns.saturating_sub(origin);
                    if e2e as f64 > self.cfg.late_fraction * self.period.as_nanos() as f64 {
                        self.late_cycles += 1;
                        self.detect(Signal::Late, None, self.clock.now());
                    }
                }
            }
        }
        if t.header.flags & msg::flags::STAGE_CMD != 0 && t.header.flags & msg::flags::HELD == 0 {
            if self.stage_streak == 0 {
                self.streak_start = self.clock.now();
            }
            self.stage_streak += 1;
        } else {
            self.stage_streak = 0;
        }
        let k = t.header.cycle;
        let n = self.cfg.fallback_after_misses;
        // A streak of misses engages the fallback (fast); it restarts nothing by itself: a stage is
        // restarted when it has sat on a valid input for `heartbeat_ms` (`poll`) or died. (Under
        // the fallback a miss is the supervisor's own command late: no streak counts then.)
        let outage = Duration::from_secs_f64(self.cfg.fallback_min_outage_ms / 1e3);
        let streak = self.clock.now().duration_since(self.streak_began);
        if self.held_streak >= n && streak >= outage && !self.hold.engaged() {
            let behind = [Role::Estimator, Role::MpcOuter, Role::MpcInner].into_iter().find(|r| {
                let i = index(*r);
                self.last_input[i - 1].is_some_and(|c| c >= k) && self.last_out[i].is_none_or(|c| c < k)
            });
            let m = self.held_streak;
            let why = match behind {
                Some(r) => format!("{m} consecutive deadline misses, {} behind", r.name()),
                None => format!("{m} consecutive deadline misses, every stage answering"),
            };
            self.detect(Signal::Misses, behind.map(Role::name), self.clock.now());
            self.engage(&why);
        }
    }

    /// A Status: a restarted process announcing (returns the cycle whose reference to send again
    /// when it is the plant), or a stage's output of a cycle.
    pub fn on_status(&mut self, s: &msg::Status) -> Option<u64> {
        let role = role_of_source(s.header.source)?;
        let i = index(role);
        if !s.is_announcement() {
            self.last_out[i] = Some(self.last_out[i].map_or(s.header.cycle, |c| c.max(s.header.cycle)));
            if self.waiting[i].is_some_and(|(w, _)| s.header.cycle >= w) {
                self.waiting[i] = None;
            }
            return None;
        }
        if !self.procs[i].starting {
            return None;
        }
        self.procs[i].starting = false;
        let after =
            self.procs[i].started_at.take().map_or(0.0, |at| self.clock.now().duration_since(at).as_secs_f64() * 1e3);
        // It is counted from now on (its predecessor's last Status is not its own).
        self.last_out[i] = Some(self.cycle);
        self.waiting[i] = None;
        if role == Role::Plant {
            self.last_plant_at = self.clock.now();
        }
        self.event("up", role.name(), format!("the restarted process is connected, {after:.1} ms after its start"));
        (role == Role::Plant).then(|| self.last_truth.map_or(0, |t| t.header.cycle + 1))
    }

    /// New sequence gaps or rejects on a process's output topic.
    pub fn on_anomaly(&mut self, role: Role, gaps: bool, rejects: bool) {
        let now = self.clock.now();
        if gaps {
            self.detect(Signal::Gap, Some(role.name()), now);
        }
        if rejects {
            self.detect(Signal::Reject, Some(role.name()), now);
        }
    }

    /// Called on every wake: dead processes, a silent plant, restarts that are due, release of the
    /// fallback, recovered faults.
    pub fn poll(&mut self, children: &mut (impl ProcessTable + ?Sized)) -> Result<()> {
        let now = self.clock.now();
        for role in Role::ALL {
            let i = index(role);
            if self.procs[i].due.is_none()
                && !self.procs[i].gave_up
                && let Some(status) = children.exited(role)
            {
                let why = format!("{} exited ({status})", role.name());
                self.detect(Signal::Died, Some(role.name()), now);
                self.engage(&why);
                self.procs[i].starting = false;
                self.schedule_restart(role, &why);
            }
        }
        let silent = now.duration_since(self.last_plant_at) > Duration::from_millis(self.cfg.heartbeat_ms);
        let plant = &self.procs[0];
        if silent && plant.due.is_none() && !plant.starting && !plant.gave_up {
            let why = format!("nothing from the plant for {} ms", now.duration_since(self.last_plant_at).as_millis());
            self.detect(Signal::Silent, Some("plant"), now);
            self.schedule_restart(Role::Plant, &why);
        }
        let heartbeat = Duration::from_millis(self.cfg.heartbeat_ms);
        for role in [Role::Estimator, Role::MpcOuter, Role::MpcInner] {
            let i = index(role);
            let p = self.procs[i];
            if let Some((c, since)) = self.waiting[i].filter(|_| p.due.is_none() && !p.starting && !p.gave_up) {
                let waited = Duration::from_nanos(self.clock.monotonic_ns().saturating_sub(since));
                if waited > heartbeat {
                    self.waiting[i] = None;
                    let why = format!(
                        "{} has not answered its input of cycle {c} for {} ms",
                        role.name(),
                        waited.as_millis()
                    );
                    self.detect(Signal::Silent, Some(role.name()), now);
                    self.engage(&why);
                    self.schedule_restart(role, &why);
                }
            }
        }
        let start_timeout = Duration::from_millis(self.cfg.start_timeout_ms);
        for role in Role::ALL {
            let i = index(role);
            let p = self.procs[i];
            if let Some(at) = p.started_at.filter(|at| p.starting && now.duration_since(*at) > start_timeout) {
                // Never came up: killed and started again (the respawn kills what still runs).
                self.procs[i].starting = false;
                self.procs[i].started_at = None;
                let why = format!(
                    "the restarted {} did not announce itself within {} ms",
                    role.name(),
                    now.duration_since(at).as_millis()
                );
                self.schedule_restart(role, &why);
            }
        }
        for role in Role::ALL {
            let i = index(role);
            if self.procs[i].due.is_some_and(|d| now >= d) {
                self.restart(role, children)?;
            }
        }
        let busy = self.procs.iter().any(|p| p.due.is_some() || p.starting);
        if self.hold.engaged() && !busy && self.stage_streak >= self.cfg.release_after_cycles {
            self.hold.release();
            let n = self.stage_streak;
            self.event("release", "supervisor", format!("the attitude loop's command was in time for {n} cycles"));
        }
        if !self.hold.engaged() && !busy && self.stage_streak >= self.cfg.release_after_cycles {
            let t = self.cycle as f64 * self.ts_s;
            for i in 0..self.plan.len() {
                let p = &self.plan[i];
                if p.detected.is_some() && p.recovered.is_none() && t >= p.fault.end() {
                    // Recovered when the streak of good cycles that confirmed it began.
                    let at = self.streak_start;
                    self.plan[i].recovered = Some(at);
                    let ms = self.plan[i].started.map_or(0.0, |s| at.saturating_duration_since(s).as_secs_f64() * 1e3);
                    let (kind, tgt) = (self.plan[i].fault.kind.name(), self.plan[i].fault.target.name());
                    self.event("recovered", tgt, format!("{kind} fault: nominal after {ms:.1} ms"));
                }
            }
        }
        Ok(())
    }

    fn restart(&mut self, role: Role, children: &mut (impl ProcessTable + ?Sized)) -> Result<()> {
        let i = index(role);
        self.procs[i].due = None;
        self.procs[i].restarts += 1;
        self.restarts += 1;
        let resume = Resume {
            cycle: self.last_truth.map_or(0, |t| t.header.cycle + 1),
            disturbance: (role == Role::Estimator).then_some(self.last_d).flatten(),
            mass_kg: (role == Role::Estimator).then_some(self.last_mass).flatten(),
            state: (role == Role::Plant).then(|| self.last_truth.map(truth_state)).flatten(),
            actuators: (role == Role::Plant).then(|| self.last_truth.map(|t| t.applied)).flatten(),
        };
        std::fs::create_dir_all(&self.resume_dir)?;
        let path = self.resume_dir.join(format!("{}-{}.json", role.name(), self.procs[i].restarts));
        std::fs::write(&path, serde_json::to_string_pretty(&resume)? + "\n")?;
        let n = self.procs[i].restarts;
        if let Err(e) = children.respawn(role, &path) {
            // A restart that fails does not end the flight: the fallback flies on, and the next
            // attempt comes after its backoff (or none, past `max_restarts`).
            let why = format!("restart {n} failed: {e:#}");
            self.event("restart-failed", role.name(), why.clone());
            self.schedule_restart(role, &why);
            return Ok(());
        }
        self.procs[i].starting = true;
        self.procs[i].started_at = Some(self.clock.now());
        self.event("restart", role.name(), format!("restart {n} started (resume from cycle {})", resume.cycle));
        Ok(())
    }

    /// The fault records of the run.
    pub fn records(&self) -> Vec<FaultRecord> {
        self.plan
            .iter()
            .map(|p| {
                let after = |t: Option<Instant>| {
                    p.started.zip(t).map(|(s, t)| (t.duration_since(s).as_secs_f64() * 1e3 * 10.0).round() / 10.0)
                };
                FaultRecord {
                    kind: p.fault.kind.name().to_owned(),
                    target: p.fault.target.name().to_owned(),
                    at_s: p.fault.at,
                    detected_after_ms: after(p.detected.map(|d| d.0)),
                    recovered_after_ms: after(p.recovered),
                    detected_by: p.detected.map(|d| d.1.name().to_owned()),
                }
            })
            .collect()
    }

    /// Writes events.csv.
    pub fn write_events(&self, out: &Path) -> Result<()> {
        let mut s = String::from("wall_ms,cycle,event,target,detail\n");
        for e in &self.events {
            s += &format!("{:.3},{},{},{},\"{}\"\n", e.wall_ms, e.cycle, e.event, e.target, e.detail.replace('"', "'"));
        }
        std::fs::write(out.join("events.csv"), s)?;
        Ok(())
    }
}

fn truth_state(t: msg::GroundTruth) -> [f64; 13] {
    let mut x = [0.0; 13];
    x[0..3].copy_from_slice(&t.pos_ned_m);
    x[3..6].copy_from_slice(&t.vel_body_m_s);
    x[6..10].copy_from_slice(&t.att_ned_from_body_wxyz);
    x[10..13].copy_from_slice(&t.omega_body_rad_s);
    x
}

#[cfg(test)]
mod tests {
    //! The ladder in simulated time: a [`ManualClock`] and a recording [`ProcessTable`], every
    //! bound taken from [`RecoveryConfig`]'s keys.
    use super::*;
    use anyhow::bail;
    use bus::msg::Source;
    use control::tracker::ControllerKind;
    use dfuav::trajectory::Scenario;
    use dfuav::trim::{FlightMode, trim_mode};
    use nix::sys::signal::Signal as Sig;
    use node::clock::ManualClock;
    use runfile::Disturbance;

    const NS: Duration = Duration::from_nanos(1);

    /// A process table that records what the ladder did to it.
    struct Table {
        pids: [i32; 4],
        /// Exit statuses still to report, per process.
        exits: [Option<String>; 4],
        signals: Vec<(Role, Sig)>,
        respawns: Vec<(Role, PathBuf)>,
        /// The next respawns fail.
        fail_respawn: bool,
        /// A killed process's exit is not reported (its teardown outlasts the test).
        slow_exit: bool,
    }

    impl Table {
        fn new() -> Self {
            Self {
                pids: [100, 101, 102, 103],
                exits: Default::default(),
                signals: Vec::new(),
                respawns: Vec::new(),
                fail_respawn: false,
                slow_exit: false,
            }
        }
        fn kill(&mut self, role: Role) {
            self.exits[index(role)] = Some("signal: 9 (SIGKILL)".into());
        }
        fn respawned(&self, role: Role) -> usize {
            self.respawns.iter().filter(|(r, _)| *r == role).count()
        }
    }

    impl ProcessTable for Table {
        fn signal(&mut self, role: Role, sig: Sig) -> Option<i32> {
            self.signals.push((role, sig));
            if sig == Sig::SIGKILL && !self.slow_exit {
                self.kill(role);
            }
            Some(self.pids[index(role)])
        }
        fn signal_pid(&mut self, role: Role, pid: i32, sig: Sig) -> bool {
            self.pids[index(role)] == pid && self.signal(role, sig).is_some()
        }
        fn exited(&mut self, role: Role) -> Option<String> {
            self.exits[index(role)].take()
        }
        fn respawn(&mut self, role: Role, resume: &Path) -> Result<()> {
            if self.fail_respawn {
                bail!("starting the {} process: no such file", role.name());
            }
            self.respawns.push((role, resume.to_owned()));
            self.pids[index(role)] += 10;
            Ok(())
        }
    }

    /// A realtime flight as the supervisor sees it: the ladder, the processes, the cycle.
    struct Flight {
        r: Recovery<ManualClock>,
        procs: Table,
        cfg: RecoveryConfig,
        period: Duration,
        k: u64,
        meas: msg::Measurement,
        /// [ns] from a measurement's publish to the plant's receipt of its command.
        e2e_ns: u64,
        dir: PathBuf,
    }

    impl Drop for Flight {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }

    fn flight(name: &str, rate_hz: f64, faults: Vec<Fault>) -> Flight {
        let mut cfg = SimConfig::new(Scenario::Hover, ControllerKind::Mpc, Disturbance::None, 1);
        cfg.fault = faults;
        let v = Vehicle::new(cfg.vehicle.clone()).expect("vehicle");
        let dir = std::env::temp_dir().join(format!("dfuav-recovery-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut r = Recovery::with_clock(&cfg, &v, rate_hz, &dir, ManualClock::new(1_000_000_000)).expect("recovery");
        r.start();
        let hover = trim_mode(&v, FlightMode::Hover).expect("hover");
        let mut meas = msg::Measurement::from_state(&hover.state);
        meas.pos_ned_m = [0.0, 0.0, -20.0];
        Flight {
            r,
            procs: Table::new(),
            cfg: cfg.recovery.clone(),
            period: Duration::from_secs_f64(1.0 / rate_hz),
            k: 0,
            meas,
            e2e_ns: 1_000,
            dir,
        }
    }

    impl Flight {
        fn ns(&self) -> u64 {
            self.r.clock().monotonic_ns()
        }

        fn advance(&self, d: Duration) {
            self.r.clock().advance(d);
        }

        /// One period on, then cycle k: the measurement, the first `answering` stages of the
        /// chain (estimator, mpc-outer, mpc-inner) answering at once, the plant's truth (the
        /// fallback's command over the loop's, HELD when neither came), the supervisor's poll.
        fn cycle(&mut self, answering: usize) -> Result<()> {
            self.cycle_with(answering, answering >= 3)
        }

        /// [`Flight::cycle`], the loop's command reaching the plant in time when `cmd_in_time`.
        fn cycle_with(&mut self, answering: usize, cmd_in_time: bool) -> Result<()> {
            self.advance(self.period);
            let now = self.ns();
            let k = self.k;
            let mut m = self.meas;
            m.header = msg::Header {
                cycle: k,
                origin_ns: now,
                publish_ns: now,
                source: Source::Plant as u32,
                ..Default::default()
            };
            let fallback = self.r.on_measurement(&m, None, &mut self.procs);
            let answer = |source: Source| msg::Header { publish_ns: now, ..m.header.answer(source) };
            let status = |source: Source| msg::Status::running(answer(source));
            if answering >= 1 {
                self.r.on_estimate(&msg::StateEstimate { header: answer(Source::Estimator), ..Default::default() });
                self.r.on_status(&status(Source::Estimator));
            }
            if answering >= 2 {
                self.r.on_setpoint(&msg::AttitudeSetpoint { header: answer(Source::MpcOuter), ..Default::default() });
                self.r.on_status(&status(Source::MpcOuter));
            }
            if answering >= 3 {
                self.r.on_status(&status(Source::MpcInner));
            }
            let mut t = msg::GroundTruth::from_state(&m.state());
            t.header = msg::Header { cycle: k, source: Source::Plant as u32, publish_ns: now, ..Default::default() };
            let stage_cmd = cmd_in_time;
            if fallback.is_some() {
                t.header.flags |= msg::flags::FALLBACK;
            }
            if stage_cmd {
                t.header.flags |= msg::flags::STAGE_CMD;
            }
            if fallback.is_none() && !stage_cmd {
                t.header.flags |= msg::flags::HELD;
            } else {
                t.cmd_received_ns = now + self.e2e_ns;
            }
            self.r.on_truth(&t, &mut self.procs);
            self.k += 1;
            self.r.poll(&mut self.procs)
        }

        /// `n` cycles of the whole loop in time.
        fn good(&mut self, n: u32) {
            for _ in 0..n {
                self.cycle(3).expect("cycle");
            }
        }

        /// `n` cycles whose command misses (mpc-inner does not answer).
        fn misses(&mut self, n: u32) {
            for _ in 0..n {
                self.cycle(2).expect("cycle");
            }
        }

        fn poll(&mut self) -> Result<()> {
            self.r.poll(&mut self.procs)
        }

        /// `role`'s restarted process announces itself.
        fn up(&mut self, role: Role) -> Option<u64> {
            let header = msg::Header { cycle: self.k, source: role.source() as u32, ..Default::default() };
            self.r.on_status(&msg::Status::announcement(header))
        }

        fn events(&self, event: &str) -> Vec<&Event> {
            self.r.events.iter().filter(|e| e.event == event).collect()
        }
    }

    fn fault(kind: FaultKind, target: &str, at: f64, duration: f64) -> Fault {
        Fault { kind, target: Role::from_name(target).expect("a role"), at, duration, probability: 1.0 }
    }

    #[test]
    fn a_single_miss_is_held_and_changes_nothing_else() {
        let mut f = flight("single-miss", 100.0, vec![]);
        f.good(5);
        f.misses(1);
        f.good(5);
        assert!(!f.r.in_fallback());
        assert_eq!(f.r.fallback_engagements, 0);
        assert!(f.r.events.is_empty(), "{:?}", f.r.events);
        assert!(f.procs.respawns.is_empty() && f.procs.signals.is_empty());
    }

    #[test]
    fn fallback_after_misses_in_a_row_engage_the_fallback_one_fewer_do_not() {
        let mut f = flight("misses", 100.0, vec![]);
        let n = f.cfg.fallback_after_misses;
        // At 100 Hz the outage floor is below n periods: the count decides.
        assert!(f.period * n >= Duration::from_secs_f64(f.cfg.fallback_min_outage_ms / 1e3));
        f.good(3);
        f.misses(n - 1);
        assert!(!f.r.in_fallback(), "{} misses engaged the fallback", n - 1);
        // A command in time ends the streak: the next n - 1 do not add up with these.
        f.good(1);
        f.misses(n - 1);
        assert!(!f.r.in_fallback());
        f.good(1);
        f.misses(n);
        assert!(f.r.in_fallback(), "{n} misses did not engage the fallback");
        assert_eq!(f.r.fallback_engagements, 1);
        let e = f.events("fallback");
        assert_eq!(e.len(), 1);
        assert!(e[0].detail.contains(&format!("{n} consecutive deadline misses, mpc-inner behind")), "{}", e[0].detail);
        // The fallback answers each measurement from now on.
        let mut m = f.meas;
        m.header.cycle = f.k;
        assert!(f.r.on_measurement(&m, None, &mut f.procs).is_some_and(|c| c.header.flags & msg::flags::FALLBACK != 0));
    }

    #[test]
    fn misses_with_every_stage_answering_engage_the_fallback_and_restart_nothing() {
        let mut f = flight("lost-commands", 100.0, vec![]);
        let n = f.cfg.fallback_after_misses;
        f.good(3);
        // Every stage answers its input; the commands miss the plant's deadline (lost, late).
        for _ in 0..n {
            f.cycle_with(3, false).unwrap();
        }
        assert!(f.r.in_fallback());
        assert!(f.events("fallback")[0].detail.contains("every stage answering"));
        // Well past the heartbeat: no stage sat on an input, so nothing is restarted.
        let cycles = 3 * (f.cfg.heartbeat_ms as u128 * 1_000_000 / f.period.as_nanos()) as u32;
        for _ in 0..cycles {
            f.cycle_with(3, false).unwrap();
        }
        assert!(f.procs.respawns.is_empty() && f.events("restart").is_empty(), "{:?}", f.r.events);
        assert!(f.r.in_fallback(), "no command of the loop in time, no release");
    }

    #[test]
    fn a_streak_of_misses_engages_only_once_it_has_lasted_the_outage_floor() {
        // At 2 kHz a period is 0.5 ms: fallback_after_misses misses are far below the floor.
        let mut f = flight("outage", 2000.0, vec![]);
        let floor = Duration::from_secs_f64(f.cfg.fallback_min_outage_ms / 1e3);
        // The streak counts from the boundary before its first miss: after m misses it has lasted
        // m periods.
        let m = (floor.as_nanos()).div_ceil(f.period.as_nanos()) as u32;
        assert!(m > f.cfg.fallback_after_misses, "the floor must be what decides here");
        f.good(3);
        f.misses(m - 1);
        assert!(!f.r.in_fallback(), "{} ms of misses engaged", f.period.as_secs_f64() * 1e3 * (m - 1) as f64);
        f.misses(1);
        assert!(f.r.in_fallback(), "{m} misses ({:?}) did not engage", f.period * m);
    }

    #[test]
    fn a_dead_process_engages_the_fallback_and_is_restarted_after_backoff_ms() {
        let mut f = flight("dead", 100.0, vec![]);
        f.good(5);
        // The last armed estimate's mass goes into the resume file; a disarmed one after it
        // (zeros) does not replace it.
        let mut armed = msg::StateEstimate { mass_kg: 5.7, design_mass_kg: 5.76, ..Default::default() };
        armed.header.flags = msg::flags::ARMED;
        f.r.on_estimate(&armed);
        f.r.on_estimate(&msg::StateEstimate::default());
        f.procs.kill(Role::Estimator);
        f.poll().unwrap();
        assert!(f.r.in_fallback(), "a dead process engages the fallback");
        let scheduled = f.events("restart");
        assert_eq!(scheduled.len(), 1);
        assert!(
            scheduled[0].detail.starts_with(&format!("scheduled in {} ms", f.cfg.backoff_ms)),
            "{}",
            scheduled[0].detail
        );
        let backoff = Duration::from_millis(f.cfg.backoff_ms);
        f.advance(backoff - NS);
        f.poll().unwrap();
        assert_eq!(f.procs.respawned(Role::Estimator), 0, "restarted before backoff_ms");
        f.advance(NS);
        f.poll().unwrap();
        assert_eq!(f.procs.respawned(Role::Estimator), 1, "not restarted at backoff_ms");
        assert_eq!(f.r.restarts, 1);
        // It resumes from the cycle after the last truth, with the last disturbance estimate.
        let resume = Resume::read(&f.procs.respawns[0].1).expect("resume file");
        assert_eq!(resume.cycle, f.k);
        assert_eq!(resume.disturbance, Some([0.0; 6]));
        assert_eq!(resume.mass_kg, Some([5.7, 5.76]));
        assert_eq!(resume.state, None);
        assert!(f.r.events.last().is_some_and(|e| e.detail.starts_with("restart 1 started")));
        assert_eq!(f.up(Role::Estimator), None, "only the plant asks for a reference again");
        assert_eq!(f.events("up").len(), 1);
        // A second announcement is not a second restart.
        f.up(Role::Estimator);
        assert_eq!(f.events("up").len(), 1);
    }

    #[test]
    fn the_backoff_doubles_per_restart_and_max_restarts_is_the_cap() {
        let mut f = flight("backoff", 100.0, vec![]);
        f.good(5);
        let max = f.cfg.max_restarts;
        assert!(max >= 2, "the doubling needs two restarts to show");
        for n in 0..max {
            f.procs.kill(Role::MpcOuter);
            f.poll().unwrap();
            let backoff = Duration::from_millis(f.cfg.backoff_ms << n);
            assert!(f.r.events.last().unwrap().detail.starts_with(&format!("scheduled in {} ms", backoff.as_millis())));
            f.advance(backoff - NS);
            f.poll().unwrap();
            assert_eq!(f.procs.respawned(Role::MpcOuter), n as usize, "restart {} before {backoff:?}", n + 1);
            f.advance(NS);
            f.poll().unwrap();
            assert_eq!(f.procs.respawned(Role::MpcOuter), n as usize + 1, "restart {} not at {backoff:?}", n + 1);
            f.up(Role::MpcOuter);
        }
        // One death more: it gives up, and the fallback flies on.
        f.procs.kill(Role::MpcOuter);
        f.poll().unwrap();
        let gave_up = f.events("gave-up");
        assert_eq!(gave_up.len(), 1);
        assert!(gave_up[0].detail.starts_with(&format!("{max} restarts used")), "{}", gave_up[0].detail);
        f.advance(Duration::from_secs(10));
        f.poll().unwrap();
        assert_eq!(f.procs.respawned(Role::MpcOuter), max as usize);
        // (The plant, silent all along in this test, is restarted too: that is its heartbeat.)
        assert!(f.r.in_fallback());
        f.cycle(1).unwrap();
        assert!(f.r.in_fallback(), "nothing releases the fallback with mpc-outer gone");
    }

    #[test]
    fn a_stage_sitting_on_its_input_for_heartbeat_ms_is_restarted() {
        let mut f = flight("stall", 100.0, vec![]);
        f.good(5);
        // mpc-outer gets the estimate of cycle c and never answers; the plant and the estimator go on.
        let c = f.k;
        f.cycle(1).unwrap();
        let heartbeat = Duration::from_millis(f.cfg.heartbeat_ms);
        let periods = (heartbeat.as_nanos() / f.period.as_nanos()) as u32;
        assert_eq!(f.period * periods, heartbeat, "the test lands on the bound at a cycle");
        for _ in 0..periods {
            f.cycle(1).unwrap();
        }
        // Its input is exactly heartbeat_ms old: not yet.
        assert!(f.events("restart").is_empty(), "{:?}", f.r.events);
        // (The misses engaged the fallback meanwhile.)
        assert!(f.r.in_fallback());
        f.advance(NS);
        f.poll().unwrap();
        let r = f.events("restart");
        assert_eq!(r.len(), 1);
        assert_eq!(r[0].target, "mpc-outer");
        assert!(
            r[0].detail.contains(&format!("has not answered its input of cycle {c} for {} ms", f.cfg.heartbeat_ms)),
            "{}",
            r[0].detail
        );
        f.advance(Duration::from_millis(f.cfg.backoff_ms));
        f.poll().unwrap();
        assert_eq!(f.procs.respawned(Role::MpcOuter), 1);
        assert!(f.procs.respawns.iter().all(|(r, _)| *r == Role::MpcOuter), "only the stage behind is restarted");
    }

    #[test]
    fn a_plant_silent_for_heartbeat_ms_is_restarted_and_resumes_from_the_last_truth() {
        let mut f = flight("silent", 100.0, vec![]);
        f.good(5);
        let heartbeat = Duration::from_millis(f.cfg.heartbeat_ms);
        f.advance(heartbeat);
        f.poll().unwrap();
        assert!(f.events("restart").is_empty(), "silent for exactly heartbeat_ms is not yet silent");
        f.advance(NS);
        f.poll().unwrap();
        let r = f.events("restart");
        assert_eq!((r.len(), r[0].target.as_str()), (1, "plant"));
        // (The fallback is not engaged for a silent plant: docs/faults.md lists it, the code
        // does not; there is no measurement to fly on until the plant is back.)
        assert!(!f.r.in_fallback());
        f.advance(Duration::from_millis(f.cfg.backoff_ms));
        f.poll().unwrap();
        assert_eq!(f.procs.respawned(Role::Plant), 1);
        let resume = Resume::read(&f.procs.respawns[0].1).expect("resume file");
        assert_eq!(resume.cycle, f.k);
        assert!(resume.state.is_some() && resume.actuators.is_some() && resume.disturbance.is_none());
        // Still silent while it starts: not restarted again.
        f.advance(heartbeat * 3);
        f.poll().unwrap();
        assert_eq!(f.procs.respawned(Role::Plant), 1);
        // Up: it asks for the reference of the cycle it resumes at, and its heartbeat starts again.
        assert_eq!(f.up(Role::Plant), Some(f.k));
        f.advance(heartbeat);
        f.poll().unwrap();
        assert_eq!(f.procs.respawned(Role::Plant), 1);
        assert_eq!(f.events("restart").len(), 2, "scheduled and started, nothing more");
    }

    #[test]
    fn the_fallback_lets_go_after_release_after_cycles_in_time() {
        let mut f = flight("release", 100.0, vec![]);
        f.good(3);
        f.misses(f.cfg.fallback_after_misses);
        assert!(f.r.in_fallback());
        let n = f.cfg.release_after_cycles;
        f.good(n - 1);
        assert!(f.r.in_fallback(), "released after {} cycles", n - 1);
        // A miss starts the count again.
        f.misses(1);
        f.good(n - 1);
        assert!(f.r.in_fallback());
        f.good(1);
        assert!(!f.r.in_fallback(), "not released after {n} cycles");
        let e = f.events("release");
        assert_eq!(e.len(), 1);
        assert!(e[0].detail.contains(&format!("in time for {n} cycles")));
        assert!(f.r.fallback_cycles > 0);
    }

    #[test]
    fn the_fallback_holds_while_a_restarted_process_has_not_come_up() {
        let mut f = flight("busy", 100.0, vec![]);
        f.good(3);
        f.procs.kill(Role::MpcInner);
        f.poll().unwrap();
        assert!(f.r.in_fallback());
        let n = f.cfg.release_after_cycles;
        // (The harness lets the loop's commands come meanwhile, to isolate the rule.)
        f.good(n + 5);
        assert_eq!(f.procs.respawned(Role::MpcInner), 1);
        assert!(f.r.in_fallback(), "released while mpc-inner was starting");
        f.up(Role::MpcInner);
        f.good(1);
        assert!(!f.r.in_fallback());
    }

    #[test]
    fn a_failed_restart_does_not_end_the_flight_and_is_tried_again_after_the_doubled_backoff() {
        let mut f = flight("failed", 100.0, vec![]);
        f.good(3);
        f.procs.fail_respawn = true;
        f.procs.kill(Role::Estimator);
        f.poll().unwrap();
        f.advance(Duration::from_millis(f.cfg.backoff_ms));
        f.poll().expect("a failed restart is an event, not the end of the run");
        // Counted as a restart; the resume file was written; the fallback flies on.
        assert_eq!(f.r.restarts, 1);
        assert_eq!(std::fs::read_dir(f.dir.join("restarts")).unwrap().count(), 1);
        let failed = f.events("restart-failed");
        assert!(failed.len() == 1 && failed[0].detail.contains("starting the estimator process"), "{failed:?}");
        assert!(f.r.in_fallback());
        // The next attempt after the doubled backoff, not before; it succeeds.
        f.procs.fail_respawn = false;
        f.advance(Duration::from_millis(2 * f.cfg.backoff_ms) - NS);
        f.poll().unwrap();
        assert_eq!(f.procs.respawned(Role::Estimator), 0);
        f.advance(NS);
        f.poll().unwrap();
        assert_eq!(f.procs.respawned(Role::Estimator), 1);
        assert_eq!(f.r.restarts, 2);
    }

    #[test]
    fn failed_restarts_stop_at_max_restarts_and_the_fallback_flies_on() {
        let mut f = flight("failed-cap", 100.0, vec![]);
        // (No cycles flown meanwhile: the plant's silence is not what this test is about.)
        f.r.cfg.heartbeat_ms = 60_000;
        f.good(3);
        f.procs.fail_respawn = true;
        f.procs.kill(Role::MpcOuter);
        for _ in 0..20 {
            f.poll().unwrap();
            f.advance(Duration::from_secs(1));
        }
        assert_eq!(f.r.restarts, u64::from(f.cfg.max_restarts));
        assert_eq!(f.events("restart-failed").len(), f.cfg.max_restarts as usize);
        let gave_up = f.events("gave-up");
        assert!(gave_up.len() == 1 && gave_up[0].target == "mpc-outer", "{gave_up:?}");
        assert!(f.r.in_fallback());
    }

    #[test]
    fn a_restarted_process_that_never_announces_itself_is_restarted_after_start_timeout_ms() {
        let mut f = flight("never-up", 100.0, vec![]);
        // (No cycles flown while it starts: the plant's silence is not what this test is about.)
        f.r.cfg.heartbeat_ms = 60_000;
        f.good(3);
        f.procs.kill(Role::MpcInner);
        f.poll().unwrap();
        f.advance(Duration::from_millis(f.cfg.backoff_ms));
        f.poll().unwrap();
        assert_eq!(f.procs.respawned(Role::MpcInner), 1);
        // It never announces itself: at the timeout, scheduled again, then started again.
        f.advance(Duration::from_millis(f.cfg.start_timeout_ms));
        f.poll().unwrap();
        assert_eq!(f.procs.respawned(Role::MpcInner), 1, "not before the timeout has passed");
        f.advance(NS);
        f.poll().unwrap();
        let again = f.events("restart");
        assert!(again.iter().any(|e| e.detail.contains("did not announce itself")), "{again:?}");
        f.advance(Duration::from_millis(2 * f.cfg.backoff_ms));
        f.poll().unwrap();
        assert_eq!(f.procs.respawned(Role::MpcInner), 2);
        // This one comes up: the loop takes over again.
        f.up(Role::MpcInner);
        f.good(f.cfg.release_after_cycles + 1);
        assert!(!f.r.in_fallback());
    }

    #[test]
    fn cannot_engage_is_said_once_until_a_valid_measurement_comes() {
        let cfg = SimConfig::new(Scenario::Hover, ControllerKind::Mpc, Disturbance::None, 1);
        let v = Vehicle::new(cfg.vehicle.clone()).expect("vehicle");
        let dir = std::env::temp_dir().join(format!("dfuav-recovery-{}-cannot", std::process::id()));
        let mut r = Recovery::with_clock(&cfg, &v, 100.0, &dir, ManualClock::new(1_000_000_000)).expect("recovery");
        let mut procs = Table::new();
        r.start();
        // A process dies before any measurement: nothing to engage on, said once over many wakes.
        procs.kill(Role::Estimator);
        for _ in 0..10 {
            r.poll(&mut procs).unwrap();
            r.engage("again");
            r.clock().advance(Duration::from_millis(5));
        }
        let said =
            |r: &Recovery<ManualClock>| r.events.iter().filter(|e| e.detail.starts_with("cannot engage")).count();
        assert_eq!(said(&r), 1);
        // A measurement comes: the next failure to engage is a new fact (said again once).
        let hover = trim_mode(&v, FlightMode::Hover).expect("hover");
        let mut bad = msg::Measurement::from_state(&hover.state);
        r.observe_measurement(&bad, &mut procs);
        bad.pos_ned_m[0] = f64::NAN;
        r.last_meas = Some(bad);
        r.engage("invalid");
        r.engage("invalid");
        assert_eq!(said(&r), 2);
    }

    #[test]
    fn a_command_later_than_late_fraction_of_the_period_is_late() {
        let mut f = flight("late", 100.0, vec![]);
        let bound = (f.cfg.late_fraction * f.period.as_nanos() as f64) as u64;
        f.e2e_ns = bound;
        f.good(5);
        assert_eq!(f.r.late_cycles, 0, "a command at exactly the bound is in time");
        f.e2e_ns = bound + 1;
        f.good(2);
        assert_eq!(f.r.late_cycles, 2);
        assert!(!f.r.in_fallback(), "late commands alone do not engage the fallback");
    }

    #[test]
    fn a_kill_fault_is_signalled_detected_restarted_and_recovered_in_simulated_time() {
        let at = 0.1;
        let mut f = flight("kill-fault", 100.0, vec![fault(FaultKind::Kill, "mpc-outer", at, 0.0)]);
        let ts = 0.01;
        let due = (at / ts).round() as u64;
        // The fault starts when the plant measures its cycle: on the truth of the cycle before.
        while f.k + 1 < due {
            f.cycle(3).unwrap();
        }
        assert!(f.procs.signals.is_empty());
        f.cycle(3).unwrap();
        assert_eq!(f.procs.signals, vec![(Role::MpcOuter, Sig::SIGKILL)]);
        // The exit is seen by the poll of the same cycle.
        assert!(f.r.in_fallback());
        let backoff_cycles = (f.cfg.backoff_ms as u128 * 1_000_000).div_ceil(f.period.as_nanos()) as u32;
        for _ in 0..backoff_cycles {
            f.cycle(1).unwrap();
        }
        assert_eq!(f.procs.respawned(Role::MpcOuter), 1);
        f.up(Role::MpcOuter);
        f.good(f.cfg.release_after_cycles);
        assert!(!f.r.in_fallback());
        let rec = f.r.records();
        assert_eq!(rec.len(), 1);
        assert_eq!(rec[0].detected_by.as_deref(), Some("process exit"));
        assert_eq!(rec[0].detected_after_ms, Some(0.0));
        // Recovered at the first of the good cycles that let the fallback go: the cycle after
        // the restart's.
        let ms = (backoff_cycles + 1) as f64 * f.period.as_secs_f64() * 1e3;
        assert_eq!(rec[0].recovered_after_ms, Some((ms * 10.0).round() / 10.0));
        let order: Vec<&str> = f.r.events.iter().map(|e| e.event).collect();
        assert_eq!(order, ["fault", "detected", "fallback", "restart", "restart", "up", "release", "recovered"]);
    }

    #[test]
    fn a_kill_whose_exit_is_not_reaped_in_time_is_detected_by_the_misses_and_restarted() {
        // The kernel tears a killed process's locked memory down before its exit can be reaped:
        // the stage is late, then silent, and the kill is still detected, restarted, recovered.
        let mut f = flight("kill-slow-exit", 100.0, vec![fault(FaultKind::Kill, "estimator", 0.1, 0.0)]);
        f.procs.slow_exit = true;
        while f.procs.respawned(Role::Estimator) == 0 && f.k < 100 {
            let answering = if f.procs.signals.is_empty() { 3 } else { 0 };
            f.cycle(answering).unwrap();
        }
        assert_eq!(f.procs.respawned(Role::Estimator), 1, "restarted on silence");
        f.up(Role::Estimator);
        f.good(f.cfg.release_after_cycles);
        assert!(!f.r.in_fallback());
        let rec = f.r.records();
        assert_eq!(rec[0].detected_by.as_deref(), Some("consecutive deadline misses"), "{rec:?}");
        assert!(rec[0].recovered_after_ms.is_some(), "{rec:?}");
    }

    #[test]
    fn a_stop_fault_is_continued_after_its_window_unless_the_process_was_restarted() {
        // Stopped for 50 ms: below the heartbeat, the same process gets SIGCONT.
        let mut f = flight("stop-short", 100.0, vec![fault(FaultKind::Stop, "estimator", 0.05, 0.05)]);
        // (SIGSTOP on the truth of cycle 4, when the plant measures cycle 5; SIGCONT on that of 9.)
        while f.k < 14 {
            let answering = if (5..10).contains(&f.k) { 0 } else { 3 };
            f.cycle(answering).unwrap();
        }
        assert_eq!(f.procs.signals, vec![(Role::Estimator, Sig::SIGSTOP), (Role::Estimator, Sig::SIGCONT)]);
        assert!(f.events("fault").last().unwrap().detail == "SIGCONT sent");
        // Stopped for 300 ms: restarted at the heartbeat, the new process gets no SIGCONT.
        let mut f = flight("stop-long", 100.0, vec![fault(FaultKind::Stop, "estimator", 0.05, 0.3)]);
        let mut restarted = false;
        while f.k < 40 {
            restarted |= f.procs.respawned(Role::Estimator) > 0;
            if restarted && f.events("up").is_empty() {
                f.up(Role::Estimator);
            }
            let answering = if f.k >= 5 && !restarted { 0 } else { 3 };
            f.cycle(answering).unwrap();
        }
        assert_eq!(f.procs.respawned(Role::Estimator), 1);
        assert_eq!(f.procs.signals, vec![(Role::Estimator, Sig::SIGSTOP)]);
        assert!(f.events("fault").last().unwrap().detail.starts_with("SIGCONT not sent"));
    }
}
