//! The `dfuav-stack` command line (the binary is a one-line call of [`main`]).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use control::tracker::ControllerKind;
use dfuav::trajectory::Scenario;
use dfuav::trim::FlightMode;
use dfuav::{Vehicle, VehicleParams};

use crate::models::{self, Format, ModeReport};
use flight::sim;
use runfile::{Disturbance, SimConfig};

/// Real-time flight-control stack for a ducted-fan VTOL UAV (offset-free MPC, after Manzoor et al. 2020).
#[derive(Debug, Parser)]
#[command(name = "dfuav-stack", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// How the stack's cycles are driven.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Schedule {
    /// Cycle k+1 starts when cycle k is complete: as fast as the machine allows, deterministic.
    Lockstep,
    /// The plant paces itself; deadlines; a late command is not waited for.
    Realtime,
}

/// What a flight runs: a run file and the options that override it.
#[derive(Debug, clap::Args)]
struct FlightArgs {
    /// Run file (TOML: scenario, controller, disturbance, seed, delay_compensation, [vehicle],
    /// [cascade]), e.g. scenarios/fb.toml or a run's config.toml.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Scenario: arbitrary, adh, fb, lr, fb-paper, lr-paper, pirouette, htol, ltoh, slf, autonomous
    /// [default: fb for sim, autonomous for run].
    #[arg(long, value_parser = parse_scenario)]
    scenario: Option<Scenario>,
    /// Law in both loops [default: mpc].
    #[arg(long, value_parser = parse_controller)]
    controller: Option<ControllerKind>,
    /// Disturbance set [default: wind].
    #[arg(long, value_parser = disturbances())]
    disturbance: Option<Disturbance>,
    /// Seed of every random stream of the run [default: 1].
    #[arg(long)]
    seed: Option<u64>,
    /// Run directory [default: runs/<scenario>-<controller>-<disturbance>-s<seed>, with -stack for run].
    #[arg(long)]
    out: Option<PathBuf>,
    /// Vehicle parameters (TOML), replacing the run file's.
    #[arg(long)]
    vehicle: Option<PathBuf>,
    /// Do not tell the controllers the input delay (no prediction over the commands in flight).
    #[arg(long)]
    no_delay_compensation: bool,
    /// Input delay h_s of the plant [cycles], replacing the disturbance set's.
    #[arg(long)]
    input_delay: Option<usize>,
    /// State delay s_u of the plant [cycles], replacing the disturbance set's.
    #[arg(long)]
    state_delay: Option<usize>,
    /// Transport delay on a topic, TOPIC=MICROSECONDS (repeatable), e.g. actuator_cmd=500.
    #[arg(long)]
    inject_delay: Vec<String>,
    /// Compute stall in a stage, STAGE=MICROSECONDS@CYCLE[+CYCLES] (repeatable), e.g. mpc-inner=30000@200.
    #[arg(long)]
    inject_stall: Vec<String>,
    /// A fault, KIND:TARGET@AT[+DURATION][,p=PROBABILITY] (repeatable; `run --schedule realtime`),
    /// e.g. kill:mpc-inner@5s, stop:estimator@3s+200ms, drop:plant@2s+1s,p=0.1.
    #[arg(long)]
    fault: Vec<String>,
}

impl FlightArgs {
    /// The resolved run configuration and its run directory.
    fn resolve(self, default_scenario: Scenario, dir_suffix: &str) -> Result<(SimConfig, PathBuf)> {
        let mut cfg = match &self.config {
            Some(p) => SimConfig::from_toml_file(p)?,
            None => SimConfig::new(default_scenario, ControllerKind::Mpc, Disturbance::Wind, 1),
        };
        cfg.scenario = self.scenario.unwrap_or(cfg.scenario);
        cfg.controller = self.controller.unwrap_or(cfg.controller);
        cfg.disturbance = self.disturbance.unwrap_or(cfg.disturbance);
        cfg.seed = self.seed.unwrap_or(cfg.seed);
        if self.vehicle.is_some() {
            cfg.vehicle = vehicle(&self.vehicle)?.params().clone();
        }
        if self.no_delay_compensation {
            cfg.delay_compensation = false;
        }
        if let Some(h) = self.input_delay {
            cfg.inject.input_delay_cycles = Some(h);
        }
        if let Some(s) = self.state_delay {
            cfg.inject.state_delay_cycles = Some(s);
        }
        for d in &self.inject_delay {
            let (t, us) = node::inject::Inject::parse_delay(d)?;
            cfg.inject.transport_delay_us.insert(t, us);
        }
        for s in &self.inject_stall {
            cfg.inject.stall.push(node::inject::Inject::parse_stall(s)?);
        }
        cfg.inject.validate()?;
        for f in &self.fault {
            cfg.fault.push(node::faults::Fault::parse(f)?);
        }
        let dir = self.out.unwrap_or_else(|| {
            let c = match cfg.controller {
                ControllerKind::Mpc => "mpc",
                ControllerKind::Lqti => "lqti",
            };
            PathBuf::from("runs").join(format!(
                "{}-{c}-{}-s{}{dir_suffix}",
                cfg.scenario.name(),
                cfg.disturbance.name(),
                cfg.seed
            ))
        });
        Ok((cfg, dir))
    }
}

