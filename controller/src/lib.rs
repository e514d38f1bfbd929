//! Keel's controller: a fixed-rate LIPM balance loop.

pub mod balance;
pub mod cart_table;
pub mod estimator;
pub mod events;
pub mod gains;
pub mod kinematics;
pub mod lipm;
pub mod lqr;
pub mod mpc;
pub mod observer;
pub mod preview;
pub mod robust;
pub mod run;
pub mod stepping;
pub mod support;
pub mod vertical;
pub mod walk;
