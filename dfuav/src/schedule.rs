//! Gain scheduling over the trim table, shared by every stage: the trim (x*, u*) interpolated
//! continuously in the reference's scheduling speed, and the operating point (whose linear models a
//! stage uses) switched to the nearest one with hysteresis. Every stage runs its own copy on the
//! same sequence of references, so all of them agree on the operating point without talking.

use nalgebra::Vector3;

use crate::Vehicle;
use crate::feedforward::steady_trim;
use crate::loops::Reference;
use crate::trim::{FlightMode, Trim, TrimBranch, TrimError, trim_mode};

/// [m/s] the default spacing of the operating points on the hover branch `[A]`: 0, 2.5, …, 17.5 m/s
/// (docs/control.md, "Corrections the prototype forced", asks for at least 0, 3, 5, 8, 10, 15 m/s;
/// this grid is finer and stays below the branch's fold at 19.75 m/s: docs/model.md, "The
/// level-flight branch folds in speed"). [`PointsConfig::level_spacing_m_s`] changes it per run.
pub const DEFAULT_LEVEL_SPACING_M_S: f64 = 2.5;

/// [m/s] the fastest level operating point on the hover branch (below its fold at 19.75 m/s).
pub const MAX_LEVEL_SPEED_M_S: f64 = 17.5;

/// [m/s] hysteresis of a switch: the active point is left only for one nearer by this much.
pub const SWITCH_HYSTERESIS_M_S: f64 = 0.25;

/// [m/s] climb rates (up positive) of the vertical operating points on the hover point, every
/// 1 m/s up to the 3.8 m/s of adh and the mission (a 2 m/s grid left the arbitrary scenario's
/// 0.64-1 m/s climb on the hover point, and cost it 7-32 % of its position MSE in the wind set): steady
/// climbs and descents of the nominal vehicle in still air ([`crate::feedforward::steady_trim`]),
/// whose linear models have the axial speed in them (the duct's ram drag and lift depend on it;
/// docs/control.md, "Where the error comes from"). The hover point is the 0 m/s one.
pub const VERTICAL_SPEEDS_M_S: [f64; 8] = [-4.0, -3.0, -2.0, -1.0, 1.0, 2.0, 3.0, 4.0];

/// Multipliers of the shared weights at one class of operating points (issue 12, item 4): the
/// position loop's position weight (`cascade.outer.q`'s position entries) and the input weights of
/// both loops (`cascade.outer.r`, `cascade.inner.r`). 1 is the shared weight as it stands.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WeightScale {
    /// [-] multiplier of the position weight.
    pub position_weight: f64,
    /// [-] multiplier of both loops' input weights.
    pub input_weight: f64,
}

impl Default for WeightScale {
    fn default() -> Self {
        Self { position_weight: 1.0, input_weight: 1.0 }
    }
}

impl WeightScale {
    /// True when both multipliers are 1 (the shared weights unchanged).
    pub fn is_unit(&self) -> bool {
        self.position_weight == 1.0 && self.input_weight == 1.0
    }
}

/// The operating points of a run (`[cascade.points]`): the grid of level points, every
/// `level_spacing_m_s` from 0 up to [`MAX_LEVEL_SPEED_M_S`], and the shared weights' multipliers per
/// class of point: `hover` is the hover branch's first point (0 m/s), `transition` every other point
/// of the hover branch, `cruise` the cruise point (slf). Each stage (and the supervisor's fallback)
/// builds its points on the run's grid, so they agree on the operating point, and applies the
/// multipliers when it designs a point's loop; the switch between points hands over as with one
/// tuning. Plain data; [`PointsConfig::check_grid`] validates the grid.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PointsConfig {
    /// [m/s] spacing of the level operating points in scheduling speed.
    pub level_spacing_m_s: f64,
    /// The hover point.
    pub hover: WeightScale,
    /// The transition points of the hover branch.
    pub transition: WeightScale,
    /// The cruise point.
    pub cruise: WeightScale,
}

impl Default for PointsConfig {
    fn default() -> Self {
        Self {
            level_spacing_m_s: DEFAULT_LEVEL_SPACING_M_S,
            hover: WeightScale::default(),
            transition: WeightScale::default(),
            cruise: WeightScale::default(),
        }
    }
}

/// A class of operating points, as [`PointsConfig`] tunes them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PointClass {
    /// The hover branch's first point.
    Hover,
    /// The other points of the hover branch.
    Transition,
    /// The cruise point.
    Cruise,
}

