//! `dfuav-stack run`: the multi-process stack under the supervisor, lockstep schedule.
//!
//! The supervisor cleans what dead nodes left, writes the resolved run file, starts the four role
//! processes, waits until every port is connected, then drives cycle k: Reference(k) out; Measurement, StateEstimate, AttitudeSetpoint, ActuatorCmd, GroundTruth and three Status
//! messages of cycle k in; the same [`Mission`] and [`Recorder`] as `sim`. Cycle k+1 starts only
//! when cycle k is complete, so the flight is a pure function of the run file and equals `sim`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use bus::msg::{self, Source};
use bus::port::{Node, Publisher, Waiter, Wake};
use bus::topic;
use dfuav::Vehicle;
use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};

use flight::cascade::CycleMsgs;
use flight::latency::{Latencies, Metric, Percentiles};
use flight::mission::{Mission, Recorder};
use flight::sim::SimResult;
use flight::summary::RecoverySummary;
use node::pin::PinPlan;
use node::process::connect;
use node::role::Role;
use runfile::SimConfig;

mod children;
mod collect;

use crate::attribution::SupervisorWake;
pub use children::{Children, ProcCounters};
use children::{kernel_counters, kernel_snapshot};
use collect::{Collect, CycleWindow, Follow, Seen, placeholder};

/// [s] longest a cycle may take before the stack is declared stalled.
pub const STALL_TIMEOUT: Duration = Duration::from_secs(20);

/// Realtime: references go out at least this many cycles ahead of the mission's decisions
/// ([`Flight::issue_references`], [`reference_lookahead`]).
pub const REFERENCE_LOOKAHEAD: u64 = 4;
/// [s] Realtime: and at least this far ahead in time. The late supervisors the attribution has
/// seen were about 2-7.6 ms behind (docs/stack.md); longer stalls take the whole machine.
pub const REFERENCE_LOOKAHEAD_S: f64 = 0.008;

/// The cycles references go out ahead at `rate_hz` under the realtime schedule: the more of
/// [`REFERENCE_LOOKAHEAD`] and [`REFERENCE_LOOKAHEAD_S`], within the stages'
/// [`node::stage::REFERENCE_SLOTS`] (three kept for a stage one cycle behind and a burst).
pub fn reference_lookahead(rate_hz: f64) -> u64 {
    let cap = (node::stage::REFERENCE_SLOTS - 3) as u64;
    ((REFERENCE_LOOKAHEAD_S * rate_hz).ceil() as u64).max(REFERENCE_LOOKAHEAD).min(cap)
}

/// What a stack run measured about itself (stack.json), written and read back by this type
/// ([`StackReport::read`]: every key required).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StackReport {
    /// Run id of the stack.
    pub run_id: String,
    /// Where each process ran (`--pin`).
    #[serde(deserialize_with = "pin_plan")]
    pub pin: PinPlan,
    /// Cycles flown.
    pub cycles: u64,
    /// [s] wall time of the cycles (start-up and shutdown excluded).
    pub wall_s: f64,
    /// Lockstep cycles per second.
    pub cycles_per_s: f64,
    /// [s] from the first spawn until every port was connected.
    pub startup_s: f64,
    /// Per topic, publish → receipt by the process whose cycle it completes (measurement by the
    /// estimator, state_estimate by mpc-outer, attitude_setpoint by mpc-inner, actuator_cmd by the
    /// plant, ground_truth by the supervisor).
    pub hops: BTreeMap<String, Percentiles>,
    /// End to end: Measurement publish (its origin) → receipt of the ActuatorCmd answering it by the plant.
    pub e2e: Percentiles,
    /// Per topic the supervisor subscribes: messages received, sequence gaps and rejects.
    pub topics: BTreeMap<String, TopicReport>,
    /// Processes of the stack during the run, the supervisor included.
    pub processes: usize,
    /// The executable the role processes ran from (`dfuav-node`, or `dfuav-stack` when that was
    /// not built).
    pub process_exe: String,
    /// Exit status of each role process.
    pub exits: BTreeMap<String, String>,
    /// `lockstep` or `realtime at <rate> Hz`.
    pub schedule: String,
    /// Commands that missed their deadline (realtime; 0 in lockstep).
    pub deadline_misses: u64,
    /// Cycles recorded with a message held from the cycle before, because a stage that fell behind
    /// skipped to newer data (realtime; 0 in lockstep).
    pub stale_cycles: u64,
    /// The first cycle whose command missed its deadline (realtime): the flight equals lockstep's
    /// before it.
    #[serde(deserialize_with = "required")]
    pub first_miss_cycle: Option<u64>,
    /// The misses per cause (machine, compute, transport, fault; realtime; latency.json `misses`
    /// lists each with its evidence). They add up to `deadline_misses`.
    pub miss_causes: BTreeMap<String, u64>,
    /// Misses the stack caused (compute + transport).
    pub stack_attributed_misses: u64,
    /// Processes of the stack that got SCHED_FIFO (realtime schedule; 0 when not permitted or lockstep).
    pub sched_fifo_processes: usize,
    /// Processes of the stack that locked their memory (realtime with SCHED_FIFO asked; mlockall).
    pub memory_locked_processes: usize,
    /// Per process (the supervisor included), the kernel's counters over the cycles: page faults
    /// and context switches. A process restarted during the run is left out.
    pub kernel: BTreeMap<String, ProcCounters>,
    /// The flight recording (`flight.mcap`), when the processes recorded.
    #[serde(deserialize_with = "required")]
    pub recording: Option<RecordingReport>,
}

impl StackReport {
    /// Reads `path` (a run's stack.json); a key that is missing, renamed or of the wrong type is
    /// an error naming the file and the key.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("{} is not a stack.json of this build", path.display()))
    }

    /// The text of stack.json.
    pub fn to_json(&self) -> Result<String> {
        Ok(serde_json::to_string_pretty(self)? + "\n")
    }
}

/// An `Option` key that must be present (`null` is `None`; a missing key is an error).
fn required<'de, D: serde::Deserializer<'de>, T: Deserialize<'de>>(d: D) -> Result<T, D::Error> {
    T::deserialize(d)
}

/// A [`PinPlan`] as stack.json holds it: `{supervisor, roles}`, every key required.
fn pin_plan<'de, D: serde::Deserializer<'de>>(d: D) -> Result<PinPlan, D::Error> {
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Keys {
        #[serde(deserialize_with = "required")]
        supervisor: Option<usize>,
        roles: [Option<usize>; 4],
    }
    let k = Keys::deserialize(d)?;
    Ok(PinPlan { supervisor: k.supervisor, roles: k.roles })
}

