//! Build script: find the system Ipopt with pkg-config and link it dynamically.

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    match pkg_config::Config::new()
        .atleast_version("3.11")
        .statik(false)
        .cargo_metadata(false)
        .probe("ipopt")
    {
        // Link libipopt.so alone: it carries its own dependencies (MUMPS, LAPACK, BLAS), whose
        // development symlinks (liblapack.so, ...) Debian does not always install.
        Ok(lib) => {
            for p in &lib.link_paths {
                println!("cargo:rustc-link-search=native={}", p.display());
            }
            println!("cargo:rustc-link-lib=dylib=ipopt");
        }
        Err(e) => {
            eprintln!(
                "mux-ocp needs the Ipopt C library (>= 3.11) and pkg-config.\n\
                 On Debian/Ubuntu run `sudo bash scripts/setup.sh` (it runs\n\
                 `apt-get install -y coinor-libipopt-dev pkg-config`).\n\
                 pkg-config said: {e}"
            );
            std::process::exit(1);
        }
    }
}
