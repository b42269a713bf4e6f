//! Fault plans (`[[fault]]` in a run file, `--fault` on the command line) and their injection.
//!
//! A fault has a kind, a target process, a start `at` and a `duration` in flight time [s], and a
//! probability. The supervisor injects the process faults (kill: SIGKILL; stop: SIGSTOP, SIGCONT
//! after `duration`); each process injects the faults on its own output, from the run file every
//! process reads (drop, corrupt, delay, stall; mismatch in the plant), with a random stream
//! seeded from the run's seed and the process, so a plan is reproducible.
//!
//! What the output of a target is: the plant's measurement, the estimator's state estimate,
//! mpc-outer's attitude setpoint, mpc-inner's actuator command.

use std::time::Duration;

use anyhow::{Context, Result, bail};
use bus::msg;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::role::Role;

/// [s] the longest fault window accepted.
pub const MAX_DURATION_S: f64 = 3600.0;

/// What a fault does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FaultKind {
    /// SIGKILL the target at `at`.
    Kill,
    /// SIGSTOP the target at `at`, SIGCONT after `duration`.
    Stop,
    /// Drop each output of the target in the window with `probability`.
    Drop,
    /// Corrupt each output in the window with `probability` (NaN, Inf or out of range, in turn).
    Corrupt,
    /// Hold back the target's first output at or after `at` by `duration` (a transport spike).
    Delay,
    /// Stall the target's first compute at or after `at` by `duration`.
    Stall,
    /// (plant) From `at`, the true vehicle is a 30 % parametric perturbation of the nominal one.
    Mismatch,
}

impl FaultKind {
    /// Every kind.
    pub const ALL: [FaultKind; 7] =
        [Self::Kill, Self::Stop, Self::Drop, Self::Corrupt, Self::Delay, Self::Stall, Self::Mismatch];

    /// The name used in plans and tables.
    pub fn name(self) -> &'static str {
        match self {
            Self::Kill => "kill",
            Self::Stop => "stop",
            Self::Drop => "drop",
            Self::Corrupt => "corrupt",
            Self::Delay => "delay",
            Self::Stall => "stall",
            Self::Mismatch => "mismatch",
        }
    }

    /// Injected by the supervisor (a signal), not by the target itself.
    pub fn by_supervisor(self) -> bool {
        matches!(self, Self::Kill | Self::Stop)
    }
}

/// One fault of a plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Fault {
    /// What it does.
    pub kind: FaultKind,
    /// The process it hits (written as its name: plant, estimator, mpc-outer or mpc-inner).
    #[serde(with = "crate::keys::target")]
    pub target: Role,
    /// [s] flight time it starts.
    pub at: f64,
    /// [s] how long (stop, delay, stall: required; drop, corrupt: 0 = to the end of the flight).
    #[serde(default)]
    pub duration: f64,
    /// [-] (drop, corrupt) the chance each output in the window is hit.
    #[serde(default = "one")]
    pub probability: f64,
}

fn one() -> f64 {
    1.0
}

impl Fault {
    /// Every problem of fault `i` of a plan, each naming `fault[i].<key>`, its value and the fix.
    pub fn problems(&self, i: usize) -> Vec<String> {
        let mut errs = Vec::new();
        if !(self.at.is_finite() && (0.0..=MAX_DURATION_S).contains(&self.at)) {
            errs.push(format!(
                "`fault[{i}].at` = {} s is invalid: use 0 to {MAX_DURATION_S} s of flight time",
                self.at
            ));
        }
        let duration_ok = self.duration.is_finite() && (0.0..=MAX_DURATION_S).contains(&self.duration);
        if !duration_ok {
            errs.push(format!("`fault[{i}].duration` = {} s is invalid: use 0 to {MAX_DURATION_S} s", self.duration));
        }
        if !(self.probability.is_finite() && self.probability > 0.0 && self.probability <= 1.0) {
            errs.push(format!("`fault[{i}].probability` = {} is invalid: use a chance in (0, 1]", self.probability));
        }
        let k = self.kind;
        if duration_ok && matches!(k, FaultKind::Stop | FaultKind::Delay | FaultKind::Stall) && self.duration <= 0.0 {
            errs.push(format!(
                "`fault[{i}].duration` = {} s is invalid for a {} fault: give how long, e.g. 0.2 s",
                self.duration,
                k.name()
            ));
        }
        if duration_ok && matches!(k, FaultKind::Delay | FaultKind::Stall) && self.duration > 10.0 {
            errs.push(format!(
                "`fault[{i}].duration` = {} s is invalid for a {} fault: use at most 10 s",
                self.duration,
                k.name()
            ));
        }
        if k == FaultKind::Mismatch && self.target != Role::Plant {
            errs.push(format!(
                "`fault[{i}].target` = `{}` is invalid for a mismatch fault: only the plant has a model to change",
                self.target.name()
            ));
        }
        errs
    }

