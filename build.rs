//! Build script: find the system Ipopt with pkg-config and link it.
//!
//! Ipopt itself (and the C++ runtime it needs) is linked statically when Debian's archives are
//! there (`libipopt.a` from coinor-libipopt-dev, `libstdc++.a` from the compiler), its
//! dependencies (MUMPS, LAPACK, BLAS, the Fortran runtime) dynamically. Measured against linking
//! `libipopt.so` (README, "Speed at scale"): `mux-ocp --version` 3.9 -> 2.9 ms, and the static
//! link lets Ipopt's `getrusage` calls go to [`src/ipopt/clock.rs`] (`--wrap`), about 5,900
//! system calls fewer per small solve. Without the archives it links `libipopt.so` as before.

use std::path::PathBuf;

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo::rustc-check-cfg=cfg(ipopt_static)");
    let lib = match pkg_config::Config::new()
        .atleast_version("3.11")
        .statik(true)
        .cargo_metadata(false)
        .probe("ipopt")
    {
        Ok(lib) => lib,
        Err(e) => {
            eprintln!(
                "mux-ocp needs the Ipopt C library (>= 3.11) and pkg-config.\n\
                 On Debian/Ubuntu run `sudo bash scripts/setup.sh` (it runs\n\
                 `apt-get install -y coinor-libipopt-dev pkg-config`).\n\
                 pkg-config said: {e}"
            );
            std::process::exit(1);
        }
    };
    for p in &lib.link_paths {
        println!("cargo:rustc-link-search=native={}", p.display());
    }
    match static_link_args(&lib) {
        Some(args) => {
            println!("cargo:rustc-cfg=ipopt_static");
            for a in args {
                println!("cargo:rustc-link-arg={a}");
            }
        }
        None => {
            // libipopt.so alone: it carries its own dependencies (MUMPS, LAPACK, BLAS), whose
            // development symlinks (liblapack.so, ...) Debian does not always install
            println!("cargo:warning=libipopt.a or libstdc++.a not found: linking libipopt.so");
            println!("cargo:rustc-link-lib=dylib=ipopt");
        }
    }
}

/// Linker arguments for a static Ipopt, or None when an archive or a shared dependency is
/// missing.
fn static_link_args(lib: &pkg_config::Library) -> Option<Vec<String>> {
    let dirs: Vec<PathBuf> = lib
        .link_paths
        .iter()
        .cloned()
        .chain(
            [
                "/usr/lib/x86_64-linux-gnu",
                "/lib/x86_64-linux-gnu",
                "/usr/lib64",
                "/usr/lib",
                "/lib",
            ]
            .iter()
            .map(PathBuf::from),
        )
        .collect();
    let ipopt_a = dirs.iter().map(|d| d.join("libipopt.a")).find(|p| p.is_file())?;
    let cxx = std::env::var("CXX").unwrap_or_else(|_| "c++".into());
    let out = std::process::Command::new(&cxx)
        .arg("-print-file-name=libstdc++.a")
        .output()
        .ok()?;
    let stdcxx_a = PathBuf::from(String::from_utf8_lossy(&out.stdout).trim());
    if !stdcxx_a.is_absolute() || !stdcxx_a.is_file() {
        return None;
    }
    let mut args = vec![
        // Ipopt's CPU clock reads (src/ipopt/clock.rs)
        "-Wl,--wrap=getrusage".to_string(),
        ipopt_a.display().to_string(),
        stdcxx_a.display().to_string(),
    ];
    for name in &lib.libs {
        if name == "ipopt" {
            continue;
        }
        args.push(shared(&dirs, name)?);
    }
    Some(args)
}

/// `-lNAME` when `libNAME.so` is in one of `dirs`, else `-l:libNAME.so.V` for the runtime
/// library alone (Debian installs liblapack.so.3 without the liblapack.so symlink unless
/// liblapack-dev is there).
fn shared(dirs: &[PathBuf], name: &str) -> Option<String> {
    let plain = format!("lib{name}.so");
    if dirs.iter().any(|d| d.join(&plain).exists()) {
        return Some(format!("-l{name}"));
    }
    for d in dirs {
        let Ok(rd) = std::fs::read_dir(d) else { continue };
        let mut versioned: Vec<String> = rd
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|f| f.starts_with(&format!("{plain}.")) && d.join(f).exists())
            .collect();
        // the shortest name is the soname (liblapack.so.3 before liblapack.so.3.11.0)
        versioned.sort_by_key(|f| f.len());
        if let Some(f) = versioned.first() {
            return Some(format!("-l:{f}"));
        }
    }
    None
}
