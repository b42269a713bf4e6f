//! The processes of the stack as the supervisor starts them (`dfuav-stack role <name>`), and the
//! dispatcher each one runs: read the run file, open its node, design its stage, and hand over to
//! the process loop in its own crate (`plant::process`, `estimator::process`,
//! `mpc_outer::process`, `mpc_inner::process`; the stage loop they share is `node::stage`).
//!
//! Each process waits on the input that completes its cycle (the last one in causal order) and
//! the shutdown tick only; the other inputs of the cycle were sent before it and are drained on
//! that wake, so a cycle costs one wake per stage (two for the plant). A 50 ms timeout re-drains
//! everything, should that order ever not hold. SIGTERM/SIGINT end the loop so that every port is
//! dropped cleanly; `PR_SET_PDEATHSIG` delivers SIGTERM when the supervisor dies.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use bus::port::Node;
use dfuav::Vehicle;
use node::faults::Injector;
use node::pin::pin_current;
use node::process::{Process, parent_alive};
use node::record::Rec;
use node::resume::Resume;
use node::role::Role;
use runfile::SimConfig;

/// What the supervisor passes to a role process.
#[derive(Debug, Clone)]
pub struct RoleArgs {
    /// Run id of the stack (isolates its topics).
    pub run_id: String,
    /// The resolved run file.
    pub config: PathBuf,
    /// Pid of the supervisor: the process exits when it is gone.
    pub parent: u32,
    /// Realtime schedule at this rate [Hz] (the plant paces itself); lockstep when absent.
    pub realtime_hz: Option<f64>,
    /// Ask for SCHED_FIFO (realtime schedule).
    pub fifo: bool,
    /// A restart: resume the flight from this state (JSON written by the supervisor).
    pub resume: Option<PathBuf>,
    /// The core to run on (`--pin` plan); every core when absent.
    pub core: Option<usize>,
    /// Record what the process consumes and publishes into `<DIR>/<role>.<incarnation>.mcap`.
    pub record: Option<PathBuf>,
}

/// Starts `dfuav-stack role <role>` (`exe`) for stack `run_id` with run file `config`, child of this
/// process, its stdout and stderr into `logs/<role>.log` (appended to when `append`: a restart);
/// `extra` are further role options.
pub fn spawn_role(
    exe: &Path,
    role: &str,
    run_id: &str,
    config: &Path,
    logs: &Path,
    extra: &[String],
    append: bool,
) -> Result<std::process::Child> {
    let log = std::fs::OpenOptions::new()
        .create(true)
        .write(true)
        .append(append)
        .truncate(!append)
        .open(logs.join(format!("{}.log", role)))
        .with_context(|| format!("creating the log of {}", role))?;
    std::process::Command::new(exe)
        .args(["role", role, "--run-id", run_id, "--parent"])
        .arg(std::process::id().to_string())
        .args(extra)
        .arg("--config")
        .arg(config)
        .stdin(std::process::Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .spawn()
        .with_context(|| format!("starting the {} process ({})", role, exe.display()))
}

/// Runs `role` until the supervisor's shutdown tick, a termination signal, or the supervisor's death.
pub fn run_role(role: Role, args: &RoleArgs) -> Result<()> {
    nix::sys::prctl::set_pdeathsig(nix::sys::signal::Signal::SIGTERM).context("PR_SET_PDEATHSIG")?;
    if !parent_alive(args.parent) {
        bail!("the supervisor (pid {}) is already gone", args.parent);
    }
    pin_current(args.core)?;
    let cfg = SimConfig::from_toml_file(&args.config)?;
    let v = Vehicle::new(cfg.vehicle.clone()).context("nominal vehicle")?;
    let node = Node::new(role.name(), &args.run_id)?;
    let rt = args.realtime_hz.is_some();
    let faults = Injector::new(&cfg.fault, role, cfg.seed);
    let inject = cfg.inject.clone();
    let resume = args.resume.as_deref().map(Resume::read).transpose()?;
    let mut rec = Rec::open(args.record.as_deref(), role)?;
    if let Some(r) = &resume {
        rec.resumed(r)?;
    }
    let (ts_s, fifo) = (cfg.cascade.inner.ts_s, rt && args.fifo);
    let mut p = Process::new(&node, role, args.parent, rt, fifo, ts_s, &inject, faults, rec)?;
    let (tuning, mode) = (cfg.tuning(), cfg.schedule_mode());
    let r = match (role, args.realtime_hz) {
        (Role::Plant, None) => plant::process::lockstep(&mut p, cfg.plant(&v)?),
        (Role::Plant, Some(hz)) => plant::process::realtime(&mut p, cfg.plant(&v)?, &cfg.plant_config(), hz, resume),
        (Role::Estimator, _) => {
            let mut stage = tuning.estimator_stage(&v, mode)?;
            if let Some((d, mass)) = resume.and_then(|r| r.disturbance.map(|d| (d, r.mass_kg))) {
                stage.resume(&d, mass);
            }
            estimator::process::run(&mut p, stage)
        }
        (Role::MpcOuter, _) => mpc_outer::process::run(&mut p, tuning.outer_stage(cfg.controller, &v, mode)?),
        (Role::MpcInner, _) => mpc_inner::process::run(&mut p, tuning.inner_stage(cfg.controller, &v, mode)?),
    };
    p.rec.finish();
    r.with_context(|| format!("{} process", role.name()))
}