    /// Refuses a fault that cannot be injected, naming every `fault[i].<key>`, its value and the fix.
    pub fn validate(&self, i: usize) -> Result<()> {
        crate::keys::all_or_none(self.problems(i))
    }

    /// [s] the end of the fault's window (drop and corrupt with duration 0: never).
    pub fn end(&self) -> f64 {
        if self.duration == 0.0 && matches!(self.kind, FaultKind::Drop | FaultKind::Corrupt) {
            f64::INFINITY
        } else {
            self.at + self.duration
        }
    }

    /// Parses `KIND:TARGET@AT[+DURATION][,p=PROBABILITY]`, times as `5s`, `200ms`, `1500us` or
    /// plain seconds, e.g. `kill:mpc-inner@5s`, `stop:estimator@3s+200ms`, `drop:plant@2s+1s,p=0.1`.
    pub fn parse(s: &str) -> Result<Self> {
        let usage = "use KIND:TARGET@AT[+DURATION][,p=PROBABILITY], e.g. stop:estimator@3s+200ms";
        let (spec, p) = match s.split_once(",p=") {
            Some((spec, p)) => (spec, Some(p)),
            None => (s, None),
        };
        let Some((kind, rest)) = spec.split_once(':') else { bail!("--fault `{s}`: no kind ({usage})") };
        let Some((target, when)) = rest.split_once('@') else { bail!("--fault `{s}`: no start time ({usage})") };
        let kind = FaultKind::ALL.into_iter().find(|k| k.name().eq_ignore_ascii_case(kind)).ok_or_else(|| {
            anyhow::anyhow!(
                "--fault `{s}`: kind `{kind}` is invalid: use one of kill, stop, drop, corrupt, delay, stall, mismatch"
            )
        })?;
        let (at, duration) = match when.split_once('+') {
            Some((a, d)) => (a, Some(d)),
            None => (when, None),
        };
        let at = parse_time(at).with_context(|| format!("--fault `{s}`: the start time"))?;
        let duration = duration.map(parse_time).transpose().with_context(|| format!("--fault `{s}`: the duration"))?;
        let probability = match p {
            Some(p) => {
                p.parse().map_err(|_| anyhow::anyhow!("--fault `{s}`: probability `{p}` is not a number ({usage})"))?
            }
            None => 1.0,
        };
        let target = Role::from_name(target).ok_or_else(|| {
            anyhow::anyhow!(
                "--fault `{s}`: `target` = `{target}` is invalid: use one of {}",
                Role::ALL.map(Role::name).join(", ")
            )
        })?;
        let f = Self { kind, target, at, duration: duration.unwrap_or(0.0), probability };
        let problems = f.problems(0);
        if !problems.is_empty() {
            bail!("--fault `{s}`: {}", problems.join("; ").replace("fault[0].", ""));
        }
        Ok(f)
    }
}

/// `5s`, `200ms`, `1500us` or plain seconds → seconds.
pub fn parse_time(s: &str) -> Result<f64> {
    let (num, scale) = if let Some(n) = s.strip_suffix("ms") {
        (n, 1e-3)
    } else if let Some(n) = s.strip_suffix("us") {
        (n, 1e-6)
    } else if let Some(n) = s.strip_suffix('s') {
        (n, 1.0)
    } else {
        (s, 1.0)
    };
    let v: f64 = num.parse().map_err(|_| anyhow::anyhow!("`{s}` is not a time: use e.g. 5s, 200ms, 1500us"))?;
    if !v.is_finite() || v < 0.0 {
        bail!("`{s}` is not a time: use a non-negative number with s, ms or us");
    }
    Ok(v * scale)
}

/// Every problem of a plan.
pub fn problems(plan: &[Fault]) -> Vec<String> {
    plan.iter().enumerate().flat_map(|(i, f)| f.problems(i)).collect()
}

/// Refuses a plan with an invalid fault, naming every problem.
pub fn validate(plan: &[Fault]) -> Result<()> {
    crate::keys::all_or_none(problems(plan))
}

/// `[[fault]]` (a `deserialize_with` of the run file), an error in entry `i` named `fault[i]`.
pub fn plan<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<Fault>, D::Error> {
    crate::keys::indexed(d, "fault")
}

/// How an output is corrupted (each kind in turn).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Corruption {
    /// A NaN in a field.
    Nan,
    /// An infinity in a field.
    Inf,
    /// A value outside the field's range.
    OutOfRange,
}

/// A message whose payload a corrupt fault can spoil.
pub trait Corrupt {
    /// Spoils the payload the way `c` says (the validator of every subscriber must refuse it).
    fn corrupt(&mut self, c: Corruption);
}