/// Prints what a flight produced; a diverged flight, or one that failed its outcome criteria, is an
/// error (exit 1).
fn report_flight(result: &sim::SimResult, dir: &std::path::Path, wall: f64) -> Result<()> {
    print!("{}", result.summary_md());
    let simulated = result.summary.duration_s;
    println!("\n{simulated:.1} s simulated in {wall:.2} s wall ({:.1}x real time)", simulated / wall.max(1e-9));
    println!("results in {}", dir.display());
    if result.summary.diverged {
        return Err(anyhow::Error::new(FlightFailed).context(format!(
            "the vehicle left its reference by more than 200 m: the run diverged (see {})",
            dir.display()
        )));
    }
    if !result.summary.outcome.passed {
        let reasons: Vec<String> = result
            .summary
            .outcome
            .failures
            .iter()
            .map(|f| format!("{} at {:.2} s ({})", f.reason.name(), flight::summary::shown(f.at_s), f.detail))
            .collect();
        return Err(anyhow::Error::new(FlightFailed).context(format!(
            "the flight failed its outcome criteria (`[outcome]` in the run file): {} (see {})",
            reasons.join("; "),
            dir.display()
        )));
    }
    Ok(())
}

/// Options of `campaign` that override the campaign file.
#[derive(Debug, clap::Args)]
struct CampaignOverrides {
    /// Samples (draws), replacing the file's.
    #[arg(long)]
    samples: Option<usize>,
    /// Scenarios (comma-separated), replacing the file's.
    #[arg(long, value_delimiter = ',', value_parser = parse_scenario)]
    scenario: Vec<Scenario>,
    /// Laws (comma-separated: mpc, lqti, lqti-paper), replacing the file's.
    #[arg(long, value_delimiter = ',', value_parser = parse_law)]
    controller: Vec<crate::compare::Law>,
    /// Seed of the draws, replacing the file's.
    #[arg(long)]
    seed: Option<u64>,
}

/// `campaign` flying a campaign.
#[derive(Debug, clap::Args)]
struct CampaignArgs {
    /// Campaign file (TOML), e.g. scenarios/campaigns/quick.toml [default: the built-in
    /// robustness set, scenarios/campaigns/robustness.toml without its tuning].
    file: Option<PathBuf>,
    #[command(flatten)]
    overrides: CampaignOverrides,
    /// Output directory [default: runs/campaign-<name>, with -shard-K-of-N for a shard].
    #[arg(long)]
    out: Option<PathBuf>,
    /// Worker threads [default: every core of the machine].
    #[arg(long)]
    workers: Option<usize>,
    /// Finish the campaign already in --out (the same file and options): flies only what its
    /// journal does not hold.
    #[arg(long)]
    resume: bool,
    /// Fly one slice, K/N (samples i with i mod N = K - 1), for a batch system's array job.
    #[arg(long)]
    shard: Option<String>,
}

