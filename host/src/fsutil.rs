//! File writing that never leaves a half-written file behind.

use std::io::Write;
use std::path::{Path, PathBuf};

/// A sibling temporary path for `path`, unique to this process.
pub fn temp_path(path: &Path) -> PathBuf {
    sibling(path, "tmp")
}

/// A hidden sibling of `path` for work in progress of kind `tag`, unique to this process:
/// `.NAME.TAG-PID`, renamed onto `path` or removed when done.
pub fn sibling(path: &Path, tag: &str) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.{tag}-{}", std::process::id()))
}

/// Write `bytes` to `path` through a temporary file and a rename, so that readers see
/// either the old file or the whole new one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let tmp = temp_path(path);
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

/// Move a folder built at `partial` (a [`sibling`] of `out`) onto `out`, creating `out`'s
/// parent: readers see no folder or the whole one. `out` must not exist.
pub fn publish_dir(partial: &Path, out: &Path) -> anyhow::Result<()> {
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        create_dir(parent)?;
    }
    std::fs::rename(partial, out).map_err(|e| {
        let _ = std::fs::remove_dir_all(partial);
        anyhow::anyhow!("moving the folder into {}: {e}", out.display())
    })
}
