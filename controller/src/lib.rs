//! Keel's controller: a fixed-rate LIPM balance loop.

pub mod kinematics;
pub mod lipm;
pub mod lqr;
pub mod support;
pub mod estimator;
pub mod balance;
