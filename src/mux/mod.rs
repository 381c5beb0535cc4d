//! Multiplexing formulations on top of the element NLP: the paper's z-state NLP, the
//! partial outer convexification (relaxation), fixed schedules, the complementarity (MPCC)
//! form, rounding of relaxed weights, and the default pipeline that chains them.

pub mod build;
pub mod pipeline;
pub mod rounding;
pub mod switching;
