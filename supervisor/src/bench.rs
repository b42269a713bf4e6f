//! `dfuav-stack bench`: the stack under the realtime schedule, and in the same invocation the two
//! baselines its numbers mean something against on a shared, noisy machine: a raw iceoryx2
//! event-driven ping-pong with the same payload and pacing, and the same flight in-process.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Result, bail};
use bus::msg;
use bus::port::{Node, Waiter, Wake};
use bus::topic;
use hdrhistogram::Histogram;

use flight::latency::histogram_ns;
use node::process::{FirstError, connect, event_loop, parent_alive, shutdown_requested};

use crate::latency::{
    Baseline, InProcess, LatencyReport, Machine, OVERHEAD_RATIO_DEFINITION, Probe, RecorderCost, RecorderRun, Steal,
};
use crate::stack::{StackOptions, StackReport};
use flight::latency::Percentiles;
use runfile::SimConfig;

/// What `bench` runs.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// The flight (its first `cycles` cycles are flown).
    pub cfg: SimConfig,
    /// [Hz] realtime rate.
    pub rate_hz: f64,
    /// Cycles of the stack run and round trips of the raw ping-pong.
    pub cycles: u64,
    /// Where each process runs.
    pub pin: node::pin::PinPlan,
    /// Output directory.
    pub out: PathBuf,
    /// The dfuav-stack executable.
    pub exe: PathBuf,
    /// Ask for SCHED_FIFO.
    pub fifo: bool,
    /// The stack records its flight (flight.mcap), as `run` does by default.
    pub record: bool,
    /// Also fly the stack without the recorder (into `out/no-record`) and report the difference.
    pub record_cost: bool,
    /// [s] the machine-noise probe's time on each core, before and after the stack (0: no probe).
    pub probe_s: f64,
}

/// Steal ticks (USER_HZ) of each CPU, from /proc/stat; `None` where the file is not Linux's.
fn steal_ticks() -> Option<Vec<u64>> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let cpus: Vec<u64> = stat
        .lines()
        .filter(|l| l.starts_with("cpu") && l.as_bytes().get(3).is_some_and(u8::is_ascii_digit))
        .map(|l| l.split_whitespace().nth(8).and_then(|v| v.parse().ok()))
        .collect::<Option<_>>()?;
    (!cpus.is_empty()).then_some(cpus)
}

/// Samples the steal of every CPU each `window` on a thread of its own until the returned stop
/// flag is set; the thread's result is the run's [`Steal`] (`None` without /proc/stat).
fn watch_steal(
    window: Duration,
) -> (std::sync::Arc<std::sync::atomic::AtomicBool>, std::thread::JoinHandle<Option<Steal>>) {
    use std::sync::atomic::Ordering;
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = stop.clone();
    let handle = std::thread::spawn(move || {
        let hz = nix::unistd::sysconf(nix::unistd::SysconfVar::CLK_TCK).ok().flatten().unwrap_or(100) as f64;
        let first = steal_ticks()?;
        let (mut last, mut worst, mut stolen, mut windows) = (first.clone(), 0u64, 0u64, 0u64);
        while !flag.load(Ordering::Relaxed) {
            std::thread::sleep(window);
            let now = steal_ticks()?;
            let d: u64 = now.iter().zip(&last).map(|(a, b)| a.saturating_sub(*b)).sum();
            worst = worst.max(d);
            stolen += u64::from(d > 0);
            windows += 1;
            last = now;
        }
        Some(Steal {
            per_cpu_ms: last.iter().zip(&first).map(|(a, b)| a.saturating_sub(*b) as f64 * 1e3 / hz).collect(),
            worst_window_ms: worst as f64 * 1e3 / hz,
            window_ms: window.as_millis() as u64,
            windows_with_steal: stolen,
            windows,
        })
    });
    (stop, handle)
}

/// The name the echo of the raw ping-pong baseline runs under (`dfuav-stack role pong`).
pub const ECHO: &str = "pong";

