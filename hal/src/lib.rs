//! Keel's hardware abstraction layer: talks CAN to the joint motor drivers, enforces limits and
//! watchdogs, and is the last line of safety between the controller and the motors.
//!
//! Layers, bottom up: [`frame`] (plain CAN frames), [`bus`] (one socket on one wire, SocketCAN or
//! the shared-memory emulation), [`mit`] (the MIT-mode joint-driver codec, plain functions over
//! frames), [`motor_map`] (which motor drives which joint, and the joint ↔ motor conversions),
//! [`driver`] (an emulated MIT-mode driver, for the simulator and tests), [`busload`] (worst-case wire time), [`config`] (the `[hal]` section), [`safety`]
//! (limits), [`absence`] (what to command while the controller is silent), [`cycle`] (commands in, frames out, replies in, states out) and [`run`] (the process
//! loop).
#![deny(missing_docs)]

pub mod absence;
pub mod bus;
pub mod busload;
pub mod config;
pub mod cycle;
pub mod driver;
pub mod events;
pub mod frame;
pub mod mit;
pub mod motor_map;
pub mod run;
pub mod safety;
pub mod supervise;
