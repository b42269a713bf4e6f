//! The stack's processes as executables: `dfuav-node role <ROLE> …` (the `dfuav-node` binary,
//! built beside `dfuav-stack`), and the same through `dfuav-stack role <ROLE> …`.
//!
//! The supervisor starts its processes from `dfuav-node` ([`process_exe`]): that binary links the
//! process crates (`plant`, `estimator`, `mpc-outer`, `mpc-inner` through `supervisor::roles`) and
//! this module, not the commands, the reports or the plotting, so a realtime process's
//! `mlockall` locks no CLI or figure code. When `dfuav-node` is absent (a bare `cargo run`
//! builds only `dfuav-stack`), the supervisor starts them from its own executable and says so.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Parser;
use node::role::Role;
use supervisor::roles::RoleArgs;

/// The processes `role` starts by name: the stack's, or the bench's echo.
pub fn names() -> clap::builder::PossibleValuesParser {
    clap::builder::PossibleValuesParser::new(Role::ALL.map(Role::name).into_iter().chain([supervisor::bench::ECHO]))
}

/// What the supervisor passes to a role process (`role`'s options; `RoleArgs`).
#[derive(Debug, Clone, clap::Args)]
pub struct RoleCli {
    /// Run id of the stack (isolates its topics).
    #[arg(long)]
    run_id: String,
    /// The resolved run file.
    #[arg(long)]
    config: PathBuf,
    /// Pid of the supervisor: the process exits when it is gone.
    #[arg(long)]
    parent: u32,
    /// Realtime schedule at this rate [Hz] (the plant paces itself); lockstep when absent.
    #[arg(long)]
    realtime_hz: Option<f64>,
    /// Ask for SCHED_FIFO (realtime schedule).
    #[arg(long)]
    fifo: bool,
    /// A restart: resume the flight from this state (JSON written by the supervisor).
    #[arg(long)]
    resume: Option<PathBuf>,
    /// The core to run on (`--pin` plan); every core when absent.
    #[arg(long)]
    core: Option<usize>,
    /// Record what the process consumes and publishes into `<DIR>/<role>.<incarnation>.mcap`.
    #[arg(long, value_name = "DIR")]
    record: Option<PathBuf>,
}

impl From<RoleCli> for RoleArgs {
    fn from(a: RoleCli) -> Self {
        let RoleCli { run_id, config, parent, realtime_hz, fifo, resume, core, record } = a;
        RoleArgs { run_id, config, parent, realtime_hz, fifo, resume, core, record }
    }
}

/// Runs process `role` (a name of [`names`]) until the supervisor ends it.
pub fn run(role: &str, args: RoleCli) -> Result<()> {
    match Role::from_name(role) {
        Some(role) => supervisor::roles::run_role(role, &args.into()),
        None => supervisor::bench::echo(&args.into()).context("the bench's echo process"),
    }
}

/// `dfuav-node`'s command line: the argument list the supervisor gives either executable.
#[derive(Debug, Parser)]
#[command(name = "dfuav-node", version, about = "One process of the dfuav stack (started by `dfuav-stack run`)")]
enum NodeCli {
    /// One process of the stack.
    Role {
        /// Which process.
        #[arg(value_parser = names())]
        role: String,
        #[command(flatten)]
        args: RoleCli,
    },
}

/// The diagnostics of the supervisor and of every process (a process's stderr is its
/// logs/<role>.log): `tracing`, filtered by RUST_LOG (default `info`), never on the per-cycle path;
/// iceoryx2's own log at errors unless `IOX2_LOG_LEVEL` says otherwise.
pub fn init_diagnostics() {
    bus::init_logging();
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ =
        tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_target(false).try_init();
}