/// The echo of the raw ping-pong baseline (`dfuav-stack role pong`, not a process of the stack):
/// every ping back as a pong at once, on the same event-driven path (WaitSet wake, drain, loan,
/// send, notify) as a hop of the stack, with no compute.
pub fn echo(args: &crate::roles::RoleArgs) -> Result<()> {
    nix::sys::prctl::set_pdeathsig(nix::sys::signal::Signal::SIGTERM)?;
    if !parent_alive(args.parent) {
        bail!("the bench (pid {}) is already gone", args.parent);
    }
    node::pin::pin_current(args.core)?;
    // Like the stack's stages: SCHED_FIFO at the estimator's priority when the bench asks for it.
    if args.fifo {
        node::rt::request_fifo(ECHO, node::role::fifo_priority(node::role::Role::Estimator));
    }
    let node = Node::new(ECHO, &args.run_id)?;
    let ticks = node.subscriber(&topic::TICK)?;
    let pings = node.subscriber(&topic::BENCH_PING)?;
    let mut pongs = node.publisher(&topic::BENCH_PONG)?;
    connect(&node, &pongs, &topic::BENCH_PONG)?;
    let waiter = Waiter::new()?;
    let _attached = (waiter.attach(&ticks)?, waiter.attach(&pings)?);
    let mut err = FirstError::default();
    event_loop(&waiter, args.parent, || {
        let stop = shutdown_requested(&ticks)?;
        pings.drain(|p| err.keep(pongs.send(*p)))?;
        err.check()?;
        Ok(stop)
    })
}

/// One-way latency of a raw iceoryx2 hop: `n` round trips ping → pong process → back, paced at
/// `rate_hz` like the stack's cycles, each woken by a WaitSet; one-way = round trip / 2. The ping
/// runs on the caller's core (`bench`: the pin plan's plant core), the pong on `pong_core` (the
/// estimator's): the first hop of the chain. With `fifo` both ends run SCHED_FIFO at the plant's and
/// the estimator's priorities, as the stack's processes do (the ping thread returns to SCHED_OTHER
/// after), so that the baseline is taken under the same scheduling as the hops it is compared with.
pub fn raw_ping_pong(
    exe: &Path,
    config: &Path,
    logs: &Path,
    n: u64,
    rate_hz: f64,
    pong_core: Option<usize>,
    fifo: bool,
) -> Result<Histogram<u64>> {
    let run_id = format!("raw{}", std::process::id());
    let node = Node::new("ping", &run_id)?;
    let mut ping = node.publisher(&topic::BENCH_PING)?;
    let pong = node.subscriber(&topic::BENCH_PONG)?;
    let mut tick = node.publisher(&topic::TICK)?;
    let mut extra: Vec<String> = pong_core.map(|c| format!("--core={c}")).into_iter().collect();
    if fifo {
        extra.push("--fifo".into());
    }
    let mut child = crate::roles::spawn_role(exe, ECHO, &run_id, config, logs, &extra, false)?;
    let ping_fifo = fifo && node::rt::request_fifo("ping", node::role::fifo_priority(node::role::Role::Plant));
    let result = (|| -> Result<Histogram<u64>> {
        // The pong's subscriber exists once connected; a ping then waits in its queue.
        connect(&node, &ping, &topic::BENCH_PING)?;
        let waiter = Waiter::new()?;
        let _a = waiter.attach(&pong)?;
        let mut h = histogram_ns();
        let period_ns = (1e9 / rate_hz).round() as u64;
        let t0 = msg::monotonic_ns();
        for i in 0..n + 100 {
            let sent = msg::monotonic_ns();
            ping.send(msg::ActuatorCmd {
                header: msg::Header { cycle: i, ..Default::default() },
                ..Default::default()
            })?;
            let mut back = false;
            while !back {
                if waiter.wait(Duration::from_secs(1))? == Wake::Terminate {
                    bail!("terminated");
                }
                pong.drain(|p| back |= p.header.cycle == i)?;
                if !back && msg::monotonic_ns() - sent > 5_000_000_000 {
                    bail!("no pong for ping {i} within 5 s");
                }
            }
            let rtt = msg::monotonic_ns() - sent;
            if i >= 100 {
                // The first 100 warm the path up (page faults, caches).
                let _ = h.record((rtt / 2).max(1));
            }
            let next = t0 + (i + 1) * period_ns;
            let now = msg::monotonic_ns();
            if next > now {
                std::thread::sleep(Duration::from_nanos(next - now));
            }
        }
        Ok(h)
    })();
    if ping_fifo {
        node::rt::release_fifo();
    }
    let _ = tick.send(msg::Tick { shutdown: 1, ..Default::default() });
    let start = Instant::now();
    while child.try_wait()?.is_none() && start.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(5));
    }
    let _ = child.kill();
    let _ = child.wait();
    result
}

