//! The controllers of the paper wired in-process as the cascade: estimator → position loop (every
//! M-th cycle) → attitude loop, each a gain-scheduled stage exchanging bus messages. The processes
//! of the stack run the very same stages, one per process, so the two agree bit for bit.

use bus::msg;
use control::tracker::ControllerKind;
use dfuav::Vehicle;
use dfuav::trim::FlightMode;
use estimator::stage::EstimatorStage;
use mpc_inner::stage::InnerStage;
use mpc_outer::stage::OuterStage;
use runfile::cascade::{CascadeConfig, CascadeError};

/// Everything one cycle produced: the messages the stages would have published.
#[derive(Debug, Clone, Copy)]
pub struct CycleMsgs {
    /// The estimate.
    pub estimate: msg::StateEstimate,
    /// The attitude setpoint in force.
    pub setpoint: msg::AttitudeSetpoint,
    /// The command for the plant.
    pub cmd: msg::ActuatorCmd,
    /// The position loop's status.
    pub outer: msg::Status,
    /// The attitude loop's status.
    pub inner: msg::Status,
}

/// The three controller stages in one process, in the order the stack runs them.
pub struct Cascade {
    /// Estimator.
    pub estimator: EstimatorStage,
    /// Position loop.
    pub outer: OuterStage,
    /// Attitude loop.
    pub inner: InnerStage,
}

impl Cascade {
    /// Designs every stage for `kind` over the operating points of a `mode` run of the nominal vehicle.
    pub fn new(kind: ControllerKind, v: &Vehicle, mode: FlightMode, cfg: &CascadeConfig) -> Result<Self, CascadeError> {
        Ok(Self {
            estimator: cfg.estimator_stage(v, mode)?,
            outer: cfg.outer_stage(kind, v, mode)?,
            inner: cfg.inner_stage(kind, v, mode)?,
        })
    }