/// `campaign`'s other actions.
#[derive(Debug, Subcommand)]
enum CampaignAction {
    /// Combine the shard directories of one campaign into one report.
    Merge {
        /// Shard directories.
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
    },
    /// Write the run file of one sample (`sim --config` re-flies it bit for bit).
    Sample {
        /// Campaign file.
        file: Option<PathBuf>,
        #[command(flatten)]
        overrides: CampaignOverrides,
        /// Sample index (0-based).
        #[arg(long)]
        index: usize,
        /// Where to write the run file [default: standard output].
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

fn parse_law(s: &str) -> Result<crate::compare::Law, String> {
    crate::compare::LAWS
        .into_iter()
        .find(|l| l.name() == s)
        .ok_or_else(|| format!("unknown law `{s}`: expected one of mpc, lqti, lqti-paper"))
}

fn campaign_file(file: &Option<PathBuf>, o: &CampaignOverrides) -> Result<crate::campaign::CampaignFile> {
    let mut c = match file {
        Some(p) => crate::campaign::CampaignFile::from_toml_file(p)?,
        None => crate::campaign::robustness(),
    };
    if let Some(n) = o.samples {
        c.samples = n;
    }
    if !o.scenario.is_empty() {
        c.scenarios = o.scenario.clone();
    }
    if !o.controller.is_empty() {
        c.controllers = o.controller.clone();
    }
    if let Some(s) = o.seed {
        c.seed = s;
    }
    c.validate().context("the campaign with the command line's options")?;
    Ok(c)
}

/// `run`'s options.
#[derive(Debug, clap::Args)]
struct RunArgs {
    #[command(flatten)]
    flight: FlightArgs,
    /// Run id of the stack (isolates its topics from other stacks) [default: r<pid>].
    #[arg(long)]
    run_id: Option<String>,
    /// Core plan: `none` (the OS places them), a core for every process, `chain` (plant and stages
    /// on the last core, the supervisor on the first), `split` (plant and supervisor on the first core, the stages on the last),
    /// or PROCESS=CORE,... [default: `chain` under `--schedule realtime` (the fewest misses and
    /// the lowest overhead `bench` measured, docs/stack.md), `none` in lockstep].
    #[arg(long)]
    pin: Option<String>,
    /// lockstep: each cycle waits for the last (reproduces sim bit for bit); realtime: the plant
    /// paces itself at --rate and holds the last command when one misses its deadline.
    #[arg(long, value_enum, default_value = "lockstep")]
    schedule: Schedule,
    /// Realtime cycle rate [Hz] (100 = the control period in wall time; higher runs faster than real time).
    #[arg(long, default_value_t = 100.0)]
    rate: f64,
    /// Realtime: do not ask for SCHED_FIFO (by default every process asks, and warns when not permitted).
    #[arg(long)]
    no_fifo: bool,
    /// Do not record the flight (by default every process records what it consumes and
    /// publishes, and the run directory gets flight.mcap: docs/stack.md "Flight recorder").
    #[arg(long)]
    no_record: bool,
    /// Fly only the first N cycles of the scenario [default: all].
    #[arg(long)]
    cycles: Option<u64>,
}

/// `bench`'s options.
#[derive(Debug, clap::Args)]
struct BenchArgs {
    #[command(flatten)]
    flight: FlightArgs,
    /// [Hz] realtime cycle rate.
    #[arg(long, default_value_t = 500.0)]
    rate: f64,
    /// Cycles to fly (and raw round trips); past the scenario's end its last reference is held.
    #[arg(long, default_value_t = 3000)]
    cycles: u64,
    /// Core plan: `none`, a core for every process, `chain`, `split`, or PROCESS=CORE,... (as
    /// for run) [default: chain: on 2 vCPUs it measured the fewest misses and a third of the
    /// hop latency of `none` and `split`, docs/stack.md].
    #[arg(long)]
    pin: Option<String>,
    /// Find the highest rate (250 Hz doubling up to 16 kHz) with zero stack-attributed deadline
    /// misses (compute + transport: latency.json `misses`) in --cycles cycles; the raw miss count
    /// and the machine's share are printed beside each.
    #[arg(long)]
    sweep: bool,
    /// Do not ask for SCHED_FIFO.
    #[arg(long)]
    no_fifo: bool,
    /// Fly without the flight recorder (pure latency; by default the stack records, as `run` does).
    #[arg(long)]
    no_record: bool,
    /// Also fly the stack without the recorder in the same invocation and report the recorder's
    /// cost (overhead ratio and e2e p99 with and without).
    #[arg(long, conflicts_with = "no_record")]
    record_cost: bool,
    /// [s] the machine-noise probe on each core before and after the stack (a lone SCHED_FIFO
    /// sleeper to the same deadlines, then a fixed workload busy as long: what the machine alone
    /// does to a wake and to a thread's CPU clock); 0 skips it.
    #[arg(long, default_value_t = 2.0)]
    probe_s: f64,
}

/// `faults`'s options.
#[derive(Debug, clap::Args)]
struct FaultsArgs {
    #[command(flatten)]
    flight: FlightArgs,
    /// Cycles of each flight.
    #[arg(long, default_value_t = 500)]
    cycles: u64,
    /// [s] flight time the fault starts.
    #[arg(long, default_value_t = 2.0)]
    at: f64,
    /// [Hz] realtime cycle rate.
    #[arg(long, default_value_t = 100.0)]
    rate: f64,
    /// Do not ask for SCHED_FIFO.
    #[arg(long)]
    no_fifo: bool,
    /// Cases flown at a time. 1 (the default) flies each stack alone on the machine, for the
    /// detection and recovery times; more shortens the matrix (the test suite flies 2).
    #[arg(long, default_value_t = 1)]
    jobs: usize,
}

/// `compare`'s options.
#[derive(Debug, clap::Args)]
struct CompareArgs {
    /// Output directory.
    #[arg(long, default_value = "runs/compare")]
    out: PathBuf,
    /// One seed for every run (the same as `--seeds N`).
    #[arg(long, conflicts_with = "seeds")]
    seed: Option<u64>,
    /// Seeds to fly every cell on (comma-separated); the tables are their means. The default
    /// seeds were not used to choose the default tuning.
    #[arg(long, value_delimiter = ',', default_values_t = crate::compare::DEFAULT_SEEDS)]
    seeds: Vec<u64>,
    /// Parallel runs (the machine has 2 cores).
    #[arg(long, default_value_t = 2)]
    jobs: usize,
    /// Tuned run files of the laws (`DIR/mpc.toml`, `DIR/lqti.toml`, from `tune`); default tuning otherwise.
    #[arg(long)]
    tuning: Option<PathBuf>,
    /// Instead of the tables: the equal-effort view, every law flown (wind set) with both loops'
    /// input weights multiplied by each of `--input-weights`; writes pareto.md, pareto.csv, pareto.png.
    #[arg(long)]
    pareto: bool,
    /// Input-weight multipliers of `--pareto` (comma-separated, each in (0, 1000]).
    #[arg(long, value_delimiter = ',', default_values_t = crate::pareto::INPUT_WEIGHTS, requires = "pareto")]
    input_weights: Vec<f64>,
}

/// `tune`'s options.
#[derive(Debug, clap::Args)]
struct TuneArgs {
    /// Output directory (mpc.toml, lqti.toml, report.md, pareto.png).
    #[arg(long, default_value = "runs/tuning")]
    out: PathBuf,
    /// Training seeds (comma-separated); keep them apart from compare's.
    #[arg(long, value_delimiter = ',', default_values_t = crate::tune::TRAINING_SEEDS)]
    seeds: Vec<u64>,
    /// Seeds a tie of steps 2 and 3 is settled on (comma-separated; apart from --seeds and from
    /// compare's): the candidates within 0.005 of the best are rescored on them.
    #[arg(long, value_delimiter = ',', default_values_t = crate::tune::TIE_SEEDS)]
    tie_seeds: Vec<u64>,
    /// Parallel runs (the machine has 2 cores).
    #[arg(long, default_value_t = 2)]
    jobs: usize,
    /// Run step 3 (the per-point multipliers) alone, from the laws' tunings of a previous run in
    /// DIR (mpc.toml, lqti.toml, report.md); writes into --out.
    #[arg(long, value_name = "DIR")]
    points_from: Option<PathBuf>,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Trim state and input, continuous A and B, eigenvalues and controllability of a flight mode.
    Models {
        /// Flight mode: hover (0 m/s), transition (level 10 m/s), cruise (level, alpha = 5 deg).
        #[arg(long, value_parser = parse_mode, default_value = "hover")]
        mode: FlightMode,
        /// Output format.
        #[arg(long, value_enum, default_value = "text")]
        format: Format,
        /// Also print the exact ZOH discretisation at this sample time [s].
        #[arg(long)]
        ts_s: Option<f64>,
        /// Vehicle parameters (TOML); the paper's values when absent.
        #[arg(long)]
        vehicle: Option<PathBuf>,
    },
    /// Fly a scenario in-process (plant, estimator and both loops in one process, lockstep).
    /// Options override the run file; the run file overrides the defaults.
    Sim {
        #[command(flatten)]
        flight: FlightArgs,
    },
    /// Fly a scenario through the multi-process stack: the supervisor starts plant, estimator,
    /// mpc-outer and mpc-inner as processes over iceoryx2 shared memory and drives them in lockstep.
    /// The flight log equals `sim`'s bit for bit. Default: the autonomous mission, MPC, wind.
    Run(RunArgs),
    /// Benchmark on this machine: the stack under the realtime schedule for --cycles cycles at
    /// --rate, and in the same invocation a raw iceoryx2 ping-pong (same payload, same pacing) and the
    /// same flight in-process. Prints e2e, hop, stage and lateness percentiles, deadline misses and
    /// the overhead ratio; writes latency.json, .hgrm files and stack.json. Default flight: adh, MPC.
    Bench(BenchArgs),
    /// The fault matrix {kill, stop 200 ms, drop 10 %, corrupt 300 ms, delay spike 5 ms} × {plant,
    /// estimator, mpc-outer, mpc-inner}: one realtime stack flight per case (default: hover, MPC,
    /// wind); prints detection and recovery times, tracking error, rejects and a verdict per case;
    /// writes faults.md and faults.json. Exit 1 when a case fails.
    Faults(FaultsArgs),
    /// One process of the stack (started by `run`; not for direct use).
    #[command(hide = true)]
    Role {
        /// Which process.
        #[arg(value_parser = crate::role::names())]
        role: String,
        #[command(flatten)]
        args: crate::role::RoleCli,
    },
    /// MPC vs LQTI on every scenario under wind and wind+uncertainty: the paper's Tables 2-4 and claims.
    Compare(CompareArgs),
    /// Tune both laws by one automatic procedure on training seeds: the shared position weight,
    /// then each law's own knobs (MPC horizon and r_delta, then its integral action; LQTI integral weights); writes run files.
    Tune(TuneArgs),
    /// Monte-Carlo campaign: every scenario × law of a campaign file flown on N sampled draws
    /// (vehicle factors, turbulence, delays, initial offset) on every core; writes samples.csv,
    /// report.md, report.json and figures. `campaign merge DIR... --out DIR` combines shards;
    /// `campaign sample FILE --index I ...` writes the run file of one sample.
    #[command(args_conflicts_with_subcommands = true)]
    Campaign {
        #[command(subcommand)]
        action: Option<CampaignAction>,
        #[command(flatten)]
        args: CampaignArgs,
    },
    /// Replay a recorded run: feed each stage process exactly the inputs it consumed (flight.mcap)
    /// and check every output bit for bit; prints the first divergence (cycle, field, both values).
    /// Exit 0 when identical, 1 when an output differs. With --config, the same inputs answered by
    /// another run file (e.g. a changed tuning).
    Replay {
        /// The run directory (of `dfuav-stack run`, with flight.mcap).
        run_dir: PathBuf,
        /// The stage to replay.
        #[arg(long, value_enum, default_value = "all")]
        stage: crate::replay::ReplayStage,
        /// Another run file to answer the recorded inputs with [default: the run's config.toml].
        #[arg(long)]
        config: Option<PathBuf>,
        /// Also write the result as JSON to this file.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// List the topics of the stacks running on this machine.
    Topics,
    /// Print decoded messages of a topic of a running stack.
    Echo {
        /// Topic: tick, reference, measurement, state_estimate, attitude_setpoint, actuator_cmd, status, fault.
        topic: String,
        /// Stack to inspect [default: the only one running].
        #[arg(long)]
        run_id: Option<String>,
        /// Stop after this many messages.
        #[arg(long)]
        count: Option<u64>,
        /// Stop after this many seconds.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
    },
    /// Measure the message rate of a topic of a running stack.
    Hz {
        /// Topic name (as for echo).
        topic: String,
        /// Stack to inspect [default: the only one running].
        #[arg(long)]
        run_id: Option<String>,
        /// Measurement window [s].
        #[arg(long, default_value_t = 2.0)]
        seconds: f64,
    },
    /// Level-flight trims from hover to cruise, continued in the duct angle of attack.
    Trims {
        /// Angle-of-attack step [deg].
        #[arg(long, default_value_t = 1.0)]
        step_deg: f64,
        /// Output format.
        #[arg(long, value_enum, default_value = "text")]
        format: Format,
        /// Vehicle parameters (TOML); the paper's values when absent.
        #[arg(long)]
        vehicle: Option<PathBuf>,
    },
}

fn parse_mode(s: &str) -> Result<FlightMode, String> {
    s.parse()
}

fn parse_scenario(s: &str) -> Result<Scenario, String> {
    s.parse()
}

fn parse_controller(s: &str) -> Result<ControllerKind, String> {
    s.parse()
}

fn seconds_arg(s: f64) -> Result<std::time::Duration> {
    anyhow::ensure!(s > 0.0 && s <= 3600.0, "--seconds = {s} is invalid: must be in (0, 3600]");
    Ok(std::time::Duration::from_secs_f64(s))
}

fn vehicle(path: &Option<PathBuf>) -> Result<Vehicle> {
    let params = match path {
        Some(p) => VehicleParams::from_toml_file(p)?,
        None => VehicleParams::default(),
    };
    Ok(Vehicle::new(params)?)
}

/// The `run` command.
fn run_stack(a: RunArgs) -> Result<()> {
    let RunArgs { flight, run_id, pin, schedule, rate, no_fifo, no_record, cycles } = a;
    anyhow::ensure!(
        rate.is_finite() && (1.0..=20_000.0).contains(&rate),
        "--rate {rate} is invalid: use 1 to 20000 Hz"
    );
    let realtime_hz = (schedule == Schedule::Realtime).then_some(rate);
    let pin =
        node::pin::PinPlan::parse(pin.as_deref().unwrap_or(node::pin::PinPlan::default_for(realtime_hz.is_some())))?;
    let (cfg, out) = flight.resolve(Scenario::Autonomous, "-stack")?;
    if !cfg.fault.is_empty() && realtime_hz.is_none() {
        bail!(
            "{} fault(s) planned under the lockstep schedule: faults need deadlines, use `--schedule realtime`",
            cfg.fault.len()
        );
    }
    let run_id = run_id.unwrap_or_else(|| format!("r{}", std::process::id()));
    bus::topic::check_run_id(&run_id).map_err(anyhow::Error::msg)?;
    let exe = crate::role::process_exe()?;
    supervisor::stack::check(&cfg)?;
    let opts = supervisor::stack::StackOptions {
        cfg,
        out: out.clone(),
        run_id,
        exe,
        pin,
        realtime_hz,
        max_cycles: cycles,
        fifo: !no_fifo,
        record: !no_record,
        witness: true,
    };
    let started = std::time::Instant::now();
    let (result, report) = supervisor::stack::run(&opts).map_err(|e| e.context(StackFailed))?;
    let wall = started.elapsed().as_secs_f64();
    println!(
        "stack {} ({}): {} processes, started in {:.2} s, {} cycles at {:.0} cycles/s, {} deadline misses{}; measurement → actuator_cmd p50 {:.1} µs, p99 {:.1} µs",
        report.run_id,
        report.schedule,
        report.processes,
        report.startup_s,
        report.cycles,
        report.cycles_per_s,
        report.deadline_misses,
        match report.deadline_misses {
            0 => String::new(),
            _ => format!(
                " ({}; latency.json lists each)",
                report.miss_causes.iter().map(|(c, n)| format!("{c} {n}")).collect::<Vec<_>>().join(", ")
            ),
        },
        report.e2e.p50_us,
        report.e2e.p99_us
    );
    report_flight(&result, &out, wall)?;
    Ok(())
}

/// The `bench` command.
fn bench(a: BenchArgs) -> Result<()> {
    let BenchArgs { flight, rate, cycles, pin, sweep, no_fifo, no_record, record_cost, probe_s } = a;
    anyhow::ensure!(
        probe_s.is_finite() && (0.0..=600.0).contains(&probe_s),
        "--probe-s {probe_s} is invalid: use 0 (no probe) to 600 s"
    );
    let (cfg, out) = flight.resolve(Scenario::Adh, "-bench")?;
    anyhow::ensure!(
        rate.is_finite() && (1.0..=20_000.0).contains(&rate),
        "--rate {rate} is invalid: use 1 to 20000 Hz"
    );
    let pin = node::pin::PinPlan::parse(pin.as_deref().unwrap_or("chain"))?;
    supervisor::stack::check(&cfg)?;
    let v = Vehicle::new(cfg.vehicle.clone())?;
    flight::mission::Mission::new(&cfg, &v)?.set_cycles(cycles)?;
    let exe = crate::role::process_exe()?;
    let rates: Vec<f64> = if sweep {
        std::iter::successors(Some(250.0), |r| Some(r * 2.0)).take_while(|r| *r <= 16_000.0).collect()
    } else {
        vec![rate]
    };
    let bar = indicatif::ProgressBar::new(rates.len() as u64);
    bar.set_style(indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} rates {msg}").expect("valid template"));
    let (mut best, mut rows) = (None, Vec::new());
    for r in rates {
        bar.set_message(format!("{r} Hz"));
        let rate_out = if sweep { out.join(format!("{r}hz")) } else { out.clone() };
        let o = supervisor::bench::BenchOptions {
            cfg: cfg.clone(),
            rate_hz: r,
            cycles,
            pin,
            out: rate_out.clone(),
            exe: exe.clone(),
            fifo: !no_fifo,
            record: !no_record,
            record_cost,
            probe_s,
        };
        let (text, report) = supervisor::bench::run(&o).map_err(|e| e.context(StackFailed))?;
        // A compute miss whose work, replayed from this run's recording, fits its share and
        // ran at least twice as slowly in the run is the machine's (docs/stack.md). Without a
        // recording of this run (--no-record; a stale flight.mcap is not this run's) or when
        // the replay fails, the compute misses stay compute.
        let check = match report.recording {
            Some(_) => crate::replay::check_misses(&rate_out).unwrap_or_else(|e| {
                tracing::warn!(
                    "the replay check of {} failed ({e:#}); its compute misses stay compute",
                    rate_out.display()
                );
                None
            }),
            None => None,
        };
        bar.suspend(|| {
            println!("{text}");
            if let Some(c) = &check {
                println!("{}", crate::replay::render_check(c));
            }
        });
        bar.inc(1);
        let stack_attributed = check.as_ref().map_or(report.stack_attributed_misses, |c| c.stack_attributed);
        let checked = match &check {
            Some(_) => format!(", {} before the replay check", report.stack_attributed_misses),
            None => String::new(),
        };
        rows.push(format!(
            "{r:>7} Hz: {} misses, {stack_attributed} stack-attributed{checked} ({})",
            report.deadline_misses,
            report.miss_causes.iter().map(|(c, n)| format!("{c} {n}")).collect::<Vec<_>>().join(", ")
        ));
        if stack_attributed > 0 && sweep {
            break;
        }
        best = Some(r);
    }
    bar.finish_and_clear();
    if sweep {
        println!("sweep, {cycles} cycles per rate ({:?}):\n{}", cfg.controller, rows.join("\n"));
        match best {
            Some(r) => println!("highest rate with zero stack-attributed misses in {cycles} cycles: {r} Hz"),
            None => println!("no rate from 250 Hz up held {cycles} cycles without a stack-attributed miss"),
        }
    }
    println!("results in {}", out.display());
    Ok(())
}

/// The `faults` command.
fn faults(a: FaultsArgs) -> Result<()> {
    let FaultsArgs { flight, cycles, at, rate, no_fifo, jobs } = a;
    let (cfg, out) = flight.resolve(Scenario::Hover, "-faults")?;
    anyhow::ensure!(
        rate.is_finite() && (1.0..=20_000.0).contains(&rate),
        "--rate {rate} is invalid: use 1 to 20000 Hz"
    );
    anyhow::ensure!(cfg.fault.is_empty(), "--fault is not for `faults`: it flies its own matrix of faults");
    anyhow::ensure!((1..=20).contains(&jobs), "--jobs = {jobs} is invalid: fly 1 to 20 cases at a time");
    supervisor::stack::check(&cfg)?;
    let v = Vehicle::new(cfg.vehicle.clone())?;
    flight::mission::Mission::new(&cfg, &v)?.set_cycles(cycles)?;
    let flight_s = cycles as f64 * cfg.cascade.inner.ts_s;
    anyhow::ensure!(
        at.is_finite() && at >= 0.0 && at + 1.5 <= flight_s,
        "--at {at} s is invalid: a fault must start at least 1.5 s before the end of the {flight_s} s flight (--cycles {cycles})"
    );
    let exe = crate::role::process_exe()?;
    let o = supervisor::matrix::MatrixOptions {
        cfg,
        cycles,
        at_s: at,
        rate_hz: rate,
        out: out.clone(),
        exe,
        fifo: !no_fifo,
        jobs,
    };
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} {msg}").expect("valid template"));
    let progress = |done: usize, total: usize, next: &str| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
        bar.set_message(next.to_owned());
    };
    let cases = supervisor::matrix::run(&o, &progress);
    bar.finish_and_clear();
    let (md, cases) = cases.map_err(|e| e.context(StackFailed))?;
    println!(
        "{md}
results in {}",
        out.display()
    );
    let failed = cases.iter().filter(|c| !c.pass).count();
    if failed > 0 {
        return Err(
            anyhow::Error::new(FlightFailed).context(format!("{failed} fault case(s) failed (see {})", out.display()))
        );
    }
    Ok(())
}

/// The `compare` command.
fn compare(a: CompareArgs) -> Result<()> {
    let CompareArgs { out, seed, seeds, jobs, tuning, pareto, input_weights } = a;
    anyhow::ensure!((1..=64).contains(&jobs), "--jobs = {jobs} is invalid: must be in [1, 64]");
    let seeds = seed.map_or(seeds, |s| vec![s]);
    anyhow::ensure!(!seeds.is_empty(), "--seeds is empty: give at least one seed, e.g. --seeds 11,12");
    let tunings = match &tuning {
        Some(dir) => crate::compare::Tunings::from_dir(dir).with_context(|| format!("--tuning {}", dir.display()))?,
        None => crate::compare::Tunings::default(),
    };
    let started = std::time::Instant::now();
    if pareto {
        for &k in &input_weights {
            anyhow::ensure!(
                k > 0.0 && k <= 1000.0,
                "--input-weights has {k}: every multiplier must be in (0, 1000], e.g. 0.5,1,2"
            );
        }
        anyhow::ensure!(!input_weights.is_empty(), "--input-weights is empty: give e.g. 0.5,1,2");
        let s = crate::pareto::sweep(&seeds, &input_weights, jobs, &tunings)?;
        let md = crate::pareto::write(&out, &s)?;
        println!("{md}");
        println!(
            "{} runs in {:.1} s; pareto.md, pareto.csv, pareto.png in {}",
            s.curves.len() * input_weights.len() * seeds.len(),
            started.elapsed().as_secs_f64(),
            out.display()
        );
        return Ok(());
    }
    let cells = crate::compare::run_matrix(&out, &seeds, jobs, &tunings)?;
    let md = crate::compare::write(&out, &cells)?;
    println!("{md}");
    println!("{} runs in {:.1} s; tables in {}", cells.len(), started.elapsed().as_secs_f64(), out.display());
    Ok(())
}

/// The `tune` command.
fn tune(a: TuneArgs) -> Result<()> {
    let TuneArgs { out, seeds, tie_seeds, jobs, points_from } = a;
    anyhow::ensure!((1..=64).contains(&jobs), "--jobs = {jobs} is invalid: must be in [1, 64]");
    anyhow::ensure!(!seeds.is_empty(), "--seeds is empty: give at least one seed, e.g. --seeds 101,102");
    anyhow::ensure!(
        !tie_seeds.is_empty(),
        "--tie-seeds is empty: give at least one seed apart from --seeds, e.g. --tie-seeds 107,108"
    );
    if let Some(s) = tie_seeds.iter().find(|s| seeds.contains(s)) {
        anyhow::bail!(
            "--tie-seeds contains {s}, which is also a training seed (--seeds): a tie must be settled on seeds the step did not score on"
        );
    }
    let started = std::time::Instant::now();
    let t = match &points_from {
        Some(dir) => crate::tune::tune_points_from(dir, &seeds, &tie_seeds, jobs)
            .with_context(|| format!("--points-from {}", dir.display()))?,
        None => crate::tune::tune(&seeds, &tie_seeds, jobs)?,
    };
    let md = crate::tune::write(&out, &t, &seeds)?;
    println!("{md}");
    println!("tuned in {:.1} s; run files in {}", started.elapsed().as_secs_f64(), out.display());
    Ok(())
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Models { mode, format, ts_s, vehicle: path } => {
            let v = vehicle(&path)?;
            let report = ModeReport::compute(&v, mode, ts_s)?;
            match format {
                Format::Json => {
                    println!("{}", serde_json::to_string_pretty(&report.to_json(&v)).context("encoding JSON")?)
                }
                Format::Text => print!("{}", report.to_text()),
            }
        }
        Command::Sim { flight } => {
            let (cfg, dir) = flight.resolve(Scenario::Fb, "")?;
            if !cfg.fault.is_empty() {
                bail!(
                    "{} fault(s) planned: faults hit processes, fly them with `run --schedule realtime`",
                    cfg.fault.len()
                );
            }
            let started = std::time::Instant::now();
            let result = sim::run(&cfg)?;
            let wall = started.elapsed().as_secs_f64();
            result.write(&dir)?;
            report_flight(&result, &dir, wall)?;
        }
        Command::Run(a) => run_stack(a)?,
        Command::Role { role, args } => crate::role::run(&role, args)?,
        Command::Faults(a) => faults(a)?,
        Command::Bench(a) => bench(a)?,
        Command::Compare(a) => compare(a)?,
        Command::Tune(a) => tune(a)?,
        Command::Campaign { action: None, args } => {
            let c = campaign_file(&args.file, &args.overrides)?;
            let shard = match &args.shard {
                Some(s) => crate::campaign::Shard::parse(s)?,
                None => crate::campaign::Shard::ALL,
            };
            let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
            let workers = args.workers.unwrap_or(cores);
            anyhow::ensure!((1..=256).contains(&workers), "--workers = {workers} is invalid: use 1 to 256");
            let out = args.out.unwrap_or_else(|| {
                let suffix = if shard == crate::campaign::Shard::ALL {
                    String::new()
                } else {
                    format!("-shard-{}-of-{}", shard.index, shard.count)
                };
                PathBuf::from("runs").join(format!("campaign-{}{suffix}", c.name))
            });
            let started = std::time::Instant::now();
            let opts =
                crate::campaign::RunOptions { out: out.clone(), workers, resume: args.resume, shard, progress: true };
            let md = crate::campaign::run(&c, &opts)?;
            println!("{md}");
            println!(
                "campaign in {:.1} s on {workers} workers; report in {}",
                started.elapsed().as_secs_f64(),
                out.display()
            );
        }
        Command::Campaign { action: Some(CampaignAction::Merge { dirs, out }), .. } => {
            let md = crate::campaign::merge(&dirs, &out)?;
            println!("{md}");
            println!("merged {} shards into {}", dirs.len(), out.display());
        }
        Command::Campaign { action: Some(CampaignAction::Sample { file, overrides, index, out }), .. } => {
            let c = campaign_file(&file, &overrides)?;
            anyhow::ensure!(
                index < c.samples,
                "--index {index} is invalid: the campaign has {} samples (0 to {})",
                c.samples,
                c.samples - 1
            );
            anyhow::ensure!(
                c.scenarios.len() == 1 && c.controllers.len() == 1,
                "a sample is one flight: give one --scenario and one --controller (the campaign has {} and {})",
                c.scenarios.len(),
                c.controllers.len()
            );
            let draws = crate::campaign::Draws::new(&c);
            let cfg = c.run_config(&draws, c.scenarios[0], c.controllers[0], index, &c.tunings()?);
            match out {
                Some(p) => runfile::write_run_file(&cfg, &p)?,
                None => print!("{}", toml::to_string(&cfg)?),
            }
        }
        Command::Topics => print!("{}", crate::inspect::topics()?),
        Command::Echo { topic, run_id, count, seconds } => {
            let window = seconds_arg(seconds)?;
            bus::topic::check_name(&topic).map_err(anyhow::Error::msg)?;
            let id = crate::inspect::resolve_run_id(run_id)?;
            let n = crate::inspect::echo(&topic, &id, window, count)?;
            eprintln!("{n} messages");
        }
        Command::Replay { run_dir, stage, config, json } => {
            let replays = crate::replay::replay(&run_dir, stage, config.as_deref())?;
            print!("{}", crate::replay::render(&replays));
            if let Some(path) = json {
                std::fs::write(&path, serde_json::to_string_pretty(&replays)? + "\n")
                    .with_context(|| format!("writing {}", path.display()))?;
            }
            if replays.is_empty() {
                bail!("{}: the recording holds no stage to replay", run_dir.display());
            }
            if replays.iter().any(|r| r.diverged > 0) {
                return Err(anyhow::Error::new(FlightFailed).context("the replay diverged from the recording"));
            }
        }
        Command::Hz { topic, run_id, seconds } => {
            let window = seconds_arg(seconds)?;
            bus::topic::check_name(&topic).map_err(anyhow::Error::msg)?;
            let id = crate::inspect::resolve_run_id(run_id)?;
            print!("{}", crate::inspect::hz(&topic, &id, window)?);
        }
        Command::Trims { step_deg, format, vehicle: path } => {
            let v = vehicle(&path)?;
            print!("{}", models::trims(&v, step_deg, format)?);
            if format == Format::Json {
                println!();
            }
        }
    }
    Ok(())
}