impl Corrupt for msg::Measurement {
    fn corrupt(&mut self, c: Corruption) {
        match c {
            Corruption::Nan => self.pos_ned_m[2] = f64::NAN,
            Corruption::Inf => self.vel_body_m_s[0] = f64::INFINITY,
            Corruption::OutOfRange => self.att_ned_from_body_wxyz = [2.0, 0.0, 0.0, 0.0],
        }
    }
}

impl Corrupt for msg::StateEstimate {
    fn corrupt(&mut self, c: Corruption) {
        match c {
            Corruption::Nan => self.x[0] = f64::NAN,
            Corruption::Inf => self.d[2] = f64::NEG_INFINITY,
            Corruption::OutOfRange => self.cov_trace = -1.0,
        }
    }
}

impl Corrupt for msg::AttitudeSetpoint {
    fn corrupt(&mut self, c: Corruption) {
        match c {
            Corruption::Nan => self.throttle_dev = f64::NAN,
            Corruption::Inf => self.att_err_cmd_rad[1] = f64::INFINITY,
            Corruption::OutOfRange => self.att_err_cmd_rad[0] = 3.0,
        }
    }
}

impl Corrupt for msg::ActuatorCmd {
    fn corrupt(&mut self, c: Corruption) {
        match c {
            Corruption::Nan => self.throttle = f64::NAN,
            Corruption::Inf => self.elevator_rad = f64::INFINITY,
            Corruption::OutOfRange => self.throttle = 7.0,
        }
    }
}

/// What happens to one output.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Output {
    /// Not sent.
    pub drop: bool,
    /// Sent spoiled.
    pub corrupt: Option<Corruption>,
    /// Sent after this wait.
    pub delay: Option<Duration>,
}

/// The faults a process injects on itself (every kind but kill and stop).
#[derive(Debug, Clone)]
pub struct Injector {
    faults: Vec<(Fault, bool)>,
    rng: ChaCha8Rng,
    corruptions: u64,
}

impl Injector {
    /// The faults of `plan` that `target` injects, with a random stream of `seed` for this target.
    pub fn new(plan: &[Fault], target: Role, seed: u64) -> Self {
        let faults =
            plan.iter().filter(|f| f.target == target && !f.kind.by_supervisor()).map(|f| (f.clone(), false)).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(16 + Role::ALL.iter().position(|t| *t == target).unwrap_or(0) as u64);
        Self { faults, rng, corruptions: 0 }
    }

    /// Nothing to inject.
    pub fn is_empty(&self) -> bool {
        self.faults.is_empty()
    }

    /// Whether a fault of this process acts on the cycle at flight time `t_s`: one in its window,
    /// or a one-shot delay or stall that has not fired yet and is due. A deadline miss of such a
    /// cycle is the fault's (flag [`msg::flags::INJECTED`]).
    pub fn acts_at(&self, t_s: f64) -> bool {
        self.faults.iter().any(|(f, fired)| match f.kind {
            FaultKind::Delay | FaultKind::Stall => t_s >= f.at && (!*fired || t_s < f.end()),
            FaultKind::Drop | FaultKind::Corrupt => t_s >= f.at && t_s < f.end(),
            _ => false,
        })
    }

    /// The fate of the output of the cycle at flight time `t_s`.
    pub fn output(&mut self, t_s: f64) -> Output {
        let mut out = Output::default();
        for (f, fired) in &mut self.faults {
            let active = t_s >= f.at && t_s < f.end();
            match f.kind {
                FaultKind::Drop if active => out.drop |= self.rng.random_bool(f.probability),
                FaultKind::Corrupt if active && self.rng.random_bool(f.probability) => {
                    out.corrupt = Some(match self.corruptions % 3 {
                        0 => Corruption::Nan,
                        1 => Corruption::Inf,
                        _ => Corruption::OutOfRange,
                    });
                    self.corruptions += 1;
                }
                FaultKind::Delay if t_s >= f.at && !*fired => {
                    *fired = true;
                    out.delay = Some(Duration::from_secs_f64(f.duration));
                }
                _ => {}
            }
        }
        out
    }

    /// The compute stall of the cycle at flight time `t_s` (once per stall fault).
    pub fn stall(&mut self, t_s: f64) -> Option<Duration> {
        let mut d = None;
        for (f, fired) in &mut self.faults {
            if f.kind == FaultKind::Stall && t_s >= f.at && !*fired {
                *fired = true;
                d = Some(Duration::from_secs_f64(f.duration));
            }
        }
        d
    }

    /// True once, on the first cycle at or after a mismatch fault's start.
    pub fn mismatch(&mut self, t_s: f64) -> bool {
        let mut now = false;
        for (f, fired) in &mut self.faults {
            if f.kind == FaultKind::Mismatch && t_s >= f.at && !*fired {
                *fired = true;
                now = true;
            }
        }
        now
    }