/// What the supervisor's subscriber of one topic counted (stack.json `topics`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TopicReport {
    /// Messages taken (plausible ones).
    pub received: u64,
    /// Sequence gaps seen (messages lost or overwritten).
    pub gaps: u64,
    /// Refused: NaN or infinite fields.
    pub not_finite: u64,
    /// Refused: out-of-range fields.
    pub out_of_range: u64,
    /// Refused: sequence numbers that did not increase.
    pub out_of_sequence: u64,
    /// New publisher ports of a source already seen (a restarted process).
    pub publisher_restarts: u64,
    /// Publishers' warm-ups absorbed unread (one per publisher at the start, one per restarted
    /// publisher: `bus::port::Publisher::warm_up`).
    #[serde(default)]
    pub warm_ups: u64,
    /// Refused: a header implausible for the cycle recorded.
    pub implausible_header: u64,
    /// Refused, every reason.
    pub rejected: u64,
}

/// What the flight recording of a run holds (stack.json).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordingReport {
    /// The MCAP file, in the run directory.
    pub file: String,
    /// [B] its size.
    pub bytes: u64,
    /// Messages it holds.
    pub messages: u64,
    /// Records missing from it: gaps in a process's sequence numbers (the writer fell behind, or a
    /// killed process lost its last chunk).
    pub lost: u64,
    /// Process files that did not end cleanly (a process killed while recording).
    pub incomplete: Vec<String>,
    /// Messages per channel (`/<process>/<in|out>/<topic>`, every incarnation).
    pub channels: BTreeMap<String, u64>,
}

/// Joins the processes' recordings under `out/rec` into `out/flight.mcap` and removes them.
fn join_recording(out: &Path) -> Result<RecordingReport> {
    let dir = out.join("rec");
    let order = |p: &Path| {
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_owned();
        let mut it = name.split('.');
        let (role, n) = (it.next().unwrap_or_default().to_owned(), it.next().and_then(|n| n.parse::<u32>().ok()));
        (Role::ALL.iter().position(|r| r.name() == role).unwrap_or(usize::MAX), n, name)
    };
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort_by_key(|p| order(p));
    let file = out.join("flight.mcap");
    let merged = flightrec::merge(&files, &file)?;
    let recording = flightrec::Recording::read(&file)?;
    let mut channels = BTreeMap::new();
    for ((topic, _), n) in recording.counts() {
        *channels.entry(topic).or_insert(0) += n;
    }
    let report = RecordingReport {
        file: "flight.mcap".into(),
        bytes: std::fs::metadata(&file).map(|m| m.len()).unwrap_or(0),
        messages: recording.entries.len() as u64,
        lost: flightrec::gaps(&recording).values().sum(),
        incomplete: merged
            .iter()
            .filter(|m| !m.complete)
            .map(|m| m.path.file_name().unwrap_or_default().to_string_lossy().into_owned())
            .collect(),
        channels,
    };
    std::fs::remove_dir_all(&dir).with_context(|| format!("removing {}", dir.display()))?;
    Ok(report)
}

/// [ns] the realtime schedule's period (0 in lockstep).
fn period_ns(realtime_hz: Option<f64>) -> u64 {
    realtime_hz.map_or(0, |hz| (1e9 / hz).round() as u64)
}

/// Options of a stack run.
#[derive(Debug, Clone)]
pub struct StackOptions {
    /// The run file.
    pub cfg: SimConfig,
    /// Run directory.
    pub out: PathBuf,
    /// Run id (topic isolation).
    pub run_id: String,
    /// The executable the processes start from (`dfuav-node role <ROLE> …`, or the same arguments
    /// to `dfuav-stack` when `dfuav-node` is not built).
    pub exe: PathBuf,
    /// Core of each process; nothing pinned by default (the OS places them). With the pipelined
    /// supervisor one core for all and none measured the same in lockstep on 2 cores
    /// (`cargo bench -p dfuav-stack --bench lockstep`).
    pub pin: PinPlan,
    /// Realtime schedule at this rate [Hz]; lockstep when `None`.
    pub realtime_hz: Option<f64>,
    /// Fly only the first cycles of the scenario (benchmarks); the whole scenario when `None`.
    pub max_cycles: Option<u64>,
    /// Realtime schedule: ask for SCHED_FIFO in every process (a warning when not permitted).
    pub fifo: bool,
    /// Every process records what it consumes and publishes; the run directory gets `flight.mcap`.
    pub record: bool,
    /// Realtime: run the machine's witness on every core (the evidence of the misses' attribution).
    pub witness: bool,
}

/// Nodes of stack `run_id` alive now.
pub fn live_nodes(run_id: &str) -> Result<usize> {
    bus::port::live_nodes(run_id).map_err(|e| anyhow!("listing iceoryx2 nodes: {}", e.reason))
}

/// Refuses a configuration the stack cannot fly, before any process starts (bad input: the
/// error names the key, the value and the fix).
pub fn check(cfg: &SimConfig) -> Result<()> {
    cfg.cascade.validate()?;
    cfg.outcome.validate()?;
    let v = Vehicle::new(cfg.vehicle.clone()).context("nominal vehicle")?;
    Mission::new(cfg, &v)?;
    // Every stage designs here, before a process starts: a tuning that cannot be designed is
    // refused as bad input (the processes would only fail one by one).
    flight::cascade::Cascade::new(cfg.controller, &v, cfg.schedule_mode(), &cfg.tuning())
        .context("designing the controllers")?;
    Ok(())
}

