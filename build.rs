//! Build script: find the system Ipopt with pkg-config and link it.
//!
//! Ipopt itself (and the C++ runtime it needs) is linked statically when Debian's archives are
//! there (`libipopt.a` from coinor-libipopt-dev, `libstdc++.a` from the compiler), its
//! dependencies (MUMPS, LAPACK, BLAS, the Fortran runtime) dynamically. Measured against linking
//! `libipopt.so` (docs/speed.md, "`ldl` itself"): `mux-ocp --version` 3.9 -> 2.9 ms, and the static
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
    println!("cargo::rustc-check-cfg=cfg(ipopt_dense)");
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
    let cxx = std::env::var("CXX").unwrap_or_else(|_| "c++".into());
    // Ipopt's C interface, ours (csrc/ipopt_app.cpp): linked ahead of Ipopt, which it calls
    let app = match application(&lib, &cxx) {
        Ok(objects) => objects,
        Err(e) => {
            eprintln!("mux-ocp: {e}");
            std::process::exit(1);
        }
    };
    match static_link_args(&lib, &cxx) {
        Some((args, lazy)) => {
            println!("cargo:rustc-cfg=ipopt_static");
            for o in &app {
                println!("cargo:rustc-link-arg={}", o.display());
            }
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
            for o in &app {
                println!("cargo:rustc-link-arg={}", o.display());
            }
            println!("cargo:rustc-link-arg=-lipopt");
            println!("cargo:rustc-link-arg=-lstdc++");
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
fn static_link_args(lib: &pkg_config::Library, cxx: &str) -> Option<(Vec<String>, Option<Lazy>)> {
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
    let out = std::process::Command::new(cxx)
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
    ];
    match dense_override(lib, &ipopt_a, cxx) {
        Ok((archive, objects)) => {
            println!("cargo:rustc-cfg=ipopt_dense");
            args.extend(objects.iter().map(|o| o.display().to_string()));
            args.push(archive.display().to_string());
        }
        Err(why) => {
            println!("cargo:warning=Ipopt's own DenseVector loops kept: {why}");
            args.push(ipopt_a.display().to_string());
        }
    }
    args.push(stdcxx_a.display().to_string());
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

/// A C++ build with Ipopt's headers and defines, objects only (build.rs places them on the link
/// line itself).
fn cxx_build(lib: &pkg_config::Library, cxx: &str) -> cc::Build {
    let mut build = cc::Build::new();
    build.cpp(true).compiler(cxx).cargo_metadata(false).warnings(true);
    for d in &lib.include_paths {
        // Ipopt's headers as system headers: their unused parameters are not ours to warn of
        build.flag("-isystem").flag(d.display().to_string());
    }
    for (k, v) in &lib.defines {
        build.define(k, v.as_deref());
    }
    build
}

/// csrc/ipopt_app.cpp compiled against the installed Ipopt headers: the C interface's functions
/// (`muxocp_` + their names), with one table of registered options for all problems.
fn application(lib: &pkg_config::Library, cxx: &str) -> Result<Vec<PathBuf>, String> {
    println!("cargo:rerun-if-changed=csrc/ipopt_app.cpp");
    println!("cargo:rerun-if-changed=csrc/new_delete.cpp");
    println!("cargo:rerun-if-changed=csrc/cpu.cpp");
    cxx_build(lib, cxx)
        .file("csrc/ipopt_app.cpp")
        .file("csrc/new_delete.cpp")
        .file("csrc/cpu.cpp")
        .opt_level(2)
        .try_compile_intermediates()
        .map_err(|e| format!("compiling csrc/ipopt_app.cpp against Ipopt's headers: {e}"))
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

/// The DenseVector methods csrc/dense_vector.cpp defines: Itanium C++ name (as in Ipopt's
/// `IpDenseVector.o`) and the name Ipopt's own code keeps for the unit test that compares the
/// two (`muxocp_ipopt_` + it).
const DENSE_METHODS: [(&str, &str); 5] = [
    (
        "_ZN5Ipopt11DenseVector17AddTwoVectorsImplEdRKNS_6VectorEdS3_d",
        "AddTwoVectorsImpl",
    ),
    (
        "_ZNK5Ipopt11DenseVector15FracToBoundImplERKNS_6VectorEd",
        "FracToBoundImpl",
    ),
    ("_ZNK5Ipopt11DenseVector7MinImplEv", "MinImpl"),
    (
        "_ZN5Ipopt11DenseVector23ElementWiseMultiplyImplERKNS_6VectorE",
        "ElementWiseMultiplyImpl",
    ),
    (
        "_ZN5Ipopt11DenseVector21ElementWiseDivideImplERKNS_6VectorE",
        "ElementWiseDivideImpl",
    ),
];

/// The archive member that defines [`DENSE_METHODS`].
const DENSE_MEMBER: &str = "IpDenseVector.o";

/// A copy of `libipopt.a` whose `IpDenseVector.o` has [`DENSE_METHODS`] weak (each also under
/// its `muxocp_ipopt_` name), and the compiled csrc/dense_vector.cpp, whose strong definitions
/// the linker then takes (the class's virtual table names them). Err (and Ipopt's own loops
/// are linked) when the member is not there once with each method defined once in it, a tool
/// (ar, objdump, objcopy) is missing or the C++ file does not compile against the installed
/// headers. `MUXOCP_NO_DENSE=1` keeps Ipopt's own.
fn dense_override(
    lib: &pkg_config::Library,
    ipopt_a: &std::path::Path,
    cxx: &str,
) -> Result<(PathBuf, Vec<PathBuf>), String> {
    use std::process::Command;
    println!("cargo:rerun-if-changed=csrc/dense_vector.cpp");
    // a new libipopt.a (a Debian update) needs a new copy
    println!("cargo:rerun-if-changed={}", ipopt_a.display());
    println!("cargo:rerun-if-env-changed=MUXOCP_NO_DENSE");
    if std::env::var_os("MUXOCP_NO_DENSE").is_some_and(|v| v == "1") {
        return Err("MUXOCP_NO_DENSE=1".into());
    }
    let run = |cmd: &mut Command| -> Result<String, String> {
        let what = format!("{cmd:?}");
        let out = cmd.output().map_err(|e| format!("{what}: {e}"))?;
        if !out.status.success() {
            return Err(format!("{what}: {}", String::from_utf8_lossy(&out.stderr).trim()));
        }
        Ok(String::from_utf8_lossy(&out.stdout).into_owned())
    };
    let dir = PathBuf::from(std::env::var("OUT_DIR").map_err(|e| e.to_string())?).join("ipopt_dense");
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let copy = dir.join("libipopt.a");
    std::fs::copy(ipopt_a, &copy).map_err(|e| format!("copying {}: {e}", ipopt_a.display()))?;
    let members = run(Command::new("ar").arg("t").arg(&copy))?;
    if members.lines().filter(|l| *l == DENSE_MEMBER).count() != 1 {
        return Err(format!("{} has no single {DENSE_MEMBER}", ipopt_a.display()));
    }
    run(Command::new("ar")
        .arg("x")
        .arg(&copy)
        .arg(DENSE_MEMBER)
        .current_dir(&dir))?;
    let member = dir.join(DENSE_MEMBER);
    // objdump -t: "VALUE g     F SECTION  SIZE NAME" for a global function
    let table = run(Command::new("objdump").arg("-t").arg(&member))?;
    let mut objcopy = Command::new("objcopy");
    for (m, short) in DENSE_METHODS {
        let defs: Vec<(&str, &str)> = table
            .lines()
            .filter_map(|l| match l.split_whitespace().collect::<Vec<_>>()[..] {
                [value, "g", "F", section, _, name] if name == m => Some((value, section)),
                _ => None,
            })
            .collect();
        let [(value, section)] = defs[..] else {
            return Err(format!("{DENSE_MEMBER} defines {m} {} times, not once", defs.len()));
        };
        objcopy.arg(format!("--weaken-symbol={m}")).arg(format!(
            "--add-symbol=muxocp_ipopt_{short}={section}:0x{value},global,function"
        ));
    }
    run(objcopy.arg(&member))?;
    run(Command::new("ar").arg("rs").arg(&copy).arg(&member))?;
    let objects = cxx_build(lib, cxx)
        .file("csrc/dense_vector.cpp")
        .opt_level(3)
        .flag("-ffp-contract=off")
        .try_compile_intermediates()
        .map_err(|e| format!("compiling csrc/dense_vector.cpp: {e}"))?;
    Ok((copy, objects))
}