    /// Publishes `m` on `p` as the faults of the cycle at `t_s` say (a dropped message uses up
    /// its sequence number: subscribers see the gap); returns what was done.
    pub fn send<T: Corrupt + bus::port::Message>(
        &mut self,
        t_s: f64,
        m: T,
        p: &mut bus::port::Publisher<T>,
    ) -> Result<Output, bus::port::BusError> {
        if self.faults.is_empty() {
            p.send(m)?;
            return Ok(Output::default());
        }
        let out = self.output(t_s);
        Self::deliver(out, m, p)
    }

    /// Publishes `m` on `p` as `out` (decided by [`Injector::output`] beforehand) says.
    pub fn deliver<T: Corrupt + bus::port::Message>(
        out: Output,
        mut m: T,
        p: &mut bus::port::Publisher<T>,
    ) -> Result<Output, bus::port::BusError> {
        if out.drop {
            p.skip();
            return Ok(out);
        }
        if let Some(c) = out.corrupt {
            m.corrupt(c);
        }
        if let Some(d) = out.delay {
            std::thread::sleep(d);
        }
        p.send(m)?;
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bus::msg::Validate;

    #[test]
    fn the_command_line_form_parses_every_kind_and_refuses_what_is_wrong() {
        let f = Fault::parse("stop:estimator@3s+200ms").unwrap();
        assert_eq!((f.kind, f.target, f.at, f.duration), (FaultKind::Stop, Role::Estimator, 3.0, 0.2));
        let f = Fault::parse("drop:plant@2.5+1500ms,p=0.1").unwrap();
        assert_eq!((f.kind, f.at, f.duration, f.probability), (FaultKind::Drop, 2.5, 1.5, 0.1));
        assert_eq!(Fault::parse("kill:mpc-inner@5s").unwrap().duration, 0.0);
        assert_eq!(Fault::parse("delay:mpc-outer@1s+5ms").unwrap().duration, 0.005);
        for (bad, says) in [
            ("explode:plant@1s", "kind `explode`"),
            ("kill:autopilot@1s", "`autopilot` is invalid"),
            ("kill:plant", "no start time"),
            ("stop:plant@1s", "give how long"),
            ("drop:plant@1s,p=2", "probability"),
            ("drop:plant@-1s", "not a time"),
            ("mismatch:estimator@1s", "only the plant"),
            ("stall:mpc-inner@1s+1h", "not a time"),
        ] {
            let e = Fault::parse(bad).unwrap_err();
            assert!(format!("{e:#}").contains(says), "{bad}: {e:#}");
        }
    }

    #[test]
    fn every_corruption_is_refused_by_the_validator_of_its_message() {
        for c in [Corruption::Nan, Corruption::Inf, Corruption::OutOfRange] {
            let mut m = msg::Measurement { att_ned_from_body_wxyz: [1.0, 0.0, 0.0, 0.0], ..Default::default() };
            assert!(m.check().is_ok());
            m.corrupt(c);
            assert!(m.check().is_err(), "{c:?}");
            let mut e = msg::StateEstimate::default();
            assert!(e.check().is_ok());
            e.corrupt(c);
            assert!(e.check().is_err(), "{c:?}");
            let mut s = msg::AttitudeSetpoint::default();
            assert!(s.check().is_ok());
            s.corrupt(c);
            assert!(s.check().is_err(), "{c:?}");
            let mut a = msg::ActuatorCmd { throttle: 0.5, ..Default::default() };
            assert!(a.check().is_ok());
            a.corrupt(c);
            assert!(a.check().is_err(), "{c:?}");
        }
    }

    #[test]
    fn a_drop_plan_drops_about_its_probability_inside_its_window_only_and_is_reproducible() {
        let plan =
            vec![Fault { kind: FaultKind::Drop, target: Role::Estimator, at: 1.0, duration: 10.0, probability: 0.1 }];
        let run = || {
            let mut inj = Injector::new(&plan, Role::Estimator, 7);
            (0..2000).map(|k| inj.output(k as f64 * 0.01).drop).collect::<Vec<_>>()
        };
        let a = run();
        assert_eq!(a, run(), "same seed, same drops");
        assert!(a[..100].iter().all(|d| !d), "nothing before `at`");
        assert!(a[1100..].iter().all(|d| !d), "nothing after the window");
        let n = a[100..1100].iter().filter(|d| **d).count();
        assert!((60..=140).contains(&n), "{n} of 1000 dropped at p = 0.1");
        assert!(Injector::new(&plan, Role::MpcInner, 7).is_empty(), "another target's fault is not ours");
    }
}
