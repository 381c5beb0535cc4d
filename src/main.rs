//! The `mux-ocp` binary: exit code from [`mux_ocp::cli::run`].
fn main() -> std::process::ExitCode {
    mux_ocp::cli::main()
}