/// Flies the run through the multi-process stack; writes the run directory (the files of `sim`
/// plus stack.json and the processes' logs). The phases: [`Stack::start`] (processes up),
/// [`Stack::await_ready`] (every port connected), then per cycle k [`Flight::issue_references`],
/// [`Flight::collect`] until [`Flight::completion`] settles the cycle, [`Flight::complete`] and
/// [`Flight::record`]; [`Flight::finish`] (shutdown, reports, files).
pub fn run(opts: &StackOptions) -> Result<(SimResult, StackReport)> {
    // Every core of the machine (the witness's), read before the supervisor pins itself.
    let cores: Vec<usize> = core_affinity::get_core_ids().unwrap_or_default().iter().map(|c| c.id).collect();
    let mut stack = Stack::start(opts)?;
    let ready = stack.await_ready()?;
    stack.warm_up()?;
    let Stack { opts, cfg, mission, rec, recovery, children, logs, node: _node, mut pubs, subs, started } = stack;
    // Per cycle the supervisor wakes on the measurement (to issue the next reference) and on the
    // ground truth: every other message of the cycle was sent before it (each stage publishes its
    // status before its result), so it is queued by then.
    let waiter = Waiter::new()?;
    let attached = (waiter.attach(&subs.meas.sub)?, waiter.attach(&subs.truth.sub)?);
    let startup_s = started.elapsed().as_secs_f64();
    let processes = live_nodes(&opts.run_id)?;
    let mut f = Flight::new(opts, cfg, mission, rec, recovery, children, logs, ready);
    f.begin(&mut pubs, &cores)?;
    // (Realtime: the thread's CPU time at each wake and wait, a system call each, is the evidence
    // of a late reference from a supervisor that was busy; lockstep leaves it 0.)
    let cpu_now = |realtime: bool| if realtime { node::rt::thread_cpu_ns() } else { 0 };
    let mut cpu_at_wake = cpu_now(f.realtime);
    'cycles: for k in 0..f.cycles {
        let mut last_progress = Instant::now();
        loop {
            f.issue_references(&mut pubs)?;
            match f.completion(k) {
                Completion::Settled => break,
                Completion::Lost => {
                    f.pending.remove(k);
                    f.sent.remove(k);
                    f.lost_cycles += 1;
                    continue 'cycles;
                }
                Completion::Waiting => {}
            }
            let waited_from_ns = msg::monotonic_ns();
            let busy_cpu_ns = cpu_now(f.realtime).saturating_sub(cpu_at_wake);
            match waiter.wait(f.idle)? {
                Wake::Terminate => bail!("terminated at cycle {k}"),
                Wake::Timeout | Wake::Notified => {}
            }
            cpu_at_wake = cpu_now(f.realtime);
            f.wake = SupervisorWake {
                waited_from_ns,
                woke_ns: msg::monotonic_ns(),
                first_input_ns: u64::MAX,
                busy_from_ns: f.wake.woke_ns,
                busy_cpu_ns,
            };
            let before = f.pending.get(k).map_or(0, Collect::have);
            let diverged = f.collect(k, &subs, &mut pubs)?;
            let c = f.pending.entry(k);
            if diverged {
                // The plant's state is no longer a valid message: the flight diverged.
                let msgs = placeholder(c);
                f.rec.record(f.sent.get(k).expect("sent"), &msgs, None);
                break 'cycles;
            }
            if c.have() != before {
                last_progress = Instant::now();
            } else if last_progress.elapsed() > STALL_TIMEOUT {
                let missing = c.missing();
                f.children.check_alive(&f.logs).with_context(|| format!("the stack stopped at cycle {k}"))?;
                bail!("the stack stalled at cycle {k}: no {missing} within {} s", STALL_TIMEOUT.as_secs());
            }
        }
        let (c, msgs, truth) = f.complete(k);
        if !f.record(k, &c, &msgs, &truth) {
            break;
        }
    }
    f.finish(pubs, &subs, attached, startup_s, processes)
}

/// What the supervisor publishes.
struct Pubs {
    tick: Publisher<msg::Tick>,
    reference: Publisher<msg::Reference>,
    /// The fallback's commands (realtime): the plant takes them over the attitude loop's.
    fallback: Publisher<msg::ActuatorCmd>,
}

/// What the supervisor follows.
struct Subs {
    meas: Follow<msg::Measurement>,
    est: Follow<msg::StateEstimate>,
    sp: Follow<msg::AttitudeSetpoint>,
    cmd: Follow<msg::ActuatorCmd>,
    truth: Follow<msg::GroundTruth>,
    status: Follow<msg::Status>,
}

/// A stack whose processes are starting.
struct Stack<'a> {
    opts: &'a StackOptions,
    cfg: &'a SimConfig,
    mission: Mission,
    rec: Recorder,
    recovery: Option<crate::recovery::Recovery>,
    children: Children,
    logs: PathBuf,
    node: Node,
    pubs: Pubs,
    subs: Subs,
    started: Instant,
}

/// What the processes said when they announced, and the supervisor's own realtime means.
struct Ready {
    /// Processes that run SCHED_FIFO, and that locked their memory.
    fifo: usize,
    locked: usize,
    /// The supervisor's thread runs SCHED_FIFO.
    supervisor_fifo: bool,
    /// Leaves SCHED_FIFO and unlocks the memory whatever the way out.
    normal: Normal,
}

/// Whatever the way out, the supervisor's thread leaves SCHED_FIFO with the run (`.0`) and its
/// memory is unlocked (`.1`).
struct Normal(bool, bool);

impl Drop for Normal {
    fn drop(&mut self) {
        if self.0 {
            node::rt::release_fifo();
        }
        if self.1 {
            node::rt::unlock_memory();
        }
    }
}

impl<'a> Stack<'a> {
    /// Start: refuses what the configuration cannot fly, cleans what dead nodes left, writes the
    /// resolved run file, opens the supervisor's ports and starts the four processes.
    fn start(opts: &'a StackOptions) -> Result<Self> {
        let cfg = &opts.cfg;
        let v = Vehicle::new(cfg.vehicle.clone()).context("nominal vehicle")?;
        // Everything that can refuse the configuration does so before a process starts.
        let mut mission = Mission::new(cfg, &v)?;
        if let Some(n) = opts.max_cycles {
            mission.set_cycles(n)?;
        }
        let mut rec = Recorder::new(cfg, &v)?;
        rec.reserve(mission.cycles());
        let (cleaned, failed) = bus::port::cleanup_dead_nodes()?;
        if cleaned > 0 {
            tracing::info!("removed the resources of {cleaned} dead dfuav-stack node(s)");
        }
        if !failed.is_empty() {
            tracing::warn!("could not clean {} dead node(s): {}", failed.len(), failed.join("; "));
        }
        let logs = opts.out.join("logs");
        std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
        // A recording left by an earlier run into this directory is not this run's.
        for stale in [opts.out.join("rec"), opts.out.join("flight.mcap")] {
            if stale.is_dir() {
                std::fs::remove_dir_all(&stale).with_context(|| format!("removing {}", stale.display()))?;
            } else if stale.exists() {
                std::fs::remove_file(&stale).with_context(|| format!("removing {}", stale.display()))?;
            }
        }
        let config = opts.out.join("config.toml");
        runfile::write_run_file(cfg, &config)?;
        let config = config.canonicalize().with_context(|| format!("resolving {}", config.display()))?;

        let node = Node::new("supervisor", &opts.run_id)?;
        let (tick, reference) = (node.publisher(&topic::TICK)?, node.publisher(&topic::REFERENCE)?);
        let subs = Subs {
            meas: Follow::new(&node, &topic::MEASUREMENT)?,
            est: Follow::quiet(&node, &topic::STATE_ESTIMATE)?,
            sp: Follow::quiet(&node, &topic::ATTITUDE_SETPOINT)?,
            cmd: Follow::quiet(&node, &topic::ACTUATOR_CMD)?,
            truth: Follow::new(&node, &topic::GROUND_TRUTH)?,
            status: Follow::new(&node, &topic::STATUS)?,
        };
        let pubs = Pubs { tick, reference, fallback: node.publisher(&topic::ACTUATOR_CMD)? };
        let recovery = match opts.realtime_hz {
            Some(hz) => Some(crate::recovery::Recovery::new(cfg, &v, hz, &opts.out)?),
            None => None,
        };
        if let Err(e) = node::pin::pin_current(opts.pin.supervisor) {
            tracing::warn!("{e:#}; the supervisor runs unpinned");
        }
        let started = Instant::now();
        let children = Children::spawn(opts, &config, &logs)?;
        Ok(Self { opts, cfg, mission, rec, recovery, children, logs, node, pubs, subs, started })
    }

