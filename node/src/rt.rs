//! Realtime means of a process: SCHED_FIFO, locked memory, absolute sleeps on CLOCK_MONOTONIC.

/// Asks for SCHED_FIFO at `priority` (1-99) for the calling thread (realtime schedule). Not
/// permitted (no CAP_SYS_NICE, a container) is a warning in the process's log, not a failure:
/// returns whether it was granted.
pub fn request_fifo(what: &str, priority: u8) -> bool {
    request_fifo_for(what, thread_priority::unix::thread_native_id(), priority)
}

/// As [`request_fifo`], for the thread `native` of this process (a helper thread, from its
/// `JoinHandle`'s pthread handle).
pub fn request_fifo_for(what: &str, native: std::os::unix::thread::RawPthread, priority: u8) -> bool {
    use thread_priority::unix::{RealtimeThreadSchedulePolicy, ThreadSchedulePolicy, set_thread_priority_and_policy};
    let value = match thread_priority::ThreadPriorityValue::try_from(priority) {
        Ok(v) => v,
        Err(e) => {
            tracing::warn!("{what}: SCHED_FIFO priority {priority} is invalid ({e}); running SCHED_OTHER");
            return false;
        }
    };
    match set_thread_priority_and_policy(
        native,
        thread_priority::ThreadPriority::Crossplatform(value),
        ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
    ) {
        Ok(()) => true,
        Err(e) => {
            tracing::warn!(
                "{what}: SCHED_FIFO not permitted ({e:?}); running SCHED_OTHER. Grant CAP_SYS_NICE or an rtprio limit to get it."
            );
            false
        }
    }
}

/// [ns] CPU time of the calling thread (`CLOCK_THREAD_CPUTIME_ID`): beside the wall clock, whether
/// the thread ran (CPU ≈ wall) or waited for its core (CPU ≪ wall) over an interval.
pub fn thread_cpu_ns() -> u64 {
    nix::time::clock_gettime(nix::time::ClockId::CLOCK_THREAD_CPUTIME_ID)
        .map_or(0, |t| t.tv_sec() as u64 * 1_000_000_000 + t.tv_nsec() as u64)
}

/// Locks every page the process has mapped now into RAM (`mlockall(MCL_CURRENT)`, which also
/// faults them in), so that the loop takes no page fault on them. Not `MCL_FUTURE`: under a small
/// RLIMIT_MEMLOCK it would make later mappings fail. Not permitted is a warning, not a failure:
/// returns whether it was done.
pub fn lock_memory(what: &str) -> bool {
    use nix::sys::mman::{MlockAllFlags, mlockall};
    match mlockall(MlockAllFlags::MCL_CURRENT) {
        Ok(()) => true,
        Err(e) => {
            tracing::warn!(
                "{what}: could not lock its memory ({e}); page faults may stall it. Raise RLIMIT_MEMLOCK (ulimit -l) or grant CAP_IPC_LOCK."
            );
            false
        }
    }
}

/// Unlocks the process's memory (the supervisor after a realtime run).
pub fn unlock_memory() {
    let _ = nix::sys::mman::munlockall();
}

/// Back to SCHED_OTHER for the calling thread (the supervisor after a realtime run).
pub fn release_fifo() {
    use thread_priority::unix::{
        NormalThreadSchedulePolicy, ThreadSchedulePolicy, set_thread_priority_and_policy, thread_native_id,
    };
    let _ = set_thread_priority_and_policy(
        thread_native_id(),
        thread_priority::ThreadPriority::Crossplatform(thread_priority::ThreadPriorityValue::default()),
        ThreadSchedulePolicy::Normal(NormalThreadSchedulePolicy::Other),
    );
}

/// Sleeps until `deadline_ns` on CLOCK_MONOTONIC (absolute: no drift from the time spent awake).
pub fn sleep_until(deadline_ns: u64) {
    use nix::time::{ClockId, ClockNanosleepFlags, clock_nanosleep};
    let ts = nix::sys::time::TimeSpec::new((deadline_ns / 1_000_000_000) as i64, (deadline_ns % 1_000_000_000) as i64);
    while let Err(nix::errno::Errno::EINTR) =
        clock_nanosleep(ClockId::CLOCK_MONOTONIC, ClockNanosleepFlags::TIMER_ABSTIME, &ts)
    {}
}
