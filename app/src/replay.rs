//! `dfuav-stack replay RUN_DIR`: feeds each recorded stage process (estimator, mpc-outer,
//! mpc-inner; every incarnation, a restarted one from what it resumed from) exactly the inputs it
//! consumed, in the order it consumed them (`flight.mcap`, docs/stack.md "Flight recorder"), and
//! checks every output bit for bit against the recording. With another run file (`--config`) it
//! shows how the same inputs would have been answered.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result, bail};
use bus::msg;
use bus::schema::{Recordable, first_difference};
use flightrec::{Entry, Recording};

use node::resume::Resume;
use node::role::Role;
use runfile::SimConfig;

/// Fields of a Status that are measurements of the run, not results of the stage.
const STATUS_TIMING: [&str; 6] = ["compute_ns", "input_latency_ns", "rejects", "window_ns", "cpu_ns", "held_back_ns"];

/// A recorded Status against the replayed one: the times and the injection flag are the run's
/// (what the machine and the fault plan did), the rest the stage's.
fn check_status(r: &mut StageReplay, e: &Entry, replayed: &mut msg::Status) -> Result<()> {
    let recorded = decode::<msg::Status>(e)?;
    replayed.header.flags |= recorded.header.flags & msg::flags::INJECTED;
    if replayed.solved == 1 {
        r.solves.insert(recorded.header.cycle, (recorded.compute_ns, replayed.compute_ns));
    }
    if recorded.cpu_ns > 0 {
        r.windows.insert(recorded.header.cycle, (recorded.cpu_ns, recorded.window_ns, recorded.compute_ns));
    }
    check(r, e, &recorded, replayed, &STATUS_TIMING);
    Ok(())
}

/// Where a replayed stage first answered differently.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Divergence {
    /// The cycle of the output.
    pub cycle: u64,
    /// The output's channel.
    pub channel: String,
    /// The field (with its element index).
    pub field: String,
    /// The recorded value.
    pub recorded: String,
    /// The replayed value.
    pub replayed: String,
}

/// The replay of one stage process incarnation.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct StageReplay {
    /// The process.
    pub process: String,
    /// Its incarnation (0 the first start, then one per restart).
    pub incarnation: u32,
    /// Inputs fed.
    pub inputs: u64,
    /// Outputs compared.
    pub outputs: u64,
    /// Outputs that differ.
    pub diverged: u64,
    /// The first that differs.
    pub first: Option<Divergence>,
    /// Records the recording lacks (the replay stops at the first gap: the stage's state would
    /// miss an input).
    pub lost: u64,
    /// It resumed from a restart's state.
    pub resumed: bool,
    /// [ns] per cycle the stage solved: (the recorded solve's wall time, the replayed one's).
    #[serde(skip)]
    pub solves: BTreeMap<u64, (u64, u64)>,
    /// [ns] per cycle of a realtime recording: the window's thread CPU time, its wall time and the
    /// solve's wall time, as the run recorded them.
    #[serde(skip)]
    pub windows: BTreeMap<u64, (u64, u64, u64)>,
}

/// Which stages `replay` runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ReplayStage {
    /// The estimator.
    Estimator,
    /// The position loop.
    MpcOuter,
    /// The attitude loop.
    MpcInner,
    /// All three.
    All,
}

impl ReplayStage {
    fn role(self) -> Option<Role> {
        match self {
            ReplayStage::Estimator => Some(Role::Estimator),
            ReplayStage::MpcOuter => Some(Role::MpcOuter),
            ReplayStage::MpcInner => Some(Role::MpcInner),
            ReplayStage::All => None,
        }
    }
}

/// Replays the stages `stage` of `run_dir` with the run's own run file, or `config` instead.
pub fn replay(run_dir: &Path, stage: ReplayStage, config: Option<&Path>) -> Result<Vec<StageReplay>> {
    let (recording, cfg) = open(run_dir, config)?;
    replay_recording(&recording, &cfg, stage)
}