/// Sleeps to absolute deadlines `period_ns` apart on `core` for `duration` and records how late
/// each wake is (a short cyclictest); then runs a fixed workload back to back as long and records
/// each run's thread CPU time (what the machine adds to a thread's CPU clock).
fn probe_core(
    core: usize,
    when: &'static str,
    period_ns: u64,
    duration: Duration,
    fifo: bool,
) -> Result<(Probe, Histogram<u64>)> {
    std::thread::scope(|s| {
        s.spawn(move || -> Result<(Probe, Histogram<u64>)> {
            node::pin::pin_current(Some(core))?;
            let fifo =
                fifo && node::rt::request_fifo("noise probe", node::role::fifo_priority(node::role::Role::Plant));
            let _ = nix::sys::prctl::set_timerslack(1);
            let mut h = histogram_ns();
            let mut work = histogram_ns();
            let n = (duration.as_nanos() as u64 / period_ns).max(1);
            let t0 = msg::monotonic_ns();
            let mut late_wakes = 0;
            for k in 1..=n {
                let deadline = t0 + k * period_ns;
                sleep_until(deadline);
                let late = msg::monotonic_ns().saturating_sub(deadline);
                h.saturating_record(late.max(1));
                late_wakes += u64::from(late > period_ns);
            }
            // Then the same time busy: the fixed workload back to back, each run's CPU time.
            let busy_until = msg::monotonic_ns() + duration.as_nanos() as u64;
            let cpu_start = node::rt::thread_cpu_ns();
            while msg::monotonic_ns() < busy_until {
                let c0 = node::rt::thread_cpu_ns();
                fixed_workload();
                work.saturating_record(node::rt::thread_cpu_ns().saturating_sub(c0).max(1));
            }
            let workload_cpu_s = node::rt::thread_cpu_ns().saturating_sub(cpu_start) as f64 / 1e9;
            let over = work.value_at_quantile(0.5) + WORKLOAD_INFLATED_NS;
            let p = Probe {
                core,
                when: when.to_owned(),
                period_us: period_ns as f64 / 1e3,
                fifo,
                lateness: Percentiles::of(&h),
                late_wakes,
                workload_cpu: Some(Percentiles::of(&work)),
                workload_inflated: if over <= work.max() { work.count_between(over, work.max()) } else { 0 },
                workload_cpu_s,
            };
            Ok((p, h))
        })
        .join()
        .map_err(|_| anyhow::anyhow!("the noise probe's thread panicked"))?
    })
}

/// [ns] how far above its median a run of the probe's fixed workload counts as inflated.
const WORKLOAD_INFLATED_NS: u64 = 100_000;

/// A fixed few microseconds of arithmetic, the same instructions on every call.
fn fixed_workload() {
    let mut acc = 0.0f64;
    for i in 0..4000 {
        acc = std::hint::black_box(acc + f64::from(i) * 1e-9);
    }
    std::hint::black_box(acc);
}

/// Sleeps until `deadline_ns` on CLOCK_MONOTONIC.
fn sleep_until(deadline_ns: u64) {
    use nix::time::{ClockId, ClockNanosleepFlags, clock_nanosleep};
    let ts = nix::sys::time::TimeSpec::new((deadline_ns / 1_000_000_000) as i64, (deadline_ns % 1_000_000_000) as i64);
    while let Err(nix::errno::Errno::EINTR) =
        clock_nanosleep(ClockId::CLOCK_MONOTONIC, ClockNanosleepFlags::TIMER_ABSTIME, &ts)
    {}
}

