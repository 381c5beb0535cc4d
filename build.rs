//! Build script: find the system Ipopt with pkg-config and link it.
//!
//! Ipopt itself (and the C++ runtime it needs) is linked statically when Debian's archives are
//! there (`libipopt.a` from coinor-libipopt-dev, `libstdc++.a` from the compiler), its
//! dependencies (MUMPS, LAPACK, BLAS, the Fortran runtime) dynamically. Measured against linking
//! `libipopt.so` (README, "Speed at scale"): `mux-ocp --version` 3.9 -> 2.9 ms, and the static
//! link lets Ipopt's `getrusage` calls go to [`src/ipopt/clock.rs`] (`--wrap`), about 5,900
//! system calls fewer per small solve. Without the archives it links `libipopt.so` as before.
//!
//! With the static link, MUMPS, LAPACK and BLAS (and with them the Fortran runtime, SCOTCH and
//! the compression libraries MUMPS needs) are not linked at all when pkg-config names no other
//! dependency: Ipopt's calls into them go to the forwarders of [`src/ipopt/lazy.rs`], which open
//! each library (by its soname, found here) at its first use. A solve with `ldl` never loads
//! them: `mux-ocp --version` 2.3 -> 1.4 ms.

use std::path::PathBuf;

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo::rustc-check-cfg=cfg(ipopt_static)");
    println!("cargo::rustc-check-cfg=cfg(ipopt_lazy)");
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
        Some((args, lazy)) => {
            println!("cargo:rustc-cfg=ipopt_static");
            for a in args {
                println!("cargo:rustc-link-arg={a}");
            }
            if let Some(l) = lazy {
                println!("cargo:rustc-cfg=ipopt_lazy");
                println!("cargo:rustc-env=MUXOCP_SONAME_MUMPS={}", l.mumps);
                println!("cargo:rustc-env=MUXOCP_SONAME_LAPACK={}", l.lapack);
                println!("cargo:rustc-env=MUXOCP_SONAME_BLAS={}", l.blas);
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

/// The shared libraries opened at their first use (sonames, for `dlopen`).
struct Lazy {
    mumps: String,
    lapack: String,
    blas: String,
}

/// Linker arguments for a static Ipopt (and the libraries to open lazily, when the
/// dependencies are the ones src/ipopt/lazy.rs forwards to), or None when an archive or a
/// shared dependency is missing.
fn static_link_args(lib: &pkg_config::Library) -> Option<(Vec<String>, Option<Lazy>)> {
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
        // Ipopt's broadcasting vector copy and axpy (src/ipopt/blas.rs)
        "-Wl,--wrap=_ZN5Ipopt11IpBlasDcopyEiPKdiPdi".to_string(),
        "-Wl,--wrap=_ZN5Ipopt11IpBlasDaxpyEidPKdiPdi".to_string(),
        ipopt_a.display().to_string(),
        stdcxx_a.display().to_string(),
    ];
    let libs: Vec<&str> = lib.libs.iter().map(String::as_str).filter(|n| *n != "ipopt").collect();
    // Debian's list: lapack, dmumps_seq, gfortran, quadmath, blas, m, dl. The Fortran runtime
    // is needed by the Fortran libraries only; anything else keeps the plain link
    let fortran = ["lapack", "blas", "dmumps_seq", "dmumps", "gfortran", "quadmath"];
    // MUXOCP_NO_LAZY=1: link them as before (to compare, or where dlopen is unwanted)
    println!("cargo:rerun-if-env-changed=MUXOCP_NO_LAZY");
    let no_lazy = std::env::var_os("MUXOCP_NO_LAZY").is_some_and(|v| v == "1");
    let lazy = if no_lazy {
        None
    } else if libs
        .iter()
        .all(|n| fortran.contains(n) || matches!(*n, "m" | "dl" | "pthread"))
    {
        let mumps = libs.iter().find(|n| n.contains("mumps"));
        match (mumps, libs.contains(&"lapack"), libs.contains(&"blas")) {
            (Some(m), true, true) => (|| {
                Some(Lazy {
                    mumps: soname(&dirs, m)?,
                    lapack: soname(&dirs, "lapack")?,
                    blas: soname(&dirs, "blas")?,
                })
            })(),
            _ => None,
        }
    } else {
        None
    };
    for name in &libs {
        if lazy.is_some() && fortran.contains(name) {
            continue;
        }
        args.push(shared(&dirs, name)?);
    }
    if lazy.is_some() {
        // the shared libraries opened later find our level-1 BLAS routines (src/ipopt/blas.rs)
        // ahead of libblas.so.3, as they do when they are linked
        for f in ["idamax_", "dcopy_", "dscal_", "daxpy_", "ddot_", "dnrm2_", "dasum_"] {
            args.push(format!("-Wl,--export-dynamic-symbol={f}"));
        }
    }
    Some((args, lazy))
}

/// The soname of the shared library `name` links (`libdmumps_seq-5.5.so`, `liblapack.so.3`):
/// the ELF `SONAME` of the file `-lNAME` finds, as `objdump -p` prints it.
fn soname(dirs: &[PathBuf], name: &str) -> Option<String> {
    let arg = shared(dirs, name)?;
    let file = match arg.strip_prefix("-l:") {
        Some(f) => f.to_string(),
        None => format!("lib{name}.so"),
    };
    let path = dirs.iter().map(|d| d.join(&file)).find(|p| p.exists())?;
    let out = std::process::Command::new("objdump")
        .arg("-p")
        .arg(&path)
        .output()
        .ok()?;
    let text = String::from_utf8_lossy(&out.stdout);
    let so = text
        .lines()
        .find_map(|l| l.trim().strip_prefix("SONAME").map(|s| s.trim().to_string()))?;
    (!so.is_empty()).then_some(so)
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