/// A run that completed but failed in flight (diverged, or failed its outcome criteria): exit 1,
/// unlike bad input (exit 2).
#[derive(Debug, thiserror::Error)]
#[error("the flight failed")]
struct FlightFailed;

/// The stack failed while running (a process died or stalled): exit 1, unlike bad input (exit 2).
#[derive(Debug, thiserror::Error)]
#[error("the stack failed")]
struct StackFailed;

/// Runs the command line; the exit code says what went wrong (2 bad input, 1 a failed flight or stack).
/// The disturbance sets, named and described as in run files.
fn disturbances() -> impl clap::builder::TypedValueParser<Value = Disturbance> {
    use clap::builder::TypedValueParser as _;
    let values = Disturbance::ALL.map(|d| clap::builder::PossibleValue::new(d.name()).help(d.describe()));
    clap::builder::PossibleValuesParser::new(values)
        .map(|s: String| s.parse::<Disturbance>().expect("a listed disturbance set"))
}

/// Runs the command line; every command (and every process of the stack) starts here.
pub fn main() -> ExitCode {
    flight::figures::install(&crate::figures::Plotters);
    crate::role::init_diagnostics();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("dfuav-stack: error: {e:#}");
            // Bad input (parameters, options, run files) exits 2 like a usage error; a flight that
            // diverged exits 1.
            let runtime = e.downcast_ref::<FlightFailed>().is_some() || e.downcast_ref::<StackFailed>().is_some();
            ExitCode::from(if runtime { 1 } else { 2 })
        }
    }
}