/// A run directory's recording and run file (its own, or `config` instead).
fn open(run_dir: &Path, config: Option<&Path>) -> Result<(Recording, SimConfig)> {
    let file = run_dir.join("flight.mcap");
    if !file.exists() {
        bail!(
            "{} has no flight.mcap: replay needs a run of `dfuav-stack run` with the recorder on (the default; not --no-record)",
            run_dir.display()
        );
    }
    let config = config.map(Path::to_path_buf).unwrap_or_else(|| run_dir.join("config.toml"));
    let cfg = SimConfig::from_toml_file(&config)?;
    Ok((Recording::read(&file)?, cfg))
}

/// Replays the stages `stage` of a read recording with run file `cfg`.
fn replay_recording(recording: &Recording, cfg: &SimConfig, stage: ReplayStage) -> Result<Vec<StageReplay>> {
    let role = stage.role();
    let v = dfuav::Vehicle::new(cfg.vehicle.clone()).context("nominal vehicle")?;
    let resumes: BTreeMap<(String, u32), Resume> = recording
        .metadata
        .iter()
        .filter(|(name, _)| name == "resume")
        .filter_map(|(_, m)| {
            let key = (m.get("process")?.clone(), m.get("incarnation")?.parse().ok()?);
            Some(serde_json::from_str(m.get("json")?).map(|r| (key, r)))
        })
        .collect::<Result<_, _>>()
        .context("a resume record of the recording")?;
    let mut groups: BTreeMap<(usize, u32), (String, Vec<&Entry>)> = BTreeMap::new();
    for e in &recording.entries {
        let Some(pos) = [Role::Estimator, Role::MpcOuter, Role::MpcInner].iter().position(|r| r.name() == e.process)
        else {
            continue;
        };
        if role.is_some_and(|r| r.name() != e.process) {
            continue;
        }
        groups.entry((pos, e.incarnation)).or_insert_with(|| (e.process.clone(), Vec::new())).1.push(e);
    }
    let mut out = Vec::new();
    for ((_, incarnation), (process, entries)) in groups {
        let resume = resumes.get(&(process.clone(), incarnation));
        let mut r = StageReplay {
            process: process.clone(),
            incarnation,
            inputs: 0,
            outputs: 0,
            diverged: 0,
            first: None,
            lost: 0,
            resumed: resume.is_some(),
            solves: BTreeMap::new(),
            windows: BTreeMap::new(),
        };
        let entries = complete_prefix(&entries, &mut r);
        match process.as_str() {
            "estimator" => replay_estimator(cfg, &v, resume, entries, &mut r)?,
            "mpc-outer" => replay_outer(cfg, &v, entries, &mut r)?,
            _ => replay_inner(cfg, &v, entries, &mut r)?,
        }
        out.push(r);
    }
    Ok(out)
}