    /// Await ready: every process announces (Status state 0) once its ports are connected.
    fn await_ready(&mut self) -> Result<Ready> {
        let opts = self.opts;
        let startup = Waiter::new()?;
        let on_status = startup.attach(&self.subs.status.sub)?;
        let mut ready = Vec::new();
        let (mut fifo, mut locked) = (0usize, 0usize);
        let supervisor_fifo = opts.realtime_hz.is_some()
            && opts.fifo
            && node::rt::request_fifo("supervisor", node::role::SUPERVISOR_FIFO);
        let normal = Normal(supervisor_fifo, false);
        while ready.len() < Role::ALL.len() {
            match startup.wait(Duration::from_millis(200))? {
                Wake::Terminate => bail!("terminated during start-up"),
                Wake::Timeout | Wake::Notified => {}
            }
            self.subs.status.drain(0, |s| {
                if s.is_announcement() && !ready.contains(&s.header.source) {
                    ready.push(s.header.source);
                    if s.header.flags & msg::flags::FIFO != 0 {
                        fifo += 1;
                    }
                    if s.header.flags & msg::flags::MLOCKED != 0 {
                        locked += 1;
                    }
                }
            })?;
            self.children.check_alive(&self.logs).context("a process of the stack failed to start")?;
            if self.started.elapsed() > node::process::CONNECT_TIMEOUT {
                bail!(
                    "the stack did not start within {} s ({} of 4 processes ready)",
                    node::process::CONNECT_TIMEOUT.as_secs(),
                    ready.len()
                );
            }
        }
        drop(on_status);
        Ok(Ready { fifo, locked, supervisor_fifo, normal })
    }

    /// The warm-up round, once every process has announced (so every process's publishers have
    /// sent their warm-ups): the supervisor's own publishers send theirs, the tick's last, and
    /// the supervisor waits until every process has drained its subscribers on that tick (Status
    /// flag WARMED), draining its own. Every subscriber has then taken a first delivery from
    /// every publisher it flies with, and maps no data segment in cycle 0 (measured before: a
    /// stage's first drains took 100-500 µs there, a missed cycle 0 at 2 kHz).
    fn warm_up(&mut self) -> Result<()> {
        connect(&self.node, &self.pubs.tick, &topic::TICK)?;
        connect(&self.node, &self.pubs.reference, &topic::REFERENCE)?;
        let supervisor = Source::Supervisor as u32;
        self.pubs.reference.warm_up(supervisor)?;
        self.pubs.fallback.warm_up(supervisor)?;
        self.pubs.tick.warm_up(supervisor)?;
        let startup = Waiter::new()?;
        let on_status = startup.attach(&self.subs.status.sub)?;
        let mut warmed = Vec::new();
        let since = Instant::now();
        while warmed.len() < Role::ALL.len() {
            match startup.wait(Duration::from_millis(200))? {
                Wake::Terminate => bail!("terminated during start-up"),
                Wake::Timeout | Wake::Notified => {}
            }
            let subs = &self.subs;
            subs.status.drain(0, |s| {
                if s.is_announcement() && s.header.flags & msg::flags::WARMED != 0 && !warmed.contains(&s.header.source)
                {
                    warmed.push(s.header.source);
                }
            })?;
            subs.meas.drain(0, |_| {})?;
            subs.est.drain(0, |_| {})?;
            subs.sp.drain(0, |_| {})?;
            subs.cmd.drain(0, |_| {})?;
            subs.truth.drain(0, |_| {})?;
            self.children.check_alive(&self.logs).context("a process of the stack failed in its warm-up")?;
            if since.elapsed() > node::process::CONNECT_TIMEOUT {
                let silent: Vec<&str> =
                    Role::ALL.iter().filter(|r| !warmed.contains(&(r.source() as u32))).map(|r| r.name()).collect();
                bail!(
                    "the stack did not start: {} did not drain its warm-ups within {} s of the warm-up tick \
                     (its log in {} says where it waits)",
                    silent.join(", "),
                    node::process::CONNECT_TIMEOUT.as_secs(),
                    self.logs.display()
                );
            }
        }
        drop(on_status);
        // From here on the statuses are drained when the supervisor wakes on the cycle's
        // measurement or truth: a listener would cost every stage a notification (a sendto and
        // the supervisor's recvfrom) per cycle for a wake nobody waits on.
        self.subs.status.sub.silence();
        Ok(())
    }
}

/// How far cycle k is.
enum Completion {
    /// Recorded with what there is (every message, or what a realtime schedule let through).
    Settled,
    /// Realtime: its ground truth never came while later ones did (a gap in the log).
    Lost,
    /// Its messages are still coming.
    Waiting,
}

/// The flight of a started stack: the cycles' state between the phases.
struct Flight<'a> {
    opts: &'a StackOptions,
    cfg: &'a SimConfig,
    mission: Mission,
    rec: Recorder,
    recovery: Option<crate::recovery::Recovery>,
    children: Children,
    logs: PathBuf,
    ready: Ready,
    realtime: bool,
    cycles: u64,
    /// Realtime: wake at least every two periods (a dead plant sends nothing to wake on).
    idle: Duration,
    lat: Latencies,
    truth_hop: Histogram<u64>,
    seen: [Seen; 4],
    /// The messages of the cycles in flight, and the references sent.
    pending: CycleWindow<Collect>,
    sent: CycleWindow<msg::Reference>,
    /// The wake that sent each reference (the evidence of a late one), and the latest wake.
    sent_by: CycleWindow<SupervisorWake>,
    wake: SupervisorWake,
    /// The newest reference sent, and the newest the mission has decided (realtime: up to
    /// [`reference_lookahead`] behind it; lockstep: the same).
    last_sent: u64,
    decided: u64,
    /// The messages of the last recorded cycle (what a realtime stage skipped is held from it).
    held: CycleMsgs,
    kernel_start: Vec<(String, u32, ProcCounters)>,
    t0: Instant,
    flown: u64,
    deadline_misses: u64,
    stale_cycles: u64,
    lost_cycles: u64,
    first_miss_cycle: Option<u64>,
    /// Realtime: every miss attributed, from the cycle's messages and the witness.
    misses: crate::attribution::Misses,
    witness: Option<crate::attribution::Witness>,
    /// Each stage's latest window, and each process's latest injected span [ns] (from, to).
    last_windows: [Option<crate::attribution::LastWindow>; 3],
    injected: [Option<(u64, u64, u64)>; 4],
    /// [ns] the plant's wake lateness at the last recorded cycle's end (the next one's start).
    last_lateness_ns: u64,
    /// [ns] the plant's step CPU time in its GroundTruth of the cycle before (0: none reported).
    last_step_cpu_ns: Option<u64>,
}

