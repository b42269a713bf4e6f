//! Nothing from another process takes the supervisor down (issue 15, item 5): a rogue publisher
//! on a live realtime stack's topics (random bytes, NaN, huge values, wrong sequence numbers, a
//! flood at 10× the rate) is refused message by message and counted, and the flight completes.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use bus::msg::{self, Source};
use bus::port::{Message, Node, Publisher};
use bus::topic::{self, Topic};
use control::tracker::ControllerKind;
use dfuav::trajectory::Scenario;
use runfile::Disturbance;
use stack_tests::{config, scratch_in};

const EXE: &str = env!("CARGO_BIN_EXE_dfuav-stack-it");

/// SplitMix64: the rogue's bytes, seeded.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn f64(&mut self) -> f64 {
        f64::from_bits(self.next())
    }
    fn fill<const N: usize>(&mut self) -> [f64; N] {
        std::array::from_fn(|_| self.f64())
    }
    fn header(&mut self) -> msg::Header {
        msg::Header {
            cycle: self.next(),
            seq: 0,
            sim_time_ns: self.next(),
            origin_ns: self.next(),
            publish_ns: self.next(),
            source: self.next() as u32,
            flags: self.next() as u32,
        }
    }
}

/// The four bad forms of a message, each refused by some check of the supervisor's subscriber.
trait Forge: Message + Sized {
    /// Every field from random bits.
    fn random(r: &mut Rng) -> Self;
    /// A valid message with one field NaN.
    fn nan(r: &mut Rng) -> Self;
    /// A value far out of range (or a header no flight can have).
    fn huge(r: &mut Rng) -> Self;
    /// A message whose payload would pass (sent with a sequence number that does not increase).
    fn valid(r: &mut Rng) -> Self;
}

fn unit_state_measurement() -> msg::Measurement {
    msg::Measurement {
        att_ned_from_body_wxyz: [1.0, 0.0, 0.0, 0.0],
        pos_ned_m: [0.0, 0.0, -20.0],
        ..Default::default()
    }
}

impl Forge for msg::Measurement {
    fn random(r: &mut Rng) -> Self {
        Self {
            header: r.header(),
            pos_ned_m: r.fill(),
            vel_body_m_s: r.fill(),
            att_ned_from_body_wxyz: r.fill(),
            omega_body_rad_s: r.fill(),
        }
    }
    fn nan(_: &mut Rng) -> Self {
        let mut m = unit_state_measurement();
        m.vel_body_m_s[1] = f64::NAN;
        m
    }
    fn huge(_: &mut Rng) -> Self {
        let mut m = unit_state_measurement();
        m.att_ned_from_body_wxyz = [1e300, 0.0, 0.0, 0.0];
        m
    }
    fn valid(_: &mut Rng) -> Self {
        unit_state_measurement()
    }
}

impl Forge for msg::StateEstimate {
    fn random(r: &mut Rng) -> Self {
        Self {
            header: r.header(),
            x: r.fill(),
            d: r.fill(),
            cov_trace: r.f64(),
            mass_kg: r.f64(),
            design_mass_kg: r.f64(),
        }
    }
    fn nan(_: &mut Rng) -> Self {
        let mut e = Self::default();
        e.d[3] = f64::NAN;
        e
    }
    fn huge(_: &mut Rng) -> Self {
        Self { cov_trace: -1e300, ..Default::default() }
    }
    fn valid(_: &mut Rng) -> Self {
        Self::default()
    }
}

impl Forge for msg::AttitudeSetpoint {
    fn random(r: &mut Rng) -> Self {
        Self { header: r.header(), throttle_dev: r.f64(), att_err_cmd_rad: r.fill(), throttle_floor: r.f64() }
    }
    fn nan(_: &mut Rng) -> Self {
        Self { throttle_dev: f64::NAN, ..Default::default() }
    }
    fn huge(_: &mut Rng) -> Self {
        Self { throttle_dev: 1e300, ..Default::default() }
    }
    fn valid(_: &mut Rng) -> Self {
        Self::default()
    }
}

impl Forge for msg::ActuatorCmd {
    fn random(r: &mut Rng) -> Self {
        let u: [f64; 4] = r.fill();
        Self {
            header: r.header(),
            throttle: u[0],
            aileron_rad: u[1],
            elevator_rad: u[2],
            rudder_rad: u[3],
            dev: r.fill(),
            vanes_target_dev_rad: r.fill(),
        }
    }
    fn nan(_: &mut Rng) -> Self {
        Self { throttle: 0.5, aileron_rad: f64::NAN, ..Default::default() }
    }
    fn huge(_: &mut Rng) -> Self {
        Self { throttle: 7.0, elevator_rad: 1e300, ..Default::default() }
    }
    fn valid(_: &mut Rng) -> Self {
        Self { throttle: 0.5, ..Default::default() }
    }
}

