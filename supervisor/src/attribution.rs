//! Why each deadline was missed (realtime schedule; docs/stack.md "Deadline misses").
//!
//! A cycle's chain runs from the plant's boundary b = deadline − period to the deadline: the
//! plant wakes and measures, then each stage receives its input (a hop) and works on it (its
//! window: the Status's wall-clock `window_ns` beside its thread CPU time `cpu_ns`), down to the
//! command's hop to the plant. Every message of the cycle places one segment of that chain in
//! time; a stage that published nothing for the cycle leaves a segment "did not run" from the
//! last known point to the deadline. A miss is attributed, in this order, to
//! - **fault**: an injection acted on the cycle: a message of the cycle flagged
//!   [`msg::flags::INJECTED`] (an `[inject]` delay or stall, a fault of the plan the process
//!   injects itself), an earlier injected cycle whose late message reaches into this one, or a
//!   fault the supervisor injects (kill, stop) between its start and the loop's recovery;
//! - else the chain's **longest segment** says:
//!   - the plant's (boundary → its measurement): *machine* when the plant woke late (its
//!     lateness is most of it), the core was taken (the witness) or its thread ran less than half
//!     the time since its wake (`GroundTruth::step_cpu_ns`), else *compute*;
//!   - a stage's window: *compute* when its CPU time alone exceeds its share of the period
//!     (period / 3), else *machine* (wall ≫ CPU: it was not running);
//!   - a hop: *machine* when the receiver's core was taken for at least half of it (the
//!     witness, below), else *transport*;
//!   - a late reference (the estimator waited for it): the supervisor's, *machine* when its
//!     core was taken or when the wake that sent it came at least half the lateness after the
//!     input it was waiting for ([`SupervisorWake`]: the kernel did not run it), or when it was
//!     busy since its previous wake with under half of that stretch on its CPU (it was not
//!     running), else *compute*;
//!   - "did not run": what the stage was doing — still busy with an earlier cycle's window (that
//!     window's verdict), or nothing of it at all: *machine* (stopped, killed or starved from
//!     outside the stack; the stage is named).
//!
//! The **witness** is the machine's evidence beside the stack's own: on every core, a thread of
//! the supervisor at the lowest SCHED_FIFO priority (when permitted) sleeps to absolute
//! deadlines half a period apart and records each wake later than a quarter period as a gap:
//! the core ran something else (the stack's stages, whose CPU times are known, or another
//! process) or nothing at all (a vCPU stall). A hop is a wait, with nothing of the chain
//! running, so a gap that covers it is the machine's.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::thread::JoinHandle;

use bus::msg;
use serde::{Deserialize, Serialize};

/// Who missed: the four causes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Cause {
    /// The core did not run us (the plant woke late, a stage was not running, a hop's receiver's core was taken;
    /// after `bench`'s [`ReplayCheck`], also a stage's work run at least twice as slowly as it replays).
    Machine,
    /// A stage's own CPU time exceeded its share of the period.
    Compute,
    /// A hop was slow while both ends were running.
    Transport,
    /// An injected fault or delay.
    Fault,
}

impl Cause {
    /// Every cause, in report order.
    pub const ALL: [Cause; 4] = [Cause::Machine, Cause::Compute, Cause::Transport, Cause::Fault];

    /// Its name in the reports (as serialised).
    pub fn name(self) -> &'static str {
        match self {
            Cause::Machine => "machine",
            Cause::Compute => "compute",
            Cause::Transport => "transport",
            Cause::Fault => "fault",
        }
    }

    /// The stack caused it (compute, transport), as opposed to the machine or an injection.
    pub fn stack_attributed(self) -> bool {
        matches!(self, Cause::Compute | Cause::Transport)
    }
}

/// The chain's segments, in order.
pub const SEGMENTS: [&str; 9] = [
    "plant",
    "hop measurement",
    "estimator",
    "hop state_estimate",
    "mpc-outer",
    "hop attitude_setpoint",
    "mpc-inner",
    "hop actuator_cmd",
    "reference",
];

/// A stage's part of a cycle, from its Status.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StageTiming {
    /// [ns] receipt of its input (CLOCK_MONOTONIC).
    pub received_ns: u64,
    /// [ns] the input's hop: receipt − publish.
    pub hop_ns: u64,
    /// [ns] wall clock from the receipt to its Status.
    pub window_ns: u64,
    /// [ns] thread CPU time over the window.
    pub cpu_ns: u64,
    /// It slept an injection in the cycle.
    pub injected: bool,
}

impl StageTiming {
    /// From a stage's Status of the cycle.
    pub fn of(s: &msg::Status) -> Self {
        Self {
            received_ns: s.header.publish_ns.saturating_sub(s.window_ns),
            hop_ns: s.input_latency_ns,
            window_ns: s.window_ns,
            cpu_ns: s.cpu_ns,
            injected: s.header.flags & msg::flags::INJECTED != 0,
        }
    }
    fn end_ns(&self) -> u64 {
        self.received_ns.saturating_add(self.window_ns)
    }
}

/// What the messages of a missed cycle say about its chain.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CycleTiming {
    /// The cycle.
    pub cycle: u64,
    /// [ns] the period.
    pub period_ns: u64,
    /// [ns] when its command was due (the plant's GroundTruth).
    pub deadline_ns: u64,
    /// [ns] how late the plant woke at the cycle's boundary (its GroundTruth of the cycle before).
    pub plant_lateness_ns: u64,
    /// [ns] the plant thread's CPU time from that wake to its GroundTruth of the cycle before (the
    /// step that opens this cycle), when it reported one.
    pub plant_step_cpu_ns: Option<u64>,
    /// [ns] the measurement's publish time, and whether the plant injected on it.
    pub measurement: Option<(u64, bool)>,
    /// The estimator, mpc-outer, mpc-inner.
    pub stages: [Option<StageTiming>; 3],
    /// [ns] publish time of the cycle's command, if it came at all.
    pub cmd_publish_ns: Option<u64>,
    /// [ns] publish time of each stage's output of the cycle (StateEstimate, AttitudeSetpoint,
    /// ActuatorCmd), if it came: a stage publishes its Status first, then its output.
    pub outputs: [Option<u64>; 3],
    /// [ns] when the supervisor sent the cycle's reference (the estimator steps on it and its
    /// measurement), if it did.
    pub reference_ns: Option<u64>,
    /// The supervisor's wake that sent the cycle's reference, if it was sent from a wake.
    pub reference_wake: Option<SupervisorWake>,
    /// The estimator, mpc-outer, mpc-inner were stopped (SIGSTOP: state T) when the miss was attributed.
    pub stopped: [bool; 3],
}

/// One wake of the supervisor's cycle loop: when it began to wait, when the wait returned, and
/// the publish time of the first measurement or ground truth it then collected (what it waited
/// for). The wait's return after both is the kernel waking it; a message that came before the
/// wait began found it busy.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SupervisorWake {
    /// [ns] CLOCK_MONOTONIC when it began to wait.
    pub waited_from_ns: u64,
    /// [ns] when the wait returned.
    pub woke_ns: u64,
    /// [ns] publish time of the first measurement or truth the wake collected (`u64::MAX`: none).
    pub first_input_ns: u64,
    /// [ns] when the busy stretch before this wait began (the previous wake; 0: not known).
    pub busy_from_ns: u64,
    /// [ns] the supervisor thread's CPU time over that stretch (`CLOCK_THREAD_CPUTIME_ID`;
    /// realtime only, 0 in lockstep).
    pub busy_cpu_ns: u64,
}

impl SupervisorWake {
    /// [ns] how long after its input came (and it waited) the supervisor woke: the kernel's part.
    pub fn wake_latency_ns(&self) -> u64 {
        if self.first_input_ns == u64::MAX {
            return 0;
        }
        self.woke_ns.saturating_sub(self.first_input_ns.max(self.waited_from_ns))
    }

    /// [ns] the busy stretch before the wait: from the previous wake to the wait's start.
    pub fn busy_ns(&self) -> u64 {
        if self.busy_from_ns == 0 {
            return 0;
        }
        self.waited_from_ns.saturating_sub(self.busy_from_ns)
    }
}

/// A stage's latest window before the cycle being attributed (what it was busy with).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LastWindow {
    /// Its cycle.
    pub cycle: u64,
    /// The window.
    pub timing: StageTiming,
}

