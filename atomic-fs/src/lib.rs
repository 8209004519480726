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
    let tmp = sibling(path, "tmp");
    let result = (|| -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        anyhow::bail!("writing {}: {e}", path.display());
    }
    Ok(())
}

/// Create `dir` (and parents), with the path in the error.
pub fn create_dir(dir: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| anyhow::anyhow!("creating {}: {e}", dir.display()))
}

/// Build the folder `out` with `fill`, which writes into the folder it is given (a fresh
/// [`sibling`]); on success the folder is renamed onto `out`, replacing an older `out`
/// when `replace` is set (the older one is moved aside first, then removed), and on
/// failure nothing is left behind. Parents of `out` are created.
pub fn publish_dir(
    out: &Path,
    replace: bool,
    fill: impl FnOnce(&Path) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let partial = sibling(out, "partial");
    let _ = std::fs::remove_dir_all(&partial);
    create_dir(&partial)?;
    let published = fill(&partial).and_then(|()| {
        if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
            create_dir(parent)?;
        }
        let old = sibling(out, "old");
        let moved_aside = replace && out.exists();
        if moved_aside {
            std::fs::rename(out, &old)
                .map_err(|e| anyhow::anyhow!("replacing {}: {e}", out.display()))?;
        }
        std::fs::rename(&partial, out)
            .map_err(|e| anyhow::anyhow!("moving the folder into {}: {e}", out.display()))?;
        if moved_aside {
            let _ = std::fs::remove_dir_all(&old);
        }
        Ok(())
    });
    if published.is_err() {
        let _ = std::fs::remove_dir_all(&partial);
    }
    published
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
}
