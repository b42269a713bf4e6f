//! # supervisor: the in-process simulation, the model reports, and (later) the process supervisor
#![warn(missing_docs)]

pub mod cascade;
pub mod compare;
pub mod figures;
pub mod inspect;
pub mod mission;
pub mod models;
pub mod sim;
