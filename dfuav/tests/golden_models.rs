//! Change indication: the trim and the continuous (A, B) of every flight mode against committed
//! golden files. A deliberate model change regenerates them with
//! `UPDATE_GOLDEN=1 cargo test -p dfuav --test golden_models` and shows up as a diff in review.

use std::path::PathBuf;

use dfuav::Vehicle;
use dfuav::linear::{NU, NX, linearise};
use dfuav::trim::{FlightMode, trim_mode};
use serde_json::{Value, json};

fn golden_path(mode: FlightMode) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/golden").join(format!("{}.json", mode.name()))
}

fn current(mode: FlightMode) -> Value {
    let v = Vehicle::nominal();
    let t = trim_mode(&v, mode).unwrap();
    let m = linearise(&v, &t);
    let a: Vec<Vec<f64>> = (0..NX).map(|i| (0..NX).map(|j| m.A[(i, j)]).collect()).collect();
    let b: Vec<Vec<f64>> = (0..NX).map(|i| (0..NU).map(|j| m.B[(i, j)]).collect()).collect();
    json!({
        "trim": {
            "speed_m_s": t.speed_m_s,
            "body_pitch_rad": t.body_pitch_rad,
            "throttle": t.inputs.throttle,
            "elevator_rad": t.inputs.elevator_rad,
        },
        "A": a,
        "B": b,
    })
}

fn flatten(v: &Value, out: &mut Vec<f64>) {
    match v {
        Value::Number(n) => out.push(n.as_f64().unwrap()),
        Value::Array(a) => a.iter().for_each(|x| flatten(x, out)),
        Value::Object(o) => o.values().for_each(|x| flatten(x, out)),
        _ => {}
    }
}

#[test]
fn trims_and_jacobians_match_the_golden_files() {
    for mode in FlightMode::ALL {
        let now = current(mode);
        let path = golden_path(mode);
        if std::env::var_os("UPDATE_GOLDEN").is_some() {
            std::fs::write(&path, serde_json::to_string_pretty(&now).unwrap() + "\n").unwrap();
            continue;
        }
        let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let gold: Value = serde_json::from_str(&text).unwrap();
        let (mut g, mut c) = (Vec::new(), Vec::new());
        flatten(&gold, &mut g);
        flatten(&now, &mut c);
        assert_eq!(g.len(), c.len(), "{mode:?}: layout changed");
        for (k, (x, y)) in g.iter().zip(&c).enumerate() {
            // Central differences are reproducible to rounding; 1e-8 absolute + relative is a change.
            assert!((x - y).abs() <= 1e-8 * (1.0 + x.abs()), "{mode:?} value {k}: golden {x}, now {y}");
        }
    }
}
