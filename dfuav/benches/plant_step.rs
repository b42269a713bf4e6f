//! Cost of one 1 kHz RK4 plant step (rigid body + actuators, in turbulent air) and of one Dryden
//! sample, against an in-process baseline of one force-and-moment evaluation (RK4 makes four).
#![allow(missing_docs)]

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use dfuav::trim::{FlightMode, trim_mode};
use dfuav::wind::{Dryden, DrydenParams};
use dfuav::{Inputs, PLANT_DT_S, PlantState, Vehicle, Wind};
use nalgebra::Vector3;

fn plant(c: &mut Criterion) {
    let v = Vehicle::nominal();
    let trim = trim_mode(&v, FlightMode::Transition).expect("transition trims");
    let x0 = PlantState { body: trim.state, actuators: trim.inputs };
    let cmd = Inputs { aileron_rad: 0.02, ..trim.inputs };
    let wind = Wind {
        wind_ned_m_s: Vector3::new(2.0, 1.0, 0.0),
        gust_body_m_s: Vector3::new(0.3, -0.2, 0.1),
        gust_rate_body_rad_s: Vector3::new(0.01, 0.02, -0.01),
    };
    c.bench_function("loads (one force/moment evaluation)", |b| {
        b.iter(|| black_box(v.loads(black_box(&x0.body), black_box(&cmd), black_box(&wind))))
    });
    c.bench_function("plant RK4 step (1 ms)", |b| {
        let mut x = x0;
        b.iter(|| {
            x = v.step(black_box(&x), black_box(&cmd), black_box(&wind), PLANT_DT_S);
            if !x.body.is_finite() || x.body.pos_ned_m.z > 0.0 {
                x = x0;
            }
        })
    });
    c.bench_function("Dryden sample (fixed airspeed)", |b| {
        let mut d = Dryden::new(DrydenParams::default(), 1);
        b.iter(|| black_box(d.sample(black_box(40.0), black_box(10.0), PLANT_DT_S)))
    });
    c.bench_function("Dryden sample (airspeed changing: rediscretisation)", |b| {
        let mut d = Dryden::new(DrydenParams::default(), 1);
        let mut k = 0u64;
        b.iter(|| {
            k += 1;
            black_box(d.sample(40.0, 10.0 + (k % 2) as f64, PLANT_DT_S))
        })
    });
}

criterion_group!(benches, plant);
criterion_main!(benches);
