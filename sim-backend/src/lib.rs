//! Keel's plant: a LIPM biped that answers on the CAN bus exactly as MIT-mode joint drivers do.
//!
//! The physics library: [`lipm`] (the body), [`kinematics`] (leg FK and flat-foot IK),
//! [`contact`] (per-foot CoP and load split), [`servo`] (driver law, watchdog, swing-joint
//! dynamics), [`disturbance`] (push scenarios) and [`biped`] (the whole plant of one robot).

pub mod biped;
pub mod contact;
pub mod disturbance;
pub mod kinematics;
pub mod lipm;
pub mod run;
pub mod servo;