/// The probe on each of `cores` for `duration` each (one after the other), at the bench's period.
fn probe_machine(
    cores: &[usize],
    when: &'static str,
    period_ns: u64,
    duration: Duration,
    fifo: bool,
) -> Result<Vec<Probe>> {
    let mut out = Vec::new();
    for &c in cores {
        let (p, _) = probe_core(c, when, period_ns, duration, fifo)?;
        out.push(p);
    }
    Ok(out)
}

fn row(name: &str, p: &Percentiles) -> String {
    format!("{name:<24} {:>7} {:>9.1} {:>9.1} {:>9.1} {:>9.1}\n", p.count, p.p50_us, p.p99_us, p.p999_us, p.max_us)
}

/// The misses' attribution and the witness, from latency.json, in a few lines of the report.
fn miss_lines(lat: &LatencyReport) -> String {
    let mut s = String::new();
    if let Some(m) = &lat.misses {
        let causes: Vec<String> = m.by_cause.iter().map(|(c, n)| format!("{c} {n}")).collect();
        s.push_str(&format!(
            "misses by cause: {} → {} stack-attributed (compute + transport) of {}\n",
            causes.join(", "),
            m.stack_attributed,
            m.count
        ));
        for a in m.list.iter().take(8) {
            s.push_str(&format!("  cycle {}: {} at {}: {}\n", a.cycle, a.cause.name(), a.at, a.evidence));
        }
    }
    if let Some(Some(w)) = &lat.witness {
        let per: Vec<String> = w
            .cores
            .iter()
            .map(|c| {
                format!(
                    "core {} {} gaps, {:.1} ms in all, longest {:.2} ms",
                    c.core, c.gaps, c.gap_total_ms, c.gap_max_ms
                )
            })
            .collect();
        s.push_str(&format!(
            "witness (lowest-priority sleeper on every core, during the run, period {:?} µs): {}\n\n",
            w.period_us,
            per.join("; ")
        ));
    }
    s
}