impl Forge for msg::GroundTruth {
    fn random(r: &mut Rng) -> Self {
        Self {
            header: r.header(),
            pos_ned_m: r.fill(),
            vel_body_m_s: r.fill(),
            att_ned_from_body_wxyz: r.fill(),
            omega_body_rad_s: r.fill(),
            cmd_received_ns: r.next(),
            applied: r.fill(),
            lateness_ns: r.next(),
            deadline_misses: r.next(),
            effective: r.fill(),
            deadline_ns: r.next(),
            step_cpu_ns: r.next(),
        }
    }
    fn nan(_: &mut Rng) -> Self {
        let mut t = Self::from_state(&unit_state_measurement().state());
        t.omega_body_rad_s[2] = f64::NAN;
        t
    }
    fn huge(_: &mut Rng) -> Self {
        // A valid state from a cycle no flight has, with every count at its maximum.
        let mut t = Self::from_state(&unit_state_measurement().state());
        t.header.cycle = u64::MAX / 2;
        t.header.source = Source::Plant as u32;
        t.header.flags = msg::flags::HELD;
        (t.lateness_ns, t.deadline_misses, t.cmd_received_ns, t.deadline_ns, t.step_cpu_ns) =
            (u64::MAX, u64::MAX, u64::MAX, u64::MAX, u64::MAX);
        t
    }
    fn valid(_: &mut Rng) -> Self {
        Self::from_state(&unit_state_measurement().state())
    }
}

impl Forge for msg::Status {
    fn random(r: &mut Rng) -> Self {
        Self {
            header: r.header(),
            state: r.next() as u32,
            solver_status: r.next() as u32,
            plan_source: r.next() as u32,
            solved: r.next() as u32,
            compute_ns: r.next(),
            solver_iterations: r.next(),
            solver_failures: r.next(),
            rejects: r.next(),
            input_latency_ns: r.next(),
            window_ns: r.next(),
            cpu_ns: r.next(),
            held_back_ns: r.next(),
        }
    }
    fn nan(r: &mut Rng) -> Self {
        // (No float in a Status: a compute time no process can have.)
        Self { state: 1, solved: 1, compute_ns: u64::MAX - (r.next() % 1000), ..Default::default() }
    }
    fn huge(r: &mut Rng) -> Self {
        let mut s = Self { state: 1, solved: 1, ..Default::default() };
        s.header.source = Source::MpcInner as u32;
        if r.next() % 2 == 0 {
            s.solver_iterations = u64::MAX;
        } else {
            s.header.cycle = u64::MAX - 1; // a valid payload from a cycle no flight has
        }
        s
    }
    fn valid(_: &mut Rng) -> Self {
        let mut s = Self { state: 1, solved: 1, ..Default::default() };
        s.header.source = Source::Estimator as u32;
        s
    }
}

/// One rogue publisher on a topic: its own sequence (1, 2, 3, ... for the bad payloads; a
/// number already used for the valid ones) and the count of what it delivered.
struct Rogue<T: Forge> {
    p: Publisher<T>,
    seq: u64,
    delivered: u64,
    n: u64,
}

impl<T: Forge> Rogue<T> {
    fn new(node: &Node, t: &Topic<T>) -> Self {
        Self { p: node.publisher(t).expect("rogue publisher"), seq: 0, delivered: 0, n: 0 }
    }

    fn send(&mut self, r: &mut Rng) {
        let (mut m, seq) = match self.n % 4 {
            0 => (T::random(r), self.seq + 1),
            1 => (T::nan(r), self.seq + 1),
            2 => (T::huge(r), self.seq + 1),
            // A valid payload under a number this publisher used already: refused as out of sequence.
            _ => (T::valid(r), self.seq.max(1)),
        };
        // The first message of the rogue is a bad payload: its sequence starts there.
        self.seq = self.seq.max(seq);
        m.header_mut().seq = seq;
        if self.n % 4 != 0 {
            m.header_mut().publish_ns = msg::monotonic_ns();
        }
        self.n += 1;
        // Delivered to the supervisor's subscriber (the stack is up: every subscriber is there).
        if self.p.send_as_is(m).expect("rogue send") > 0 {
            self.delivered += 1;
        }
    }
}

