//! Every message of the stack (docs/stack.md; adding one: docs/architecture.md): `#[repr(C)]`,
//! `Copy`, fixed size, SI units, a common [`Header`] first, an explicit versioned iceoryx2 type
//! name, and a compile-time layout assert. Receivers check them with [`Validate`] before use.

use dfuav::{Inputs, State};
use iceoryx2::prelude::*;
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

/// Layout version of every message; part of every topic name and type name.
pub const LAYOUT_VERSION: u32 = 7;

/// Preview points a [`Reference`] carries (the position loop's horizon must not exceed it).
pub const MAX_PREVIEW: usize = 64;

/// First field of every message.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
pub struct Header {
    /// Control cycle the message belongs to.
    pub cycle: u64,
    /// Per-publisher sequence number, +1 per message.
    pub seq: u64,
    /// [ns] simulated time of the sample.
    pub sim_time_ns: u64,
    /// [ns] CLOCK_MONOTONIC publish time of the Measurement this result depends on.
    pub origin_ns: u64,
    /// [ns] CLOCK_MONOTONIC publish time of this message.
    pub publish_ns: u64,
    /// Publishing process ([`Source`] as u32).
    pub source: u32,
    /// Bit flags ([`flags`]).
    pub flags: u32,
}
const _: () = assert!(core::mem::size_of::<Header>() == 48 && core::mem::align_of::<Header>() == 8);

impl Header {
    /// The header of a message computed from one with header `self`: same cycle, simulated time and
    /// origin, published by `source` (sequence and publish time are stamped by the publisher).
    pub fn answer(&self, source: Source) -> Header {
        Header {
            cycle: self.cycle,
            seq: 0,
            sim_time_ns: self.sim_time_ns,
            origin_ns: self.origin_ns,
            publish_ns: 0,
            source: source as u32,
            flags: self.flags & flags::ARMED,
        }
    }

    /// True when the vehicle is armed ([`flags::ARMED`]); a header without the flag (a zeroed
    /// one too) is disarmed.
    pub fn armed(&self) -> bool {
        self.flags & flags::ARMED != 0
    }

    /// The cycle is in the landing phase ([`flags::LANDING`]).
    pub fn landing(&self) -> bool {
        self.flags & flags::LANDING != 0
    }
}

/// Header flag bits.
pub mod flags {
    /// The publisher is running its fallback law.
    pub const FALLBACK: u32 = 1 << 0;
    /// The value is held from an earlier cycle (missed deadline).
    pub const HELD: u32 = 1 << 1;
    /// The vehicle is armed: the controllers fly it. Without it (after touchdown, or in a
    /// zeroed header) the vehicle is disarmed: idle actuators, no steps.
    pub const ARMED: u32 = 1 << 2;
    /// (Status announcement) the process runs under SCHED_FIFO.
    pub const FIFO: u32 = 1 << 3;
    /// (GroundTruth) the attitude loop's own command of the cycle was there by the deadline
    /// (whether or not the plant applied it: under the fallback it applies the supervisor's).
    pub const STAGE_CMD: u32 = 1 << 4;
    /// (Status announcement) the process has locked its memory (mlockall: no page fault on what
    /// it has mapped).
    pub const MLOCKED: u32 = 1 << 5;
    /// (Reference) the landing phase: the reference is on its final descent to the ground (no
    /// throttle floor; a touchdown disarms on contact).
    pub const LANDING: u32 = 1 << 6;
    /// (GroundTruth) the simulated vehicle's state is no longer a valid state (the flight
    /// diverged): the message carries a placeholder state that validates, and the supervisor ends
    /// the flight on it (a refused message could be anybody's, and must not end a flight).
    pub const DIVERGED: u32 = 1 << 7;
    /// (Status) the process slept an injected delay or stall in this cycle (`[inject]` or a fault
    /// of the plan): a deadline miss of the cycle is the injection's.
    pub const INJECTED: u32 = 1 << 8;
    /// A publisher's warm-up: the message's default with only its stamps, its source and this
    /// flag (`Publisher::warm_up`), sent once when its subscribers are connected, before the
    /// flight. Subscribers absorb it unread: the first delivery on a connection maps the
    /// publisher's data segment (measured: 100-500 µs in a stage's cycle 0 at 2 kHz), and this
    /// pays it before the flight. A publisher's later message flagged so is refused.
    pub const WARMUP: u32 = 1 << 9;
    /// (Status, state Starting) the process has drained every subscriber it flies with after the
    /// supervisor's warm-up tick, so every warm-up sent to it is absorbed: the supervisor starts
    /// the flight once every process has said so.
    pub const WARMED: u32 = 1 << 10;
}

/// Who published a message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Source {
    /// The supervisor.
    Supervisor = 1,
    /// The plant.
    Plant = 2,
    /// The estimator.
    Estimator = 3,
    /// The position loop.
    MpcOuter = 4,
    /// The attitude loop.
    MpcInner = 5,
}

