//! MUMPS, LAPACK and BLAS opened at their first use instead of at the process start.
//!
//! Linked the usual way, these libraries and theirs (the Fortran runtime, SCOTCH, zlib, bzip2,
//! xz) are mapped and relocated before `main` runs: 1.4 of the 2.3 ms a `mux-ocp` process takes
//! to start (`hyperfine -N 'mux-ocp --version'`), on every run, although a solve with `ldl`
//! calls none of them. When build.rs links Ipopt statically and pkg-config names no other
//! dependency, they are left out of the link; Ipopt's calls go to the forwarders below, each of
//! which opens its library by the soname build.rs found (`dlopen`, once per process) and calls
//! the real routine. The level-1 BLAS routines Ipopt uses are ours ([`super::blas`]).
//!
//! MUMPS is opened before a solve that may use it ([`ensure_mumps`]): a missing library is then
//! a clear error of that solve, not a failure at the start of every command. The LAPACK and
//! BLAS forwarders serve Ipopt's dense-matrix code, which none of mux-ocp's formulations reach;
//! should one be called on a system whose library is gone, the process says which and exits 1.

use std::ffi::{CStr, CString};
use std::os::raw::c_void;
use std::sync::OnceLock;

/// A shared library opened on demand.
pub struct Library {
    soname: &'static str,
    handle: OnceLock<Result<usize, String>>,
}

/// MUMPS (sequential), for `linear_solver = "mumps"`.
pub static MUMPS: Library = Library::new(env!("MUXOCP_SONAME_MUMPS"));
/// LAPACK.
pub static LAPACK: Library = Library::new(env!("MUXOCP_SONAME_LAPACK"));
/// BLAS (whichever `libblas.so.3` the system's alternatives select).
pub static BLAS: Library = Library::new(env!("MUXOCP_SONAME_BLAS"));

impl Library {
    const fn new(soname: &'static str) -> Self {
        Library {
            soname,
            handle: OnceLock::new(),
        }
    }

    /// The library's soname.
    pub fn soname(&self) -> &'static str {
        self.soname
    }

    /// Open the library (the first call; later calls return the same answer).
    pub fn open(&self) -> Result<*mut c_void, String> {
        self.handle
            .get_or_init(|| open(self.soname))
            .clone()
            .map(|h| h as *mut c_void)
    }

    /// Address of `name` in the library.
    fn symbol(&self, name: &CStr) -> Result<usize, String> {
        let h = self.open()?;
        // SAFETY: a handle from dlopen and a C string
        let p = unsafe { libc::dlsym(h, name.as_ptr()) };
        if p.is_null() {
            Err(format!("{} has no {}", self.soname, name.to_string_lossy()))
        } else {
            Ok(p as usize)
        }
    }
}

fn open(soname: &str) -> Result<usize, String> {
    let c = CString::new(soname).map_err(|_| format!("bad library name {soname:?}"))?;
    // SAFETY: a C string; RTLD_LOCAL keeps the library's symbols out of the process' global
    // scope (its own references still find ours first: build.rs exports them)
    let h = unsafe { libc::dlopen(c.as_ptr(), libc::RTLD_NOW | libc::RTLD_LOCAL) };
    if h.is_null() {
        // SAFETY: dlerror returns a C string or null
        let e = unsafe { libc::dlerror() };
        let why = if e.is_null() {
            "not found".to_string()
        } else {
            unsafe { CStr::from_ptr(e) }.to_string_lossy().into_owned()
        };
        Err(format!("cannot load {soname} ({why})"))
    } else {
        Ok(h as usize)
    }
}

/// Open MUMPS before a solve that may use it; the error names the library and what to do.
pub fn ensure_mumps() -> Result<(), String> {
    MUMPS.open().map(|_| ()).map_err(|e| {
        // Debian names the package after the library: libdmumps_seq-5.5.so in libmumps-seq-5.5
        let pkg = MUMPS
            .soname
            .strip_prefix("libdmumps_seq-")
            .and_then(|v| v.strip_suffix(".so"))
            .map_or("libmumps-seq".to_string(), |v| format!("libmumps-seq-{v}"));
        format!(
            "the MUMPS linear solver is not available: {e}; install it (Debian: `apt-get install {pkg}`, \
             which coinor-libipopt-dev depends on), or use `[solver] linear_solver = \"ldl\"`"
        )
    })
}

/// The address of `name` in `lib`, or the end of the process with a message (see the module
/// text: only a library removed after the build gets here).
fn resolve(lib: &Library, name: &CStr) -> usize {
    match lib.symbol(name) {
        Ok(p) => p,
        Err(e) => {
            say!("mux-ocp: {} needs {}: {e}", name.to_string_lossy(), lib.soname);
            // SAFETY: ends the process at once (no unwinding through Ipopt's frames)
            unsafe { libc::_exit(1) }
        }
    }
}

