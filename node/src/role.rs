//! The processes of the stack.

use bus::msg::Source;

/// The four processes the supervisor starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// The nonlinear vehicle with wind, uncertainty, delays and sensors.
    Plant,
    /// The offset-free Kalman observer.
    Estimator,
    /// The position loop.
    MpcOuter,
    /// The attitude loop.
    MpcInner,
}

impl Role {
    /// Every role, in start order.
    pub const ALL: [Role; 4] = [Role::Plant, Role::Estimator, Role::MpcOuter, Role::MpcInner];

    /// The role named `name` (its process name).
    pub fn from_name(name: &str) -> Option<Role> {
        Self::ALL.into_iter().find(|r| r.name() == name)
    }

    /// Process and node name.
    pub fn name(self) -> &'static str {
        match self {
            Role::Plant => "plant",
            Role::Estimator => "estimator",
            Role::MpcOuter => "mpc-outer",
            Role::MpcInner => "mpc-inner",
        }
    }

    /// The `source` of its messages.
    pub fn source(self) -> Source {
        match self {
            Role::Plant => Source::Plant,
            Role::Estimator => Source::Estimator,
            Role::MpcOuter => Source::MpcOuter,
            Role::MpcInner => Source::MpcInner,
        }
    }
}

/// SCHED_FIFO priority of each role under the realtime schedule: the plant (the clock) highest,
/// then the stages rising along the chain (estimator 70, mpc-outer 71, mpc-inner 72), so that on
/// a shared core a stage's output runs its consumer at once, ahead of what the producer still does
/// after publishing (its status, its records); the supervisor (off the critical path) takes
/// [`SUPERVISOR_FIFO`].
pub fn fifo_priority(role: Role) -> u8 {
    match role {
        Role::Plant => 80,
        Role::Estimator => 70,
        Role::MpcOuter => 71,
        Role::MpcInner => 72,
    }
}

/// SCHED_FIFO priority of the supervisor under the realtime schedule.
pub const SUPERVISOR_FIFO: u8 = 50;

/// SCHED_FIFO priority of a process's flight-recorder writer under the realtime schedule: the
/// lowest, with the attribution's witness (`node::record::Rec::writer_fifo`).
pub const RECORDER_FIFO: u8 = 1;