/// Schedule and shutdown (supervisor → all). Not sent per cycle: the Reference starts a lockstep cycle.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("dfuav.Tick.v7")]
#[repr(C)]
pub struct Tick {
    /// Common header.
    pub header: Header,
    /// 1 = every process shuts down cleanly.
    pub shutdown: u32,
    /// Padding (zero).
    pub _pad: u32,
}
const _: () = assert!(core::mem::size_of::<Tick>() == 56);

/// One previewed reference point (no header: part of [`Reference`]).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
pub struct PreviewPoint {
    /// [m] [NED] reference position.
    pub pos_ned_m: [f64; 3],
    /// [m/s] [NED] reference velocity.
    pub vel_ned_m_s: [f64; 3],
    /// [rad] [-π, π] reference heading.
    pub heading_rad: f64,
    /// [m/s] [0, 50] scheduling speed (the trim's level-flight speed).
    pub speed_m_s: f64,
    /// [m/s²] [NED] reference acceleration (feedforward; valid when `has_feedforward` = 1).
    pub acc_ned_m_s2: [f64; 3],
    /// [-] accelerated trim attitude, body → path frame, unit quaternion (w, x, y, z).
    pub trim_att_wxyz: [f64; 4],
    /// [rad/s] [body] accelerated trim body rates.
    pub trim_omega_body_rad_s: [f64; 3],
    /// [rad/s²] [body] accelerated trim angular acceleration.
    pub trim_omega_dot_body_rad_s2: [f64; 3],
    /// [-, rad, rad, rad] accelerated trim actuator positions (δ_t, δ_a, δ_e, δ_r).
    pub trim_inputs: [f64; 4],
    /// 1 = the point carries the accelerated trim of the nominal vehicle (the loops fly about it);
    /// 0 = no feedforward (the loops fly about the level trim of the scheduling speed).
    pub has_feedforward: u32,
    /// Padding (zero).
    pub _pad: u32,
}
const _: () = assert!(core::mem::size_of::<PreviewPoint>() == 208);

/// The reference of a cycle (supervisor → plant, estimator, mpc-outer, mpc-inner); it starts the
/// lockstep cycle (the plant measures on it). The header's
/// [`flags::ARMED`] tells the controllers to fly; without it the vehicle has landed (idle
/// actuators, no steps).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("dfuav.Reference.v7")]
#[repr(C)]
pub struct Reference {
    /// Common header.
    pub header: Header,
    /// Flight-mode label: 0 hover, 1 transition, 2 cruise.
    pub flight_mode: u32,
    /// Valid entries of `preview` (≤ [`MAX_PREVIEW`]).
    pub preview_len: u32,
    /// The reference now.
    pub now: PreviewPoint,
    /// `preview[j]` is the reference at t + j · (position-loop period); j = 0 is now.
    pub preview: [PreviewPoint; MAX_PREVIEW],
}
const _: () = assert!(core::mem::size_of::<Reference>() == 56 + 208 * (1 + MAX_PREVIEW));

impl Default for Reference {
    fn default() -> Self {
        Self {
            header: Header::default(),
            flight_mode: 0,
            preview_len: 0,
            now: PreviewPoint::default(),
            preview: [PreviewPoint::default(); MAX_PREVIEW],
        }
    }
}

/// Sensor data (plant → estimator, supervisor).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("dfuav.Measurement.v7")]
#[repr(C)]
pub struct Measurement {
    /// Common header.
    pub header: Header,
    /// [m] [NED] position.
    pub pos_ned_m: [f64; 3],
    /// [m/s] [body] velocity.
    pub vel_body_m_s: [f64; 3],
    /// [-] unit quaternion body → NED (w, x, y, z).
    pub att_ned_from_body_wxyz: [f64; 4],
    /// [rad/s] [body] rates.
    pub omega_body_rad_s: [f64; 3],
}
const _: () = assert!(core::mem::size_of::<Measurement>() == 152);

