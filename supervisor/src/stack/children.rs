//! The processes of a stack as the supervisor holds them: started, watched, signalled, restarted
//! and reaped ([`Children`], the recovery ladder's [`ProcessTable`]), with their kernel counters.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};

use anyhow::{Result, anyhow};
use node::pin::PinPlan;
use node::role::Role;
use serde::{Deserialize, Serialize};

use super::StackOptions;
use crate::recovery::ProcessTable;

/// A process's kernel counters (/proc/PID/stat and /proc/PID/status): a page fault stalls a
/// realtime loop, an involuntary context switch is a preemption.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProcCounters {
    /// Minor page faults (no I/O), the whole process.
    pub minor_faults: u64,
    /// Major page faults (I/O), the whole process.
    pub major_faults: u64,
    /// Voluntary context switches (waits) of the main thread.
    pub voluntary_switches: u64,
    /// Involuntary context switches (preemptions) of the main thread.
    pub involuntary_switches: u64,
    /// [KiB] memory locked into RAM (VmLck) at the end of the cycles: with `mlockall`, every page
    /// the process had mapped, its executable's included.
    pub locked_kib: u64,
    /// [KiB] resident memory (VmRSS) at the end of the cycles.
    pub resident_kib: u64,
}

impl ProcCounters {
    /// The counters of process `pid` now (`None` when it is gone or /proc is not Linux's).
    pub fn read(pid: u32) -> Option<Self> {
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
        // Fields after the command name in parentheses: state is field 3, minflt 10, majflt 12.
        let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
        let field = |n: usize| fields.get(n - 3).and_then(|v| v.parse().ok());
        let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
        let line = |key: &str| {
            status
                .lines()
                .find_map(|l| l.strip_prefix(key))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        };
        Some(Self {
            minor_faults: field(10)?,
            major_faults: field(12)?,
            voluntary_switches: line("voluntary_ctxt_switches:")?,
            involuntary_switches: line("nonvoluntary_ctxt_switches:")?,
            locked_kib: line("VmLck:")?,
            resident_kib: line("VmRSS:")?,
        })
    }

    /// What happened since `before` (the memory as it is now).
    pub fn since(&self, before: &Self) -> Self {
        Self {
            minor_faults: self.minor_faults.saturating_sub(before.minor_faults),
            major_faults: self.major_faults.saturating_sub(before.major_faults),
            voluntary_switches: self.voluntary_switches.saturating_sub(before.voluntary_switches),
            involuntary_switches: self.involuntary_switches.saturating_sub(before.involuntary_switches),
            locked_kib: self.locked_kib,
            resident_kib: self.resident_kib,
        }
    }
}

/// Every process of the stack with its pid and counters now (the supervisor as `supervisor`).
pub(super) fn kernel_snapshot(children: &Children) -> Vec<(String, u32, ProcCounters)> {
    let me = std::process::id();
    std::iter::once(("supervisor".to_owned(), me))
        .chain(children.procs.iter().map(|(r, c, _)| (r.name().to_owned(), c.id())))
        .filter_map(|(name, pid)| ProcCounters::read(pid).map(|c| (name, pid, c)))
        .collect()
}

/// The counters over a run from the snapshots at its start and end, for the processes that kept
/// their pid.
pub(super) fn kernel_counters(
    start: &[(String, u32, ProcCounters)],
    end: &[(String, u32, ProcCounters)],
) -> BTreeMap<String, ProcCounters> {
    end.iter()
        .filter_map(|(name, pid, c)| {
            let (_, _, b) = start.iter().find(|(n, p, _)| n == name && p == pid)?;
            Some((name.clone(), c.since(b)))
        })
        .collect()
}

/// The role processes of a stack and how to start them again.
pub struct Children {
    procs: Vec<(Role, Child, bool)>,
    pin: PinPlan,
    exe: PathBuf,
    run_id: String,
    config: PathBuf,
    logs: PathBuf,
    extra: Vec<String>,
}

impl Children {
    pub(super) fn spawn(opts: &StackOptions, config: &Path, logs: &Path) -> Result<Self> {
        let mut extra: Vec<String> = opts.realtime_hz.map(|hz| format!("--realtime-hz={hz}")).into_iter().collect();
        if opts.fifo {
            extra.push("--fifo".into());
        }
        if opts.record {
            extra.push(format!("--record={}", opts.out.join("rec").display()));
        }
        let mut me = Self {
            pin: opts.pin,
            procs: Vec::new(),
            exe: opts.exe.clone(),
            run_id: opts.run_id.clone(),
            config: config.to_owned(),
            logs: logs.to_owned(),
            extra,
        };
        for role in Role::ALL {
            let extra = me.args_of(role);
            let child =
                crate::roles::spawn_role(&me.exe, role.name(), &me.run_id, &me.config, &me.logs, &extra, false)?;
            me.procs.push((role, child, false));
        }
        Ok(me)
    }

    /// The options of `role`'s process.
    pub(super) fn args_of(&self, role: Role) -> Vec<String> {
        let mut extra = self.extra.clone();
        if let Some(c) = self.pin.core_of(role) {
            extra.push(format!("--core={c}"));
        }
        extra
    }

