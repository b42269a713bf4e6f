//! Prints the level-flight trim table from hover to cruise (body pitch; paper pitch = body + 90°).
use dfuav::{Vehicle, trim::TrimTable};

fn main() {
    let v = Vehicle::nominal();
    let step = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(1.0);
    match TrimTable::compute(&v, step) {
        Ok(t) => {
            println!(
                "{:>8} {:>10} {:>9} {:>10} {:>9} {:>6}",
                "speed", "pitch_deg", "throttle", "elev_deg", "alpha_deg", "iters"
            );
            for p in &t.points {
                println!(
                    "{:8.3} {:10.3} {:9.4} {:10.3} {:9.3} {:6}",
                    p.speed_m_s,
                    p.body_pitch_rad.to_degrees(),
                    p.inputs.throttle,
                    p.inputs.elevator_rad.to_degrees(),
                    p.alpha_rad.to_degrees(),
                    p.iterations
                );
            }
        }
        Err(e) => eprintln!("{e}"),
    }
}