/// The entries up to the first gap in the sequence numbers; the records lost are counted.
fn complete_prefix<'a>(entries: &'a [&'a Entry], r: &mut StageReplay) -> &'a [&'a Entry] {
    let first_seq = entries.first().map_or(0, |e| e.sequence);
    let end = entries
        .iter()
        .enumerate()
        .position(|(i, e)| u64::from(e.sequence) != u64::from(first_seq) + i as u64)
        .unwrap_or(entries.len());
    if end < entries.len() {
        let last = entries.last().map_or(0, |e| e.sequence);
        r.lost = u64::from(last) + 1 - u64::from(first_seq) - entries.len() as u64;
    }
    &entries[..end]
}

fn decode<T: Recordable>(e: &Entry) -> Result<T> {
    e.decode::<T>().with_context(|| format!("{} (record {})", e.topic, e.sequence))
}

/// Compares a replayed output with the recorded one.
fn check<T: Recordable>(r: &mut StageReplay, e: &Entry, recorded: &T, replayed: &T, ignore: &[&str]) {
    r.outputs += 1;
    if let Some(d) = first_difference(recorded, replayed, ignore) {
        r.diverged += 1;
        r.first.get_or_insert(Divergence {
            cycle: recorded.header().cycle,
            channel: e.topic.clone(),
            field: d.field,
            recorded: d.a,
            replayed: d.b,
        });
    }
}

/// Where in its topic an entry is: `in/<topic>` or `out/<topic>`.
fn direction_topic(e: &Entry) -> &str {
    e.topic.splitn(3, '/').nth(2).unwrap_or_default()
}

fn replay_estimator(
    cfg: &SimConfig,
    v: &dfuav::Vehicle,
    resume: Option<&Resume>,
    entries: &[&Entry],
    r: &mut StageReplay,
) -> Result<()> {
    let mut stage = cfg.tuning().estimator_stage(v, cfg.schedule_mode())?;
    if let Some((d, mass)) = resume.and_then(|x| x.disturbance.map(|d| (d, x.mass_kg))) {
        stage.resume(&d, mass);
    }
    let (mut m, mut rf) = (None::<msg::Measurement>, None::<msg::Reference>);
    for e in entries {
        match direction_topic(e) {
            "in/actuator_cmd" => {
                stage.on_command(&decode::<msg::ActuatorCmd>(e)?);
                r.inputs += 1;
            }
            "in/measurement" => (m, r.inputs) = (Some(decode(e)?), r.inputs + 1),
            "in/reference" => (rf, r.inputs) = (Some(decode(e)?), r.inputs + 1),
            "out/state_estimate" => {
                let (Some(m), Some(rf)) = (&m, &rf) else { bail!("{}: an estimate before its inputs", e.topic) };
                let got = stage.step(m, rf);
                check(r, e, &decode::<msg::StateEstimate>(e)?, &got, &[]);
            }
            _ => {}
        }
    }
    Ok(())
}

fn replay_outer(cfg: &SimConfig, v: &dfuav::Vehicle, entries: &[&Entry], r: &mut StageReplay) -> Result<()> {
    let mut stage = cfg.tuning().outer_stage(cfg.controller, v, cfg.schedule_mode())?;
    let (mut est, mut rf, mut status) = (None::<msg::StateEstimate>, None::<msg::Reference>, None::<msg::Status>);
    for e in entries {
        match direction_topic(e) {
            "in/actuator_cmd" => {
                stage.on_command(&decode::<msg::ActuatorCmd>(e)?);
                r.inputs += 1;
            }
            "in/state_estimate" => (est, r.inputs) = (Some(decode(e)?), r.inputs + 1),
            "in/reference" => (rf, r.inputs) = (Some(decode(e)?), r.inputs + 1),
            // What the plant applied instead of the cascade's command (fallback, hold).
            "in/ground_truth" => {
                stage.on_applied(&decode::<msg::GroundTruth>(e)?.applied);
                r.inputs += 1;
            }
            "out/attitude_setpoint" => {
                let (Some(est), Some(rf)) = (&est, &rf) else { bail!("{}: a setpoint before its inputs", e.topic) };
                let (sp, st) = stage.step(est, rf)?;
                status = Some(st);
                check(r, e, &decode::<msg::AttitudeSetpoint>(e)?, &sp, &[]);
            }
            "out/status" => {
                if let Some(mut st) = status.take() {
                    check_status(r, e, &mut st)?;
                }
            }
            _ => {}
        }
    }
    Ok(())
}

fn replay_inner(cfg: &SimConfig, v: &dfuav::Vehicle, entries: &[&Entry], r: &mut StageReplay) -> Result<()> {
    let mut stage = cfg.tuning().inner_stage(cfg.controller, v, cfg.schedule_mode())?;
    let (mut est, mut sp, mut rf, mut status) =
        (None::<msg::StateEstimate>, None::<msg::AttitudeSetpoint>, None::<msg::Reference>, None::<msg::Status>);
    for e in entries {
        match direction_topic(e) {
            "in/state_estimate" => (est, r.inputs) = (Some(decode(e)?), r.inputs + 1),
            "in/attitude_setpoint" => (sp, r.inputs) = (Some(decode(e)?), r.inputs + 1),
            "in/reference" => (rf, r.inputs) = (Some(decode(e)?), r.inputs + 1),
            // What the plant applied instead of the cascade's command (fallback, hold).
            "in/ground_truth" => {
                stage.on_applied(&decode::<msg::GroundTruth>(e)?.applied);
                r.inputs += 1;
            }
            "out/actuator_cmd" => {
                let (Some(est), Some(sp), Some(rf)) = (&est, &sp, &rf) else {
                    bail!("{}: a command before its inputs", e.topic)
                };
                let (cmd, st) = stage.step(est, sp, rf)?;
                status = Some(st);
                check(r, e, &decode::<msg::ActuatorCmd>(e)?, &cmd, &[]);
            }
            "out/status" => {
                if let Some(mut st) = status.take() {
                    check_status(r, e, &mut st)?;
                }
            }
            _ => {}
        }
    }
    Ok(())
}

/// Replays of each stage in [`check_misses`]: the least cost of the replays per cycle is kept,
/// so that a stall of the machine during one replay does not count against the stage.
pub const CHECK_REPLAYS: u32 = 3;

/// Checks the compute misses of a bench run (`run_dir/latency.json`, `misses.list[].work`) against
/// the same work replayed in-process from its recording
/// ([`supervisor::attribution::judge_replayed`]): a window whose solve the machine ran at least
/// twice as slowly as it runs, and whose work fits its share, is the machine's. Writes
/// `misses.replay_check` into latency.json and returns it (`None`: no compute miss of a stage, or
/// no recording).
pub fn check_misses(run_dir: &Path) -> Result<Option<supervisor::attribution::ReplayCheck>> {
    use supervisor::attribution::{Cause, REPLAY_RULE, ReplayCheck, ReplayedWork, judge_replayed};
    let mut lat = supervisor::latency::LatencyReport::read(&run_dir.join("latency.json"))?;
    let Some(misses) = lat.misses.as_mut() else { return Ok(None) };
    let stages: std::collections::BTreeSet<String> = misses
        .list
        .iter()
        .filter_map(|a| a.work.as_ref())
        .filter(|w| w.stage == "mpc-outer" || w.stage == "mpc-inner")
        .map(|w| w.stage.clone())
        .collect();
    if stages.is_empty() || !run_dir.join("flight.mcap").exists() {
        return Ok(None);
    }
    // Per stage and cycle: (the recorded solve, the least replayed solve) [ns].
    let mut solves: BTreeMap<(String, u64), (u64, u64)> = BTreeMap::new();
    let (recording, cfg) = open(run_dir, None)?;
    for stage in &stages {
        let which = if stage == "mpc-outer" { ReplayStage::MpcOuter } else { ReplayStage::MpcInner };
        for _ in 0..CHECK_REPLAYS {
            for r in replay_recording(&recording, &cfg, which)? {
                if r.diverged > 0 {
                    bail!(
                        "{}#{} replays differently from its recording ({} of {} outputs): its replayed solves are not the recorded ones",
                        r.process,
                        r.incarnation,
                        r.diverged,
                        r.outputs
                    );
                }
                for (cycle, (rec, rep)) in r.solves {
                    let e = solves.entry((r.process.clone(), cycle)).or_insert((rec, u64::MAX));
                    e.1 = e.1.min(rep);
                }
            }
        }
    }
    let mut checked = Vec::new();
    for a in misses.list.iter().filter(|a| a.cause == Cause::Compute) {
        let Some(w) = &a.work else { continue };
        let Some(&(rec, rep)) = solves.get(&(w.stage.clone(), w.cycle)) else { continue };
        let (recorded_solve_us, replayed_solve_us) = (rec as f64 / 1e3, rep as f64 / 1e3);
        let (cause, work_us) = judge_replayed(w.cpu_us, recorded_solve_us, replayed_solve_us, w.share_us);
        checked.push(ReplayedWork {
            cycle: a.cycle,
            work: w.clone(),
            recorded_solve_us,
            replayed_solve_us,
            work_us,
            cause,
        });
    }
    let machine = checked.iter().filter(|c| c.cause == Cause::Machine).count() as u64;
    let check = ReplayCheck {
        rule: REPLAY_RULE.to_owned(),
        replays: CHECK_REPLAYS,
        checked,
        stack_attributed: misses.stack_attributed.saturating_sub(machine),
    };
    misses.replay_check = Some(check.clone());
    lat.write(run_dir)?;
    Ok(Some(check))
}

/// The replay check in a few lines of the bench's report.
pub fn render_check(c: &supervisor::attribution::ReplayCheck) -> String {
    let mut s = format!(
        "replay check of the compute misses ({} replays of each stage from flight.mcap): {} stack-attributed after it\n",
        c.replays, c.stack_attributed
    );
    for w in &c.checked {
        s += &format!(
            "  cycle {}: {} window of cycle {}: CPU {:.1} µs in the run, solve {:.1} µs in the run, {:.1} µs replayed; work {:.1} µs against a share of {:.1} µs: {}\n",
            w.cycle,
            w.work.stage,
            w.work.cycle,
            w.work.cpu_us,
            w.recorded_solve_us,
            w.replayed_solve_us,
            w.work_us,
            w.work.share_us,
            w.cause.name()
        );
    }
    s
}

/// The report a user reads: one line per stage incarnation, and the first divergence of each.
pub fn render(replays: &[StageReplay]) -> String {
    let mut s = String::new();
    for r in replays {
        let who = format!("{}#{}", r.process, r.incarnation) + if r.resumed { " (restarted)" } else { "" };
        let verdict = match &r.first {
            None => "identical, bit for bit".to_owned(),
            Some(_) => format!("{} of {} outputs differ", r.diverged, r.outputs),
        };
        s += &format!("{who}: {} inputs, {} outputs: {verdict}\n", r.inputs, r.outputs);
        if let Some(d) = &r.first {
            s += &format!(
                "  first divergence: cycle {}, {} field {}: recorded {}, replayed {}\n",
                d.cycle, d.channel, d.field, d.recorded, d.replayed
            );
        }
        if r.lost > 0 {
            s += &format!("  the recording lacks {} records: replayed up to the first gap\n", r.lost);
        }
        s += &solve_lines(r);
    }
    s
}

/// The stage's solves in the run against the same solves replayed: the medians and maxima, and
/// the cycles the run took the longest over their replay (the machine's or the stage's: a solve
/// that replays fast was slowed by its core).
fn solve_lines(r: &StageReplay) -> String {
    if r.solves.is_empty() {
        return String::new();
    }
    let us = |ns: u64| ns as f64 / 1e3;
    let pct = |mut v: Vec<u64>, q: f64| {
        v.sort_unstable();
        v[((v.len() - 1) as f64 * q).round() as usize]
    };
    let rec: Vec<u64> = r.solves.values().map(|v| v.0).collect();
    let rep: Vec<u64> = r.solves.values().map(|v| v.1).collect();
    let mut s = format!(
        "  solves: {}; wall time in the run p50 {:.1} µs, max {:.1} µs; replayed p50 {:.1} µs, max {:.1} µs\n",
        r.solves.len(),
        us(pct(rec.clone(), 0.5)),
        us(pct(rec, 1.0)),
        us(pct(rep.clone(), 0.5)),
        us(pct(rep, 1.0))
    );
    let mut over: Vec<(u64, u64, u64)> = r.solves.iter().map(|(&c, &(a, b))| (c, a, b)).collect();
    over.sort_by_key(|&(_, a, b)| std::cmp::Reverse(a.saturating_sub(b)));
    let worst: Vec<String> = over
        .iter()
        .take(3)
        .map(|&(c, a, b)| format!("cycle {c}: {:.1} µs in the run, {:.1} µs replayed", us(a), us(b)))
        .collect();
    s += &format!("  longest over their replay: {}\n", worst.join("; "));
    // A realtime recording: the windows whose CPU time went most outside their solve (the loop's
    // drains, the recorder's copies, the status, or time the machine charged to the thread).
    let mut outside: Vec<(u64, u64, u64, u64)> =
        r.windows.iter().map(|(&c, &(cpu, w, solve))| (c, cpu, w, solve)).collect();
    outside.sort_by_key(|&(_, cpu, _, solve)| std::cmp::Reverse(cpu.saturating_sub(solve)));
    if !outside.is_empty() {
        let worst: Vec<String> = outside
            .iter()
            .take(3)
            .map(|&(c, cpu, w, solve)| {
                format!("cycle {c}: CPU {:.1} µs of a {:.1} µs window, solve {:.1} µs", us(cpu), us(w), us(solve))
            })
            .collect();
        s += &format!("  most CPU outside the solve in the run: {}\n", worst.join("; "));
    }
    s
}