impl<'a> Flight<'a> {
    #[allow(clippy::too_many_arguments)]
    fn new(
        opts: &'a StackOptions,
        cfg: &'a SimConfig,
        mission: Mission,
        rec: Recorder,
        recovery: Option<crate::recovery::Recovery>,
        children: Children,
        logs: PathBuf,
        ready: Ready,
    ) -> Self {
        let lat = Latencies::default();
        let idle = opts
            .realtime_hz
            .map_or(Duration::from_millis(50), |hz| Duration::from_secs_f64(2.0 / hz).min(Duration::from_millis(50)));
        let cycles = mission.cycles();
        Self {
            opts,
            cfg,
            mission,
            rec,
            recovery,
            children,
            logs,
            ready,
            realtime: opts.realtime_hz.is_some(),
            cycles,
            idle,
            lat,
            truth_hop: flight::latency::histogram_ns(),
            seen: [Seen::default(); 4],
            pending: CycleWindow::new(),
            sent: CycleWindow::new(),
            sent_by: CycleWindow::new(),
            wake: SupervisorWake::default(),
            last_sent: 0,
            decided: 0,
            held: placeholder(&Collect::default()),
            kernel_start: Vec::new(),
            t0: Instant::now(),
            flown: 0,
            deadline_misses: 0,
            stale_cycles: 0,
            lost_cycles: 0,
            first_miss_cycle: None,
            misses: crate::attribution::Misses::default(),
            witness: None,
            last_windows: [None; 3],
            injected: [None; 4],
            last_lateness_ns: 0,
            last_step_cpu_ns: None,
        }
    }

    /// Starts the flight: the recovery ladder's clock, the supervisor's memory lock and the
    /// witness on every one of `cores` (realtime), and the first reference, which starts the
    /// plant's clock.
    fn begin(&mut self, pubs: &mut Pubs, cores: &[usize]) -> Result<()> {
        if let Some(r) = &mut self.recovery {
            r.start();
        }
        // Realtime: the supervisor's pages stay in RAM too, everything the cycles use being allocated
        // by now (the log's rows reserved, the cycle windows and histograms built), and before the
        // first reference starts the plant's clock.
        self.ready.normal.1 = self.realtime && self.opts.fifo && node::rt::lock_memory("supervisor");
        self.kernel_start = kernel_snapshot(&self.children);
        if let (Some(hz), true) = (self.opts.realtime_hz, self.opts.witness) {
            // The witness on every core, before the first reference starts the plant's clock.
            self.witness = Some(crate::attribution::Witness::start(cores, (1e9 / hz).round() as u64, self.opts.fifo));
        }
        self.t0 = Instant::now();
        let first = self.mission.reference(0)?;
        pubs.reference.send(first)?;
        self.sent.insert(0, first);
        Ok(())
    }

    /// Issue references. Pipelined: once measurement j is in, the mission decides cycle j + 1 and
    /// its reference goes out while the controllers still work on cycle j (lockstep: the plant
    /// measures j + 1 only after it has applied command j; realtime: the reference must be there
    /// before the plant's next boundary, so it is issued as the measurements come, whatever the
    /// recording lags). It goes out on the newest measurement (one the plant dropped or lost must
    /// not stop the flight: realtime).
    ///
    /// Realtime, the references also go out [`reference_lookahead`] cycles ahead of the mission's
    /// decisions: a reference is a function of its cycle and of whether the vehicle has landed, so
    /// the stages hold the coming ones before the supervisor has seen the cycle before, and a
    /// supervisor the kernel runs late no longer delays the chain. When a decision lands the
    /// vehicle, the references already sent ahead go out again, disarmed, at the moment the
    /// pipelined schedule would have sent the first of them (and a stage steps on the newest of
    /// its cycle's references): the flight equals lockstep's up to the first miss.
    fn issue_references(&mut self, pubs: &mut Pubs) -> Result<()> {
        // (Realtime: a truth of cycle j means the plant has measured j + 1, valid or not. Not in
        // lockstep: there the plant measures j + 1 on its reference.)
        let realtime = self.realtime;
        let newest = self
            .pending
            .iter()
            .filter_map(|(j, c)| match (c.meas.is_some(), c.truth.is_some()) {
                (_, true) if realtime => Some(j + 1),
                (true, _) => Some(j),
                _ => None,
            })
            .max();
        while newest.is_some_and(|j| self.decided <= j) && self.decided + 1 < self.cycles {
            let last = self.decided;
            let landed = self.mission.landed();
            if let (Some(m), Some(r)) = (self.pending.get(last).and_then(|c| c.meas), self.sent.get(last)) {
                self.mission.observe(&m, r);
            }
            self.decided += 1;
            if self.mission.landed() != landed && self.last_sent >= self.decided {
                // Sent ahead while armed: again, as decided now.
                for j in self.decided..=self.last_sent {
                    self.send_reference(pubs, j)?;
                }
            }
            if self.last_sent < self.decided {
                self.send_reference(pubs, self.decided)?;
            }
        }
        // One more ahead per wake: the lookahead fills over the first cycles (and after a stall)
        // instead of in a burst that every stage would copy and record at once.
        let ahead = self.opts.realtime_hz.map_or(0, reference_lookahead);
        if newest.is_some() && self.last_sent < self.decided + ahead && self.last_sent + 1 < self.cycles {
            self.send_reference(pubs, self.last_sent + 1)?;
        }
        Ok(())
    }

    /// Sends the reference of cycle `j` as the mission has it now, and keeps its copy with the
    /// wake that sent it.
    fn send_reference(&mut self, pubs: &mut Pubs, j: u64) -> Result<()> {
        let n = self.mission.reference(j)?;
        node::inject::pause(self.cfg.inject.transport_delay(node::inject::Topic::Reference));
        pubs.reference.send(n)?;
        self.last_sent = self.last_sent.max(j);
        // (The copy kept remembers when it went out: the evidence of a late reference.)
        let n = msg::Reference { header: msg::Header { publish_ns: msg::monotonic_ns(), ..n.header }, ..n };
        self.sent.insert(j, n);
        self.sent_by.insert(j, self.wake);
        Ok(())
    }