/// One miss, attributed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Attribution {
    /// The missed cycle.
    pub cycle: u64,
    /// [ns] CLOCK_MONOTONIC when its command was due.
    pub deadline_ns: u64,
    /// Why.
    pub cause: Cause,
    /// Where in the chain: a segment of [`SEGMENTS`] or the injection's process.
    pub at: String,
    /// The evidence, in words with its numbers.
    pub evidence: String,
    /// [µs] the chain's segments as the messages place them (`None`: not known), in [`SEGMENTS`] order.
    pub segments_us: [Option<f64>; 9],
    /// (compute, a stage's window) the work judged: which stage's window of which cycle, its CPU
    /// time and its share, for [`ReplayCheck`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub work: Option<StageWork>,
}

/// A stage window a compute verdict judged ([`Attribution::work`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageWork {
    /// The stage.
    pub stage: String,
    /// The cycle of the window (the missed one, or an earlier one it was still busy with).
    pub cycle: u64,
    /// [µs] its thread CPU time over the window.
    pub cpu_us: f64,
    /// [µs] its share of the period.
    pub share_us: f64,
}

/// A compute miss checked against the same work replayed in-process ([`judge_replayed`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplayedWork {
    /// The missed cycle.
    pub cycle: u64,
    /// The stage and the cycle of its window.
    pub work: StageWork,
    /// [µs] the solve's wall time in the run (`Status.compute_ns`).
    pub recorded_solve_us: f64,
    /// [µs] the same solve replayed from the recording (the least of the replays).
    pub replayed_solve_us: f64,
    /// [µs] the work the window holds at the replayed cost: the replayed solve plus the window's
    /// CPU time outside the solve in the run, at the window's slowdown when that is at least 2
    /// ([`judge_replayed`]).
    pub work_us: f64,
    /// Compute when the work exceeds the share or the run's CPU time was under twice it, else
    /// machine: the core ran the same work at least twice as slowly as it runs.
    pub cause: Cause,
}

/// The compute misses of a run checked against their work replayed (latency.json
/// `misses.replay_check`; `bench` with the recorder on).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplayCheck {
    /// How the verdicts are reached ([`REPLAY_RULE`]).
    pub rule: String,
    /// Replays of each stage (the least cost per cycle is kept).
    pub replays: u32,
    /// Each compute miss whose window was replayed.
    pub checked: Vec<ReplayedWork>,
    /// The misses the stack caused after the check: the run's compute + transport less the
    /// compute misses the check found to be the machine's.
    pub stack_attributed: u64,
}

/// [`ReplayCheck::rule`].
pub const REPLAY_RULE: &str = "a compute miss's stage window is replayed in-process from flight.mcap (the same inputs, the same solve, bit for bit); work = the replayed solve's wall time + the window's CPU time outside the solve in the run, divided by the window's slowdown (run solve / replayed solve) when that is at least 2; machine when work <= share and the run's CPU time >= 2 x work (the core ran the same work at least twice as slowly), else compute";

/// The verdict of [`ReplayedWork::cause`] and the work [µs]: the stage's window in the run took
/// `cpu_us` of CPU, its solve `solve_us` of wall time; the same solve replayed takes
/// `replayed_us`; the stage's share is `share_us`.
///
/// The window's CPU time outside the solve (its drains, the recorder's copies, the Status) is not
/// replayed. When the run took at least twice as long over the window's own solve as the replay,
/// the core ran that window slowly, and the rest of it is counted at the same slowdown (since
/// 2026-12-21: windows of 2.6-3.4 ms of CPU around solves of 46-134 µs that replay in 4.6-8.3 µs,
/// the solve itself run 7.6-16 times slower, were compute by their CPU time outside the solve
/// alone). A solve the run did not slow keeps the rest at its CPU time.
pub fn judge_replayed(cpu_us: f64, solve_us: f64, replayed_us: f64, share_us: f64) -> (Cause, f64) {
    let slowdown = solve_us / replayed_us;
    let outside = (cpu_us - solve_us).max(0.0);
    let outside = if slowdown >= 2.0 { outside / slowdown } else { outside };
    let work = replayed_us + outside;
    let machine = work.is_finite() && work <= share_us && cpu_us >= 2.0 * work;
    (if machine { Cause::Machine } else { Cause::Compute }, work)
}

/// An injection known to act on a missed cycle, as the supervisor knows it (fixed size: its words
/// are written at the end of the run).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FaultNote {
    /// `process`'s injected delay or stall of cycle `cycle` ran until `into_ns` into the missed cycle.
    Span {
        /// The process that slept it.
        process: &'static str,
        /// The cycle it was injected on.
        cycle: u64,
        /// [ns] how far into the missed cycle it ran.
        into_ns: u64,
    },
    /// Entry `0` of the supervisor's fault plan (a kill or a stop) acted on the cycle.
    Plan(usize),
}

