//! Heap allocations per cycle of each stage's step in steady state, counted by a global allocator
//! (allocation-counter). The goal (issue 5) is none; the bounds below are what the stages do now, a
//! ratchet that fails when a change adds allocations: lower them as the control crates lose theirs.

use control::tracker::ControllerKind;
use dfuav::trajectory::Scenario;
use supervisor::cascade::Cascade;
use supervisor::sim::{Disturbance, SimConfig};

/// Heap allocations while `f` runs (allocation-counter's global allocator).
fn count<R>(f: impl FnOnce() -> R) -> (R, u64) {
    let mut r = None;
    let info = allocation_counter::measure(|| r = Some(f()));
    (r.expect("ran"), info.count_total)
}

#[test]
fn no_stage_allocates_more_per_cycle_than_its_bound_and_the_plant_not_at_all() {
    for kind in [ControllerKind::Mpc, ControllerKind::Lqti] {
        let cfg = SimConfig::new(Scenario::Fb, kind, Disturbance::Wind, 1);
        let v = dfuav::Vehicle::new(cfg.vehicle.clone()).unwrap();
        let mut c = Cascade::new(kind, &v, cfg.schedule_mode(), &cfg.tuning()).unwrap();
        let mut plant = cfg.plant(&v).unwrap();
        let mission = supervisor::mission::Mission::new(&cfg, &v).unwrap();
        let (mut e, mut o, mut i, mut p) = (0, 0, 0, 0);
        let n = 400;
        for k in 0..600 {
            let r = mission.reference(k).unwrap();
            let (m, pm) = count(|| plant.measure_msg(&r.header));
            let (est, ce) = count(|| c.estimator.step(&m, &r));
            let ((sp, _), co) = count(|| c.outer.step(&est, &r).unwrap());
            let ((cmd, _), ci) = count(|| c.inner.step(&est, &sp, &r).unwrap());
            c.estimator.on_command(&cmd);
            c.outer.on_command(&cmd);
            let (_, pa) = count(|| plant.apply(&cmd));
            if k >= 200 {
                (e, o, i, p) = (e + ce, o + co, i + ci, p + pm + pa);
            }
        }
        let per = |x: u64| x as f64 / n as f64;
        println!(
            "{kind:?}: allocations per cycle: estimator {}, position loop {}, attitude loop {}, plant {}",
            per(e),
            per(o),
            per(i),
            per(p)
        );
        // (estimator, position loop, attitude loop) per cycle, measured at this commit.
        let bound = match kind {
            ControllerKind::Mpc => (1.0, 51.5, 43.0),
            ControllerKind::Lqti => (1.0, 5.0, 10.0),
        };
        assert_eq!(p, 0, "{kind:?}: the plant allocates");
        assert!(per(e) <= bound.0, "{kind:?}: estimator {} > {}", per(e), bound.0);
        assert!(per(o) <= bound.1, "{kind:?}: position loop {} > {}", per(o), bound.1);
        assert!(per(i) <= bound.2, "{kind:?}: attitude loop {} > {}", per(i), bound.2);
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