    /// The completion rule of the schedule for cycle k: lockstep, every message of the cycle is
    /// in; realtime, also the plant's truth of k with a truth of k + 2 (a stage that fell behind
    /// skipped to the newest data, so some messages of k never come), and lost when no truth of k
    /// came while one of k + 4 did. Never before the mission has decided the reference of k + 1 (or k
    /// is the last).
    fn completion(&mut self, k: u64) -> Completion {
        // (Decided, not only sent: a reference sent ahead may still change at a landing.)
        let issued = self.decided > k || self.decided + 1 == self.cycles;
        if !issued {
            self.pending.entry(k);
            return Completion::Waiting;
        }
        if self.pending.entry(k).complete() {
            return Completion::Settled;
        }
        if !self.realtime {
            return Completion::Waiting;
        }
        let truth_after = |n: u64| self.pending.iter().any(|(j, l)| j >= k + n && l.truth.is_some());
        let has_truth = self.pending.get(k).is_some_and(|c| c.truth.is_some());
        if has_truth && truth_after(2) {
            Completion::Settled
        } else if !has_truth && truth_after(4) {
            Completion::Lost
        } else {
            Completion::Waiting
        }
    }

    /// Collect: drains every topic once (after a wake) into the cycles in flight (k and the
    /// cycles already started: lockstep k + 1 at most; realtime, the plant does not wait for the
    /// supervisor), and runs the recovery ladder on what came. Returns whether the plant flagged
    /// its state as diverged.
    fn collect(&mut self, k: u64, subs: &Subs, pubs: &mut Pubs) -> Result<bool> {
        let slot = |h: &msg::Header| (h.cycle >= k && h.cycle < k + 256).then_some(h.cycle);
        let Self {
            recovery,
            children,
            pending,
            sent,
            sent_by,
            mission,
            truth_hop,
            seen,
            last_sent,
            wake,
            injected,
            misses,
            opts,
            ..
        } = self;
        let period_ns = period_ns(opts.realtime_hz);
        // The fallback answers the newest measurement of the wake, once the truths are in
        // (its command starts from the one the plant applied the cycle before).
        let mut newest_meas: Option<msg::Measurement> = None;
        subs.meas.drain(k, |m| {
            if let Some(r) = recovery.as_mut() {
                r.observe_measurement(m, &mut *children);
            }
            wake.first_input_ns = wake.first_input_ns.min(m.header.publish_ns);
            if newest_meas.is_none_or(|n| n.header.cycle < m.header.cycle) {
                newest_meas = Some(*m);
            }
            if let Some(c) = slot(&m.header) {
                pending.entry(c).meas.get_or_insert(*m);
            }
        })?;
        subs.est.drain(k, |m| {
            if let Some(r) = recovery.as_mut() {
                r.on_estimate(m);
            }
            if let Some(c) = slot(&m.header) {
                pending.entry(c).est.get_or_insert(*m);
            }
        })?;
        subs.sp.drain(k, |m| {
            if let Some(r) = recovery.as_mut() {
                r.on_setpoint(m);
            }
            if let Some(c) = slot(&m.header) {
                pending.entry(c).sp.get_or_insert(*m);
            }
        })?;
        subs.cmd.drain(k, |m| {
            if let Some(c) = slot(&m.header) {
                // The fallback's command is the one the plant applies.
                let e = pending.entry(c);
                if e.cmd.is_none() || node::process::is_fallback(m) {
                    e.cmd = Some(*m);
                }
            }
        })?;
        // Status before truth: a stage's Status of cycle k is in before the plant's truth of k.
        let (mut resend, mut stage_up) = (None, false);
        subs.status.drain(k, |s| {
            if let Some(r) = recovery.as_mut() {
                resend = resend.or(r.on_status(s));
            }
            // (A stage announcing itself in flight is a restarted one.)
            stage_up |= s.is_announcement() && s.header.source != Source::Plant as u32;
            // A stage that slept an injection publishes nothing until it wakes: its cycle and the
            // ones after may have been judged already, and are judged again on its span.
            let stage = [Source::Estimator, Source::MpcOuter, Source::MpcInner]
                .iter()
                .position(|x| *x as u32 == s.header.source);
            if let Some(i) = stage.filter(|_| s.header.flags & msg::flags::INJECTED != 0 && !s.is_announcement()) {
                let t = crate::attribution::StageTiming::of(s);
                let span = (t.received_ns, s.header.publish_ns.saturating_add(s.held_back_ns), s.header.cycle);
                if injected[1 + i].is_none_or(|(_, end, _)| end < span.1) {
                    injected[1 + i] = Some(span);
                }
                let name = ["estimator", "mpc-outer", "mpc-inner"][i];
                misses.rejudge_injected(name, span.2, span.0, span.1, period_ns);
            }
            let Some(c) = slot(&s.header).filter(|_| !s.is_announcement()) else { return };
            let c = pending.entry(c);
            match s.header.source {
                x if x == Source::MpcOuter as u32 => c.outer = Some(*s),
                x if x == Source::MpcInner as u32 => c.inner = Some(*s),
                x if x == Source::Estimator as u32 => {
                    c.est_status = Some(*s);
                }
                _ => {}
            }
        })?;
        let mut diverged = false;
        subs.truth.drain(k, |m| {
            // The plant flags a state that diverged (and sends a placeholder that validates).
            diverged |= m.header.flags & msg::flags::DIVERGED != 0 && m.header.source == Source::Plant as u32;
            if diverged {
                return;
            }
            if let Some(r) = recovery.as_mut() {
                r.on_truth(m, &mut *children);
            }
            wake.first_input_ns = wake.first_input_ns.min(m.header.publish_ns);
            let _ = truth_hop.record(msg::monotonic_ns().saturating_sub(m.header.publish_ns).max(1));
            if let Some(c) = slot(&m.header) {
                pending.entry(c).truth.get_or_insert(*m);
            }
        })?;
        if let (Some(r), Some(m)) = (recovery.as_ref(), newest_meas) {
            // The plant sent its truth of cycle k - 1 before its measurement of k: drained
            // after the measurements, the truths have it. It follows the mission's reference.
            let follow = sent.get(m.header.cycle).map(|r| r.now);
            if let Some(fb) = r.fallback_command(&m, follow.as_ref()) {
                pubs.fallback.send(fb).context("sending the fallback's command")?;
            }
        }
        if let Some(r) = recovery.as_mut() {
            // A restarted plant goes on at cycle j: it needs that cycle's reference.
            if let Some(j) = resend {
                let rj = match sent.get(j) {
                    Some(rj) => *rj,
                    None => mission.reference(j)?,
                };
                pubs.reference.send(rj)?;
                sent.insert(j, rj);
                // (Its evidence is this wake now, not the one that first sent it.)
                sent_by.insert(j, *wake);
                *last_sent = (*last_sent).max(j);
            }
            // A restarted stage missed the references sent ahead before it was connected: they go
            // out again (the others' copies are the same references).
            if stage_up {
                for j in k..=*last_sent {
                    if let Some(rj) = sent.get(j).copied() {
                        pubs.reference.send(rj)?;
                    }
                }
            }
            let outputs =
                [subs.meas.sub.rejects(), subs.est.sub.rejects(), subs.sp.sub.rejects(), subs.cmd.sub.rejects()];
            for (role, (now, before)) in Role::ALL.into_iter().zip(outputs.iter().zip(seen.iter_mut())) {
                let (gaps, bad) = (now.gaps > before.gaps, now.not_finite + now.out_of_range > before.rejects);
                if gaps || bad {
                    r.on_anomaly(role, gaps, bad);
                }
                *before = Seen { gaps: now.gaps, rejects: now.not_finite + now.out_of_range };
            }
            r.poll(&mut *children)?;
        }
        Ok(diverged)
    }