impl PointClass {
    /// Every class, in the order of the run file.
    pub const ALL: [PointClass; 3] = [PointClass::Hover, PointClass::Transition, PointClass::Cruise];

    /// The class of point `index` of a `mode` schedule's level points ([`Schedule::new`]; the
    /// vertical points are of the hover class: [`Schedule::class`]).
    pub fn of(mode: FlightMode, index: usize) -> Self {
        match (mode, index) {
            (FlightMode::Cruise, _) => PointClass::Cruise,
            (_, 0) => PointClass::Hover,
            _ => PointClass::Transition,
        }
    }

    /// Its key in `[cascade.points]`.
    pub fn key(self) -> &'static str {
        match self {
            PointClass::Hover => "hover",
            PointClass::Transition => "transition",
            PointClass::Cruise => "cruise",
        }
    }
}

impl PointsConfig {
    /// True when nothing differs from the default (the section is not written into run files).
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }

    /// Why the grid cannot be flown, if it cannot: the spacing must exceed twice the switch
    /// hysteresis (or a point could never be left for its neighbour) and leave at least two points.
    pub fn check_grid(&self) -> Result<(), String> {
        let s = self.level_spacing_m_s;
        let lo = 2.0 * SWITCH_HYSTERESIS_M_S;
        if s.is_finite() && s > lo && s <= MAX_LEVEL_SPEED_M_S {
            Ok(())
        } else {
            Err(format!("use a spacing in ({lo}, {MAX_LEVEL_SPEED_M_S}] m/s (more than twice the switch hysteresis)"))
        }
    }

    /// [m/s] the level points' speeds: 0, s, 2 s, … up to [`MAX_LEVEL_SPEED_M_S`].
    pub fn level_speeds(&self) -> impl Iterator<Item = f64> + use<> {
        let s = self.level_spacing_m_s;
        (0..).map(move |i| i as f64 * s).take_while(|v| *v <= MAX_LEVEL_SPEED_M_S + 1e-9)
    }

    /// The multipliers of a class.
    pub fn of(&self, class: PointClass) -> &WeightScale {
        match class {
            PointClass::Hover => &self.hover,
            PointClass::Transition => &self.transition,
            PointClass::Cruise => &self.cruise,
        }
    }

    /// The multipliers of a class, to change.
    pub fn of_mut(&mut self, class: PointClass) -> &mut WeightScale {
        match class {
            PointClass::Hover => &mut self.hover,
            PointClass::Transition => &mut self.transition,
            PointClass::Cruise => &mut self.cruise,
        }
    }

    /// True when no class changes the shared weights.
    pub fn is_unit(&self) -> bool {
        PointClass::ALL.iter().all(|c| self.of(*c).is_unit())
    }
}

/// The operating points of a run and the one in force.
#[derive(Debug, Clone)]
pub struct Schedule {
    branch: Option<TrimBranch>,
    fixed: Trim,
    mode: FlightMode,
    /// The level points first (hover branch or cruise), then the vertical points on the hover point.
    points: Vec<Trim>,
    /// [m/s] the climb rate of each point (0 for the level points).
    climb: Vec<f64>,
    /// How many of `points` are level points.
    level: usize,
    active: usize,
    /// Switches of operating point so far.
    pub switches: u64,
}

/// A change of operating point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Switch {
    /// Index of the point left.
    pub from: usize,
    /// Index of the point taken.
    pub to: usize,
}

impl Schedule {
    /// The hover branch (hover and transition scenarios) or the single cruise point (`mode` cruise),
    /// on the default grid.
    pub fn new(v: &Vehicle, mode: FlightMode) -> Result<Self, TrimError> {
        Self::on_grid(v, mode, &PointsConfig::default())
    }

