//! Verification of a trajectory against its scenario: primal checks and first-order
//! optimality certificates.

pub mod primal;