    /// Complete a cycle: takes cycle k's messages; a message a realtime stage skipped is held from
    /// the cycle before (lockstep: all are there).
    fn complete(&mut self, k: u64) -> (Collect, CycleMsgs, msg::GroundTruth) {
        let c = self.pending.remove(k).expect("collected");
        self.flown += 1;
        if !c.complete() {
            self.stale_cycles += 1;
        }
        let t = c.truth.expect("the plant's truth of every cycle");
        let held = self.held;
        let msgs = CycleMsgs {
            estimate: c.est.unwrap_or(held.estimate),
            setpoint: c.sp.unwrap_or(held.setpoint),
            cmd: c.cmd.unwrap_or(held.cmd),
            outer: c.outer.unwrap_or(held.outer),
            inner: c.inner.unwrap_or(held.inner),
        };
        self.held = msgs;
        (c, msgs, t)
    }

    /// Record: the cycle's latencies and deadline miss, and its row of the flight log; false when
    /// the flight diverged.
    fn record(&mut self, k: u64, c: &Collect, msgs: &CycleMsgs, t: &msg::GroundTruth) -> bool {
        let lat = &mut self.lat;
        let (a, so, si) = (msgs.cmd, msgs.outer, msgs.inner);
        if t.header.flags & (msg::flags::HELD | msg::flags::FALLBACK) == 0 && c.cmd.is_some() {
            lat.record(Metric::HopActuatorCmd, t.cmd_received_ns.saturating_sub(a.header.publish_ns));
            let e2e = t.cmd_received_ns.saturating_sub(a.header.origin_ns);
            lat.record(Metric::E2e, e2e);
            if c.complete() {
                // What the bus and the scheduler add: e2e less the three stages' compute.
                let compute = c.est_status.map_or(0, |e| e.compute_ns)
                    + if so.solved == 1 { so.compute_ns } else { 0 }
                    + si.compute_ns;
                lat.record(Metric::E2eTransport, e2e.saturating_sub(compute));
            }
        }
        if c.outer.is_some() {
            lat.record(Metric::HopStateEstimate, so.input_latency_ns);
            if so.solved == 1 {
                lat.record(Metric::StageMpcOuter, so.compute_ns);
            }
        }
        if c.inner.is_some() {
            lat.record(Metric::HopAttitudeSetpoint, si.input_latency_ns);
            lat.record(Metric::StageMpcInner, si.compute_ns);
        }
        if let Some(e) = c.est_status {
            lat.record(Metric::HopMeasurement, e.input_latency_ns);
            lat.record(Metric::StageEstimator, e.compute_ns);
        }
        if self.realtime {
            lat.record(Metric::PlantLateness, t.lateness_ns);
        }
        if t.header.flags & msg::flags::HELD != 0 {
            self.deadline_misses += 1;
            self.first_miss_cycle = self.first_miss_cycle.or(Some(k));
            let a = self.attribute(k, c, t);
            self.misses.push(a);
        }
        if self.realtime {
            self.after_cycle(k, c, t);
        }
        let r = self.sent.remove(k).expect("sent");
        self.rec.record(&r, msgs, Some(t))
    }

    /// Why cycle k missed its deadline ([`crate::attribution`]).
    fn attribute(&self, k: u64, c: &Collect, t: &msg::GroundTruth) -> crate::attribution::Miss {
        use crate::attribution::{CycleTiming, FaultNote, NoGaps, StageTiming, assess};
        let period_ns = period_ns(self.opts.realtime_hz);
        let timing = CycleTiming {
            cycle: k,
            period_ns,
            deadline_ns: t.deadline_ns,
            plant_lateness_ns: self.last_lateness_ns,
            plant_step_cpu_ns: self.last_step_cpu_ns,
            measurement: c.meas.map(|m| (m.header.publish_ns, m.header.flags & msg::flags::INJECTED != 0)),
            stages: [c.est_status, c.outer, c.inner].map(|s| s.as_ref().map(StageTiming::of)),
            cmd_publish_ns: c.cmd.filter(|m| !node::process::is_fallback(m)).map(|m| m.header.publish_ns),
            outputs: [
                c.est.map(|m| m.header.publish_ns),
                c.sp.map(|m| m.header.publish_ns),
                c.cmd.filter(|m| !node::process::is_fallback(m)).map(|m| m.header.publish_ns),
            ],
            reference_ns: self.sent.get(k).map(|r| r.header.publish_ns).filter(|t| *t > 0),
            reference_wake: self.sent_by.get(k).copied().filter(|w| w.woke_ns > 0),
            // (Read from /proc only for a stage that published nothing: the evidence it needs.)
            stopped: [(Role::Estimator, c.est_status), (Role::MpcOuter, c.outer), (Role::MpcInner, c.inner)]
                .map(|(r, s)| s.is_none() && self.children.stopped(r)),
        };
        let (from, to) = (t.deadline_ns.saturating_sub(period_ns), t.deadline_ns);
        let names = ["plant", "estimator", "mpc-outer", "mpc-inner"];
        let fault = self
            .injected
            .iter()
            .zip(names)
            .find_map(|(span, process)| {
                span.filter(|(a, b, _)| *b > from && *a < to).map(|(_, b, j)| FaultNote::Span {
                    process,
                    cycle: j,
                    into_ns: b.saturating_sub(from),
                })
            })
            .or_else(|| self.recovery.as_ref().and_then(|r| r.fault_acting(from, to)).map(FaultNote::Plan));
        let p = self.opts.pin;
        let cores = [
            p.core_of(Role::Plant),
            p.core_of(Role::Estimator),
            p.core_of(Role::MpcOuter),
            p.core_of(Role::MpcInner),
            p.supervisor,
        ];
        match &self.witness {
            Some(w) => assess(&timing, cores, w, fault, &self.last_windows),
            None => assess(&timing, cores, &NoGaps, fault, &self.last_windows),
        }
    }

