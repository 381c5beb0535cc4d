//! Outputs: the trajectory CSV (write and read back, with validation against the scenario)
//! and atomic file writes.

pub mod csvio;
pub mod plot;

use std::io::Write;
use std::path::{Path, PathBuf};

/// Write `bytes` to `path` atomically: a temporary file in the same folder, fsync, rename.
/// A failure leaves any earlier file of that name untouched.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_atomic_all(&[(path, bytes)]).map_err(|(_, e)| e)
}

/// [`write_atomic`] for several files at once: each is [`Staged`] (written under a temporary
/// name, its writeback started), then all are [`commit`]ted. A failure before the renames
/// changes nothing; a failed rename comes back with its path, the files before it in the list
/// then hold their new contents, the others their earlier ones. No temporary file is left.
pub fn write_atomic_all(files: &[(&Path, &[u8])]) -> Result<(), (PathBuf, std::io::Error)> {
    let mut staged = Vec::with_capacity(files.len());
    for (path, bytes) in files {
        staged.push((Staged::new(path, bytes).map_err(|e| (path.to_path_buf(), e))?, *path));
    }
    commit(staged)
}

/// A file written under a temporary name in its destination's folder (`.NAME.tmp-PID`), its
/// writeback started (`sync_file_range`), waiting to be [`commit`]ted. Dropped uncommitted, the
/// temporary file is removed; while it exists its path is listed for [`remove_staged`] (a
/// second Ctrl-C exits at once, without the drops).
///
/// A file can be staged as soon as its contents are known and committed with the others at
/// the end: `solve` stages (and flushes) the relaxed trajectory while the schedule phase runs,
/// so that its formatting, writing and flush leave the end of the run.
pub struct Staged {
    tmp: PathBuf,
    file: Option<std::fs::File>,
}

static STAGED: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());

impl Staged {
    /// Write `bytes` to the temporary file for `dest` and start its writeback.
    pub fn new(dest: &Path, bytes: &[u8]) -> std::io::Result<Staged> {
        let dir = dest
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        let name = dest
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
        let file = std::fs::File::create(&tmp)?;
        listed(|l| l.push(tmp.clone()));
        // from here the drop removes it
        let mut staged = Staged { tmp, file: Some(file) };
        if let Some(f) = &mut staged.file {
            f.write_all(bytes)?;
            start_writeback(f);
        }
        Ok(staged)
    }

    /// Flush the file to the disk now (`fsync`; [`commit`] then has nothing left to flush for
    /// it): for a file staged on another thread, whose flush can then wait there.
    pub fn flush(mut self) -> std::io::Result<Staged> {
        if let Some(f) = self.file.take() {
            f.sync_all()?;
        }
        Ok(self)
    }

    /// The temporary file is in place (renamed) or gone: off the list, and no longer the
    /// drop's to remove.
    fn settle(&mut self) -> PathBuf {
        let tmp = std::mem::take(&mut self.tmp);
        listed(|l| l.retain(|p| *p != tmp));
        tmp
    }
}

impl Drop for Staged {
    fn drop(&mut self) {
        self.file = None;
        if !self.tmp.as_os_str().is_empty() {
            let _ = std::fs::remove_file(self.settle());
        }
    }
}

fn listed(f: impl FnOnce(&mut Vec<PathBuf>)) {
    f(&mut STAGED.lock().unwrap_or_else(|e| e.into_inner()))
}

/// Remove every staged file not yet committed (for an exit that skips the drops).
pub fn remove_staged() {
    remove_staged_under(Path::new(""))
}

/// [`remove_staged`] for the staged files under `dir` (all of them for an empty path).
fn remove_staged_under(dir: &Path) {
    listed(|l| {
        l.retain(|p| {
            let mine = p.starts_with(dir);
            if mine {
                let _ = std::fs::remove_file(p);
            }
            !mine
        })
    })
}

/// Put staged files into place: each is flushed to the disk (`fsync`: the data of all is on its
/// way, so the first commit carries them together and the later ones find little left), then,
/// once all are on the disk, each is renamed to its destination, one after the other. Measured
/// on this machine's ext4 (three files of 80, 50 and 4 kB, 10 rounds each, a C probe): fsync
/// one after the other 0.5-1.0 ms, one thread each 0.45-0.7 ms, writeback started first
/// 0.32-0.48 ms; renames over earlier files one after the other 0.30-0.46 ms, one thread each
/// 0.46-1.0 ms (the threads cost more than the overlap gains). A failed flush renames nothing;
/// a failed rename comes back with its destination, the files before it renamed, the others'
/// temporary files removed.
pub fn commit(mut files: Vec<(Staged, &Path)>) -> Result<(), (PathBuf, std::io::Error)> {
    for (s, dest) in &files {
        if let Some(Err(e)) = s.file.as_ref().map(|f| f.sync_all()) {
            return Err((dest.to_path_buf(), e));
        }
    }
    for (s, _) in &mut files {
        s.file = None;
    }
    for (s, dest) in &mut files {
        let dest: &Path = dest;
        std::fs::rename(&s.tmp, dest).map_err(|e| (dest.to_path_buf(), e))?;
        s.settle();
    }
    Ok(())
}