/// `dfuav-node`'s `main`.
pub fn main() -> ExitCode {
    init_diagnostics();
    let NodeCli::Role { role, args } = NodeCli::parse();
    match run(&role, args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("dfuav-node: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// The name of the process executable beside an executable named `exe_name`: `dfuav-stack` →
/// `dfuav-node` (and `dfuav-stack-it` → `dfuav-node-it`, the test package's pair); `None` for a
/// name without `dfuav-stack`.
pub fn node_name(exe_name: &str) -> Option<String> {
    exe_name.contains("dfuav-stack").then(|| exe_name.replacen("dfuav-stack", "dfuav-node", 1))
}

/// The executable the supervisor starts its processes from: `dfuav-node` beside this executable,
/// or this executable itself (with a warning naming the fix) when that is absent or older than one
/// of its sources (a `cargo run` after an edit rebuilds `dfuav-stack` alone: the processes must not
/// run the code from before the edit).
pub fn process_exe() -> Result<PathBuf> {
    let me = std::env::current_exe().context("locating the dfuav-stack executable")?;
    let sibling = me.file_name().and_then(|n| n.to_str()).and_then(node_name).map(|n| me.with_file_name(n));
    let why = match &sibling {
        None => "no dfuav-node is named after this executable".to_owned(),
        Some(node) if !node.is_file() => format!("{} is not built", node.display()),
        Some(node) => match newer_source(node) {
            None => return Ok(node.clone()),
            Some(src) => format!("{} is older than its source {}", node.display(), src.display()),
        },
    };
    tracing::warn!(
        "{why}: the processes start from {} and lock its command-line and plotting code into memory too; \
         `cargo build --release` builds dfuav-node beside it",
        me.display()
    );
    Ok(me)
}

/// A source of executable `exe` newer than it, from the dependency list cargo writes beside it
/// (`<exe>.d`: `exe: src src …`, spaces in a path escaped by a backslash); `None` when every listed
/// source is older, or when there is no such list (an installed executable).
pub fn newer_source(exe: &std::path::Path) -> Option<PathBuf> {
    let built = std::fs::metadata(exe).and_then(|m| m.modified()).ok()?;
    let mut d = exe.as_os_str().to_owned();
    d.push(".d");
    let deps = std::fs::read_to_string(PathBuf::from(d)).ok()?;
    let (_, sources) = deps.lines().next()?.split_once(": ")?;
    let escaped = sources.replace("\\ ", "\u{0}");
    escaped
        .split(' ')
        .filter(|p| !p.is_empty())
        .map(|p| PathBuf::from(p.replace('\u{0}', " ")))
        .find(|p| std::fs::metadata(p).and_then(|m| m.modified()).is_ok_and(|t| t > built))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_process_executable_is_named_after_the_supervisors() {
        assert_eq!(node_name("dfuav-stack").as_deref(), Some("dfuav-node"));
        assert_eq!(node_name("dfuav-stack-it").as_deref(), Some("dfuav-node-it"));
        assert_eq!(node_name("dfuav-stack.exe").as_deref(), Some("dfuav-node.exe"));
        assert_eq!(node_name("my-copy"), None);
    }

    #[test]
    fn an_executable_older_than_one_of_its_sources_is_found_out() {
        let dir = std::env::temp_dir().join(format!("dfuav-role-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("my src")).unwrap();
        let (exe, a, b) = (dir.join("dfuav-node"), dir.join("a.rs"), dir.join("my src/b.rs"));
        for f in [&a, &b, &exe] {
            std::fs::write(f, "x").unwrap();
        }
        let at = |f: &std::path::Path, s: u64| {
            let t = std::time::UNIX_EPOCH + std::time::Duration::from_secs(s);
            std::fs::File::options().write(true).open(f).unwrap().set_modified(t).unwrap();
        };
        // No dependency list beside it (an installed executable): nothing to compare.
        assert_eq!(newer_source(&exe), None);
        let list = format!("{}: {} {}\n", exe.display(), a.display(), b.display().to_string().replace(' ', "\\ "));
        std::fs::write(dir.join("dfuav-node.d"), list).unwrap();
        at(&a, 1_000);
        at(&b, 1_000);
        at(&exe, 2_000);
        assert_eq!(newer_source(&exe), None, "built after its sources");
        at(&b, 3_000);
        assert_eq!(newer_source(&exe), Some(b.clone()), "a source (with a space in its path) edited since");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn both_executables_take_the_same_role_arguments() {
        let argv = ["dfuav-node", "role", "mpc-inner", "--run-id", "r1", "--config", "c.toml", "--parent", "7"];
        let NodeCli::Role { role, args } = NodeCli::try_parse_from(argv).expect("the supervisor's argument list");
        assert_eq!(role, "mpc-inner");
        let a: RoleArgs = args.into();
        assert_eq!((a.run_id.as_str(), a.parent, a.realtime_hz, a.fifo), ("r1", 7, None, false));
        // Only roles: no command of dfuav-stack runs from dfuav-node.
        assert!(NodeCli::try_parse_from(["dfuav-node", "compare"]).is_err());
        assert!(
            NodeCli::try_parse_from(["dfuav-node", "role", "bogus", "--run-id", "r", "--config", "c", "--parent", "1"])
                .is_err()
        );
    }
}
