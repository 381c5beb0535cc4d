//! Messages on standard error and data on standard output, each written whole.
//!
//! `eprintln!` hands every piece of its format to the unbuffered standard error one write at a
//! time (a solve's messages took 161 write calls at h = 0.5, one per padding space of its
//! progress lines, each one a wake-up of the reader when stderr is a pipe to a log) and panics
//! when stderr is a closed pipe; `println!` panics when stdout is (`mux-ocp models | head -3`:
//! exit 101 with an "internal error"). Here a message is formatted first and written with one
//! call. A message that cannot be written is dropped: messages are a courtesy, the results are
//! in the files and the exit code. Data for standard output whose reader has gone away (a
//! broken pipe) is dropped too, since the reader took what it wanted; any other failure to
//! write it (a full disk behind a redirect) is the caller's error to report.

use std::fmt::{self, Write as _};
use std::io::{self, Write as _};

/// `eprintln!` written in one call, never a panic (see the module text).
macro_rules! say {
    ($($arg:tt)*) => {
        $crate::say::line(format_args!($($arg)*))
    };
}

/// One line (`args` and a newline) on standard error, in one write; a failure is ignored.
pub fn line(args: fmt::Arguments) {
    let mut s = String::with_capacity(160);
    let _ = s.write_fmt(args);
    s.push('\n');
    text(&s);
}

/// `s` on standard error as it is, in one write; a failure is ignored.
pub fn text(s: &str) {
    let _ = io::stderr().lock().write_all(s.as_bytes());
}

/// `s` on standard output, flushed. A reader that has closed its end of a pipe is not an error
/// (the rest is dropped); any other failure is returned.
pub fn out(s: &str) -> io::Result<()> {
    let mut o = io::stdout().lock();
    match o.write_all(s.as_bytes()).and_then(|()| o.flush()) {
        Err(e) if e.kind() == io::ErrorKind::BrokenPipe => Ok(()),
        r => r,
    }
}