/// Runs the stack in realtime, the raw ping-pong and the in-process flight; writes latency.json
/// (with `baseline.raw_hop` and `overhead_ratio`) and the stack's files into `out`; returns the
/// printed report and the stack's report.
pub fn run(opts: &BenchOptions) -> Result<(String, StackReport)> {
    let stack_opts = StackOptions {
        cfg: opts.cfg.clone(),
        out: opts.out.clone(),
        run_id: format!("bench{}", std::process::id()),
        exe: opts.exe.clone(),
        pin: opts.pin,
        realtime_hz: Some(opts.rate_hz),
        max_cycles: Some(opts.cycles),
        fifo: opts.fifo,
        record: opts.record,
        witness: true,
    };
    let period_ns = (1e9 / opts.rate_hz).round() as u64;
    let probe_time = Duration::from_secs_f64(opts.probe_s.max(0.0));
    // Every core of the machine, read before anything here is pinned (the list follows the
    // calling thread's affinity).
    let cores: Vec<usize> = core_affinity::get_core_ids().unwrap_or_default().iter().map(|c| c.id).collect();
    let mut probes = if opts.probe_s > 0.0 {
        probe_machine(&cores, "before", period_ns, probe_time, opts.fifo)?
    } else {
        Vec::new()
    };
    let (stop, watcher) = watch_steal(Duration::from_millis(100));
    let stack = crate::stack::run(&stack_opts);
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let steal = watcher.join().ok().flatten();
    let (_, report) = stack?;
    if opts.probe_s > 0.0 {
        node::pin::pin_current(None)?;
        probes.extend(probe_machine(&cores, "after", period_ns, probe_time, opts.fifo)?);
    }
    // The recorder's cost: the same flight again without it, right after (same machine state).
    let unrecorded = match opts.record_cost {
        true => {
            let out = opts.out.join("no-record");
            let o = StackOptions {
                out: out.clone(),
                record: false,
                witness: true,
                run_id: format!("bench{}n", std::process::id()),
                ..stack_opts.clone()
            };
            let (_, r) = crate::stack::run(&o)?;
            let lat = LatencyReport::read(&out.join("latency.json"))?;
            Some((r, lat))
        }
        false => None,
    };
    let config = opts.out.join("config.toml").canonicalize()?;
    // Like for like: the raw hop goes from the plant's core to the estimator's, the first hop of
    // the chain (the same core under `chain`, across under `split`).
    node::pin::pin_current(opts.pin.core_of(node::role::Role::Plant))?;
    let pong_core = opts.pin.core_of(node::role::Role::Estimator);
    let raw =
        raw_ping_pong(&opts.exe, &config, &opts.out.join("logs"), opts.cycles, opts.rate_hz, pong_core, opts.fifo)?;
    node::pin::pin_current(None)?;
    let raw_p = Percentiles::of(&raw);
    let inproc = flight::sim::run(&opts.cfg)?;
    let inproc_cycle_us = inproc.loop_wall_s / inproc.rows.len().max(1) as f64 * 1e6;

    let mut lat = LatencyReport::read(&opts.out.join("latency.json"))?;
    let transport_p99 = lat.e2e_transport.p99_us;
    let overhead_ratio = transport_p99 / (4.0 * raw_p.p99_us);
    lat.baseline = Some(Baseline {
        raw_hop: raw_p.clone(),
        in_process: InProcess { cycles: inproc.rows.len() as u64, cycle_mean_us: inproc_cycle_us },
    });
    lat.overhead_ratio = Some(overhead_ratio);
    let recorder = report.recording.as_ref().map(|rec| {
        let without = unrecorded.as_ref().map(|(r, l)| {
            let t = l.e2e_transport.p99_us;
            RecorderRun {
                e2e_transport_p99_us: t,
                e2e_p99_us: l.e2e.p99_us,
                overhead_ratio: t / (4.0 * raw_p.p99_us),
                deadline_misses: r.deadline_misses,
            }
        });
        RecorderCost {
            bytes: rec.bytes,
            messages: rec.messages,
            lost: rec.lost,
            bytes_per_cycle: rec.bytes as f64 / report.cycles.max(1) as f64,
            with: RecorderRun {
                e2e_transport_p99_us: transport_p99,
                e2e_p99_us: lat.e2e.p99_us,
                overhead_ratio,
                deadline_misses: report.deadline_misses,
            },
            without,
        }
    });
    lat.recorder = Some(recorder);
    lat.machine = Some(Machine { steal: steal.clone(), probe: probes.clone() });
    lat.overhead_ratio_definition = Some(OVERHEAD_RATIO_DEFINITION.to_owned());
    lat.write(&opts.out)?;

    let mut s = format!(
        "bench: {} {:?}, realtime at {} Hz, {} cycles, {} of 5 processes SCHED_FIFO, {} memory-locked; deadline misses {} (first at cycle {:?}), stale cycles {}\n\n",
        opts.cfg.scenario.name(),
        opts.cfg.controller,
        opts.rate_hz,
        report.cycles,
        report.sched_fifo_processes,
        report.memory_locked_processes,
        report.deadline_misses,
        report.first_miss_cycle,
        report.stale_cycles
    );
    s.push_str(&miss_lines(&lat));
    s.push_str(&format!("{:<24} {:>7} {:>9} {:>9} {:>9} {:>9}\n", "[µs]", "count", "p50", "p99", "p99.9", "max"));
    for (name, p) in
        [("e2e", &lat.e2e), ("e2e less compute", &lat.e2e_transport), ("plant lateness", &lat.plant_lateness)]
    {
        s.push_str(&row(name, p));
    }
    for (group, ps) in [("hop", &lat.hops), ("stage", &lat.stages)] {
        for (k, p) in ps {
            s.push_str(&row(&format!("{group} {k}"), p));
        }
    }
    s.push_str(&row("raw iceoryx2 hop", &raw_p));
    s.push_str(&format!(
        "\noverhead ratio: e2e less compute p99 / (4 × raw hop p99) = {transport_p99:.1} / (4 × {:.1}) = {overhead_ratio:.2} (goal ≤ 1.2)\n",
        raw_p.p99_us
    ));
    s.push_str(&format!(
        "in-process, same flight: {} cycles, {inproc_cycle_us:.1} µs per cycle (mean)\n",
        inproc.rows.len()
    ));
    let without = lat.recorder.as_ref().and_then(|r| r.as_ref()).and_then(|r| r.without.as_ref());
    match (&report.recording, without) {
        (Some(rec), without) => {
            s.push_str(&format!(
                "flight recorder on: flight.mcap {:.1} MB ({:.0} B per cycle), {} messages, {} lost\n",
                rec.bytes as f64 / 1e6,
                rec.bytes as f64 / report.cycles.max(1) as f64,
                rec.messages,
                rec.lost
            ));
            if let Some(without) = without {
                s.push_str(&format!(
                    "recorder cost: e2e less compute p99 {transport_p99:.1} µs with, {:.1} µs without; overhead ratio {overhead_ratio:.2} with, {:.2} without; misses {} with, {}\n",
                    without.e2e_transport_p99_us,
                    without.overhead_ratio,
                    report.deadline_misses,
                    without.deadline_misses
                ));
            }
        }
        (None, _) => s.push_str("flight recorder off (--no-record)\n"),
    }
    if !report.kernel.is_empty() {
        let per: Vec<String> = report
            .kernel
            .iter()
            .map(|(n, c)| {
                format!("{n} {}/{}/{}", c.minor_faults + c.major_faults, c.involuntary_switches, c.voluntary_switches)
            })
            .collect();
        s.push_str(&format!("kernel counters over the cycles, page faults/preemptions/waits: {}\n", per.join(", ")));
    }
    if !probes.is_empty() {
        s.push_str("machine-noise probe (a lone sleeper to the same deadlines, nothing else of ours running):\n");
        let (mut wakes, mut late) = (0u64, 0u64);
        for p in &probes {
            s.push_str(&format!(
                "  core {} {:<6} {}: lateness p50 {:.1} µs, p99 {:.1} µs, max {:.1} µs; {} of {} wakes later than a period\n",
                p.core,
                p.when,
                if p.fifo { "FIFO" } else { "OTHER" },
                p.lateness.p50_us,
                p.lateness.p99_us,
                p.lateness.max_us,
                p.late_wakes,
                p.lateness.count
            ));
            if let Some(w) = &p.workload_cpu {
                s.push_str(&format!(
                    "    then busy as long, a fixed workload back to back: thread CPU time p50 {:.1} µs, p99.9 {:.1} µs, max {:.1} µs; {} of {} runs more than 100 µs over the median ({:.1} per CPU-second)\n",
                    w.p50_us,
                    w.p999_us,
                    w.max_us,
                    p.workload_inflated,
                    w.count,
                    p.workload_inflated as f64 / p.workload_cpu_s.max(1e-9)
                ));
            }
            wakes += p.lateness.count;
            late += p.late_wakes;
        }
        s.push_str(&format!(
            "  the machine alone: {:.2} late wakes per 1000 periods, i.e. about {:.1} misses in {} cycles; the stack had {}\n",
            1000.0 * late as f64 / wakes.max(1) as f64,
            late as f64 / wakes.max(1) as f64 * report.cycles as f64,
            report.cycles,
            report.deadline_misses
        ));
        let (inflated, cpu_s) =
            probes.iter().fold((0u64, 0.0), |(n, c), p| (n + p.workload_inflated, c + p.workload_cpu_s));
        if cpu_s > 0.0 {
            let compute = lat.misses.as_ref().and_then(|m| m.by_cause.get("compute").copied()).unwrap_or(0);
            s.push_str(&format!(
                "  and it charged a running thread 100 µs or more it did not spend {:.2} times per CPU-second: a compute miss of that size may be the machine's (this run: {} compute misses)\n",
                inflated as f64 / cpu_s,
                compute
            ));
        }
    }
    if let Some(st) = &steal {
        let per: Vec<String> = st.per_cpu_ms.iter().map(|ms| format!("{ms:.0}")).collect();
        s.push_str(&format!(
            "hypervisor steal during the stack run: [{}] ms per CPU; {} of {} windows of {} ms stolen, the worst {:.0} ms\n",
            per.join(", "),
            st.windows_with_steal,
            st.windows,
            st.window_ms,
            st.worst_window_ms
        ));
    }
    Ok((s, report))
}