/// A forwarder: `$name` with `$n` pointer-sized arguments (Fortran passes every argument by
/// address; the hidden lengths of character arguments, which Ipopt passes after the others,
/// are counted in `$n` and passed on unchanged).
macro_rules! forward {
    ($lib:expr, $name:ident, $ret:ty, $($a:ident),*) => {
        #[doc = concat!("`", stringify!($name), "`, forwarded to the library that has it.")]
        ///
        /// # Safety
        /// The routine's own contract (Fortran calling convention).
        #[unsafe(no_mangle)]
        pub unsafe extern "C" fn $name($($a: usize),*) -> $ret {
            static F: OnceLock<usize> = OnceLock::new();
            let f = *F.get_or_init(|| {
                let n = CString::new(stringify!($name)).unwrap_or_default();
                resolve(&$lib, &n)
            });
            // SAFETY: the routine's address; every argument is pointer-sized, as declared
            let f: unsafe extern "C" fn($($a: usize),*) -> $ret = unsafe { std::mem::transmute(f) };
            unsafe { f($($a),*) }
        }
    };
}

// MUMPS' C interface: dmumps_c(DMUMPS_STRUC_C *)
forward!(MUMPS, dmumps_c, (), id);
// LAPACK (Ipopt's dense matrices): arguments, then one length per character argument
forward!(LAPACK, dsyev_, (), jobz, uplo, n, a, lda, w, work, lwork, info, l1, l2);
forward!(LAPACK, dgetrf_, (), m, n, a, lda, ipiv, info);
forward!(LAPACK, dgetrs_, (), trans, n, nrhs, a, lda, ipiv, b, ldb, info, l1);
forward!(LAPACK, dpotrf_, (), uplo, n, a, lda, info, l1);
forward!(LAPACK, dpotrs_, (), uplo, n, nrhs, a, lda, b, ldb, info, l1);
// BLAS levels 2 and 3
forward!(
    BLAS,
    dgemm_,
    (),
    ta,
    tb,
    m,
    n,
    k,
    alpha,
    a,
    lda,
    b,
    ldb,
    beta,
    c,
    ldc,
    l1,
    l2
);
forward!(BLAS, dgemv_, (), t, m, n, alpha, a, lda, x, incx, beta, y, incy, l1);
forward!(BLAS, dsymv_, (), uplo, n, alpha, a, lda, x, incx, beta, y, incy, l1);
forward!(BLAS, dsyrk_, (), uplo, t, n, k, alpha, a, lda, beta, c, ldc, l1, l2);
forward!(
    BLAS,
    dtrsm_,
    (),
    side,
    uplo,
    ta,
    diag,
    m,
    n,
    alpha,
    a,
    lda,
    b,
    ldb,
    l1,
    l2,
    l3,
    l4
);

/// Keeps the forwarders in every link that includes the Ipopt binding.
pub fn keep() -> usize {
    [
        dmumps_c as *const () as usize,
        dsyev_ as *const () as usize,
        dgetrf_ as *const () as usize,
        dgetrs_ as *const () as usize,
        dpotrf_ as *const () as usize,
        dpotrs_ as *const () as usize,
        dgemm_ as *const () as usize,
        dgemv_ as *const () as usize,
        dsymv_ as *const () as usize,
        dsyrk_ as *const () as usize,
        dtrsm_ as *const () as usize,
    ]
    .iter()
    .fold(0, |a, b| a ^ b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_library_is_an_error_that_names_it() {
        let lib = Library::new("libmux-ocp-no-such-library.so.7");
        let e = lib.open().unwrap_err();
        assert!(e.contains("libmux-ocp-no-such-library.so.7"), "{e}");
        // the answer is kept
        assert_eq!(lib.open().unwrap_err(), e);
        assert!(MUMPS.open().is_ok(), "{:?}", MUMPS.open());
        assert!(ensure_mumps().is_ok());
    }

    #[test]
    fn forwarded_routines_reach_the_system_libraries() {
        // dgemm through the forwarder: C = A B for 2x2 matrices (column-major)
        let (ta, tb) = (b'N', b'N');
        let n: i32 = 2;
        let (alpha, beta) = (1.0f64, 0.0f64);
        let a = [1.0f64, 3.0, 2.0, 4.0];
        let b = [5.0f64, 7.0, 6.0, 8.0];
        let mut c = [0.0f64; 4];
        let p = |r: *const u8| r as usize;
        // SAFETY: dgemm's arguments by address, character lengths 1
        unsafe {
            dgemm_(
                p(&ta),
                p(&tb),
                p(&n as *const i32 as *const u8),
                p(&n as *const i32 as *const u8),
                p(&n as *const i32 as *const u8),
                p(&alpha as *const f64 as *const u8),
                p(a.as_ptr() as *const u8),
                p(&n as *const i32 as *const u8),
                p(b.as_ptr() as *const u8),
                p(&n as *const i32 as *const u8),
                p(&beta as *const f64 as *const u8),
                c.as_mut_ptr() as usize,
                p(&n as *const i32 as *const u8),
                1,
                1,
            )
        };
        assert_eq!(c, [19.0, 43.0, 22.0, 50.0]);
        // dgetrf through the forwarder: LU of [[4, 3], [6, 3]]
        let mut m = [4.0f64, 6.0, 3.0, 3.0];
        let mut ipiv = [0i32; 2];
        let mut info: i32 = -1;
        // SAFETY: dgetrf's arguments by address
        unsafe {
            dgetrf_(
                p(&n as *const i32 as *const u8),
                p(&n as *const i32 as *const u8),
                m.as_mut_ptr() as usize,
                p(&n as *const i32 as *const u8),
                ipiv.as_mut_ptr() as usize,
                &mut info as *mut i32 as usize,
            )
        };
        assert_eq!(info, 0);
        assert_eq!(ipiv, [2, 2]);
        assert_eq!(m[0], 6.0);
    }
}
