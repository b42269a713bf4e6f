//! Gain scheduling over the trim table: one cascade (estimator, loops, QPs) per operating point,
//! built at start-up; the trim (x*, u*) interpolated continuously in the reference's scheduling
//! speed; the linear models switched at the nearest point with bumpless transfer (estimate, d̂,
//! commands in flight and previous commands carried over).

use control::tracker::{ControllerKind, TrackerError};
use dfuav::Vehicle;
use dfuav::loops::Reference;
use dfuav::trim::{FlightMode, Trim, TrimBranch, trim_mode};
use estimator::StateEstimate;

use crate::cascade::{Cascade, CascadeConfig, CascadeError, Clock, CycleOutput};

/// [m/s] speeds of the operating points on the hover branch `[A]` (spec/control.md asks for at
/// least 0, 3, 5, 8, 10, 15 m/s; this grid is finer and stays below the branch's fold at 19.75 m/s).
pub const HOVER_BRANCH_SPEEDS_M_S: [f64; 8] = [0.0, 2.5, 5.0, 7.5, 10.0, 12.5, 15.0, 17.5];

/// Why the schedule could not be built.
#[derive(Debug, thiserror::Error)]
pub enum ScheduleError {
    /// A trim failed.
    #[error(transparent)]
    Trim(#[from] dfuav::trim::TrimError),
    /// A cascade design failed at an operating point.
    #[error("operating point {speed_m_s} m/s: {source}")]
    Cascade {
        /// Its speed.
        speed_m_s: f64,
        /// The failure.
        source: CascadeError,
    },
}

/// The scheduled controller.
pub struct ScheduledCascade {
    branch: Option<TrimBranch>,
    fixed: Trim,
    points: Vec<(f64, Cascade)>,
    active: usize,
    last: Option<StateEstimate>,
    /// Switches of operating point so far.
    pub switches: u64,
}

impl ScheduledCascade {
    /// The hover branch (hover and transition scenarios) or the single cruise point (`mode` cruise).
    pub fn new(
        kind: ControllerKind,
        v: &Vehicle,
        mode: FlightMode,
        cfg: &CascadeConfig,
    ) -> Result<Self, ScheduleError> {
        let build = |t: &Trim| {
            let what = format!("{} m/s operating point", t.speed_m_s);
            Cascade::new(kind, v, t, cfg, &what)
                .map_err(|source| ScheduleError::Cascade { speed_m_s: t.speed_m_s, source })
        };
        if mode == FlightMode::Cruise {
            let t = trim_mode(v, FlightMode::Cruise)?;
            return Ok(Self {
                branch: None,
                fixed: t,
                points: vec![(t.speed_m_s, build(&t)?)],
                active: 0,
                last: None,
                switches: 0,
            });
        }
        let branch = TrimBranch::hover_branch(v, 0.5f64.to_radians())?;
        let hover = trim_mode(v, FlightMode::Hover)?;
        let mut points = Vec::new();
        for s in HOVER_BRANCH_SPEEDS_M_S.into_iter().filter(|s| *s <= branch.max_speed_m_s()) {
            let t = if s == 0.0 { hover } else { *branch.point_at(s) };
            points.push((t.speed_m_s, build(&t)?));
        }
        Ok(Self { branch: Some(branch), fixed: hover, points, active: 0, last: None, switches: 0 })
    }

    /// The operating point for a reference: interpolated on the branch, or the fixed cruise trim.
    pub fn trim_for(&self, r: &Reference) -> Trim {
        match &self.branch {
            Some(b) => b.at_speed(r.speed_m_s),
            None => self.fixed,
        }
    }

    /// The cascades, with their speeds.
    pub fn points(&self) -> &[(f64, Cascade)] {
        &self.points
    }

    /// The cascade in control now.
    pub fn active(&self) -> &Cascade {
        &self.points[self.active].1
    }

    fn nearest(&self, speed: f64) -> usize {
        let cur = self.points[self.active].0;
        let mut best = self.active;
        for (i, (s, _)) in self.points.iter().enumerate() {
            // Hysteresis: leave the active point only for one clearly nearer (by 0.25 m/s).
            if (s - speed).abs() + 0.25 < (self.points[best].0 - speed).abs().min((cur - speed).abs()) {
                best = i;
            }
        }
        best
    }

    /// One control cycle.
    pub fn step(
        &mut self,
        meas: &dfuav::Measurement,
        r: &Reference,
        preview: &[Reference],
        clock: &dyn Clock,
    ) -> Result<(CycleOutput, Trim), TrackerError> {
        let trim = self.trim_for(r);
        let next = self.nearest(trim.speed_m_s);
        if next != self.active {
            if let Some(last) = self.last {
                let (a, b) = (self.active.min(next), self.active.max(next));
                let (lo, hi) = self.points.split_at_mut(b);
                let (from, to) = if next > self.active { (&lo[a].1, &mut hi[0].1) } else { (&hi[0].1, &mut lo[a].1) };
                to.take_over(from, &last);
            }
            self.active = next;
            self.switches += 1;
        }
        let out = self.points[self.active].1.step(meas, r, &trim, preview, clock)?;
        self.last = Some(out.estimate);
        Ok((out, trim))
    }

    /// QP failures of all operating points (inner, outer).
    pub fn failures(&self) -> (u64, u64) {
        self.points.iter().fold((0, 0), |(i, o), (_, c)| {
            (
                i + c.inner().tracker().mpc_counters().map_or(0, |m| m.failures),
                o + c.outer().tracker().mpc_counters().map_or(0, |m| m.failures),
            )
        })
    }
}
