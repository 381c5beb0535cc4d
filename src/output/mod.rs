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

/// [`write_atomic`] for several files at once: every temporary file is written first, then all
/// are flushed to the disk together (one thread each: the file system commits them in one
/// journal transaction, where one after the other each fsync waited for its own; a solve's three
/// outputs 1.4 -> 0.6 ms), then, once all are on the disk, all are renamed into place (also
/// in parallel). A failure before the renames changes nothing; a failed rename comes back with
/// its path, the other files then hold either their earlier or their new contents, each whole.
/// No temporary file is left.
pub fn write_atomic_all(files: &[(&Path, &[u8])]) -> Result<(), (PathBuf, std::io::Error)> {
    if files.is_empty() {
        return Ok(());
    }
    let tmps: Vec<PathBuf> = files
        .iter()
        .map(|(path, _)| {
            let dir = path
                .parent()
                .filter(|p| !p.as_os_str().is_empty())
                .unwrap_or(Path::new("."));
            let name = path
                .file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            dir.join(format!(".{name}.tmp-{}", std::process::id()))
        })
        .collect();
    let clean = || {
        for t in &tmps {
            let _ = std::fs::remove_file(t);
        }
    };
    let mut handles = Vec::with_capacity(files.len());
    for ((path, bytes), tmp) in files.iter().zip(&tmps) {
        let res = std::fs::File::create(tmp).and_then(|mut f| f.write_all(bytes).map(|_| f));
        match res {
            Ok(f) => handles.push(f),
            Err(e) => {
                clean();
                return Err((path.to_path_buf(), e));
            }
        }
    }
    let synced = in_parallel(&handles, |f| f.sync_all());
    drop(handles);
    // the renames in parallel too: renaming over an earlier result frees that file's blocks
    // inside the call (0.2-0.4 ms for a CSV), and the frees overlap
    let pairs: Vec<(&Path, &PathBuf)> = files.iter().map(|(p, _)| *p).zip(&tmps).collect();
    synced
        .and_then(|_| in_parallel(&pairs, |(path, tmp)| std::fs::rename(tmp, path)))
        .map_err(|(k, e)| {
            // every temporary file left (after a failed rename the others are gone already)
            clean();
            (files[k].0.to_path_buf(), e)
        })
}

/// `step` on every item, the first on this thread and each other one on a thread of its own;
/// every step runs, and the first failure (by item index; a panicking step is one) comes back
/// with its index.
fn in_parallel<T: Sync>(
    items: &[T],
    step: impl Fn(&T) -> std::io::Result<()> + Sync,
) -> Result<(), (usize, std::io::Error)> {
    let Some((first, rest)) = items.split_first() else {
        return Ok(());
    };
    let results: Vec<std::io::Result<()>> = std::thread::scope(|s| {
        let threads: Vec<_> = rest.iter().map(|it| s.spawn(|| step(it))).collect();
        let mine = step(first);
        std::iter::once(mine)
            .chain(threads.into_iter().map(|t| {
                t.join()
                    .unwrap_or_else(|_| Err(std::io::Error::other("output thread panicked")))
            }))
            .collect()
    });
    match results
        .into_iter()
        .enumerate()
        .find_map(|(k, r)| r.err().map(|e| (k, e)))
    {
        Some(f) => Err(f),
        None => Ok(()),
    }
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