    /// [`Schedule::new`] with the level points on `grid` (checked by [`PointsConfig::check_grid`] first:
    /// an invalid grid builds the points its speeds give, and is for the caller to refuse).
    pub fn on_grid(v: &Vehicle, mode: FlightMode, grid: &PointsConfig) -> Result<Self, TrimError> {
        if mode == FlightMode::Cruise {
            let t = trim_mode(v, FlightMode::Cruise)?;
            return Ok(Self {
                branch: None,
                fixed: t,
                mode,
                points: vec![t],
                climb: vec![0.0],
                level: 1,
                active: 0,
                switches: 0,
            });
        }
        let branch = TrimBranch::hover_branch(v, 0.5f64.to_radians())?;
        let hover = trim_mode(v, FlightMode::Hover)?;
        let mut points: Vec<Trim> = grid
            .level_speeds()
            .filter(|s| *s <= branch.max_speed_m_s())
            .map(|s| if s == 0.0 { hover } else { *branch.point_at(s) })
            .collect();
        let level = points.len();
        let mut climb = vec![0.0; level];
        for w in VERTICAL_SPEEDS_M_S {
            points.push(steady_trim(v, &hover, Vector3::new(0.0, 0.0, -w))?);
            climb.push(w);
        }
        Ok(Self { branch: Some(branch), fixed: hover, mode, points, climb, level, active: 0, switches: 0 })
    }

    /// The level-flight points (the hover branch's, or the cruise point): what a hold of level
    /// flight (the supervisor's fallback) regulates to.
    pub fn level_points(&self) -> &[Trim] {
        &self.points[..self.level]
    }

    /// [m/s] the climb rate (up positive) of point `index`: 0 for a level point.
    pub fn climb_rate(&self, index: usize) -> f64 {
        self.climb[index]
    }

    /// The weight class of point `index`: the vertical points are of the hover point's.
    pub fn class(&self, index: usize) -> PointClass {
        PointClass::of(self.mode, if index < self.level { index } else { 0 })
    }

    /// The trim for a reference: interpolated on the branch, or the fixed cruise trim.
    pub fn trim_for(&self, r: &Reference) -> Trim {
        match &self.branch {
            Some(b) => b.at_speed(r.speed_m_s),
            None => self.fixed,
        }
    }

    /// The operating points' trims.
    pub fn points(&self) -> &[Trim] {
        &self.points
    }

    /// Index of the point in force.
    pub fn active(&self) -> usize {
        self.active
    }

    /// The nearest of `candidates` (indices, values) to `x`, leaving `current` only for one nearer
    /// by the hysteresis.
    fn nearest_of(current: (usize, f64), candidates: impl Iterator<Item = (usize, f64)>, x: f64) -> usize {
        let (mut best, mut best_v) = current;
        let cur_d = (current.1 - x).abs();
        for (i, v) in candidates {
            let best_d = (best_v - x).abs().min(cur_d);
            if (v - x).abs() + SWITCH_HYSTERESIS_M_S < best_d {
                (best, best_v) = (i, v);
            }
        }
        best
    }

    /// The point for scheduling speed `speed` and climb rate `climb`: the nearest level point in
    /// speed; on the hover point, the nearest of it and the vertical points in climb rate. Both
    /// with the hysteresis.
    fn nearest(&self, speed: f64, climb: f64) -> usize {
        let level_active = if self.active < self.level { self.active } else { 0 };
        let level = Self::nearest_of(
            (level_active, self.points[level_active].speed_m_s),
            self.points[..self.level].iter().map(|p| p.speed_m_s).enumerate(),
            speed,
        );
        if level != 0 || self.level == self.points.len() {
            return level;
        }
        let on_hover = self.active == 0 || self.active >= self.level;
        let current = if on_hover { (self.active, self.climb[self.active]) } else { (0, 0.0) };
        let vertical = std::iter::once((0, 0.0)).chain((self.level..self.points.len()).map(|i| (i, self.climb[i])));
        Self::nearest_of(current, vertical, climb)
    }