/// A miss's evidence in numbers (fixed size, no allocation at the miss): [`Miss::attribution`]
/// writes its words. [ns] throughout.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Evidence {
    /// An injection the caller knows of.
    Noted(FaultNote),
    /// An injection known only once its stage's status came, after the cycle had been judged `was`.
    Later { note: FaultNote, was: Cause },
    /// Messages of the cycle flagged injected: bit 0 the plant, 1-3 the estimator, mpc-outer, mpc-inner.
    Flagged(u8),
    /// The stage was still busy with an earlier cycle's window.
    Busy { name: &'static str, cycle: u64, after: u64, window: u64, cpu: u64, share: u64 },
    /// The stage before published its status but not its output.
    NoOutput { before: &'static str, d: u64, silent: u64 },
    /// Nothing of the stage: it was stopped.
    Stopped { name: &'static str, d: u64 },
    /// Nothing of the stage: it was not running.
    NotRunning { name: &'static str, d: u64, silent: u64 },
    /// Nothing of the stage although its input was out and its core free.
    LostWake { name: &'static str, d: u64, silent: u64 },
    /// No message of the cycle came.
    NoMessage,
    /// The plant woke late or its core was taken.
    PlantLate { lateness: u64, d: u64, silent: u64 },
    /// The plant's own step (its CPU time, when it reported one).
    PlantStep { d: u64, lateness: u64, cpu: Option<u64> },
    /// The plant's step took long on the wall clock with little CPU time: it was not running.
    PlantOff { d: u64, lateness: u64, cpu: u64 },
    /// A stage's CPU time over its share.
    StageCpu { name: &'static str, cpu: u64, window: u64, share: u64 },
    /// A stage's long window with little CPU time.
    StageOff { name: &'static str, window: u64, cpu: u64, share: u64, silent: u64 },
    /// A late reference, the supervisor's core taken.
    ReferenceTaken { d: u64, silent: u64 },
    /// A late reference, the supervisor's core free but the supervisor woken late.
    ReferenceWokenLate { d: u64, latency: u64, silent: u64 },
    /// A late reference, the supervisor's core free: busy (its own work) since its previous wake.
    ReferenceBehind { d: u64, silent: u64, busy: u64, cpu: u64 },
    /// A late reference, the supervisor busy since its previous wake but with little CPU time in it.
    ReferenceOff { d: u64, busy: u64, cpu: u64 },
    /// A hop, its receiver's core taken.
    HopTaken { name: &'static str, d: u64, silent: u64 },
    /// A hop slow while its receiver's core ran.
    HopSlow { name: &'static str, d: u64, silent: u64 },
}

/// Names of the processes in [`Evidence::Flagged`]'s bit order.
const FLAGGED: [&str; 4] = ["plant", "estimator", "mpc-outer", "mpc-inner"];

/// One miss as the supervisor keeps it at the miss: the verdict and its raw evidence (fixed size,
/// `Copy`); [`Miss::attribution`] is the same miss in words, for the report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Miss {
    /// The missed cycle.
    pub cycle: u64,
    /// [ns] CLOCK_MONOTONIC when its command was due.
    pub deadline_ns: u64,
    /// Why.
    pub cause: Cause,
    /// Where in the chain: a segment of [`SEGMENTS`] or the injection's process.
    pub at: &'static str,
    evidence: Evidence,
    /// [µs] the chain's segments as the messages place them (`None`: not known), in [`SEGMENTS`] order.
    pub segments_us: [Option<f64>; 9],
}

impl Miss {
    /// The miss in words; `plan` describes an entry of the supervisor's fault plan.
    pub fn attribution(&self, plan: &dyn Fn(usize) -> String) -> Attribution {
        Attribution {
            cycle: self.cycle,
            deadline_ns: self.deadline_ns,
            cause: self.cause,
            at: self.at.to_owned(),
            evidence: self.words(plan),
            segments_us: self.segments_us,
            work: self.work(),
        }
    }

    /// The stage window a compute verdict judged.
    fn work(&self) -> Option<StageWork> {
        let (name, cycle, cpu, share) = match self.evidence {
            Evidence::StageCpu { name, cpu, share, .. } if self.cause == Cause::Compute => {
                (name, self.cycle, cpu, share)
            }
            Evidence::Busy { name, cycle, cpu, share, .. } if self.cause == Cause::Compute => (name, cycle, cpu, share),
            _ => return None,
        };
        Some(StageWork { stage: name.to_owned(), cycle, cpu_us: us(cpu), share_us: us(share) })
    }

    fn words(&self, plan: &dyn Fn(usize) -> String) -> String {
        match self.evidence {
            Evidence::Noted(FaultNote::Span { process, cycle, into_ns }) => format!(
                "{process}'s injected delay or stall of cycle {cycle} ran until {:.1} µs into this cycle",
                into_ns as f64 / 1e3
            ),
            Evidence::Noted(FaultNote::Plan(i)) => plan(i),
            Evidence::Later { note: FaultNote::Span { process, cycle, into_ns }, was } => format!(
                "{process}'s injected delay or stall of cycle {cycle} ran until {:.1} µs into this cycle (known when its status came, after the cycle had been judged {})",
                into_ns as f64 / 1e3,
                was.name()
            ),
            Evidence::Later { note: FaultNote::Plan(i), was } => {
                format!("{} (known after the cycle had been judged {})", plan(i), was.name())
            }
            Evidence::Flagged(bits) => {
                let names: Vec<&str> = (0..4).filter(|i| bits & (1 << i) != 0).map(|i| FLAGGED[i]).collect();
                format!("{} slept an injected delay or stall in this cycle", names.join(", "))
            }
            Evidence::Busy { name, cycle, after, window, cpu, share } => format!(
                "{name} was still busy with cycle {cycle} until {:.1} µs after this cycle's input: window {:.1} µs, CPU {:.1} µs (share {:.1} µs)",
                us(after),
                us(window),
                us(cpu),
                us(share)
            ),
            Evidence::NoOutput { before, d, silent } => format!(
                "{before} published its status but not its output in the {:.1} µs to the deadline; the witness on its core was kept off {:.1} µs of them",
                us(d),
                us(silent)
            ),
            Evidence::Stopped { name, d } => format!(
                "{name} published nothing for the cycle in the {:.1} µs to its deadline: it was stopped (SIGSTOP from outside the stack)",
                us(d)
            ),
            Evidence::NotRunning { name, d, silent } => format!(
                "{name} published nothing for the cycle in the {:.1} µs to its deadline: it was not running; the witness on its core was kept off {:.1} µs of them",
                us(d),
                us(silent)
            ),
            Evidence::LostWake { name, d, silent } => format!(
                "{name} published nothing for the cycle in the {:.1} µs to its deadline although its input was out, it was not stopped and its core was free (the witness ran but {:.1} µs): its wake-up came late or not at all",
                us(d),
                us(silent)
            ),
            Evidence::NoMessage => "no message of the cycle came".into(),
            Evidence::PlantLate { lateness, d, silent } => format!(
                "the plant woke {:.1} µs late at the boundary and measured {:.1} µs after it; witness on its core kept off {:.1} µs",
                us(lateness),
                us(d),
                us(silent)
            ),
            Evidence::PlantStep { d, lateness, cpu } => match cpu {
                Some(c) => format!(
                    "the plant's step took {:.1} µs after a wake {:.1} µs late, {:.1} µs of it on its CPU",
                    us(d),
                    us(lateness),
                    us(c)
                ),
                None => format!("the plant's step took {:.1} µs after a wake {:.1} µs late", us(d), us(lateness)),
            },
            Evidence::PlantOff { d, lateness, cpu } => format!(
                "the plant measured {:.1} µs after the boundary (woke {:.1} µs late) but ran only {:.1} µs of CPU in it: it was not running",
                us(d),
                us(lateness),
                us(cpu)
            ),
            Evidence::StageCpu { name, cpu, window, share } => format!(
                "{name}: CPU {:.1} µs of a window of {:.1} µs, over its share {:.1} µs",
                us(cpu),
                us(window),
                us(share)
            ),
            Evidence::StageOff { name, window, cpu, share, silent } => format!(
                "{name}: window {:.1} µs but CPU {:.1} µs (share {:.1} µs): it was not running; witness on its core kept off {:.1} µs",
                us(window),
                us(cpu),
                us(share),
                us(silent)
            ),
            Evidence::ReferenceTaken { d, silent } => format!(
                "the cycle's reference came {:.1} µs after the estimator's input; the supervisor's core was taken {:.1} µs of it (witness)",
                us(d),
                us(silent)
            ),
            Evidence::ReferenceWokenLate { d, latency, silent } => format!(
                "the cycle's reference came {:.1} µs after the estimator's input; the supervisor, waiting for its input, was woken {:.1} µs after it came (its core free: witness kept off {:.1} µs): the kernel did not run it",
                us(d),
                us(latency),
                us(silent)
            ),
            Evidence::ReferenceBehind { d, silent, busy, cpu } => format!(
                "the cycle's reference came {:.1} µs after the estimator's input although the supervisor's core was free (witness kept off {:.1} µs): the supervisor was behind (busy {:.1} µs since its previous wake, {:.1} µs of CPU)",
                us(d),
                us(silent),
                us(busy),
                us(cpu)
            ),
            Evidence::ReferenceOff { d, busy, cpu } => format!(
                "the cycle's reference came {:.1} µs after the estimator's input; the supervisor had not come back to its wait for {:.1} µs since its previous wake and ran only {:.1} µs of CPU in them: it was not running",
                us(d),
                us(busy),
                us(cpu)
            ),
            Evidence::HopTaken { name, d, silent } => {
                format!("{name}: {:.1} µs, the receiver's core taken {:.1} µs of it (witness)", us(d), us(silent))
            }
            Evidence::HopSlow { name, d, silent } => format!(
                "{name}: {:.1} µs while the witness on the receiver's core ran (kept off {:.1} µs)",
                us(d),
                us(silent)
            ),
        }
    }
}

/// The machine's evidence: [ns] how much of [from, to] `core`'s witness was kept from running
/// (any core when `None`).
pub trait Gaps {
    /// Covered time of the interval.
    fn covered(&self, core: Option<usize>, from_ns: u64, to_ns: u64) -> u64;
}

/// No witness: no machine evidence beyond the messages' own.
pub struct NoGaps;
impl Gaps for NoGaps {
    fn covered(&self, _: Option<usize>, _: u64, _: u64) -> u64 {
        0
    }
}

fn us(ns: u64) -> f64 {
    (ns as f64 / 100.0).round() / 10.0
}

/// Attributes the miss of cycle `t.cycle`. `cores`: the core of the plant, estimator, mpc-outer,
/// mpc-inner and the supervisor (`None`: unpinned); `fault`: an injection known to act on the cycle (the caller's
/// spans and the supervisor's plan); `last`: each stage's latest window before the cycle. Allocates
/// nothing: the words are [`Miss::attribution`]'s.
pub fn assess(
    t: &CycleTiming,
    cores: [Option<usize>; 5],
    gaps: &dyn Gaps,
    fault: Option<FaultNote>,
    last: &[Option<LastWindow>; 3],
) -> Miss {
    let boundary = t.deadline_ns.saturating_sub(t.period_ns);
    let share = t.period_ns / 3;
    // The segments in time: [start, end] each; the first missing element ends the chain.
    let mut seg: [Option<(u64, u64)>; 9] = [None; 9];
    let mut missing: Option<(usize, u64)> = None;
    let mut at = boundary;
    match t.measurement {
        Some((p, _)) => {
            seg[0] = Some((boundary, p.max(boundary)));
            at = p.max(boundary);
        }
        None => missing = Some((0, at)),
    }
    if missing.is_none() {
        for (i, s) in t.stages.iter().enumerate() {
            match s {
                Some(s) => {
                    let recv = s.received_ns.max(at);
                    seg[1 + 2 * i] = Some((recv.saturating_sub(s.hop_ns).max(at.min(recv)), recv));
                    // The estimator steps once its reference is there too: it waits for a late one.
                    let start = match t.reference_ns {
                        Some(r) if i == 0 && r > recv => {
                            seg[8] = Some((recv, r.min(s.end_ns())));
                            r.min(s.end_ns())
                        }
                        _ => recv,
                    };
                    seg[2 + 2 * i] = Some((start, s.end_ns().max(start)));
                    at = s.end_ns().max(recv);
                }
                None => {
                    if i == 0 {
                        // No estimate: its reference may be what it waited for.
                        let r = t.reference_ns.unwrap_or(u64::MAX).min(t.deadline_ns);
                        if r > at {
                            seg[8] = Some((at, r));
                        }
                    }
                    missing = Some((1 + 2 * i, at));
                    break;
                }
            }
        }
    }
    if missing.is_none() {
        match t.cmd_publish_ns {
            Some(p) if p < t.deadline_ns => seg[7] = Some((p, t.deadline_ns)),
            Some(p) => seg[7] = Some((p, p)),
            None => missing = Some((7, at)),
        }
    }
    let segments_us = seg.map(|s| s.map(|(a, b)| us(b.saturating_sub(a))));
    let done = |cause, at: &'static str, evidence: Evidence| Miss {
        cycle: t.cycle,
        deadline_ns: t.deadline_ns,
        cause,
        at,
        evidence,
        segments_us,
    };
    if let Some(f) = fault {
        return done(Cause::Fault, "injection", Evidence::Noted(f));
    }
    let flagged = std::iter::once(t.measurement.is_some_and(|m| m.1))
        .chain(t.stages.iter().map(|s| s.is_some_and(|s| s.injected)))
        .enumerate()
        .fold(0u8, |bits, (i, f)| bits | (u8::from(f) << i));
    if flagged != 0 {
        return done(Cause::Fault, FLAGGED[flagged.trailing_zeros() as usize], Evidence::Flagged(flagged));
    }
    // The longest segment, the missing one included (it runs to the deadline).
    let missing_len = missing.map(|(_, from)| t.deadline_ns.saturating_sub(from));
    let longest =
        seg.iter().enumerate().filter_map(|(i, s)| s.map(|(a, b)| (i, b.saturating_sub(a)))).max_by_key(|(_, d)| *d);
    let stage_name = |i: usize| SEGMENTS[i];
    let receiver_core = |i: usize| match i {
        1 | 2 => cores[1],
        3 | 4 => cores[2],
        5 | 6 => cores[3],
        8 => cores[4],
        _ => cores[0],
    };
    // An estimator that could not step for want of its reference: the reference decides.
    let reference_blocked = seg[8].is_some_and(|(a, b)| b > a);
    if let Some((i, from)) = missing
        && !(i == 1 && reference_blocked)
        && missing_len >= longest.map(|l| l.1)
    {
        let d = missing_len.unwrap_or(0);
        let name = match i {
            0 => "plant",
            7 => "mpc-inner",
            _ => stage_name(i + 1),
        };
        // What the stage was doing: still busy with an earlier window?
        let stage = match i {
            1 => Some(0),
            3 => Some(1),
            5 => Some(2),
            _ => None,
        };
        if let Some(w) = stage.and_then(|s| last[s]).filter(|w| w.timing.end_ns() > from) {
            let cause = if w.timing.cpu_ns > share { Cause::Compute } else { Cause::Machine };
            return done(
                cause,
                name,
                Evidence::Busy {
                    name,
                    cycle: w.cycle,
                    after: w.timing.end_ns() - from,
                    window: w.timing.window_ns,
                    cpu: w.timing.cpu_ns,
                    share,
                },
            );
        }
        let silent = gaps.covered(receiver_core(i.max(1)), from, t.deadline_ns);
        // Its input never came: the stage before published its Status but not its output.
        if let Some(s) = stage.filter(|s| *s > 0 && t.outputs[s - 1].is_none()) {
            let (before, topic) = (stage_name(2 * s), SEGMENTS[2 * s + 1]);
            let silent = gaps.covered(cores[s], from, t.deadline_ns);
            let cause = if silent * 2 >= d { Cause::Machine } else { Cause::Transport };
            return done(cause, topic, Evidence::NoOutput { before, d, silent });
        }
        if stage.is_some_and(|s| t.stopped[s]) {
            return done(Cause::Machine, name, Evidence::Stopped { name, d });
        }
        if silent * 2 >= d || stage.is_none() {
            return done(Cause::Machine, name, Evidence::NotRunning { name, d, silent });
        }
        return done(Cause::Transport, name, Evidence::LostWake { name, d, silent });
    }
    // A stage still busy with an earlier cycle's compute overrun when this cycle's input was
    // published: the overrun decides, as for a missing segment (the cycles after a compute stall
    // inherit it, whichever later segment came out longest).
    for (i, w) in last.iter().enumerate() {
        if let (Some((a, _)), Some(w)) = (seg[1 + 2 * i], w)
            && w.timing.end_ns() > a
            && w.timing.cpu_ns > share
        {
            let name = stage_name(2 + 2 * i);
            let after = w.timing.end_ns() - a;
            let (window, cpu) = (w.timing.window_ns, w.timing.cpu_ns);
            return done(Cause::Compute, name, Evidence::Busy { name, cycle: w.cycle, after, window, cpu, share });
        }
    }
    let longest = match missing {
        Some((1, _)) if reference_blocked => seg[8].map(|(a, b)| (8, b.saturating_sub(a))),
        _ => longest,
    };
    let Some((i, d)) = longest else {
        return done(Cause::Machine, "plant", Evidence::NoMessage);
    };
    let (a, b) = seg[i].expect("the longest exists");
    match i {
        0 => {
            let silent = gaps.covered(cores[0], a, b);
            let lateness = t.plant_lateness_ns;
            // The step's CPU time against its wall time since the wake, as for a stage's window
            // (the value is another process's: saturating, never trusted to be small).
            let cpu = t.plant_step_cpu_ns;
            if lateness.saturating_mul(2) >= d || silent.saturating_mul(2) >= d {
                done(Cause::Machine, "plant", Evidence::PlantLate { lateness, d, silent })
            } else if let Some(c) = cpu.filter(|c| c.saturating_mul(2) < d.saturating_sub(lateness)) {
                done(Cause::Machine, "plant", Evidence::PlantOff { d, lateness, cpu: c })
            } else {
                done(Cause::Compute, "plant", Evidence::PlantStep { d, lateness, cpu })
            }
        }
        2 | 4 | 6 => {
            let s = t.stages[(i - 2) / 2].expect("a window of a stage that reported");
            let name = stage_name(i);
            if s.cpu_ns > share {
                done(Cause::Compute, name, Evidence::StageCpu { name, cpu: s.cpu_ns, window: s.window_ns, share })
            } else {
                let silent = gaps.covered(receiver_core(i), a, b);
                done(
                    Cause::Machine,
                    name,
                    Evidence::StageOff { name, window: s.window_ns, cpu: s.cpu_ns, share, silent },
                )
            }
        }
        8 => {
            let silent = gaps.covered(cores[4], a, b);
            let latency = t.reference_wake.map_or(0, |w| w.wake_latency_ns());
            if silent * 2 >= d {
                done(Cause::Machine, "supervisor", Evidence::ReferenceTaken { d, silent })
            } else if latency * 2 >= d {
                // Its input was there and it was waiting for it: the kernel did not run it.
                done(Cause::Machine, "supervisor", Evidence::ReferenceWokenLate { d, latency, silent })
            } else {
                // Behind: busy since its previous wake. Its CPU time over that stretch says
                // whether the work was its own (as for a stage's window) or it was not running.
                let w = t.reference_wake.unwrap_or_default();
                let (busy, cpu) = (w.busy_ns(), w.busy_cpu_ns);
                if cpu > 0 && busy.saturating_mul(2) >= d && cpu.saturating_mul(2) < busy {
                    done(Cause::Machine, "supervisor", Evidence::ReferenceOff { d, busy, cpu })
                } else {
                    done(Cause::Compute, "supervisor", Evidence::ReferenceBehind { d, silent, busy, cpu })
                }
            }
        }
        _ => {
            let name = stage_name(i);
            let silent = gaps.covered(receiver_core(i), a, b);
            if silent * 2 >= d {
                done(Cause::Machine, name, Evidence::HopTaken { name, d, silent })
            } else {
                done(Cause::Transport, name, Evidence::HopSlow { name, d, silent })
            }
        }
    }
}

/// [`assess`] in words at once (the tests; a report writes its words at the end of the run).
pub fn attribute(
    t: &CycleTiming,
    cores: [Option<usize>; 5],
    gaps: &dyn Gaps,
    fault: Option<FaultNote>,
    last: &[Option<LastWindow>; 3],
) -> Attribution {
    assess(t, cores, gaps, fault, last).attribution(&|i| format!("entry {i} of the fault plan"))
}

/// [ns] a gap the witness saw: from the deadline it should have woken at to when it woke.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Gap {
    from_ns: u64,
    to_ns: u64,
}

/// Most gaps a witness keeps per core (preallocated; later ones are counted only).
const MAX_GAPS: usize = 1 << 16;

/// A witness's gaps, written by its thread alone and read by the supervisor without a lock: each
/// gap's two words are stored before the count that publishes them (release), and a reader reads
/// only the gaps the count (acquire) covers. A lock here allowed a priority inversion: the witness
/// of the stack's core, at the lowest SCHED_FIFO priority, could be preempted by the stack's
/// processes while it held the lock to push a gap, and the supervisor, attributing a miss on the
/// other core, would block on it for as long (a reference late "with the supervisor's core free").
struct GapStore {
    words: Box<[AtomicU64]>,
    len: AtomicUsize,
}

impl GapStore {
    fn new() -> Self {
        Self { words: (0..2 * MAX_GAPS).map(|_| AtomicU64::new(0)).collect(), len: AtomicUsize::new(0) }
    }

    /// Appends a gap (the witness thread only); false when the store is full.
    fn push(&self, g: Gap) -> bool {
        let n = self.len.load(Ordering::Relaxed);
        if n >= MAX_GAPS {
            return false;
        }
        self.words[2 * n].store(g.from_ns, Ordering::Relaxed);
        self.words[2 * n + 1].store(g.to_ns, Ordering::Relaxed);
        self.len.store(n + 1, Ordering::Release);
        true
    }

    /// The gaps published so far, newest first.
    fn newest_first(&self) -> impl Iterator<Item = Gap> + '_ {
        let n = self.len.load(Ordering::Acquire);
        (0..n).rev().map(|i| Gap {
            from_ns: self.words[2 * i].load(Ordering::Relaxed),
            to_ns: self.words[2 * i + 1].load(Ordering::Relaxed),
        })
    }
}

struct CoreWitness {
    core: usize,
    gaps: Arc<GapStore>,
    overflow: Arc<AtomicU64>,
    wakes: Arc<AtomicU64>,
    fifo: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

/// The witness threads, one per core (module doc).
pub struct Witness {
    cores: Vec<CoreWitness>,
    stop: Arc<AtomicBool>,
    period_ns: u64,
    threshold_ns: u64,
}

/// What the witness saw over a run (latency.json `witness`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WitnessReport {
    /// [µs] its period.
    pub period_us: f64,
    /// [µs] a wake later than this is a gap.
    pub threshold_us: f64,
    /// Per core.
    pub cores: Vec<WitnessCore>,
}

/// What the witness saw on one core.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WitnessCore {
    /// The core.
    pub core: usize,
    /// It ran SCHED_FIFO (lowest priority).
    pub fifo: bool,
    /// Wakes.
    pub wakes: u64,
    /// Gaps seen.
    pub gaps: u64,
    /// [ms] their total.
    pub gap_total_ms: f64,
    /// [ms] the longest.
    pub gap_max_ms: f64,
    /// Gaps not kept (beyond the preallocated store).
    pub dropped: u64,
}

impl Witness {
    /// Starts one witness per core of `cores`, for a stack at `period_ns`; SCHED_FIFO priority 1
    /// when `fifo` (a warning in the log when not permitted).
    pub fn start(cores: &[usize], period_ns: u64, fifo: bool) -> Self {
        let period = (period_ns / 2).clamp(100_000, 1_000_000);
        let threshold = (period_ns / 4).max(50_000);
        let stop = Arc::new(AtomicBool::new(false));
        let cores = cores
            .iter()
            .map(|&core| {
                let gaps = Arc::new(GapStore::new());
                let (overflow, wakes, got_fifo) =
                    (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)), Arc::new(AtomicBool::new(false)));
                let (g, o, w, f, s) = (gaps.clone(), overflow.clone(), wakes.clone(), got_fifo.clone(), stop.clone());
                let thread = std::thread::Builder::new()
                    .name(format!("witness-{core}"))
                    .spawn(move || {
                        if node::pin::pin_current(Some(core)).is_err() {
                            return;
                        }
                        f.store(fifo && node::rt::request_fifo("witness", 1), Ordering::Relaxed);
                        let _ = nix::sys::prctl::set_timerslack(1);
                        let mut next = msg::monotonic_ns() + period;
                        while !s.load(Ordering::Relaxed) {
                            node::rt::sleep_until(next);
                            let now = msg::monotonic_ns();
                            w.fetch_add(1, Ordering::Relaxed);
                            if now.saturating_sub(next) > threshold {
                                if !g.push(Gap { from_ns: next, to_ns: now }) {
                                    o.fetch_add(1, Ordering::Relaxed);
                                }
                                next = now;
                            }
                            next += period;
                        }
                    })
                    .ok();
                CoreWitness { core, gaps, overflow, wakes, fifo: got_fifo, thread }
            })
            .collect();
        Self { cores, stop, period_ns: period, threshold_ns: threshold }
    }

    /// Stops the threads and reports what they saw.
    pub fn finish(&mut self) -> WitnessReport {
        self.stop.store(true, Ordering::Relaxed);
        for c in &mut self.cores {
            if let Some(t) = c.thread.take() {
                let _ = t.join();
            }
        }
        WitnessReport {
            period_us: us(self.period_ns),
            threshold_us: us(self.threshold_ns),
            cores: self
                .cores
                .iter()
                .map(|c| {
                    let len = |g: Gap| g.to_ns - g.from_ns;
                    WitnessCore {
                        core: c.core,
                        fifo: c.fifo.load(Ordering::Relaxed),
                        wakes: c.wakes.load(Ordering::Relaxed),
                        gaps: c.gaps.newest_first().count() as u64,
                        gap_total_ms: c.gaps.newest_first().map(len).sum::<u64>() as f64 / 1e6,
                        gap_max_ms: c.gaps.newest_first().map(len).max().unwrap_or(0) as f64 / 1e6,
                        dropped: c.overflow.load(Ordering::Relaxed),
                    }
                })
                .collect(),
        }
    }
}

impl Drop for Witness {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

impl Gaps for Witness {
    fn covered(&self, core: Option<usize>, from_ns: u64, to_ns: u64) -> u64 {
        let mut best = 0;
        for c in self.cores.iter().filter(|c| core.is_none_or(|k| k == c.core)) {
            // (Read on a miss only, without a lock: GapStore.)
            let covered: u64 = c
                .gaps
                .newest_first()
                .take_while(|g| g.to_ns + 1_000_000_000 > from_ns)
                .map(|g| g.to_ns.min(to_ns).saturating_sub(g.from_ns.max(from_ns)))
                .sum();
            best = best.max(covered);
        }
        best
    }
}

/// The misses of a run, attributed (latency.json `misses`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MissReport {
    /// Deadline misses (every one attributed).
    pub count: u64,
    /// Per cause.
    pub by_cause: std::collections::BTreeMap<String, u64>,
    /// Compute + transport: the misses the stack caused.
    pub stack_attributed: u64,
    /// Each miss with its evidence (the first [`MAX_LISTED`]).
    pub list: Vec<Attribution>,
    /// How the causes are decided ([`RULE`]).
    pub rule: String,
    /// (bench, recorder on) the compute misses checked against their work replayed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replay_check: Option<ReplayCheck>,
}

/// Misses listed one by one in the report (all are counted).
pub const MAX_LISTED: usize = 512;

/// The rule, in one line for latency.json.
pub const RULE: &str = "fault: an injection acted on the cycle; else the chain's longest segment (boundary → measurement, each hop, each stage's window, or a stage that published nothing): machine when the plant woke late or ran under half its step's wall time on its CPU, a stage's CPU time is under its share (period/3) of a long window, a hop's receiver core was taken (witness), a late reference's supervisor had its core taken, was woken late for the input it waited on, or ran under half of its busy stretch since its previous wake on its CPU, or a stage did not run; compute when a stage's CPU time exceeds its share; transport when a hop was slow while its receiver's core ran";

/// The latest misses [`Misses::rejudge_injected`] can still re-judge, listed or not.
pub const REJUDGED_WINDOW: usize = 1024;

/// Counts and keeps the misses of a run (preallocated, each fixed size: keeping one allocates and
/// formats nothing; the words are written by [`Misses::report`] at the end of the run).
pub struct Misses {
    counts: [u64; 4],
    list: Vec<Miss>,
    /// (cycle, deadline, cause) of the latest [`REJUDGED_WINDOW`] misses, oldest first.
    recent: std::collections::VecDeque<(u64, u64, Cause)>,
}

impl Default for Misses {
    fn default() -> Self {
        Self {
            counts: [0; 4],
            list: Vec::with_capacity(MAX_LISTED),
            recent: std::collections::VecDeque::with_capacity(REJUDGED_WINDOW),
        }
    }
}

fn cause_index(c: Cause) -> usize {
    Cause::ALL.iter().position(|x| *x == c).expect("a cause")
}

impl Misses {
    /// Adds one.
    pub fn push(&mut self, m: Miss) {
        self.counts[cause_index(m.cause)] += 1;
        if self.recent.len() == REJUDGED_WINDOW {
            self.recent.pop_front();
        }
        self.recent.push_back((m.cycle, m.deadline_ns, m.cause));
        if self.list.len() < MAX_LISTED {
            self.list.push(m);
        }
    }

    /// An injection of `process` on cycle `cycle`, slept over [`from_ns`, `to_ns`], became known
    /// (its stage's status, flagged injected, came after the cycles it delayed had been judged:
    /// a stage asleep publishes nothing until it wakes). Every miss among the latest
    /// [`REJUDGED_WINDOW`] whose period (`period_ns` before its deadline) overlaps the span and that
    /// is not already *fault* becomes *fault*, as [`assess`] would have judged it had the span been
    /// known; its evidence keeps the earlier verdict. Returns how many changed.
    pub fn rejudge_injected(
        &mut self,
        process: &'static str,
        cycle: u64,
        from_ns: u64,
        to_ns: u64,
        period_ns: u64,
    ) -> usize {
        let mut changed = 0;
        for (k, deadline, cause) in self.recent.iter_mut().rev() {
            let start = deadline.saturating_sub(period_ns);
            if *deadline <= from_ns {
                // Older misses end before the span (deadlines only grow).
                break;
            }
            if start >= to_ns || *cause == Cause::Fault {
                continue;
            }
            let was = *cause;
            self.counts[cause_index(was)] -= 1;
            self.counts[cause_index(Cause::Fault)] += 1;
            *cause = Cause::Fault;
            changed += 1;
            if let Ok(i) = self.list.binary_search_by_key(k, |m| m.cycle) {
                let m = &mut self.list[i];
                let note = FaultNote::Span { process, cycle, into_ns: to_ns.saturating_sub(start).min(period_ns) };
                m.cause = Cause::Fault;
                m.at = "injection";
                m.evidence = Evidence::Later { note, was };
            }
        }
        changed
    }
    /// Misses attributed so far.
    pub fn count(&self) -> u64 {
        self.counts.iter().sum()
    }
    /// Of `cause`.
    pub fn of(&self, cause: Cause) -> u64 {
        self.counts[cause_index(cause)]
    }
    /// The report, every listed miss in words; `plan` describes an entry of the supervisor's fault plan.
    pub fn report(&self, plan: &dyn Fn(usize) -> String) -> MissReport {
        MissReport {
            count: self.count(),
            by_cause: self.by_cause(),
            stack_attributed: self.stack_attributed(),
            list: self.list.iter().map(|m| m.attribution(plan)).collect(),
            rule: RULE.to_owned(),
            replay_check: None,
        }
    }
    /// The counts by cause name.
    pub fn by_cause(&self) -> std::collections::BTreeMap<String, u64> {
        Cause::ALL.iter().map(|c| (c.name().to_owned(), self.of(*c))).collect()
    }
    /// Compute + transport: the misses the stack caused.
    pub fn stack_attributed(&self) -> u64 {
        Cause::ALL.iter().filter(|c| c.stack_attributed()).map(|c| self.of(*c)).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: u64 = 2_000_000;
    const B: u64 = 1_000_000_000;

    /// A cycle whose chain ran in time but for what the test changes: measurement 20 µs after
    /// the boundary, hops of 10 µs, windows of 100 µs at full CPU, command 200 µs before the deadline.
    fn cycle() -> CycleTiming {
        let mut t = CycleTiming {
            cycle: 7,
            period_ns: P,
            deadline_ns: B + P,
            plant_lateness_ns: 5_000,
            measurement: Some((B + 20_000, false)),
            ..Default::default()
        };
        let mut at = B + 20_000;
        for s in &mut t.stages {
            at += 10_000;
            *s = Some(StageTiming {
                received_ns: at,
                hop_ns: 10_000,
                window_ns: 100_000,
                cpu_ns: 95_000,
                injected: false,
            });
            at += 100_000;
        }
        t.cmd_publish_ns = Some(at);
        t.outputs = [Some(B + 130_000), Some(B + 240_000), Some(at)];
        t
    }

    struct Covered(u64);
    impl Gaps for Covered {
        fn covered(&self, _: Option<usize>, from: u64, to: u64) -> u64 {
            self.0.min(to - from)
        }
    }

    fn of(t: &CycleTiming, gaps: &dyn Gaps, last: &[Option<LastWindow>; 3]) -> Attribution {
        attribute(t, [Some(1); 5], gaps, None, last)
    }

    #[test]
    fn a_stage_whose_cpu_time_exceeds_its_share_is_compute_and_one_that_was_not_running_is_machine() {
        let mut t = cycle();
        t.stages[2] = Some(StageTiming { window_ns: 2_500_000, cpu_ns: 2_400_000, ..t.stages[2].unwrap() });
        let a = of(&t, &NoGaps, &[None; 3]);
        assert_eq!((a.cause, a.at.as_str()), (Cause::Compute, "mpc-inner"), "{a:?}");
        let w = a.work.as_ref().expect("a compute verdict names the work it judged");
        assert_eq!((w.stage.as_str(), w.cycle, w.cpu_us), ("mpc-inner", a.cycle, 2400.0));
        // Same window, a tenth of it on the CPU: the stage waited for its core.
        t.stages[2] = Some(StageTiming { window_ns: 2_500_000, cpu_ns: 240_000, ..t.stages[2].unwrap() });
        let a = of(&t, &NoGaps, &[None; 3]);
        assert_eq!((a.cause, a.at.as_str()), (Cause::Machine, "mpc-inner"), "{a:?}");
        assert!(a.evidence.contains("window 2500.0 µs but CPU 240.0 µs"), "{}", a.evidence);
        assert_eq!(a.work, None, "only a compute verdict is checked by replay");
        assert_eq!(a.segments_us[6], Some(2500.0));
    }

    /// The witness's gaps are read without a lock, newest first, and a full store refuses more
    /// (counted by the caller) without losing what it holds.
    #[test]
    fn the_gap_store_publishes_whole_gaps_newest_first_and_refuses_past_its_capacity() {
        let g = GapStore::new();
        assert_eq!(g.newest_first().count(), 0);
        assert!(g.push(Gap { from_ns: 1, to_ns: 2 }) && g.push(Gap { from_ns: 3, to_ns: 5 }));
        let got: Vec<Gap> = g.newest_first().collect();
        assert_eq!(got, vec![Gap { from_ns: 3, to_ns: 5 }, Gap { from_ns: 1, to_ns: 2 }]);
        for i in 2..MAX_GAPS as u64 {
            assert!(g.push(Gap { from_ns: 2 * i, to_ns: 2 * i + 1 }));
        }
        assert!(!g.push(Gap { from_ns: 0, to_ns: 1 }), "full");
        assert_eq!(g.newest_first().count(), MAX_GAPS);
        assert_eq!(g.newest_first().last(), Some(Gap { from_ns: 1, to_ns: 2 }));
    }

    /// The 500 Hz bench's compute miss (docs/stack.md): mpc-inner's window took 1444 µs of CPU,
    /// its solve 1761 µs of wall time, against a share of 667 µs; the same solve replayed takes
    /// 380 µs: the machine's. A solve that is itself over the share, or a run only a little
    /// slower than the replay, stays compute.
    #[test]
    fn a_compute_miss_whose_work_replays_within_its_share_at_half_the_cost_is_the_machines() {
        let (c, work) = judge_replayed(1444.0, 1761.0, 380.0, 667.0);
        assert_eq!((c, work), (Cause::Machine, 380.0));
        // The window's CPU outside the solve counts as work: 1444 − 400 = 1044 µs more, at its CPU
        // time when the run did not slow the solve (400 against 380 replayed).
        assert_eq!(judge_replayed(1444.0, 400.0, 380.0, 667.0), (Cause::Compute, 1424.0));
        // When it did (1000 against 380: 2.6 times), the rest of the window is counted at the
        // same slowdown: 444 / 2.63 µs.
        let (c, work) = judge_replayed(1444.0, 1000.0, 380.0, 667.0);
        assert!(c == Cause::Machine && (work - (380.0 + 444.0 * 0.38)).abs() < 1e-9, "{c:?} {work}");
        // The 2026-12-21 bench's mpc-inner window: 3288.1 µs of CPU around a solve of 57.4 µs that
        // replays in 7.55 µs: 3230.7 / 7.6 + 7.55 = 432.6 µs of work, the machine's.
        let (c, work) = judge_replayed(3288.1, 57.4, 7.55, 666.7);
        assert!(c == Cause::Machine && (work - 432.4).abs() < 0.5, "{c:?} {work}");
        // The same window with a solve the run slowed only twice: 1615 µs of work, compute.
        assert_eq!(judge_replayed(3288.1, 57.4, 28.7, 666.7).0, Cause::Compute, "over the share even so");
        assert_eq!(judge_replayed(1444.0, 1400.0, 700.0, 667.0).0, Cause::Compute, "the work itself is over");
        assert_eq!(judge_replayed(700.0, 700.0, 400.0, 667.0).0, Cause::Compute, "under twice the replay");
        assert_eq!(judge_replayed(1444.0, 1761.0, f64::NAN, 667.0).0, Cause::Compute, "no replayed cost");
    }

    #[test]
    fn a_slow_hop_is_transport_unless_the_receivers_core_was_taken() {
        let mut t = cycle();
        let s = t.stages[1].unwrap();
        t.stages[1] = Some(StageTiming { received_ns: s.received_ns + 3_000_000, hop_ns: 3_010_000, ..s });
        let a = of(&t, &NoGaps, &[None; 3]);
        assert_eq!((a.cause, a.at.as_str()), (Cause::Transport, "hop state_estimate"), "{a:?}");
        let a = of(&t, &Covered(2_900_000), &[None; 3]);
        assert_eq!((a.cause, a.at.as_str()), (Cause::Machine, "hop state_estimate"), "{a:?}");
    }

    #[test]
    fn a_cycle_that_inherits_an_earlier_compute_overrun_is_compute_whichever_segment_is_longest() {
        // mpc-outer's window of cycle 6 burned past its share and ran 2 ms into cycle 7, delaying
        // its input; the attitude setpoint's hop is then the longest segment, its receiver's core
        // taken (the full-suite run's cycle 102 after a 25 ms burn): the overrun decides.
        let mut t = cycle();
        let s = t.stages[1].unwrap();
        t.stages[1] = Some(StageTiming { received_ns: s.received_ns + 2_000_000, hop_ns: 2_010_000, ..s });
        let s2 = t.stages[2].unwrap();
        t.stages[2] = Some(StageTiming { received_ns: s2.received_ns + 6_000_000, hop_ns: 4_010_000, ..s2 });
        t.cmd_publish_ns = t.cmd_publish_ns.map(|c| c + 6_000_000);
        let burned = |cpu| {
            [
                None,
                Some(LastWindow {
                    cycle: 6,
                    timing: StageTiming { received_ns: B - P, window_ns: P + 2_050_000, cpu_ns: cpu, ..s },
                }),
                None,
            ]
        };
        let a = of(&t, &Covered(u64::MAX), &burned(P + 2_000_000));
        assert_eq!((a.cause, a.at.as_str()), (Cause::Compute, "mpc-outer"), "{a:?}");
        assert!(a.evidence.contains("still busy with cycle 6"), "{}", a.evidence);
        assert_eq!(
            a.work.as_ref().map(|w| (w.stage.as_str(), w.cycle)),
            Some(("mpc-outer", 6)),
            "the window of cycle 6"
        );
        // The same delay off the CPU (the stage was not running): the longest segment decides.
        let a = of(&t, &Covered(u64::MAX), &burned(100_000));
        assert_eq!((a.cause, a.at.as_str()), (Cause::Machine, "hop attitude_setpoint"), "{a:?}");
        // No earlier window: likewise.
        let a = of(&t, &Covered(u64::MAX), &[None; 3]);
        assert_eq!((a.cause, a.at.as_str()), (Cause::Machine, "hop attitude_setpoint"), "{a:?}");
    }

    #[test]
    fn a_slow_plant_step_is_compute_on_its_cpu_and_machine_off_it() {
        // The plant measured 1.2 ms after the boundary (the rest of the chain 1.18 ms later than
        // `cycle`'s, so its command misses the deadline), woke 10 µs late, its core free.
        let mut t = cycle();
        let late = 1_180_000;
        t.plant_lateness_ns = 10_000;
        t.measurement = Some((B + 20_000 + late, false));
        for s in t.stages.iter_mut().flatten() {
            s.received_ns += late;
        }
        t.outputs = t.outputs.map(|o| o.map(|o| o + late));
        t.cmd_publish_ns = t.cmd_publish_ns.map(|c| c + late);
        // No CPU time reported (an older plant): the step itself, compute.
        let a = of(&t, &NoGaps, &[None; 3]);
        assert_eq!((a.cause, a.at.as_str()), (Cause::Compute, "plant"), "{a:?}");
        // 1.1 ms of CPU in it: compute, with the CPU time in the evidence.
        t.plant_step_cpu_ns = Some(1_100_000);
        let a = of(&t, &NoGaps, &[None; 3]);
        assert_eq!((a.cause, a.at.as_str()), (Cause::Compute, "plant"), "{a:?}");
        assert!(a.evidence.contains("1100.0 µs of it on its CPU"), "{}", a.evidence);
        // 80 µs of CPU: it was not running, machine; at the bound (half the time since the wake)
        // still compute.
        t.plant_step_cpu_ns = Some(80_000);
        let a = of(&t, &NoGaps, &[None; 3]);
        assert_eq!((a.cause, a.at.as_str()), (Cause::Machine, "plant"), "{a:?}");
        assert!(a.evidence.contains("ran only 80.0 µs of CPU"), "{}", a.evidence);
        t.plant_step_cpu_ns = Some((1_200_000 - 10_000) / 2);
        assert_eq!(of(&t, &NoGaps, &[None; 3]).cause, Cause::Compute);
        // A rogue value cannot overflow the judgement.
        t.plant_step_cpu_ns = Some(u64::MAX);
        assert_eq!(of(&t, &NoGaps, &[None; 3]).cause, Cause::Compute);
    }

    #[test]
    fn a_late_plant_is_machine_and_an_injection_is_a_fault_whatever_else() {
        let mut t = cycle();
        t.plant_lateness_ns = 3_000_000;
        t.measurement = Some((B + 3_050_000, false));
        let a = of(&t, &NoGaps, &[None; 3]);
        assert_eq!((a.cause, a.at.as_str()), (Cause::Machine, "plant"), "{a:?}");
        t.stages[0] = Some(StageTiming { injected: true, ..t.stages[0].unwrap() });
        let a = of(&t, &NoGaps, &[None; 3]);
        assert_eq!((a.cause, a.at.as_str()), (Cause::Fault, "estimator"), "{a:?}");
        let span = FaultNote::Span { process: "mpc-outer", cycle: 6, into_ns: 1_000_000 };
        let a = attribute(&cycle(), [None; 5], &NoGaps, Some(span), &[None; 3]);
        assert_eq!(a.cause, Cause::Fault);
        assert_eq!(a.evidence, "mpc-outer's injected delay or stall of cycle 6 ran until 1000.0 µs into this cycle");
    }

    #[test]
    fn a_stage_that_published_nothing_is_named_with_what_kept_it() {
        let mut t = cycle();
        t.stages[1] = None;
        t.stages[2] = None;
        t.cmd_publish_ns = None;
        let a = of(&t, &Covered(u64::MAX), &[None; 3]);
        assert_eq!((a.cause, a.at.as_str()), (Cause::Machine, "mpc-outer"), "{a:?}");
        assert_eq!(a.segments_us[4], None);
        // Still busy with the cycle before, on the CPU: compute; off it: machine.
        let busy = |cpu| {
            let s = cycle().stages[1].unwrap();
            [
                None,
                Some(LastWindow {
                    cycle: 6,
                    timing: StageTiming { received_ns: B - 500_000, window_ns: 3_000_000, cpu_ns: cpu, ..s },
                }),
                None,
            ]
        };
        let a = of(&t, &NoGaps, &busy(2_900_000));
        assert_eq!((a.cause, a.at.as_str()), (Cause::Compute, "mpc-outer"), "{a:?}");
        assert!(a.evidence.contains("cycle 6"), "{}", a.evidence);
        let a = of(&t, &NoGaps, &busy(100_000));
        assert_eq!(a.cause, Cause::Machine, "{a:?}");
        // Not busy: stopped from outside is the machine's; its core taken too; neither: its
        // wake-up was lost (the stack's).
        t.stopped[1] = true;
        let a = of(&t, &NoGaps, &[None; 3]);
        assert_eq!((a.cause, a.at.as_str()), (Cause::Machine, "mpc-outer"), "{a:?}");
        assert!(a.evidence.contains("SIGSTOP"), "{}", a.evidence);
        t.stopped[1] = false;
        assert_eq!(of(&t, &Covered(u64::MAX), &[None; 3]).cause, Cause::Machine);
        assert_eq!(of(&t, &NoGaps, &[None; 3]).cause, Cause::Transport);
        // The estimator's status came but not its estimate: the estimate's hop, not mpc-outer.
        t.outputs[0] = None;
        let a = of(&t, &NoGaps, &[None; 3]);
        assert_eq!((a.cause, a.at.as_str()), (Cause::Transport, "hop state_estimate"), "{a:?}");
        assert!(a.evidence.starts_with("estimator published its status"), "{}", a.evidence);
        // No measurement at all: the plant.
        let mut t = cycle();
        t.measurement = None;
        assert_eq!(of(&t, &NoGaps, &[None; 3]).at, "plant");
    }

    #[test]
    fn an_estimator_waiting_for_a_late_reference_is_the_supervisors() {
        let mut t = cycle();
        t.stages = [None; 3];
        t.cmd_publish_ns = None;
        t.reference_ns = Some(B + 1_900_000);
        let a = of(&t, &NoGaps, &[None; 3]);
        assert_eq!((a.cause, a.at.as_str()), (Cause::Compute, "supervisor"), "{a:?}");
        let a = of(&t, &Covered(u64::MAX), &[None; 3]);
        assert_eq!((a.cause, a.at.as_str()), (Cause::Machine, "supervisor"), "{a:?}");
        // Its core free, the supervisor waited for the measurement it sends the reference on, and
        // the kernel woke it 1.5 ms after that came: the machine's.
        let prompt = SupervisorWake {
            waited_from_ns: B - 600_000,
            woke_ns: B - 490_000,
            first_input_ns: B - 500_000,
            ..Default::default()
        };
        t.reference_wake = Some(prompt);
        assert_eq!(of(&t, &NoGaps, &[None; 3]).cause, Cause::Compute, "woken at once: it was behind");
        t.reference_wake = Some(SupervisorWake { woke_ns: B + 1_000_000, ..prompt });
        let a = of(&t, &NoGaps, &[None; 3]);
        assert_eq!((a.cause, a.at.as_str()), (Cause::Machine, "supervisor"), "{a:?}");
        assert!(a.evidence.contains("woken 1500.0 µs after it came"), "{}", a.evidence);
        // The same late wake, but the input came while it was still busy (before it began to
        // wait): only the wait's own part is the kernel's, the rest is the supervisor's.
        t.reference_wake = Some(SupervisorWake { waited_from_ns: B + 900_000, woke_ns: B + 1_000_000, ..prompt });
        assert_eq!(of(&t, &NoGaps, &[None; 3]).cause, Cause::Compute);
        // Behind, busy 1.5 ms since its previous wake with 1.4 ms of CPU: its own work, compute;
        // with 0.2 ms of CPU it was not running: the machine's.
        let behind = SupervisorWake { busy_from_ns: B - 600_000, busy_cpu_ns: 1_400_000, ..prompt };
        t.reference_wake = Some(SupervisorWake { waited_from_ns: B + 900_000, woke_ns: B + 1_000_000, ..behind });
        let a = of(&t, &NoGaps, &[None; 3]);
        assert_eq!(a.cause, Cause::Compute, "{a:?}");
        assert!(a.evidence.contains("busy 1500.0 µs since its previous wake, 1400.0 µs of CPU"), "{}", a.evidence);
        let off = SupervisorWake { busy_cpu_ns: 200_000, ..behind };
        t.reference_wake = Some(SupervisorWake { waited_from_ns: B + 900_000, woke_ns: B + 1_000_000, ..off });
        let a = of(&t, &NoGaps, &[None; 3]);
        assert_eq!((a.cause, a.at.as_str()), (Cause::Machine, "supervisor"), "{a:?}");
        assert!(a.evidence.contains("ran only 200.0 µs of CPU"), "{}", a.evidence);
        // Present, it waited inside its window: the wait is the reference's, not the window's.
        let mut t = cycle();
        let e = t.stages[0].unwrap();
        t.stages[0] = Some(StageTiming { window_ns: 2_000_000, cpu_ns: 50_000, ..e });
        t.reference_ns = Some(e.received_ns + 1_950_000);
        let a = of(&t, &NoGaps, &[None; 3]);
        assert_eq!(a.at, "supervisor", "{a:?}");
    }

    #[test]
    fn the_report_counts_every_miss_once_and_names_the_stacks_share() {
        let mut m = Misses::default();
        let mut t = cycle();
        t.stages[2] = Some(StageTiming { window_ns: 2_500_000, cpu_ns: 2_400_000, ..t.stages[2].unwrap() });
        m.push(assess(&t, [Some(1); 5], &NoGaps, None, &[None; 3]));
        m.push(assess(&cycle(), [None; 5], &NoGaps, Some(FaultNote::Plan(0)), &[None; 3]));
        let r = m.report(&|i| format!("plan entry {i}"));
        assert_eq!((r.count, r.stack_attributed, r.list.len()), (2, 1, 2));
        assert_eq!(r.by_cause.values().sum::<u64>(), r.count);
        assert_eq!(r.by_cause["compute"], 1);
        assert_eq!(r.by_cause["fault"], 1);
        // The words are written at the report, from the numbers kept at the miss.
        assert!(r.list[0].evidence.starts_with("mpc-inner: CPU 2400.0 µs of a window of 2500.0 µs"), "{:?}", r.list[0]);
        assert_eq!(r.list[1].evidence, "plan entry 0");
        let mut t = cycle();
        for i in [0, 2] {
            t.stages[i] = Some(StageTiming { injected: true, ..t.stages[i].unwrap() });
        }
        let a = of(&t, &NoGaps, &[None; 3]);
        assert_eq!(
            (a.at.as_str(), a.evidence.as_str()),
            ("estimator", "estimator, mpc-inner slept an injected delay or stall in this cycle")
        );
    }

    #[test]
    fn a_stall_known_only_once_its_status_came_turns_the_misses_it_covered_into_fault() {
        // Cycles 200-203 at 100 Hz: mpc-inner asleep in an injection from 1 ms into cycle 200 to
        // 5 ms into 202 publishes nothing until then, so 200 and 201 were judged machine (not
        // running) and 202 transport before its status came.
        const P100: u64 = 10_000_000;
        let mut m = Misses::default();
        let miss = |k: u64, cause: Cause| Miss {
            cycle: k,
            deadline_ns: (k + 1) * P100,
            cause,
            at: "mpc-inner",
            evidence: Evidence::NoMessage,
            segments_us: [None; 9],
        };
        m.push(miss(150, Cause::Machine));
        m.push(miss(200, Cause::Machine));
        m.push(miss(201, Cause::Machine));
        m.push(miss(202, Cause::Transport));
        m.push(miss(203, Cause::Machine));
        let (from, to) = (200 * P100 + 1_000_000, 202 * P100 + 5_000_000);
        assert_eq!(m.rejudge_injected("mpc-inner", 200, from, to, P100), 3);
        assert_eq!((m.of(Cause::Fault), m.of(Cause::Machine), m.of(Cause::Transport)), (3, 2, 0));
        assert_eq!(m.stack_attributed(), 0);
        let r = m.report(&|i| format!("plan entry {i}"));
        assert_eq!(r.count, 5);
        let causes: Vec<Cause> = r.list.iter().map(|a| a.cause).collect();
        assert_eq!(causes, [Cause::Machine, Cause::Fault, Cause::Fault, Cause::Fault, Cause::Machine]);
        assert_eq!(r.list[3].at, "injection");
        assert_eq!(
            r.list[3].evidence,
            "mpc-inner's injected delay or stall of cycle 200 ran until 5000.0 µs into this cycle (known when its status came, after the cycle had been judged transport)"
        );
        // Known again (its status read twice): nothing left to change.
        assert_eq!(m.rejudge_injected("mpc-inner", 200, from, to, P100), 0);
    }
}