#[test]
fn a_rogue_publisher_on_every_topic_the_supervisor_reads_is_refused_and_counted_and_the_flight_completes() {
    let dir = scratch_in(Path::new(env!("CARGO_TARGET_TMPDIR")), "rogue");
    let run_id = "rogue".to_owned();
    let cfg = config(Scenario::Hover, ControllerKind::Mpc, Disturbance::Wind, 9);
    let cycles = 600u64;
    let opts = supervisor::stack::StackOptions {
        cfg,
        out: dir.clone(),
        run_id: run_id.clone(),
        exe: EXE.into(),
        pin: node::pin::PinPlan::default(),
        realtime_hz: Some(100.0),
        max_cycles: Some(cycles),
        fifo: true,
        record: true,
        witness: true,
    };
    let done = Arc::new(AtomicBool::new(false));
    let stop = done.clone();
    // The rogue: once the flight is under way (the plant's first truth), 2 s of bad messages on
    // each of the six topics at 1 kHz (10× the stack's rate), then quiet for the rest of the flight.
    let rogue = std::thread::spawn(move || {
        let node = Node::new("rogue", &run_id).expect("rogue node");
        let watch = node.quiet_subscriber(&topic::GROUND_TRUTH).expect("watch");
        let start = Instant::now();
        let mut seen = false;
        while !seen && !stop.load(Ordering::Relaxed) && start.elapsed() < Duration::from_secs(120) {
            watch.drain(|_| seen = true).expect("watch drain");
            std::thread::sleep(Duration::from_millis(5));
        }
        let mut r = Rng(0x5EED_0015);
        let mut meas = Rogue::new(&node, &topic::MEASUREMENT);
        let mut est = Rogue::new(&node, &topic::STATE_ESTIMATE);
        let mut sp = Rogue::new(&node, &topic::ATTITUDE_SETPOINT);
        let mut cmd = Rogue::new(&node, &topic::ACTUATOR_CMD);
        let mut truth = Rogue::new(&node, &topic::GROUND_TRUTH);
        let mut status = Rogue::new(&node, &topic::STATUS);
        let t0 = Instant::now();
        for i in 0..2000u32 {
            if stop.load(Ordering::Relaxed) {
                break;
            }
            meas.send(&mut r);
            est.send(&mut r);
            sp.send(&mut r);
            cmd.send(&mut r);
            truth.send(&mut r);
            status.send(&mut r);
            // 1 kHz, paced to absolute times (a late wake sends the missed ones at once).
            let next = t0 + Duration::from_millis(u64::from(i) + 1);
            if let Some(d) = next.checked_duration_since(Instant::now()) {
                std::thread::sleep(d);
            }
        }
        [
            ("measurement", meas.delivered),
            ("state_estimate", est.delivered),
            ("attitude_setpoint", sp.delivered),
            ("actuator_cmd", cmd.delivered),
            ("ground_truth", truth.delivered),
            ("status", status.delivered),
        ]
    });
    let run = supervisor::stack::run(&opts);
    done.store(true, Ordering::Relaxed);
    let sent = rogue.join().expect("the rogue thread");
    let (result, report) = run.unwrap_or_else(|e| panic!("the stack under the rogue: {e:#}"));
    // The flight completes, with nothing non-finite or out of the limits applied.
    assert_eq!(result.rows.len() as u64, cycles, "every cycle flown");
    assert!(!result.summary.diverged);
    let v = dfuav::Vehicle::new(opts.cfg.vehicle.clone()).unwrap();
    for row in &result.rows {
        let u = row.cmd.to_vector();
        assert!(u.iter().all(|x| x.is_finite()), "cycle {}: non-finite command applied {u:?}", row.cycle);
        assert!((0.0..=1.0).contains(&u[0]) && u.iter().skip(1).all(|x| x.abs() <= v.vane_limit_rad + 1e-9));
    }
    assert!(report.exits.values().all(|s| s == "exit status: 0"), "{:?}", report.exits);
    // Nothing of the stack was poisoned: the loop flies again once the rogue is quiet, and the
    // stack's own messages all came through.
    assert_eq!(result.rows.last().unwrap().control, flight::sim::Control::Loop, "the loop flies at the end");
    for name in ["measurement", "state_estimate", "ground_truth"] {
        let received = report.topics[name].received;
        assert!(received >= cycles * 9 / 10, "{name}: {received} of the stack's {cycles} messages received");
    }
    // Every bad message that reached the supervisor is refused and counted: the refusals are the
    // rogue's messages (none of the stack's), less only what a full buffer overwrote unread,
    // which its subscriber counts as a gap of the rogue's sequence.
    for (name, n) in sent {
        let t = &report.topics[name];
        let (rejected, gaps) = (t.rejected, t.gaps);
        println!("{name}: rogue delivered {n}, rejected {rejected}, gaps {gaps}: {t:?}");
        assert!(n >= 1000, "{name}: the rogue delivered {n} messages");
        assert!(rejected <= n, "{name}: {rejected} refused, more than the rogue's {n}: a message of the stack refused");
        assert!(rejected + gaps >= n, "{name}: {n} rogue messages, {rejected} refused + {gaps} lost");
        assert!(t.out_of_sequence > 0, "{name}: the repeated sequence numbers are refused");
    }
    for name in ["status", "ground_truth"] {
        assert!(report.topics[name].implausible_header > 0, "{name}: forged cycles refused");
    }
}
