//! Files and folders that appear whole or not at all. Every writer in the workspace (reports,
//! datasets, models and checkpoints, new skill crates) builds its output at a hidden
//! sibling of the destination, `.NAME.TAG-PID`, and renames it into place, so a reader or
//! a killed run never sees half of one.

use std::io::Write;
use std::path::{Path, PathBuf};

/// A hidden sibling of `path` for work in progress of kind `tag`, unique to this process:
/// `.NAME.TAG-PID`, renamed onto `path` or removed when done.
pub fn sibling(path: &Path, tag: &str) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.{tag}-{}", std::process::id()))
}

/// Write `bytes` to `path` through a sibling and a rename, so that readers see either the
/// old file or the whole new one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    write_atomic_with(path, |tmp| {
        std::fs::File::create(tmp)
            .and_then(|mut f| f.write_all(bytes))
            .map_err(|e| io_error(e, format!("writing {}", path.display())))
    })
}

/// Write `path` as [`write_atomic`] does, where `fill` writes the sibling it is given (for
/// a library that writes only to a path; its errors should name `path`): the sibling is
/// flushed to disk and renamed onto `path`, or removed on failure.
pub fn write_atomic_with(
    path: &Path,
    fill: impl FnOnce(&Path) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let tmp = sibling(path, "tmp");
    let result = fill(&tmp).and_then(|()| {
        std::fs::File::open(&tmp)
            .and_then(|f| f.sync_all())
            .and_then(|()| std::fs::rename(&tmp, path))
            .map_err(|e| io_error(e, format!("writing {}", path.display())))
    });
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// An I/O error with what was being done when it happened ("writing models/x/y: No space
/// left on device (os error 28)"). The `io::Error` is kept, so that a caller can tell a full
/// disk from a bad path by its kind rather than its text ([`IoFailure::io`]); it is part of
/// the message and not a separate source, so that a chain printed with `{:#}` names it once.
#[derive(Debug)]
pub struct IoFailure {
    doing: String,
    io: std::io::Error,
}

impl IoFailure {
    pub fn new(doing: impl Into<String>, io: std::io::Error) -> IoFailure {
        IoFailure {
            doing: doing.into(),
            io,
        }
    }

    pub fn io(&self) -> &std::io::Error {
        &self.io
    }
}

impl std::fmt::Display for IoFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.doing, self.io)
    }
}

impl std::error::Error for IoFailure {}

fn io_error(io: std::io::Error, doing: String) -> anyhow::Error {
    IoFailure::new(doing, io).into()
}

/// Create `dir` (and parents), with the path in the error.
pub fn create_dir(dir: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| io_error(e, format!("creating {}", dir.display())))
}

/// Build the folder `out` with `fill`, which writes into the folder it is given (a fresh
/// [`sibling`]); on success the folder's files are flushed to disk and it is renamed onto
/// `out`, replacing an older `out` when `replace` is set, and on failure nothing is left
/// behind. Parents of `out` are created. Siblings that a killed run of `out` left (its
/// `partial`, `old` and `tmp` work, whose process is gone) are swept first: a killed
/// collection's half-written dataset is gigabytes.
pub fn publish_dir(
    out: &Path,
    replace: bool,
    fill: impl FnOnce(&Path) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    sweep_stale_siblings(out);
    let partial = sibling(out, "partial");
    let _ = std::fs::remove_dir_all(&partial);
    create_dir(&partial)?;
    let published = fill(&partial).and_then(|()| {
        sync_tree(&partial).map_err(|e| io_error(e, format!("flushing {}", out.display())))?;
        if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
            create_dir(parent)?;
        }
        if replace && out.exists() {
            swap_into_place(&partial, out)?;
        } else {
            std::fs::rename(&partial, out)
                .map_err(|e| io_error(e, format!("moving the folder into {}", out.display())))?;
        }
        sync_parent(out).map_err(|e| io_error(e, format!("flushing {}", out.display())))
    });
    let _ = std::fs::remove_dir_all(&partial);
    published
}

/// Put the folder `new` at `old`'s path, whose folder then sits at `new`'s path (for the
/// caller to remove). One atomic exchange where the file system has it, so that `old`'s
/// path always holds one whole folder, the old or the new; elsewhere two renames, with the
/// old folder put back if the second fails.
fn swap_into_place(new: &Path, old: &Path) -> anyhow::Result<()> {
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::ffi::OsStrExt;
        let c = |p: &Path| std::ffi::CString::new(p.as_os_str().as_bytes());
        if let (Ok(a), Ok(b)) = (c(new), c(old)) {
            // SAFETY: two NUL-terminated paths that outlive the call.
            let rc = unsafe {
                libc::renameat2(
                    libc::AT_FDCWD,
                    a.as_ptr(),
                    libc::AT_FDCWD,
                    b.as_ptr(),
                    libc::RENAME_EXCHANGE,
                )
            };
            if rc == 0 {
                return Ok(());
            }
            let e = std::io::Error::last_os_error();
            // Not on this file system (or kernel): the renames below. Anything else is a
            // real failure, with both folders where they were.
            if !matches!(e.raw_os_error(), Some(libc::EINVAL | libc::ENOSYS)) {
                return Err(io_error(e, format!("replacing {}", old.display())));
            }
        }
    }
    let aside = sibling(old, "old");
    std::fs::rename(old, &aside)
        .map_err(|e| io_error(e, format!("replacing {}", old.display())))?;
    if let Err(e) = std::fs::rename(new, old) {
        let _ = std::fs::rename(&aside, old);
        return Err(io_error(
            e,
            format!("moving the folder into {}", old.display()),
        ));
    }
    std::fs::rename(&aside, new)
        .map_err(|e| io_error(e, format!("setting aside the old {}", old.display())))
}

