//! What a restarted process resumes from: the file the supervisor writes, `--resume` reads.

use std::path::Path;

use anyhow::{Context, Result};

/// What a restarted process resumes from (the supervisor writes it; `--resume`).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Resume {
    /// The first cycle the process takes part in.
    pub cycle: u64,
    /// (estimator) the latest disturbance estimate d̂ [N, N·m].
    pub disturbance: Option<[f64; 6]>,
    /// (estimator) [kg] the latest mass estimate and the mass of the observer design then in
    /// force (`cascade.estimator.mass_adaptation`); absent in files written before they were kept.
    #[serde(default)]
    pub mass_kg: Option<[f64; 2]>,
    /// (plant) the last true state: position [m] NED, velocity [m/s] body, attitude (w, x, y, z), rates [rad/s] body.
    pub state: Option<[f64; 13]>,
    /// (plant) the actuators' last command (throttle, aileron, elevator, rudder [rad]).
    pub actuators: Option<[f64; 4]>,
}

impl Resume {
    /// Reads the file the supervisor wrote.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("{} is not a resume file", path.display()))
    }
}
