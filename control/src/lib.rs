//! # control: the controller maths of dfuav-stack
//!
//! Robust DARE ([`dare`]), bounded eigenvalue and singular-value computations ([`linalg`]), the disturbance-augmented model and its steady-state Kalman observer
//! ([`observer`]), the target calculator ([`target`]), the condensed offset-free MPC on clarabel
//! ([`mpc`]) and the LQTI baseline ([`lqti`]). Problem data is built once per operating point; a tick
//! only updates vectors. Independent of the vehicle and of IPC.
//!
//! ```
//! use control::dare::dare;
//! use nalgebra::DMatrix;
//! let a = DMatrix::from_row_slice(2, 2, &[1.0, 0.1, 0.0, 1.0]);
//! let b = DMatrix::from_row_slice(2, 1, &[0.005, 0.1]);
//! let s = dare(&a, &b, &DMatrix::identity(2, 2), &DMatrix::identity(1, 1)).unwrap();
//! assert!(s.residual < 1e-9);
//! ```
#![warn(missing_docs)]

pub mod dare;
pub mod linalg;
pub mod lqti;
pub mod mpc;
pub mod observer;
pub mod target;
pub mod tracker;