/// The true state after the plant's step of a cycle (plant → supervisor, mpc-outer, mpc-inner; a
/// simulator's ground truth, for the flight log and the metrics; the loops read only its `applied`
/// command and flags, the actuator feedback they start from after a fallback or a hold, never the
/// state).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("dfuav.GroundTruth.v7")]
#[repr(C)]
pub struct GroundTruth {
    /// Common header.
    pub header: Header,
    /// [m] [NED] position.
    pub pos_ned_m: [f64; 3],
    /// [m/s] [body] velocity.
    pub vel_body_m_s: [f64; 3],
    /// [-] unit quaternion body → NED (w, x, y, z).
    pub att_ned_from_body_wxyz: [f64; 4],
    /// [rad/s] [body] rates.
    pub omega_body_rad_s: [f64; 3],
    /// [ns] CLOCK_MONOTONIC time the plant received the command it applied (0 in-process, 0 when held).
    pub cmd_received_ns: u64,
    /// [-, rad] the command the plant applied over the cycle (throttle, aileron, elevator, rudder):
    /// the attitude loop's, or the last valid one held when it missed its deadline ([`flags::HELD`]).
    pub applied: [f64; 4],
    /// [ns] realtime schedule: how late the plant woke against the cycle boundary (0 in lockstep).
    pub lateness_ns: u64,
    /// Commands that missed their deadline so far (realtime schedule).
    pub deadline_misses: u64,
    /// [-, rad] the command the actuators were given over the cycle: `applied` of h_s cycles before
    /// (the plant's input delay).
    pub effective: [f64; 4],
    /// [ns] CLOCK_MONOTONIC boundary the cycle's command was due at (realtime schedule; 0 in
    /// lockstep, where nothing is due).
    pub deadline_ns: u64,
    /// [ns] the plant thread's CPU time (`CLOCK_THREAD_CPUTIME_ID`) from its wake at the boundary to
    /// this message: the step that opens the next cycle, beside its wall time (realtime schedule;
    /// 0 in lockstep).
    pub step_cpu_ns: u64,
}
const _: () = assert!(core::mem::size_of::<GroundTruth>() == 256);

/// The estimate (estimator → mpc-outer, mpc-inner).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("dfuav.StateEstimate.v7")]
#[repr(C)]
pub struct StateEstimate {
    /// Common header.
    pub header: Header,
    /// x̂ = [δξ (m), δV (m/s), e (rad), δω (rad/s)] about the operating point.
    pub x: [f64; 12],
    /// d̂ = [d_F (N, body), d_M (N·m, body)].
    pub d: [f64; 6],
    /// Trace of the filter's prior covariance.
    pub cov_trace: f64,
    /// [kg] [0, 1000] the estimate of the vehicle's mass (the nominal mass without
    /// `cascade.estimator.mass_adaptation`; 0 while disarmed).
    pub mass_kg: f64,
    /// [kg] [0, 1000] the mass the observer in force was designed for (0 while disarmed).
    pub design_mass_kg: f64,
}
const _: () = assert!(core::mem::size_of::<StateEstimate>() == 216);

/// What the position loop asks of the attitude loop (mpc-outer → mpc-inner).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("dfuav.AttitudeSetpoint.v7")]
#[repr(C)]
pub struct AttitudeSetpoint {
    /// Common header.
    pub header: Header,
    /// [-] [-1, 1] throttle deviation from the trim.
    pub throttle_dev: f64,
    /// [rad] [±π/2] attitude error command about the trim attitude.
    pub att_err_cmd_rad: [f64; 3],
    /// [-] [0, 1] the throttle floor the loop enforced at its last solve (it follows the trim).
    pub throttle_floor: f64,
}
const _: () = assert!(core::mem::size_of::<AttitudeSetpoint>() == 88);

/// Actuator command (mpc-inner → plant).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("dfuav.ActuatorCmd.v7")]
#[repr(C)]
pub struct ActuatorCmd {
    /// Common header.
    pub header: Header,
    /// [-] [0, 1] throttle δ_t.
    pub throttle: f64,
    /// [rad] [body] [-0.785, 0.785] aileron vanes.
    pub aileron_rad: f64,
    /// [rad] [body] [-0.785, 0.785] elevator vanes.
    pub elevator_rad: f64,
    /// [rad] [body] [-0.785, 0.785] rudder vanes.
    pub rudder_rad: f64,
    /// [-, rad] the same command as a deviation from the operating point's trim (δ_t, δ_a, δ_e, δ_r):
    /// what the estimator's model was given.
    pub dev: [f64; 4],
    /// [rad] [±π/2] the attitude loop's steady-state vane target about the trim (the position loop's
    /// coupling term).
    pub vanes_target_dev_rad: [f64; 3],
}
const _: () = assert!(core::mem::size_of::<ActuatorCmd>() == 136);