    /// One control cycle: measurement and reference in, actuator command out; the command is fed
    /// back to the estimator and the position loop as the processes receive it.
    pub fn step(&mut self, meas: &msg::Measurement, r: &msg::Reference) -> Result<CycleMsgs, CascadeError> {
        let estimate = self.estimator.step(meas, r);
        let (setpoint, outer) = self.outer.step(&estimate, r)?;
        let (cmd, inner) = self.inner.step(&estimate, &setpoint, r)?;
        self.estimator.on_command(&cmd);
        self.outer.on_command(&cmd);
        Ok(CycleMsgs { estimate, setpoint, cmd, outer, inner })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dfuav::loops::Reference;
    use dfuav::trim::{FlightMode, trim_mode};
    use dfuav::wind::WindParams;
    use nalgebra::Vector3;
    use plant::{Plant, PlantConfig};

    struct Hold {
        pos_err_m: f64,
        att_track_err_rad: f64,
        /// The last estimate's (mass, design mass) [kg], as published.
        mass_kg: (f64, f64),
    }

    /// Hovers at 40 m for `cycles`; returns the worst errors over the last second.
    fn hover_hold(kind: ControllerKind, cfg: PlantConfig, cycles: usize) -> Hold {
        let v = Vehicle::nominal();
        let mut c = Cascade::new(kind, &v, FlightMode::Hover, &CascadeConfig::default()).unwrap();
        hover_hold_with(&mut c, cfg, cycles)
    }

    /// [`hover_hold`] with a cascade of the nominal vehicle already built.
    fn hover_hold_with(c: &mut Cascade, cfg: PlantConfig, cycles: usize) -> Hold {
        let trim = trim_mode(&Vehicle::nominal(), FlightMode::Hover).unwrap();
        let mut s0 = trim.state;
        s0.pos_ned_m = Vector3::new(0.0, 0.0, -40.0);
        let mut p = Plant::new(&cfg, s0, trim.inputs).unwrap();
        let r = Reference { pos_ned_m: s0.pos_ned_m, ..Reference::default() };
        let mut r_msg = msg::Reference { now: msg::PreviewPoint::from_reference(&r), ..Default::default() };
        r_msg.header.flags = msg::flags::ARMED;
        let mut h = Hold { pos_err_m: 0.0, att_track_err_rad: 0.0, mass_kg: (0.0, 0.0) };
        for k in 0..cycles {
            r_msg.header.cycle = k as u64;
            let m = p.measure_msg(&r_msg.header);
            let out = c.step(&m, &r_msg).unwrap();
            p.apply(&out.cmd);
            h.mass_kg = (out.estimate.mass_kg, out.estimate.design_mass_kg);
            if k + 100 >= cycles {
                let b = &p.state().body;
                h.pos_err_m = h.pos_err_m.max((b.pos_ned_m - r.pos_ned_m).norm());
                // Attitude error against the attitude the position loop commands.
                let cmd = Vector3::from(out.setpoint.att_err_cmd_rad);
                let want = dfuav::loops::attitude_of(&trim, &r, &cmd);
                h.att_track_err_rad = h.att_track_err_rad.max(want.angle_to(&b.att_ned_from_body));
            }
        }
        h
    }

    #[test]
    fn every_operating_point_has_a_detectable_observer_and_stable_loops_with_both_laws() {
        let v = Vehicle::nominal();
        // The hover branch's points (0 to 17.5 m/s, the transition mode's 10 m/s among them) and cruise.
        for mode in [FlightMode::Hover, FlightMode::Cruise] {
            for kind in [ControllerKind::Mpc, ControllerKind::Lqti] {
                // Building a stage refuses a point whose augmented model fails the rank test.
                let c = Cascade::new(kind, &v, mode, &CascadeConfig::default()).unwrap();
                let rho_e = c.estimator.spectral_radii();
                let rho_o: Vec<f64> =
                    c.outer.points().iter().map(|p| p.tracker().closed_loop_spectral_radius).collect();
                let rho_i: Vec<f64> =
                    c.inner.points().iter().map(|p| p.tracker().closed_loop_spectral_radius).collect();
                println!("{mode:?} {kind:?}: observer {rho_e:.5?}, outer loop {rho_o:.5?}, inner loop {rho_i:.5?}");
                assert!(!rho_e.is_empty() && rho_e.len() == rho_o.len() && rho_o.len() == rho_i.len());
                for r in rho_e.iter().chain(&rho_o).chain(&rho_i) {
                    assert!(*r < 1.0, "{mode:?} {kind:?}: {rho_e:?} {rho_o:?} {rho_i:?}");
                }
            }
        }
    }

    #[test]
    fn hover_holds_in_a_steady_wind_with_both_controllers() {
        for kind in [ControllerKind::Mpc, ControllerKind::Lqti] {
            let cfg = PlantConfig {
                wind: WindParams { mean_ned_m_s: [2.0, 1.0, 0.0], ..Default::default() },
                seed: 3,
                ..Default::default()
            };
            let h = hover_hold(kind, cfg, 3000);
            println!("{kind:?}: max position error {:.4} m over the last second, with sensor noise", h.pos_err_m);
            assert!(h.pos_err_m < 0.1, "{kind:?}: position error {}", h.pos_err_m);
        }
    }

    #[test]
    fn the_estimator_finds_the_mass_in_hover_and_filters_with_the_nearest_design() {
        use estimator::stage::MASS_FACTORS;
        let m0 = Vehicle::nominal().params().mass_kg;
        for (factor, design) in [(1.0, 1.0), (0.72, 0.7), (1.18, 1.2), (0.86, 0.9)] {
            for adapt in [true, false] {
                let mut tuning = CascadeConfig::default();
                tuning.estimator.mass_adaptation = adapt;
                let v = Vehicle::nominal();
                let mut c = Cascade::new(ControllerKind::Lqti, &v, FlightMode::Hover, &tuning).unwrap();
                let cfg = PlantConfig {
                    vehicle_factors: Some(dfuav::uncertainty::VehicleFactors { mass: factor, ..Default::default() }),
                    seed: 5,
                    ..Default::default()
                };
                let h = hover_hold_with(&mut c, cfg, 1500);
                let (m, md) = (c.estimator.mass_kg(), c.estimator.design_mass_kg());
                assert_eq!(h.mass_kg, (m, md), "the estimate publishes both");
                println!(
                    "mass ×{factor}, adaptation {adapt}: estimate {m:.4} kg, design {md:.3} kg, hold {:.3} m",
                    h.pos_err_m
                );
                assert!(h.pos_err_m < 0.1, "×{factor}: position error {} m", h.pos_err_m);
                if adapt {
                    assert!((m / (factor * m0) - 1.0).abs() < 0.01, "×{factor}: estimate {m} kg");
                    assert!(MASS_FACTORS.contains(&design));
                    assert!((md - design * m0).abs() < 1e-9, "×{factor}: design {md} kg, want {}", design * m0);
                } else {
                    assert_eq!((m, md), (m0, m0), "without adaptation the nominal mass throughout");
                }
            }
        }
    }

    #[test]
    fn a_restarted_estimator_goes_on_with_the_mass_design_it_had() {
        let m0 = Vehicle::nominal().params().mass_kg;
        let mut tuning = CascadeConfig::default();
        tuning.estimator.mass_adaptation = true;
        let v = Vehicle::nominal();
        let cfg = PlantConfig {
            vehicle_factors: Some(dfuav::uncertainty::VehicleFactors { mass: 1.18, ..Default::default() }),
            seed: 5,
            ..Default::default()
        };
        let mut c = Cascade::new(ControllerKind::Lqti, &v, FlightMode::Hover, &tuning).unwrap();
        let (m, md) = hover_hold_with(&mut c, cfg.clone(), 1500).mass_kg;
        assert!((md - 1.2 * m0).abs() < 1e-9, "the 1.2 design before the restart: {md} kg");
        // The restarted process: its first estimate flies the same design, the mass estimate
        // goes on from the old one (one low-pass step), and the hover holds.
        let mut again = Cascade::new(ControllerKind::Lqti, &v, FlightMode::Hover, &tuning).unwrap();
        again.estimator.resume_mass(m, md);
        assert_eq!((again.estimator.mass_kg(), again.estimator.design_mass_kg()), (m, md));
        let (m1, md1) = hover_hold_with(&mut again, cfg.clone(), 1).mass_kg;
        assert_eq!(md1, md);
        assert!((m1 - m).abs() < 0.01 * m, "{m1} kg after one step from {m} kg");
        let h = hover_hold_with(&mut again, cfg, 1500);
        assert!(h.pos_err_m < 0.1, "position error {} m after the restart", h.pos_err_m);
        assert_eq!(h.mass_kg.1, md);
        // What a disarmed estimate carries (zeros), a non-finite value, or a stage without the
        // adaptation: ignored, the nominal design kept.
        for (adapt, m, md) in [(true, 0.0, 0.0), (true, f64::NAN, md), (true, m, f64::INFINITY), (false, m, md)] {
            let mut t = tuning.clone();
            t.estimator.mass_adaptation = adapt;
            let mut c = Cascade::new(ControllerKind::Lqti, &v, FlightMode::Hover, &t).unwrap();
            c.estimator.resume_mass(m, md);
            assert_eq!((c.estimator.mass_kg(), c.estimator.design_mass_kg()), (m0, m0), "{adapt} {m} {md}");
        }
    }

    #[test]
    fn a_constant_unknown_force_and_torque_leave_no_steady_offset() {
        for kind in [ControllerKind::Mpc, ControllerKind::Lqti] {
            let cfg = PlantConfig {
                noise: plant::SensorNoise { pos_m: 0.0, vel_m_s: 0.0, att_deg: 0.0, rate_deg_s: 0.0 },
                external_force_body_n: [3.0, -2.0, 4.0],
                external_moment_body_n_m: [0.2, -0.15, 0.05],
                ..Default::default()
            };
            let h = hover_hold(kind, cfg.clone(), 6000);
            println!(
                "{kind:?}: steady position error {:.2e} m, attitude tracking error {:.2e} rad",
                h.pos_err_m, h.att_track_err_rad
            );
            assert!(h.pos_err_m < 1e-3, "{kind:?}: position error {} m", h.pos_err_m);
            assert!(h.att_track_err_rad < 1e-4, "{kind:?}: attitude error {} rad", h.att_track_err_rad);
            // With the mass adaptation the 4 N down reads as 0.41 kg more and the estimator flies
            // the 1.1 design, while the loops keep the nominal model: their integrators (the
            // LQTI's, the MPC's `mpc_integral`) remove the offset that leaves.
            let mut tuning = CascadeConfig::default();
            tuning.estimator.mass_adaptation = true;
            tuning.outer.mpc_integral = true;
            tuning.inner.mpc_integral = true;
            let v = Vehicle::nominal();
            let mut c = Cascade::new(kind, &v, FlightMode::Hover, &tuning).unwrap();
            let h = hover_hold_with(&mut c, cfg, 6000);
            let md = c.estimator.design_mass_kg();
            println!(
                "{kind:?}, mass adaptation (design {md:.2} kg): steady position error {:.2e} m, attitude tracking error {:.2e} rad",
                h.pos_err_m, h.att_track_err_rad
            );
            assert!((md / v.params().mass_kg - 1.1).abs() < 1e-9, "{kind:?}: design {md} kg");
            assert!(h.pos_err_m < 1e-3, "{kind:?}, mass adaptation: position error {} m", h.pos_err_m);
            assert!(
                h.att_track_err_rad < 1e-3,
                "{kind:?}, mass adaptation: attitude error {} rad",
                h.att_track_err_rad
            );
        }
    }

    /// Worst position error over the second half of a constant-acceleration reference (0.5 m/s²
    /// north from rest at 40 m, 6 s) in still air with a perfect model: nominal vehicle, no sensor
    /// noise, actuators without lag; cycle `ts` [s] (position loop at 2 ts).
    fn constant_acceleration(kind: ControllerKind, feedforward: bool, ts: f64) -> f64 {
        use dfuav::feedforward::FeedforwardTable;
        let mut vp = dfuav::VehicleParams::default();
        vp.actuators.lag_time_constant_s = 2e-3;
        let v = Vehicle::new(vp.clone()).unwrap();
        let hover = trim_mode(&v, FlightMode::Hover).unwrap();
        let a = 0.5;
        let reference = |t: f64| Reference {
            pos_ned_m: Vector3::new(0.5 * a * t * t, 0.0, -40.0),
            vel_ned_m_s: Vector3::new(a * t, 0.0, 0.0),
            ..Reference::default()
        };
        let mut cfg = CascadeConfig::default();
        cfg.inner.ts_s = ts;
        cfg.outer.ts_s = 2.0 * ts;
        let horizon = cfg.outer.horizon;
        let table = FeedforwardTable::new(&v, reference, |_| hover, ts, 8.0).unwrap();
        let point = |t: f64| {
            let r = reference(t);
            if feedforward {
                msg::PreviewPoint::with_feedforward(&r, table.at(t))
            } else {
                msg::PreviewPoint::from_reference(&r)
            }
        };
        let mut c = Cascade::new(kind, &v, FlightMode::Hover, &cfg).unwrap();
        let r0 = reference(0.0);
        let trim0 = point(0.0).trim(&hover);
        let att0 = r0.trim_attitude(&trim0);
        let s0 = dfuav::State {
            pos_ned_m: r0.pos_ned_m,
            vel_body_m_s: att0.inverse() * r0.vel_ned_m_s,
            att_ned_from_body: att0,
            omega_body_rad_s: trim0.state.omega_body_rad_s,
        };
        let pc = PlantConfig {
            vehicle: vp,
            noise: plant::SensorNoise { pos_m: 0.0, vel_m_s: 0.0, att_deg: 0.0, rate_deg_s: 0.0 },
            plant_steps_per_cycle: (ts / dfuav::PLANT_DT_S).round() as u32,
            ..Default::default()
        };
        let mut p = Plant::new(&pc, s0, trim0.inputs).unwrap();
        let cycles = (6.0 / ts).round() as usize;
        let mut worst = 0.0f64;
        for k in 0..cycles {
            let t = k as f64 * ts;
            let mut r = msg::Reference { now: point(t), preview_len: horizon as u32, ..Default::default() };
            for (j, pp) in r.preview.iter_mut().take(horizon).enumerate() {
                *pp = point(t + j as f64 * 2.0 * ts);
            }
            r.header.cycle = k as u64;
            r.header.flags = msg::flags::ARMED;
            let m = p.measure_msg(&r.header);
            let out = c.step(&m, &r).unwrap();
            p.apply(&out.cmd);
            if k >= cycles / 2 {
                worst = worst.max((p.state().body.pos_ned_m - reference(t + ts).pos_ned_m).norm());
            }
        }
        worst
    }

    #[test]
    fn the_feedforward_tracks_a_constant_acceleration_with_an_error_that_shrinks_with_the_step() {
        for kind in [ControllerKind::Mpc, ControllerKind::Lqti] {
            let without = constant_acceleration(kind, false, 0.01);
            let coarse = constant_acceleration(kind, true, 0.01);
            let fine = constant_acceleration(kind, true, 0.005);
            println!(
                "{kind:?}: worst error without feedforward {without:.4} m, with {coarse:.2e} m (10 ms), {fine:.2e} m (5 ms)"
            );
            assert!(coarse < without / 20.0, "{kind:?}: {coarse} vs {without} without feedforward");
            assert!(fine < 0.75 * coarse, "{kind:?}: {fine} (5 ms) vs {coarse} (10 ms)");
        }
    }
}