    /// The cycle's trim for `r`, and the switch of operating point it causes, if any.
    pub fn select(&mut self, r: &Reference) -> (Trim, Option<Switch>) {
        let trim = self.trim_for(r);
        let next = self.nearest(trim.speed_m_s, -r.vel_ned_m_s.z);
        if next == self.active {
            return (trim, None);
        }
        let s = Switch { from: self.active, to: next };
        self.active = next;
        self.switches += 1;
        (trim, Some(s))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_point_follows_the_speed_with_hysteresis() {
        let v = Vehicle::nominal();
        let mut s = Schedule::new(&v, FlightMode::Hover).unwrap();
        let level: Vec<f64> = PointsConfig::default().level_speeds().collect();
        assert_eq!(level, [0.0, 2.5, 5.0, 7.5, 10.0, 12.5, 15.0, 17.5]);
        assert_eq!(s.level_points().len(), level.len());
        assert_eq!(s.points().len(), level.len() + VERTICAL_SPEEDS_M_S.len());
        let at = |speed: f64| Reference { speed_m_s: speed, ..Reference::default() };
        assert_eq!(s.select(&at(1.2)).1, None, "1.2 m/s is nearer 0 than 2.5 by less than the hysteresis");
        assert_eq!(s.select(&at(1.6)).1, Some(Switch { from: 0, to: 1 }));
        assert_eq!(s.select(&at(1.2)).1, None, "back within the hysteresis band");
        assert_eq!(s.select(&at(0.5)).1, Some(Switch { from: 1, to: 0 }));
        let (t, _) = s.select(&at(6.0));
        assert!((t.speed_m_s - 6.0).abs() < 1e-9, "the trim is interpolated: {}", t.speed_m_s);
        assert_eq!(s.switches, 3);
    }

    #[test]
    fn the_level_points_lie_on_the_runs_grid() {
        let v = Vehicle::nominal();
        let fine = PointsConfig { level_spacing_m_s: 1.25, ..PointsConfig::default() };
        assert_eq!(fine.check_grid(), Ok(()));
        let mut s = Schedule::on_grid(&v, FlightMode::Hover, &fine).unwrap();
        let speeds: Vec<f64> = s.level_points().iter().map(|t| t.speed_m_s).collect();
        assert_eq!(speeds.len(), 15, "0 to 17.5 m/s every 1.25: {speeds:?}");
        for (k, w) in speeds.windows(2).enumerate() {
            // Each point is the branch's first trim at or above its grid speed (a 0.5° α table).
            assert!(w[0] >= k as f64 * 1.25 - 1e-9 && w[0] < w[1], "{speeds:?}");
        }
        assert_eq!(s.points().len(), 15 + VERTICAL_SPEEDS_M_S.len());
        let at = |speed: f64| Reference { speed_m_s: speed, ..Reference::default() };
        assert_eq!(s.select(&at(1.0)).1, Some(Switch { from: 0, to: 1 }), "1 m/s is nearer 1.25 than 0");
        assert_eq!(s.class(1), PointClass::Transition);
        for bad in [0.5, 0.25, 17.6, f64::NAN, f64::INFINITY, -2.5] {
            let g = PointsConfig { level_spacing_m_s: bad, ..PointsConfig::default() };
            assert!(g.check_grid().is_err(), "{bad}");
        }
        assert!(PointsConfig::default().is_default());
        assert!(!fine.is_default());
    }

    #[test]
    fn on_the_hover_point_the_climb_rate_picks_a_vertical_point_with_hysteresis() {
        let v = Vehicle::nominal();
        let mut s = Schedule::new(&v, FlightMode::Hover).unwrap();
        let n = PointsConfig::default().level_speeds().count();
        let at = |speed: f64, climb: f64| Reference {
            speed_m_s: speed,
            vel_ned_m_s: Vector3::new(0.0, 0.0, -climb),
            ..Reference::default()
        };
        let idx = |w: f64| n + VERTICAL_SPEEDS_M_S.iter().position(|x| *x == w).unwrap();
        assert_eq!(s.select(&at(0.0, 0.6)).1, None, "0.6 m/s up is within the band of hover");
        assert_eq!(s.select(&at(0.0, 0.7)).1, Some(Switch { from: 0, to: idx(1.0) }));
        assert_eq!(s.class(idx(1.0)), PointClass::Hover);
        assert!((s.climb_rate(idx(1.0)) - 1.0).abs() < 1e-12);
        assert_eq!(s.select(&at(0.0, 3.2)).1, Some(Switch { from: idx(1.0), to: idx(3.0) }));
        assert_eq!(s.select(&at(0.0, 3.6)).1, None, "within the band");
        assert_eq!(s.select(&at(0.0, -0.1)).1, Some(Switch { from: idx(3.0), to: 0 }));
        assert_eq!(s.select(&at(0.0, -1.3)).1, Some(Switch { from: 0, to: idx(-1.0) }));
        // A horizontal speed leaves the vertical points for the branch.
        assert_eq!(s.select(&at(1.6, -1.3)).1, Some(Switch { from: idx(-1.0), to: 1 }));
        assert_eq!(s.select(&at(0.5, 3.9)).1, Some(Switch { from: 1, to: idx(4.0) }));
        // The points are steady: the trim's velocity is the climb.
        for w in VERTICAL_SPEEDS_M_S {
            let t = &s.points()[idx(w)];
            assert!((t.state.vel_ned_m_s().z + w).abs() < 1e-9, "{w}: {:?}", t.state.vel_ned_m_s());
        }
    }
}
