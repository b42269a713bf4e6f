//! Heap allocations per cycle of each stage's step in steady state, counted by a global allocator
//! (allocation-counter). Our step code allocates nothing: the estimator, the plant, the LQTI loops
//! and the supervisor's cycle (reference, mission logic, flight log, fallback) none at all, and an
//! MPC loop exactly the allocations of its clarabel solves (one per solve in clarabel 0.11, in its
//! timers; measured on a bare clarabel problem by `control/tests/alloc.rs`). iceoryx2's own per wake
//! is measured below.

use control::tracker::ControllerKind;
use dfuav::trajectory::Scenario;
use flight::cascade::{Cascade, CycleMsgs};
use flight::mission::{Mission, Recorder};
use runfile::{Disturbance, SimConfig};
use supervisor::fallback::LqrHold;

/// Heap allocations while `f` runs (allocation-counter's global allocator).
fn count<R>(f: impl FnOnce() -> R) -> (R, u64) {
    let mut r = None;
    let info = allocation_counter::measure(|| r = Some(f()));
    (r.expect("ran"), info.count_total)
}

/// (clarabel solves, ticks) so far of every operating point's MPC of a stage.
fn solves<'a>(trackers: impl Iterator<Item = &'a control::tracker::Tracker>) -> (u64, u64) {
    trackers
        .map(|t| t.mpc_counters().map_or((0, 0), |c| (c.solves - c.unconstrained - c.active_set, c.solves)))
        .fold((0, 0), |a, b| (a.0 + b.0, a.1 + b.1))
}

/// clarabel 0.11.1 allocates once per interior-point solve (`control/tests/alloc.rs`).
const CLARABEL_ALLOCATIONS_PER_SOLVE: u64 = 1;

#[test]
fn no_step_allocates_in_steady_state_but_the_mpc_loops_clarabel_solves() {
    for (scenario, kind) in [
        (Scenario::Fb, ControllerKind::Mpc),
        (Scenario::Htol, ControllerKind::Mpc),
        (Scenario::Fb, ControllerKind::Lqti),
        (Scenario::Htol, ControllerKind::Lqti),
    ] {
        let cfg = SimConfig::new(scenario, kind, Disturbance::WindUncertainty, 1);
        let v = dfuav::Vehicle::new(cfg.vehicle.clone()).unwrap();
        let mut c = Cascade::new(kind, &v, cfg.schedule_mode(), &cfg.tuning()).unwrap();
        let mut plant = cfg.plant(&v).unwrap();
        let mut mission = Mission::new(&cfg, &v).unwrap();
        let mut rec = Recorder::new(&cfg, &v).unwrap();
        let schedule = dfuav::schedule::Schedule::on_grid(&v, cfg.schedule_mode(), &cfg.cascade.points).unwrap();
        let ts_s = cfg.cascade.inner.ts_s;
        let bounds = supervisor::fallback::CommandBounds::of(&v, &cfg.cascade.outer, ts_s);
        let mut hold = LqrHold::design(&v, schedule.level_points(), ts_s, bounds).unwrap();
        let mut applied = [0.0; 4];
        let (mut e, mut o, mut i, mut p, mut sup, mut fb) = (0, 0, 0, 0, 0, 0);
        let (from, to) = (200, 600);
        let (mut solves_o, mut solves_i) = ((0, 0), (0, 0));
        for k in 0..to {
            if k == from {
                solves_o = solves(c.outer.points().iter().map(|l| l.tracker()));
                solves_i = solves(c.inner.points().iter().map(|l| l.tracker()));
            }
            let (r, cr) = count(|| mission.reference(k).unwrap());
            let (m, pm) = count(|| plant.measure_msg(&r.header));
            let (est, ce) = count(|| c.estimator.step(&m, &r));
            let ((sp, so), co) = count(|| c.outer.step(&est, &r).unwrap());
            let ((cmd, si), ci) = count(|| c.inner.step(&est, &sp, &r).unwrap());
            // The fallback's command for the same measurement (engaged once, before the window).
            if k == 100 {
                assert!(hold.engage(&m, 1.0));
            }
            let (alt, cf) =
                count(|| hold.command(&m, k as f64 * 0.01, Some(&r.now), Some(&applied), sp.throttle_floor));
            assert!(k < 100 || alt.is_some(), "the fallback answers");
            c.estimator.on_command(&cmd);
            c.outer.on_command(&cmd);
            let (truth, pa) = count(|| plant.apply(&cmd));
            applied = truth.applied;
            let cycle = CycleMsgs { estimate: est, setpoint: sp, cmd, outer: so, inner: si };
            let (ok, cm) = count(|| {
                mission.observe(&m, &r);
                rec.record(&r, &cycle, Some(&truth))
            });
            assert!(ok, "{scenario:?} {kind:?}: the flight diverged at cycle {k}");
            if k >= from {
                (e, o, i, p) = (e + ce, o + co, i + ci, p + pm + pa);
                (sup, fb) = (sup + cr + cm, fb + cf);
            }
        }
        // (clarabel solves, ticks): a tick whose unconstrained optimum met the bounds, or that the
        // active-set passes settled, calls no clarabel.
        let (end_o, end_i) = (
            solves(c.outer.points().iter().map(|l| l.tracker())),
            solves(c.inner.points().iter().map(|l| l.tracker())),
        );
        let (solves_o, ticks_o) = (end_o.0 - solves_o.0, end_o.1 - solves_o.1);
        let (solves_i, ticks_i) = (end_i.0 - solves_i.0, end_i.1 - solves_i.1);
        println!(
            "{scenario:?} {kind:?}, cycles {from}..{to}: allocations: estimator {e}, position loop {o} ({solves_o} solves of {ticks_o} ticks), \
             attitude loop {i} ({solves_i} solves of {ticks_i} ticks), plant {p}, supervisor {sup}, fallback {fb}"
        );
        assert_eq!((e, p, sup, fb), (0, 0, 0, 0), "{scenario:?} {kind:?}: estimator, plant, supervisor, fallback");
        assert_eq!(o, solves_o * CLARABEL_ALLOCATIONS_PER_SOLVE, "{scenario:?} {kind:?}: position loop");
        assert_eq!(i, solves_i * CLARABEL_ALLOCATIONS_PER_SOLVE, "{scenario:?} {kind:?}: attitude loop");
        if kind == ControllerKind::Mpc {
            assert!(ticks_o >= (to - from) / 2 && ticks_i == to - from, "the MPCs solved");
        }
        if (scenario, kind) == (Scenario::Fb, ControllerKind::Mpc) {
            // The window has bounds active (its attitude loop called clarabel 21 times before the
            // active-set passes): their ticks are among those counted above, which allocate nothing.
            let settled: u64 =
                c.inner.points().iter().filter_map(|l| l.tracker().mpc_counters()).map(|c| c.active_set).sum();
            assert!(settled > 0, "{scenario:?} {kind:?}: no tick was settled by the active-set passes");
        }
    }
}

