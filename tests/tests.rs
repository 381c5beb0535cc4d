//! All integration tests in one binary; each module says what it covers.

/// Helpers: run the built tool, temp folders, scenario paths.
#[path = "suite/util.rs"]
mod util;

/// Bad inputs: exit 2 and a message naming the file, key or column.
#[path = "suite/bad_input.rs"]
mod bad_input;
/// Solver faults, Ctrl-C, batch runs: statuses, exit codes, nothing lost.
#[path = "suite/faults.rs"]
mod faults;
/// Property-test harness (fuzzing) for the scenario loader and the CSV reader.
#[path = "suite/fuzz.rs"]
mod fuzz;
/// `solve` end to end: files, JSON fields, exit codes, re-simulation, determinism.
#[path = "suite/solve.rs"]
mod solve;
/// check, models, init, plot, completions.
#[path = "suite/tools.rs"]
mod tools;
/// `verify`: the known-answer cases (a)-(e) of the verify issue.
#[path = "suite/verify.rs"]
mod verify;
