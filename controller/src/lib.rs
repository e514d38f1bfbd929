//! Keel's controller: a fixed-rate LIPM balance loop.

pub mod balance;
pub mod estimator;
pub mod kinematics;
pub mod lipm;
pub mod lqr;
pub mod run;
pub mod support;