    /// After cycle k is recorded (realtime): each stage's latest window, the plant's latest
    /// injected span (the stages' are kept as their statuses come), and the plant's lateness at
    /// the cycle's end.
    fn after_cycle(&mut self, k: u64, c: &Collect, t: &msg::GroundTruth) {
        use crate::attribution::{LastWindow, StageTiming};
        for (i, s) in [c.est_status, c.outer, c.inner].into_iter().enumerate() {
            if let Some(s) = s {
                let timing = StageTiming::of(&s);
                // (A stage's injected span is kept as its status comes: `collect`.)
                self.last_windows[i] = Some(LastWindow { cycle: k, timing });
            }
        }
        if let Some(m) = c.meas.filter(|m| m.header.flags & msg::flags::INJECTED != 0) {
            let period_ns = period_ns(self.opts.realtime_hz);
            self.injected[0] = Some((t.deadline_ns.saturating_sub(period_ns), m.header.publish_ns, k));
        }
        self.last_lateness_ns = t.lateness_ns;
        self.last_step_cpu_ns = (t.step_cpu_ns > 0).then_some(t.step_cpu_ns);
    }

    /// Finish: the shutdown tick, the processes' exits, stack.json, latency.json, events.csv and
    /// the files of `sim`.
    fn finish(
        mut self,
        mut pubs: Pubs,
        subs: &Subs,
        attached: impl Sized,
        startup_s: f64,
        processes: usize,
    ) -> Result<(SimResult, StackReport)> {
        let opts = self.opts;
        let wall_s = self.t0.elapsed().as_secs_f64();
        let kernel = kernel_counters(&self.kernel_start, &kernel_snapshot(&self.children));
        // Shutdown: every role leaves its loop on this tick and drops its ports.
        pubs.tick.send(self.mission.shutdown_tick(self.mission.cycles()))?;
        let exits = self.children.reap(Duration::from_secs(5));
        drop(attached);
        // A recording that cannot be joined costs the recording, never the flight's own results.
        let recording = match opts.record {
            true => match join_recording(&opts.out) {
                Ok(r) => Some(r),
                Err(e) => {
                    tracing::warn!("the flight recording was not joined ({e:#}); the per-process files stay in rec/");
                    None
                }
            },
            false => None,
        };
        let lat = &mut self.lat;
        lat.set(Metric::HopGroundTruth, self.truth_hop.clone());
        let hops: BTreeMap<String, Percentiles> = lat
            .named()
            .into_iter()
            .filter_map(|(n, h)| n.strip_prefix("hop.").map(|t| (t.to_owned(), Percentiles::of(h))))
            .collect();
        let mut topics = BTreeMap::new();
        topics.insert("measurement".to_owned(), subs.meas.report());
        topics.insert("state_estimate".to_owned(), subs.est.report());
        topics.insert("attitude_setpoint".to_owned(), subs.sp.report());
        topics.insert("actuator_cmd".to_owned(), subs.cmd.report());
        topics.insert("ground_truth".to_owned(), subs.truth.report());
        topics.insert("status".to_owned(), subs.status.report());
        let flown = self.flown;
        let report = StackReport {
            run_id: opts.run_id.clone(),
            pin: opts.pin,
            cycles: flown,
            wall_s,
            cycles_per_s: flown as f64 / wall_s.max(1e-9),
            startup_s,
            hops,
            e2e: lat.percentiles(Metric::E2e),
            schedule: match opts.realtime_hz {
                Some(hz) => format!("realtime at {hz} Hz"),
                None => "lockstep".into(),
            },
            deadline_misses: self.deadline_misses,
            stale_cycles: self.stale_cycles,
            first_miss_cycle: self.first_miss_cycle,
            miss_causes: if self.realtime { self.misses.by_cause() } else { BTreeMap::new() },
            stack_attributed_misses: self.misses.stack_attributed(),
            sched_fifo_processes: self.ready.fifo + usize::from(self.ready.supervisor_fifo),
            memory_locked_processes: self.ready.locked + usize::from(self.ready.normal.1),
            topics,
            processes,
            process_exe: opts.exe.display().to_string(),
            exits,
            kernel,
            recording,
        };
        let failed: Vec<String> = report
            .exits
            .iter()
            .filter(|(_, s)| s.as_str() != "exit status: 0")
            .map(|(r, s)| format!("{r}: {s}"))
            .collect();
        if !failed.is_empty() {
            bail!(
                "processes of the stack did not exit cleanly: {} (logs in {})",
                failed.join(", "),
                self.logs.display()
            );
        }
        let mut result = SimResult { loop_wall_s: wall_s, ..self.rec.finish()? };
        if let Some(r) = &self.recovery {
            result.summary.faults = Some(r.records());
            result.summary.recovery = Some(RecoverySummary {
                fallback_engagements: r.fallback_engagements,
                fallback_cycles: r.fallback_cycles,
                restarts: r.restarts,
                late_cycles: r.late_cycles,
                lost_cycles: self.lost_cycles,
                deadline_misses: self.deadline_misses,
            });
            r.write_events(&opts.out)?;
        }
        result.write(&opts.out)?;
        std::fs::write(opts.out.join("stack.json"), report.to_json()?).context("writing stack.json")?;
        let rate_hz = opts.realtime_hz.unwrap_or(report.cycles_per_s);
        let witness = self.witness.as_mut().map(|w| w.finish());
        self.lat.write_hgrm(&opts.out)?;
        let mut lat = crate::latency::LatencyReport::of(
            &self.lat,
            &report.schedule,
            rate_hz,
            flown,
            self.deadline_misses,
            self.stale_cycles,
        );
        if self.realtime {
            // (The misses' words are written now, from the numbers kept at each miss.)
            let plan = |i: usize| {
                self.recovery.as_ref().map_or_else(|| format!("entry {i} of the fault plan"), |r| r.describe_fault(i))
            };
            lat.misses = Some(self.misses.report(&plan));
            lat.witness = Some(witness);
        }
        lat.write(&opts.out)?;
        self.lat.figures(&opts.out)?;
        Ok((result, report))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn references_go_out_at_least_four_cycles_and_eight_ms_ahead_within_the_stages_slots() {
        assert_eq!(reference_lookahead(100.0), 4);
        assert_eq!(reference_lookahead(500.0), 4);
        assert_eq!(reference_lookahead(1000.0), 8);
        assert_eq!(reference_lookahead(2000.0), 16);
        let cap = (node::stage::REFERENCE_SLOTS - 3) as u64;
        assert_eq!(reference_lookahead(16_000.0), cap);
        assert!(cap >= REFERENCE_LOOKAHEAD);
    }
}