/// Flush every file under `dir`, and the folders themselves, to disk.
fn sync_tree(dir: &Path) -> std::io::Result<()> {
    for e in std::fs::read_dir(dir)? {
        let p = e?.path();
        if p.is_dir() {
            sync_tree(&p)?;
        } else {
            std::fs::File::open(&p)?.sync_all()?;
        }
    }
    std::fs::File::open(dir)?.sync_all()
}

/// Flush the folder that holds `path`, so that a rename into it survives a power cut.
fn sync_parent(path: &Path) -> std::io::Result<()> {
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    std::fs::File::open(parent)?.sync_all()
}

/// Remove the `.NAME.TAG-PID` siblings of `path` whose process no longer runs.
fn sweep_stale_siblings(path: &Path) {
    let (Some(name), Some(parent)) = (path.file_name(), path.parent()) else {
        return;
    };
    let parent = if parent.as_os_str().is_empty() {
        Path::new(".")
    } else {
        parent
    };
    let prefix = format!(".{}.", name.to_string_lossy());
    let Ok(entries) = std::fs::read_dir(parent) else {
        return;
    };
    for e in entries.flatten() {
        let file = e.file_name().to_string_lossy().into_owned();
        let Some(rest) = file.strip_prefix(&prefix) else {
            continue;
        };
        let Some((tag, pid)) = rest.rsplit_once('-') else {
            continue;
        };
        let Ok(pid) = pid.parse::<u32>() else {
            continue;
        };
        let ours = ["partial", "old", "tmp"].contains(&tag);
        if ours && pid != std::process::id() && !process_runs(pid) {
            let p = e.path();
            // Killed between setting the old output aside and moving the new one in (where
            // the file system has no atomic exchange): the old one is all there is.
            if tag == "old" && !path.exists() && std::fs::rename(&p, path).is_ok() {
                continue;
            }
            let _ = if p.is_dir() {
                std::fs::remove_dir_all(&p)
            } else {
                std::fs::remove_file(&p)
            };
        }
    }
}

/// Whether process `pid` exists (a zombie counts; so does one of another user).
fn process_runs(pid: u32) -> bool {
    // SAFETY: signal 0 sends nothing; it only checks that the process exists.
    let rc = unsafe { libc::kill(pid as libc::pid_t, 0) };
    rc == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failed_fill_leaves_nothing_and_a_good_one_replaces_whole() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("sub").join("out");
        let e = publish_dir(&out, false, |p| {
            write_atomic(&p.join("a"), b"half")?;
            anyhow::bail!("interrupted")
        });
        assert!(e.is_err() && !out.exists());
        assert_eq!(
            std::fs::read_dir(out.parent().unwrap())
                .map(|r| r.count())
                .unwrap_or(0),
            0
        );
        publish_dir(&out, false, |p| write_atomic(&p.join("a"), b"one")).unwrap();
        publish_dir(&out, true, |p| write_atomic(&p.join("b"), b"two")).unwrap();
        assert!(!out.join("a").exists());
        assert_eq!(std::fs::read(out.join("b")).unwrap(), b"two");
        // No sibling is left beside it.
        assert_eq!(std::fs::read_dir(out.parent().unwrap()).unwrap().count(), 1);
    }

    #[test]
    fn a_killed_runs_work_beside_the_output_is_swept_and_a_live_ones_kept() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("data");
        // No process has a pid this high (the kernel's limit is 2^22).
        let stale = d.path().join(".data.partial-4999999");
        std::fs::create_dir_all(stale.join("episodes")).unwrap();
        std::fs::write(stale.join("episodes/0.bin"), b"half a dataset").unwrap();
        std::fs::write(d.path().join(".data.tmp-4999998"), b"half a file").unwrap();
        // Another run, still going (this test's own parent process stands for it).
        let live = d.path().join(format!(".data.partial-{}", parent_pid()));
        std::fs::create_dir(&live).unwrap();
        let other = d.path().join(".other.partial-4999999");
        std::fs::create_dir(&other).unwrap();
        publish_dir(&out, false, |p| write_atomic(&p.join("a"), b"new")).unwrap();
        let mut left: Vec<String> = std::fs::read_dir(d.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        left.sort();
        let mut want = vec![
            ".other.partial-4999999".to_string(),
            live.file_name().unwrap().to_string_lossy().into_owned(),
            "data".to_string(),
        ];
        want.sort();
        assert_eq!(left, want);
    }

    #[test]
    fn an_old_output_a_killed_replace_left_aside_is_put_back() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("model");
        let aside = d.path().join(".model.old-4999999");
        std::fs::create_dir(&aside).unwrap();
        std::fs::write(aside.join("w"), b"old").unwrap();
        let e = publish_dir(&out, false, |_| anyhow::bail!("interrupted"));
        assert!(e.is_err());
        assert_eq!(std::fs::read(out.join("w")).unwrap(), b"old");
        assert!(!aside.exists());
    }

    fn parent_pid() -> u32 {
        // SAFETY: a plain query.
        unsafe { libc::getppid() as u32 }
    }
}
