//! `[[fault]]`: the fault plan of a run, with its target typed as a [`Role`]. The TOML is the one
//! `node::faults::Fault` reads (the same keys and values); [`Fault::runtime`] hands the
//! supervisor and the processes that type.

use anyhow::{Result, anyhow};
use node::faults::{FaultKind, MAX_DURATION_S};
use node::role::Role;
use serde::{Deserialize, Deserializer, Serialize};

/// One fault of a plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Fault {
    /// What it does.
    pub kind: FaultKind,
    /// The process it hits.
    #[serde(with = "crate::role::target")]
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
    /// Every problem of fault `i` of the plan, each naming `fault[i].<key>`, its value and the fix.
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

    /// The fault as the supervisor and the processes take it (`node::faults::Fault`).
    pub fn runtime(&self) -> node::faults::Fault {
        node::faults::Fault {
            kind: self.kind,
            target: self.target.name().to_owned(),
            at: self.at,
            duration: self.duration,
            probability: self.probability,
        }
    }

    /// The fault of a `--fault` (`node::faults::Fault::parse`, which checks it), its target typed.
    pub fn from_runtime(f: &node::faults::Fault) -> Result<Self> {
        let target = Role::from_name(&f.target).ok_or_else(|| {
            anyhow!("--fault: target `{}` is invalid: use one of {}", f.target, Role::ALL.map(Role::name).join(", "))
        })?;
        Ok(Self { kind: f.kind, target, at: f.at, duration: f.duration, probability: f.probability })
    }
}

/// Every problem of a plan.
pub fn problems(plan: &[Fault]) -> Vec<String> {
    plan.iter().enumerate().flat_map(|(i, f)| f.problems(i)).collect()
}

/// The plan as the supervisor and the processes take it.
pub fn runtime(plan: &[Fault]) -> Vec<node::faults::Fault> {
    plan.iter().map(Fault::runtime).collect()
}

/// `[[fault]]`, an error in entry `i` named `fault[i]`.
pub(crate) fn plan<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Fault>, D::Error> {
    crate::role::indexed(d, "fault")
}