    /// Whether `role`'s process is stopped now (SIGSTOP: state T in /proc), the evidence of an
    /// outage from outside the stack.
    pub(super) fn stopped(&self, role: Role) -> bool {
        use std::io::{Read, Write};
        self.procs.iter().find(|(r, _, _)| *r == role).is_some_and(|(_, c, _)| {
            // On the supervisor's cycle path at a miss: the path and the file's text in stack
            // buffers (no allocation; a short path is opened through a stack buffer too).
            let mut path = [0u8; 32];
            let mut w = &mut path[..];
            if write!(w, "/proc/{}/stat", c.id()).is_err() {
                return false;
            }
            let len = 32 - w.len();
            let path = <std::ffi::OsStr as std::os::unix::ffi::OsStrExt>::from_bytes(&path[..len]);
            let mut stat = [0u8; 512];
            let n = std::fs::File::open(std::path::Path::new(path)).and_then(|mut f| f.read(&mut stat)).unwrap_or(0);
            // The state is the first field after the command name in parentheses.
            let stat = &stat[..n];
            let state = stat.iter().rposition(|b| *b == b')').and_then(|i| stat[i + 1..].iter().find(|b| **b != b' '));
            matches!(state, Some(b'T' | b't'))
        })
    }

    fn find(&mut self, role: Role) -> Option<&mut (Role, Child, bool)> {
        self.procs.iter_mut().find(|(r, _, _)| *r == role)
    }

    /// An error naming every role process that has exited, with its log's last lines.
    pub(super) fn check_alive(&mut self, logs: &Path) -> Result<()> {
        let mut dead = Vec::new();
        for (role, child, _) in &mut self.procs {
            if let Some(status) = child.try_wait()? {
                let log = std::fs::read_to_string(logs.join(format!("{}.log", role.name()))).unwrap_or_default();
                let tail: Vec<&str> = log.lines().rev().take(5).collect();
                let tail: Vec<&str> = tail.into_iter().rev().collect();
                dead.push(format!("{} exited ({status}): {}", role.name(), tail.join(" | ")));
            }
        }
        if dead.is_empty() { Ok(()) } else { Err(anyhow!("{}", dead.join("; "))) }
    }

    /// Waits up to `grace` for every process to exit, then kills what is left.
    pub(super) fn reap(&mut self, grace: Duration) -> BTreeMap<String, String> {
        let start = Instant::now();
        let mut exits = BTreeMap::new();
        for (role, child, _) in &mut self.procs {
            // A stopped process (a stop fault) cannot act on the shutdown tick.
            let _ = nix::sys::signal::kill(
                nix::unistd::Pid::from_raw(child.id() as i32),
                nix::sys::signal::Signal::SIGCONT,
            );
            let status = loop {
                match child.try_wait() {
                    Ok(Some(s)) => break s.to_string(),
                    Ok(None) if start.elapsed() < grace => std::thread::sleep(Duration::from_millis(5)),
                    _ => {
                        let _ = child.kill();
                        break child.wait().map_or_else(|e| e.to_string(), |s| format!("killed after {grace:?}: {s}"));
                    }
                }
            };
            exits.insert(role.name().to_owned(), status);
        }
        exits
    }
}

impl ProcessTable for Children {
    /// Sends `sig` to `role`'s process; returns its pid.
    fn signal(&mut self, role: Role, sig: nix::sys::signal::Signal) -> Option<i32> {
        let (_, child, _) = self.find(role)?;
        let pid = child.id() as i32;
        nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid), sig).ok().map(|_| pid)
    }

    /// Sends `sig` to `role`'s process if it is still the one of `pid` (not restarted since).
    fn signal_pid(&mut self, role: Role, pid: i32, sig: nix::sys::signal::Signal) -> bool {
        match self.find(role) {
            Some((_, child, _)) if child.id() as i32 == pid => self.signal(role, sig).is_some(),
            _ => false,
        }
    }

    /// `role`'s process has exited: its status, reported once per process.
    fn exited(&mut self, role: Role) -> Option<String> {
        let (_, child, reported) = self.find(role)?;
        if *reported {
            return None;
        }
        let status = child.try_wait().ok().flatten()?;
        *reported = true;
        Some(status.to_string())
    }

    /// Kills `role`'s process if it still runs, removes what it left in shared memory, and starts
    /// it again with `--resume resume` (its log goes on in the same file).
    fn respawn(&mut self, role: Role, resume: &Path) -> Result<()> {
        if let Some((_, child, _)) = self.find(role) {
            if matches!(child.try_wait(), Ok(None)) {
                let _ = child.kill();
            }
            let _ = child.wait();
        }
        let (_, failed) = bus::port::cleanup_dead_nodes()?;
        if !failed.is_empty() {
            tracing::warn!("could not clean {} dead node(s): {}", failed.len(), failed.join("; "));
        }
        let mut extra = self.args_of(role);
        extra.push("--resume".into());
        extra.push(resume.display().to_string());
        let child =
            crate::roles::spawn_role(&self.exe, role.name(), &self.run_id, &self.config, &self.logs, &extra, true)?;
        if let Some(slot) = self.find(role) {
            *slot = (role, child, false);
        }
        Ok(())
    }
}

impl Drop for Children {
    /// On an error path: SIGTERM (each process then drops its ports cleanly), SIGKILL after 2 s.
    fn drop(&mut self) {
        for (_, child, _) in &mut self.procs {
            if matches!(child.try_wait(), Ok(None)) {
                let _ = nix::sys::signal::kill(
                    nix::unistd::Pid::from_raw(child.id() as i32),
                    nix::sys::signal::Signal::SIGTERM,
                );
            }
        }
        self.reap(Duration::from_secs(2));
    }
}