/// Ask the kernel to start writing `f`'s data now, without waiting (a hint: where the call is
/// not supported, the later fsync does all the work).
fn start_writeback(f: &std::fs::File) {
    #[cfg(target_os = "linux")]
    {
        use std::os::fd::AsRawFd;
        // SAFETY: a valid open descriptor; the call only schedules I/O.
        unsafe { libc::sync_file_range(f.as_raw_fd(), 0, 0, libc::SYNC_FILE_RANGE_WRITE) };
    }
    #[cfg(not(target_os = "linux"))]
    let _ = f;
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("mux-ocp-write-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn temps_left(d: &Path) -> usize {
        std::fs::read_dir(d)
            .unwrap()
            .filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().contains(".tmp-"))
            .count()
    }

    #[test]
    fn several_files_are_written_and_replace_earlier_ones() {
        let d = dir("all");
        let (a, b, c) = (d.join("a.csv"), d.join("b.csv"), d.join("c.json"));
        std::fs::write(&b, "earlier").unwrap();
        write_atomic_all(&[(&a, b"1"), (&b, b"22"), (&c, b"333")]).unwrap();
        assert_eq!(std::fs::read_to_string(&a).unwrap(), "1");
        assert_eq!(std::fs::read_to_string(&b).unwrap(), "22");
        assert_eq!(std::fs::read_to_string(&c).unwrap(), "333");
        assert_eq!(temps_left(&d), 0);
        write_atomic_all(&[]).unwrap();
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_staged_file_is_removed_unless_committed_and_listed_until_then() {
        let d = dir("staged");
        let (a, b) = (d.join("a.csv"), d.join("b.csv"));
        std::fs::write(&a, "old a").unwrap();
        // dropped: its temporary file goes, the earlier file stays
        let s = Staged::new(&a, b"new a").unwrap();
        assert_eq!(temps_left(&d), 1);
        drop(s);
        assert_eq!(temps_left(&d), 0);
        assert_eq!(std::fs::read_to_string(&a).unwrap(), "old a");
        // flushed early on another thread, committed with a file staged later
        let early = std::thread::spawn({
            let a = a.clone();
            move || Staged::new(&a, b"new a").and_then(Staged::flush).unwrap()
        })
        .join()
        .unwrap();
        let late = Staged::new(&b, b"new b").unwrap();
        commit(vec![(early, &a), (late, &b)]).unwrap();
        assert_eq!(std::fs::read_to_string(&a).unwrap(), "new a");
        assert_eq!(std::fs::read_to_string(&b).unwrap(), "new b");
        assert_eq!(temps_left(&d), 0);
        // what a second Ctrl-C does before it exits (no drops run after it), here for this
        // test's folder only (other tests stage files at the same time)
        let kept = Staged::new(&b, b"newer b").unwrap();
        remove_staged_under(&d);
        assert_eq!(temps_left(&d), 0);
        std::mem::forget(kept);
        assert_eq!(std::fs::read_to_string(&b).unwrap(), "new b");
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_failed_rename_leaves_every_file_whole_and_no_temporary_file() {
        let d = dir("fail");
        let (a, b, c) = (d.join("a.csv"), d.join("b"), d.join("c.json"));
        std::fs::write(&a, "old a").unwrap();
        std::fs::write(&c, "old c").unwrap();
        // a non-empty folder where file b should go: its rename fails
        std::fs::create_dir_all(b.join("inside")).unwrap();
        let (p, _) = write_atomic_all(&[(&a, b"new a"), (&b, b"new b"), (&c, b"new c")]).unwrap_err();
        assert_eq!(p, b);
        // the others were renamed or not, each whole
        let a_now = std::fs::read_to_string(&a).unwrap();
        assert!(a_now == "new a" || a_now == "old a", "{a_now}");
        let c_now = std::fs::read_to_string(&c).unwrap();
        assert!(c_now == "new c" || c_now == "old c", "{c_now}");
        assert!(b.join("inside").is_dir());
        assert_eq!(temps_left(&d), 0);
        // a folder that does not exist: nothing is written
        let (p, _) = write_atomic_all(&[(&a, b"x"), (&d.join("no/such.csv"), b"y")]).unwrap_err();
        assert_eq!(p, d.join("no/such.csv"));
        assert_eq!(std::fs::read_to_string(&a).unwrap(), a_now);
        assert_eq!(temps_left(&d), 0);
        std::fs::remove_dir_all(&d).unwrap();
    }
}