/// Health and cost of one process's last cycle (every process → supervisor).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("dfuav.Status.v7")]
#[repr(C)]
pub struct Status {
    /// Common header (`source` names the process).
    pub header: Header,
    /// [`StageState`] as u32: 0 starting, 1 running, 2 running its fallback law, 3 stopping.
    pub state: u32,
    /// [`SolverStatus`] as u32 of the last solve (0 solved, 1 almost solved, 2 failed; 0 without a solver).
    pub solver_status: u32,
    /// [`PlanSource`] as u32: where the stage's move came from (0 the QP or the law, 1 the
    /// shifted plan, 2 the LQR).
    pub plan_source: u32,
    /// 1 when the stage solved this cycle (the position loop solves every M-th cycle).
    pub solved: u32,
    /// [ns] compute time of the stage's solve (0 when it did not solve).
    pub compute_ns: u64,
    /// Interior-point iterations of the last solve.
    pub solver_iterations: u64,
    /// QP solves that failed so far (a fallback was used).
    pub solver_failures: u64,
    /// Messages this process rejected so far (all reasons).
    pub rejects: u64,
    /// [ns] latency of the input that completed this cycle: its receipt here − its publish time.
    pub input_latency_ns: u64,
    /// [ns] wall-clock time from the receipt of that input to this Status (the stage's whole
    /// cycle here: injected stalls, the step, the recording).
    pub window_ns: u64,
    /// [ns] the thread CPU time (`CLOCK_THREAD_CPUTIME_ID`) over the same window: far below
    /// `window_ns`, the stage was not running for most of it. Realtime only (the attribution's
    /// evidence; reading it is a system call): 0 under lockstep.
    pub cpu_ns: u64,
    /// [ns] how long an injected delay holds the cycle's output back after this Status
    /// (`[inject]` or the fault plan; 0 without).
    pub held_back_ns: u64,
}
const _: () = assert!(core::mem::size_of::<Status>() == 128);

/// What a process says it is doing ([`Status::state`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum StageState {
    /// Ready, before its first cycle (the announcement).
    Starting = 0,
    /// Running its law.
    Running = 1,
    /// Running its fallback law.
    Fallback = 2,
    /// Shutting down.
    Stopping = 3,
}

/// How the last solve ended ([`Status::solver_status`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum SolverStatus {
    /// Solved (or no solver).
    Solved = 0,
    /// Almost solved (accepted).
    AlmostSolved = 1,
    /// Failed (a fallback move was used).
    Failed = 2,
}

/// Where a stage's move came from ([`Status::plan_source`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum PlanSource {
    /// The QP's solution, or the law's move.
    Solved = 0,
    /// The previous plan, shifted by a step.
    ShiftedPlan = 1,
    /// The unconstrained LQR.
    Lqr = 2,
}

impl Status {
    /// The announcement of a process that is ready: state [`StageState::Starting`].
    pub fn announcement(header: Header) -> Self {
        Self { header, state: StageState::Starting as u32, ..Default::default() }
    }
    /// A cycle's status of a process running its law.
    pub fn running(header: Header) -> Self {
        Self { header, state: StageState::Running as u32, ..Default::default() }
    }
    /// Its state (`None`: out of range; [`Validate`] refuses such a message).
    pub fn stage_state(&self) -> Option<StageState> {
        [StageState::Starting, StageState::Running, StageState::Fallback, StageState::Stopping]
            .into_iter()
            .find(|s| *s as u32 == self.state)
    }
    /// True for the announcement of a process that is ready (no cycle yet).
    pub fn is_announcement(&self) -> bool {
        self.stage_state() == Some(StageState::Starting)
    }
}

/// [ns] `CLOCK_MONOTONIC` now: the one clock of every timestamp, comparable across processes.
pub fn monotonic_ns() -> u64 {
    let t = nix::time::clock_gettime(nix::time::ClockId::CLOCK_MONOTONIC).expect("CLOCK_MONOTONIC is always readable");
    t.tv_sec() as u64 * 1_000_000_000 + t.tv_nsec() as u64
}

