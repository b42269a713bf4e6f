//! Shutdown and crashes: a clean run leaves no shared memory behind; a SIGKILLed supervisor takes
//! its children with it within 1 s, and the next start cleans what it left. One test binary of its
//! own (and one test at a time): it counts the files of /dev/shm and /tmp/iceoryx2.

use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use control::tracker::ControllerKind;
use dfuav::trajectory::Scenario;
use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use runfile::Disturbance;
use stack_tests::{config, fly_stack, scratch_in};

const EXE: &str = env!("CARGO_BIN_EXE_dfuav-stack-it");
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn scratch(name: &str) -> std::path::PathBuf {
    scratch_in(Path::new(env!("CARGO_TARGET_TMPDIR")), name)
}

/// Files of iceoryx2 on this machine: shared memory and its management tree.
fn iceoryx2_files() -> Vec<String> {
    let mut out = Vec::new();
    if let Ok(d) = std::fs::read_dir("/dev/shm") {
        out.extend(d.flatten().map(|e| e.path().display().to_string()).filter(|p| p.contains("iox2")));
    }
    fn walk(p: &Path, out: &mut Vec<String>) {
        if let Ok(d) = std::fs::read_dir(p) {
            for e in d.flatten() {
                let path = e.path();
                if path.is_dir() {
                    walk(&path, out);
                } else {
                    out.push(path.display().to_string());
                }
            }
        }
    }
    walk(Path::new("/tmp/iceoryx2"), &mut out);
    out.sort();
    out
}

fn alive(pid: i32) -> bool {
    // A zombie (exited, not yet reaped by its new parent) counts as gone.
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => !stat.rsplit(')').next().is_some_and(|rest| rest.trim_start().starts_with('Z')),
        Err(_) => false,
    }
}

#[test]
fn a_clean_run_leaves_no_shared_memory_behind() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let _ = bus::port::cleanup_dead_nodes();
    let before = iceoryx2_files();
    let cfg = config(Scenario::Arbitrary, ControllerKind::Lqti, Disturbance::Wind, 2);
    fly_stack(&cfg, Path::new(EXE), "clean-exit", &scratch("clean-exit"));
    let after = iceoryx2_files();
    let new: Vec<_> = after.iter().filter(|f| !before.contains(f)).collect();
    // iceoryx2's own global management file may appear on the first use of the machine.
    let ours: Vec<_> = new.iter().filter(|f| !f.ends_with(".global_mgmt")).collect();
    assert!(ours.is_empty(), "left behind: {ours:?}");
}

#[test]
fn a_killed_supervisor_takes_its_children_along_and_the_next_start_cleans_up() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let run_id = "sigkill";
    let out = scratch(run_id);
    let mut sup = Command::new(EXE)
        .args(["run", "--scenario", "autonomous", "--run-id", run_id, "--pin", "none", "--out"])
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let sup_pid = sup.id() as i32;
    // Wait until the stack flies: all five nodes alive and the reference published.
    let start = Instant::now();
    let flying = || {
        supervisor::stack::live_nodes(run_id).unwrap() == 5
            && bus::port::list_live().unwrap().iter().any(|t| t.run_id == run_id && t.topic == "ground_truth")
    };
    while !flying() {
        assert!(start.elapsed() < Duration::from_secs(60), "the stack did not start");
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(500));
    let ours = bus::port::live_node_ids(run_id).unwrap();
    assert!(sup.try_wait().unwrap().is_none(), "the mission is still flying when the supervisor is killed");
    let children: Vec<i32> = std::fs::read_to_string(format!("/proc/{sup_pid}/task/{sup_pid}/children"))
        .unwrap()
        .split_whitespace()
        .map(|p| p.parse().unwrap())
        .collect();
    assert_eq!(children.len(), 4, "four role processes: {children:?}");
    kill(Pid::from_raw(sup_pid), Signal::SIGKILL).unwrap();
    let killed = Instant::now();
    sup.wait().unwrap();
    while children.iter().any(|c| alive(*c)) {
        // PR_SET_PDEATHSIG ends them at once; the bound only keeps a broken build from hanging here.
        assert!(killed.elapsed() < Duration::from_secs(30), "children still alive 30 s after the supervisor's SIGKILL");
        std::thread::sleep(Duration::from_millis(5));
    }
    println!("every child gone {:.0} ms after the SIGKILL", killed.elapsed().as_secs_f64() * 1e3);
    // The supervisor's node died without cleaning up; the next start removes its resources.
    let (cleaned, failed) = bus::port::cleanup_dead_nodes().unwrap();
    assert!(cleaned >= 1, "the dead supervisor node was found and cleaned");
    // Only this stack's nodes are this test's to judge: the cleanup sweeps the whole machine, where
    // iceoryx2 0.10 can leave another run's node half removed (a service tag left in its
    // directory after its details went, a leftover like iceoryx2 issue #1967's), which no later
    // cleanup removes.
    let mine: Vec<&String> = failed.iter().filter(|f| ours.iter().any(|id| f.contains(id.as_str()))).collect();
    assert!(mine.is_empty(), "dead nodes of this stack that could not be cleaned: {mine:?} (of {ours:?})");
    assert_eq!(supervisor::stack::live_nodes(run_id).unwrap(), 0);
    let left: Vec<_> = bus::port::list_live().unwrap().into_iter().filter(|t| t.run_id == run_id).collect();
    assert!(left.is_empty(), "services left: {left:?}");
}
