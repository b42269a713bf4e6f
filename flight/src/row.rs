//! One row of the flight log (`flight.csv`): what a control cycle did, and which law commanded it
//! (`Control`). Written by the `mission::Recorder`, drawn by `figures`, summarised by `result`.

use dfuav::Inputs;
use nalgebra::Vector3;

/// One logged control cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlightRow {
    /// Cycle index.
    pub cycle: u64,
    /// [s] time.
    pub t_s: f64,
    /// [m] [NED] true position.
    pub pos_ned_m: Vector3<f64>,
    /// [m] [NED] reference position.
    pub ref_ned_m: Vector3<f64>,
    /// [m/s] [NED] true velocity.
    pub vel_ned_m_s: Vector3<f64>,
    /// [rad] attitude error against the commanded attitude, in the paper's axes (φ about the duct axis, θ, ψ).
    pub att_err_paper_rad: Vector3<f64>,
    /// The command applied this cycle (the attitude loop's, or the one held on a missed deadline).
    pub cmd: Inputs,
    /// The command the actuators were given this cycle: `cmd` of h_s cycles before (input delay).
    pub effective: Inputs,
    /// Who commanded the cycle (the flight log's `control` column).
    pub control: Control,
    /// d̂ (N, N·m, body).
    pub d_hat: [f64; 6],
    /// Source of the attitude loop's move (0 QP/law, 1 shifted plan, 2 LQR).
    pub inner_source: u8,
    /// Solver iterations of the attitude loop.
    pub inner_iterations: u32,
    /// [-] the throttle floor the position loop enforced at its last solve (it follows the trim).
    pub throttle_floor: f64,
    /// [m/s] scheduling speed of the operating point in force.
    pub trim_speed_m_s: f64,
    /// False once the vehicle has landed and been disarmed (idle actuators).
    pub armed: bool,
}

/// Who commanded a cycle: the flight log's `control` column (`0` the loop, `1` held, `2` the
/// fallback).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Control {
    /// The attitude loop's command, in time.
    Loop,
    /// The last valid command held over the cycle (a missed deadline).
    Held,
    /// The supervisor's fallback (the LQR hold).
    Fallback,
}

impl Control {
    /// Who commanded the cycle whose ground truth carries header flags `flags` (the fallback's
    /// flag wins over the held one).
    pub fn of_flags(flags: u32) -> Self {
        if flags & bus::msg::flags::FALLBACK != 0 {
            Control::Fallback
        } else if flags & bus::msg::flags::HELD != 0 {
            Control::Held
        } else {
            Control::Loop
        }
    }

    /// The code in the flight log.
    pub fn code(self) -> u8 {
        match self {
            Control::Loop => 0,
            Control::Held => 1,
            Control::Fallback => 2,
        }
    }
}
