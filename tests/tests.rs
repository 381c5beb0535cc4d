//! All integration tests in one binary; each module says what it covers.

/// Helpers: run the built tool, temp folders, scenario paths.
#[path = "suite/util.rs"]
mod util;

/// Bad inputs: exit 2 and a message naming the file, key or column.
#[path = "suite/bad_input.rs"]
mod bad_input;
/// `solve` end to end: files, JSON fields, exit codes, re-simulation, determinism.
#[path = "suite/solve.rs"]
mod solve;
/// `verify`: the known-answer cases (a)-(e) of the verify issue.
#[path = "suite/verify.rs"]
mod verify;