fn quat_wxyz(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

fn quat_of(wxyz: &[f64; 4]) -> UnitQuaternion<f64> {
    // Exact: the quaternion was unit when it was written.
    UnitQuaternion::new_unchecked(Quaternion::new(wxyz[0], wxyz[1], wxyz[2], wxyz[3]))
}

impl Measurement {
    /// The message of a model measurement (the header is left to the caller).
    pub fn from_state(s: &State) -> Self {
        Self {
            header: Header::default(),
            pos_ned_m: s.pos_ned_m.into(),
            vel_body_m_s: s.vel_body_m_s.into(),
            att_ned_from_body_wxyz: quat_wxyz(&s.att_ned_from_body),
            omega_body_rad_s: s.omega_body_rad_s.into(),
        }
    }
    /// The measured state, bit for bit what was written.
    pub fn state(&self) -> State {
        State {
            pos_ned_m: Vector3::from(self.pos_ned_m),
            vel_body_m_s: Vector3::from(self.vel_body_m_s),
            att_ned_from_body: quat_of(&self.att_ned_from_body_wxyz),
            omega_body_rad_s: Vector3::from(self.omega_body_rad_s),
        }
    }
}

impl GroundTruth {
    /// The message of a true state (the header is left to the caller).
    pub fn from_state(s: &State) -> Self {
        let m = Measurement::from_state(s);
        Self {
            header: m.header,
            pos_ned_m: m.pos_ned_m,
            vel_body_m_s: m.vel_body_m_s,
            att_ned_from_body_wxyz: m.att_ned_from_body_wxyz,
            omega_body_rad_s: m.omega_body_rad_s,
            cmd_received_ns: 0,
            applied: [0.0; 4],
            lateness_ns: 0,
            deadline_misses: 0,
            effective: [0.0; 4],
            deadline_ns: 0,
            step_cpu_ns: 0,
        }
    }
    /// The true state, bit for bit what was written.
    pub fn state(&self) -> State {
        Measurement {
            header: self.header,
            pos_ned_m: self.pos_ned_m,
            vel_body_m_s: self.vel_body_m_s,
            att_ned_from_body_wxyz: self.att_ned_from_body_wxyz,
            omega_body_rad_s: self.omega_body_rad_s,
        }
        .state()
    }
}

impl PreviewPoint {
    /// The point of a model reference.
    pub fn from_reference(r: &dfuav::loops::Reference) -> Self {
        Self {
            pos_ned_m: r.pos_ned_m.into(),
            vel_ned_m_s: r.vel_ned_m_s.into(),
            heading_rad: r.heading_rad,
            speed_m_s: r.speed_m_s,
            ..Self::default()
        }
    }

    /// The point of a model reference with its accelerated trim.
    pub fn with_feedforward(r: &dfuav::loops::Reference, ff: &dfuav::feedforward::Feedforward) -> Self {
        let q = ff.att_path_from_body.quaternion();
        Self {
            acc_ned_m_s2: ff.acc_ned_m_s2.into(),
            trim_att_wxyz: [q.w, q.i, q.j, q.k],
            trim_omega_body_rad_s: ff.omega_body_rad_s.into(),
            trim_omega_dot_body_rad_s2: ff.omega_dot_body_rad_s2.into(),
            trim_inputs: ff.inputs.to_vector().into(),
            has_feedforward: 1,
            ..Self::from_reference(r)
        }
    }

    /// The accelerated trim the point carries, if any, bit for bit what was written.
    pub fn feedforward(&self) -> Option<dfuav::feedforward::Feedforward> {
        (self.has_feedforward == 1).then(|| {
            let [w, x, y, z] = self.trim_att_wxyz;
            dfuav::feedforward::Feedforward {
                acc_ned_m_s2: Vector3::from(self.acc_ned_m_s2),
                att_path_from_body: UnitQuaternion::new_unchecked(Quaternion::new(w, x, y, z)),
                omega_body_rad_s: Vector3::from(self.trim_omega_body_rad_s),
                omega_dot_body_rad_s2: Vector3::from(self.trim_omega_dot_body_rad_s2),
                inputs: Inputs::from_vector(&self.trim_inputs.into()),
            }
        })
    }

    /// The operating point of this point: its accelerated trim when it carries one, else `level`
    /// (the level trim of its scheduling speed).
    pub fn trim(&self, level: &dfuav::trim::Trim) -> dfuav::trim::Trim {
        match self.feedforward() {
            Some(ff) => ff.trim(&self.reference()),
            None => *level,
        }
    }

    /// The model reference, bit for bit what was written.
    pub fn reference(&self) -> dfuav::loops::Reference {
        dfuav::loops::Reference {
            pos_ned_m: Vector3::from(self.pos_ned_m),
            vel_ned_m_s: Vector3::from(self.vel_ned_m_s),
            heading_rad: self.heading_rad,
            speed_m_s: self.speed_m_s,
        }
    }
}

impl GroundTruth {
    /// The command the plant applied.
    pub fn applied_inputs(&self) -> Inputs {
        Inputs::from_vector(&nalgebra::Vector4::from(self.applied))
    }
}

impl ActuatorCmd {
    /// The absolute command.
    pub fn inputs(&self) -> Inputs {
        Inputs {
            throttle: self.throttle,
            aileron_rad: self.aileron_rad,
            elevator_rad: self.elevator_rad,
            rudder_rad: self.rudder_rad,
        }
    }
}

/// Why a received message was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Reject {
    /// A field is NaN or infinite.
    #[error("field `{0}` is not finite")]
    NotFinite(&'static str),
    /// A field is outside its documented range.
    #[error("field `{0}` is out of range")]
    OutOfRange(&'static str),
    /// The sequence number did not increase.
    #[error("sequence number {seq} after {last}")]
    Sequence {
        /// Received.
        seq: u64,
        /// Last accepted.
        last: u64,
    },
}

/// A stage's input with a value that is not finite (the bus refuses such a message; a caller
/// in-process may not have): the stage does not step on it, and its state is untouched.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("the {input}'s `{field}` is not finite ({value}): the stage does not step on it")]
pub struct NotFiniteInput {
    /// The message.
    pub input: &'static str,
    /// Its field.
    pub field: &'static str,
    /// The first value that is not finite.
    pub value: f64,
}

/// The first value of `v` (field `field` of message `input`) that is not finite, as a
/// [`NotFiniteInput`].
pub fn check_finite(input: &'static str, field: &'static str, v: &[f64]) -> Result<(), NotFiniteInput> {
    match v.iter().find(|x| !x.is_finite()) {
        Some(value) => Err(NotFiniteInput { input, field, value: *value }),
        None => Ok(()),
    }
}

/// Receive-side checks of a payload (the header's sequence is checked by the port).
pub trait Validate {
    /// The header.
    fn header(&self) -> &Header;
    /// Finite values and documented ranges.
    fn check(&self) -> Result<(), Reject>;
}

fn finite(name: &'static str, v: &[f64]) -> Result<(), Reject> {
    if v.iter().all(|x| x.is_finite()) { Ok(()) } else { Err(Reject::NotFinite(name)) }
}

fn within(name: &'static str, v: f64, lo: f64, hi: f64) -> Result<(), Reject> {
    if (lo..=hi).contains(&v) { Ok(()) } else { Err(Reject::OutOfRange(name)) }
}

impl Validate for Tick {
    fn header(&self) -> &Header {
        &self.header
    }
    fn check(&self) -> Result<(), Reject> {
        if self.shutdown > 1 {
            return Err(Reject::OutOfRange("shutdown"));
        }
        Ok(())
    }
}

fn check_point(p: &PreviewPoint) -> Result<(), Reject> {
    finite("pos_ned_m", &p.pos_ned_m)?;
    finite("vel_ned_m_s", &p.vel_ned_m_s)?;
    finite("heading_rad", &[p.heading_rad])?;
    finite("speed_m_s", &[p.speed_m_s])?;
    within("heading_rad", p.heading_rad, -std::f64::consts::PI, std::f64::consts::PI)?;
    within("speed_m_s", p.speed_m_s, 0.0, 50.0)?;
    if p.has_feedforward > 1 {
        return Err(Reject::OutOfRange("has_feedforward"));
    }
    if p.has_feedforward == 1 {
        finite("acc_ned_m_s2", &p.acc_ned_m_s2)?;
        finite("trim_att_wxyz", &p.trim_att_wxyz)?;
        finite("trim_omega_body_rad_s", &p.trim_omega_body_rad_s)?;
        finite("trim_omega_dot_body_rad_s2", &p.trim_omega_dot_body_rad_s2)?;
        finite("trim_inputs", &p.trim_inputs)?;
        let norm: f64 = p.trim_att_wxyz.iter().map(|q| q * q).sum::<f64>().sqrt();
        within("trim_att_wxyz", norm, 1.0 - 1e-6, 1.0 + 1e-6)?;
        for (i, a) in p.acc_ned_m_s2.iter().enumerate() {
            within(["acc_ned_m_s2[0]", "acc_ned_m_s2[1]", "acc_ned_m_s2[2]"][i], *a, -100.0, 100.0)?;
        }
        within("trim_inputs[0]", p.trim_inputs[0], -1.0, 2.0)?;
    }
    Ok(())
}

impl Validate for Reference {
    fn header(&self) -> &Header {
        &self.header
    }
    fn check(&self) -> Result<(), Reject> {
        if self.flight_mode > 2 {
            return Err(Reject::OutOfRange("flight_mode"));
        }
        if self.preview_len as usize > MAX_PREVIEW {
            return Err(Reject::OutOfRange("preview_len"));
        }
        check_point(&self.now)?;
        self.preview[..self.preview_len as usize].iter().try_for_each(check_point)
    }
}

fn check_state(pos: &[f64; 3], vel: &[f64; 3], att: &[f64; 4], omega: &[f64; 3]) -> Result<(), Reject> {
    finite("pos_ned_m", pos)?;
    finite("vel_body_m_s", vel)?;
    finite("att_ned_from_body_wxyz", att)?;
    finite("omega_body_rad_s", omega)?;
    let norm: f64 = att.iter().map(|q| q * q).sum::<f64>().sqrt();
    within("att_ned_from_body_wxyz", norm, 0.99, 1.01)
}

impl Validate for Measurement {
    fn header(&self) -> &Header {
        &self.header
    }
    fn check(&self) -> Result<(), Reject> {
        check_state(&self.pos_ned_m, &self.vel_body_m_s, &self.att_ned_from_body_wxyz, &self.omega_body_rad_s)
    }
}

impl Validate for GroundTruth {
    fn header(&self) -> &Header {
        &self.header
    }
    fn check(&self) -> Result<(), Reject> {
        check_state(&self.pos_ned_m, &self.vel_body_m_s, &self.att_ned_from_body_wxyz, &self.omega_body_rad_s)
    }
}

/// [m, m/s, rad, rad/s; N, N·m] the largest magnitude of a state deviation or a disturbance
/// estimate a StateEstimate may carry.
pub const MAX_ESTIMATE: f64 = 1e6;

impl Validate for StateEstimate {
    fn header(&self) -> &Header {
        &self.header
    }
    fn check(&self) -> Result<(), Reject> {
        finite("x", &self.x)?;
        finite("d", &self.d)?;
        finite("cov_trace", &[self.cov_trace])?;
        // Finite is not enough: no flight has a deviation or a disturbance this large, and a
        // stage must not compute on one.
        for v in self.x {
            within("x", v, -MAX_ESTIMATE, MAX_ESTIMATE)?;
        }
        for v in self.d {
            within("d", v, -MAX_ESTIMATE, MAX_ESTIMATE)?;
        }
        within("cov_trace", self.cov_trace, 0.0, f64::MAX)?;
        finite("mass_kg", &[self.mass_kg, self.design_mass_kg])?;
        within("mass_kg", self.mass_kg, 0.0, 1000.0)?;
        within("design_mass_kg", self.design_mass_kg, 0.0, 1000.0)
    }
}

impl Validate for AttitudeSetpoint {
    fn header(&self) -> &Header {
        &self.header
    }
    fn check(&self) -> Result<(), Reject> {
        finite("throttle_dev", &[self.throttle_dev])?;
        finite("att_err_cmd_rad", &self.att_err_cmd_rad)?;
        finite("throttle_floor", &[self.throttle_floor])?;
        within("throttle_dev", self.throttle_dev, -1.0, 1.0)?;
        within("throttle_floor", self.throttle_floor, 0.0, 1.0)?;
        for v in self.att_err_cmd_rad {
            within("att_err_cmd_rad", v, -std::f64::consts::FRAC_PI_2, std::f64::consts::FRAC_PI_2)?;
        }
        Ok(())
    }
}

impl Validate for ActuatorCmd {
    fn header(&self) -> &Header {
        &self.header
    }
    fn check(&self) -> Result<(), Reject> {
        finite("throttle", &[self.throttle])?;
        finite("aileron_rad", &[self.aileron_rad])?;
        finite("elevator_rad", &[self.elevator_rad])?;
        finite("rudder_rad", &[self.rudder_rad])?;
        finite("dev", &self.dev)?;
        finite("vanes_target_dev_rad", &self.vanes_target_dev_rad)?;
        within("throttle", self.throttle, 0.0, 1.0)?;
        // The deviation from the trim (what the estimator predicts with): within what a command
        // and a trim in their ranges can differ by.
        within("dev", self.dev[0], -1.0, 1.0)?;
        for v in &self.dev[1..] {
            within("dev", *v, -std::f64::consts::FRAC_PI_2, std::f64::consts::FRAC_PI_2)?;
        }
        for v in self.vanes_target_dev_rad {
            within("vanes_target_dev_rad", v, -std::f64::consts::FRAC_PI_2, std::f64::consts::FRAC_PI_2)?;
        }
        let lim = std::f64::consts::FRAC_PI_4;
        within("aileron_rad", self.aileron_rad, -lim, lim)?;
        within("elevator_rad", self.elevator_rad, -lim, lim)?;
        within("rudder_rad", self.rudder_rad, -lim, lim)
    }
}

/// [ns] the longest compute time or input latency a Status may report (one minute: the
/// supervisor reports a cycle without progress as a stall after 20 s).
pub const MAX_STATUS_NS: u64 = 60_000_000_000;
/// The most solver iterations a Status may report (clarabel's default limit is 200).
pub const MAX_SOLVER_ITERATIONS: u64 = 100_000;

impl Validate for Status {
    fn header(&self) -> &Header {
        &self.header
    }
    fn check(&self) -> Result<(), Reject> {
        if self.state > 3 {
            return Err(Reject::OutOfRange("state"));
        }
        if self.solver_status > 2 {
            return Err(Reject::OutOfRange("solver_status"));
        }
        if self.plan_source > 2 {
            return Err(Reject::OutOfRange("plan_source"));
        }
        if self.solved > 1 {
            return Err(Reject::OutOfRange("solved"));
        }
        // Times and counts from another process are bounded before anyone records them.
        if self.compute_ns > MAX_STATUS_NS {
            return Err(Reject::OutOfRange("compute_ns"));
        }
        if self.input_latency_ns > MAX_STATUS_NS {
            return Err(Reject::OutOfRange("input_latency_ns"));
        }
        if self.window_ns > MAX_STATUS_NS {
            return Err(Reject::OutOfRange("window_ns"));
        }
        if self.cpu_ns > MAX_STATUS_NS {
            return Err(Reject::OutOfRange("cpu_ns"));
        }
        if self.held_back_ns > MAX_STATUS_NS {
            return Err(Reject::OutOfRange("held_back_ns"));
        }
        if self.solver_iterations > MAX_SOLVER_ITERATIONS {
            return Err(Reject::OutOfRange("solver_iterations"));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_header_is_armed_only_with_its_flag_and_an_answer_keeps_that_flag_alone() {
        assert!(!Header::default().armed(), "a zeroed header is disarmed");
        assert!(!Reference::default().header.armed());
        let h = Header { flags: flags::ARMED | flags::LANDING | flags::HELD, ..Default::default() };
        assert!(h.armed() && h.landing());
        assert_eq!(h.answer(Source::Estimator).flags, flags::ARMED);
        assert_eq!(Header { flags: flags::LANDING, ..h }.answer(Source::Estimator).flags, 0);
    }

    #[test]
    fn times_counts_and_estimates_from_another_process_are_bounded() {
        let ok = Status {
            state: 1,
            compute_ns: MAX_STATUS_NS,
            solver_iterations: MAX_SOLVER_ITERATIONS,
            ..Default::default()
        };
        assert_eq!(ok.check(), Ok(()));
        for (s, field) in [
            (Status { compute_ns: MAX_STATUS_NS + 1, ..ok }, "compute_ns"),
            (Status { compute_ns: u64::MAX, ..ok }, "compute_ns"),
            (Status { input_latency_ns: u64::MAX, ..ok }, "input_latency_ns"),
            (Status { window_ns: MAX_STATUS_NS + 1, ..ok }, "window_ns"),
            (Status { cpu_ns: u64::MAX, ..ok }, "cpu_ns"),
            (Status { solver_iterations: MAX_SOLVER_ITERATIONS + 1, ..ok }, "solver_iterations"),
        ] {
            assert_eq!(s.check(), Err(Reject::OutOfRange(field)));
        }
        let mut e = StateEstimate::default();
        e.x[3] = MAX_ESTIMATE;
        assert_eq!(e.check(), Ok(()));
        e.x[3] = 2.0 * MAX_ESTIMATE;
        assert_eq!(e.check(), Err(Reject::OutOfRange("x")));
        e.x[3] = 0.0;
        e.d[5] = -1e300;
        assert_eq!(e.check(), Err(Reject::OutOfRange("d")));
        e.d[5] = 0.0;
        e.mass_kg = 4.8;
        e.design_mass_kg = 5.28;
        assert_eq!(e.check(), Ok(()));
        e.mass_kg = -1.0;
        assert_eq!(e.check(), Err(Reject::OutOfRange("mass_kg")));
        e.mass_kg = f64::NAN;
        assert_eq!(e.check(), Err(Reject::NotFinite("mass_kg")));
        e.mass_kg = 4.8;
        e.design_mass_kg = 2e3;
        assert_eq!(e.check(), Err(Reject::OutOfRange("design_mass_kg")));
    }

    #[test]
    fn non_finite_and_out_of_range_values_are_rejected_by_field() {
        let ok = ActuatorCmd { throttle: 0.5, ..Default::default() };
        assert_eq!(ok.check(), Ok(()));
        assert_eq!(ActuatorCmd { elevator_rad: f64::NAN, ..ok }.check(), Err(Reject::NotFinite("elevator_rad")));
        assert_eq!(ActuatorCmd { throttle: 1.5, ..ok }.check(), Err(Reject::OutOfRange("throttle")));
        let m = Measurement { att_ned_from_body_wxyz: [1.0, 0.0, 0.0, 0.0], ..Default::default() };
        assert_eq!(m.check(), Ok(()));
        assert_eq!(
            Measurement { att_ned_from_body_wxyz: [2.0, 0.0, 0.0, 0.0], ..m }.check(),
            Err(Reject::OutOfRange("att_ned_from_body_wxyz"))
        );
        assert_eq!(
            Measurement { omega_body_rad_s: [0.0, f64::INFINITY, 0.0], ..m }.check(),
            Err(Reject::NotFinite("omega_body_rad_s"))
        );
        let mut r = Reference::default();
        assert_eq!(r.check(), Ok(()));
        r.preview_len = 2;
        r.preview[1].speed_m_s = 60.0;
        assert_eq!(r.check(), Err(Reject::OutOfRange("speed_m_s")));
        r.preview_len = 1;
        assert_eq!(r.check(), Ok(()), "entries past preview_len are not read");
        r.preview_len = MAX_PREVIEW as u32 + 1;
        assert_eq!(r.check(), Err(Reject::OutOfRange("preview_len")));
        // A feedforward is read only when flagged, and then checked.
        let mut r = Reference::default();
        r.now.trim_att_wxyz = [f64::NAN; 4];
        assert_eq!(r.check(), Ok(()));
        r.now.has_feedforward = 1;
        assert_eq!(r.check(), Err(Reject::NotFinite("trim_att_wxyz")));
        r.now.trim_att_wxyz = [2.0, 0.0, 0.0, 0.0];
        assert_eq!(r.check(), Err(Reject::OutOfRange("trim_att_wxyz")));
        r.now.trim_att_wxyz = [1.0, 0.0, 0.0, 0.0];
        assert_eq!(r.check(), Ok(()));
        r.now.has_feedforward = 2;
        assert_eq!(r.check(), Err(Reject::OutOfRange("has_feedforward")));
    }
}