#[test]
fn what_iceoryx2_allocates_per_wake_is_measured_and_bounded() {
    use bus::msg::ActuatorCmd;
    use bus::port::{Node, Waiter};
    let run_id = format!("alloc{}", std::process::id());
    let node = Node::new("alloc", &run_id).unwrap();
    let mut p = node.publisher(&bus::topic::BENCH_PING).unwrap();
    let s = node.subscriber(&bus::topic::BENCH_PING).unwrap();
    let waiter = Waiter::new().unwrap();
    let _a = waiter.attach(&s).unwrap();
    let (mut send, mut wait, mut drain, mut got) = (0, 0, 0, 0);
    let n = 1000;
    for k in 0..n + 100 {
        let c = ActuatorCmd { throttle: 0.5, ..Default::default() };
        let (_, a) = count(|| p.send(c).unwrap());
        let (_, b) = count(|| waiter.wait(std::time::Duration::from_millis(100)).unwrap());
        let (r, d) = count(|| s.drain(|_| {}).unwrap());
        if k >= 100 {
            (send, wait, drain, got) = (send + a, wait + b, drain + d, got + r);
        }
    }
    assert_eq!(got, n, "every sample arrived");
    let per = |x: u64| x as f64 / n as f64;
    println!(
        "iceoryx2 0.10 per wake: publish (loan, send, notify) {} allocations, WaitSet wait {}, drain (listener, receive) {}",
        per(send),
        per(wait),
        per(drain)
    );
    // Measured at this commit (iceoryx2 0.10): a publish allocates once and a WaitSet wait twice
    // (its triggered-descriptor vector among them); a drain does not (our bus wrappers included).
    // A ratchet, as above.
    assert!(per(send) <= 1.0, "publish allocates {}", per(send));
    assert!(per(drain) <= 0.0, "drain allocates {}", per(drain));
    assert!(per(wait) <= 2.0, "wait allocates {}", per(wait));
}
