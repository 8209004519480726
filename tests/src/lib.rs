//! Helpers for the workspace tests: where the build put the `must` binary and the plugins,
//! and a way to run the CLI as a user would.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The build's output folder (`target/release` or `target/debug`), found from the test
/// binary's own path (`<target>/<profile>/deps/<test>`).
pub fn build_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test binary path");
    exe.parent()
        .and_then(Path::parent)
        .expect("<profile>/deps/<test>")
        .to_path_buf()
}

/// The repository root.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// Path of a library the workspace built, e.g. `lib_path("must_skill_flip")`.
pub fn lib_path(name: &str) -> PathBuf {
    let p = build_dir().join(format!("lib{name}.{}", std::env::consts::DLL_EXTENSION));
    assert!(
        p.exists(),
        "{} is missing: build the workspace first (scripts/test.sh does)",
        p.display()
    );
    if let Some(skill) = name.strip_prefix("must_skill_") {
        assert_fresh(&p, &[&format!("skills/{skill}"), "skill-api"]);
    }
    p
}

/// The crates the `must` binary is built from (the workspace's, beside the registry's).
const HOST_CRATES: [&str; 10] = [
    "host",
    "cell",
    "plugins",
    "episodes",
    "figures",
    "training",
    "engine",
    "backbone",
    "skill-api",
    "atomic-fs",
];
/// The plugins the `must` binary loads from its own folder.
const BUILT_IN_SKILLS: [&str; 5] = ["flip", "pick", "pack", "push", "center"];

/// The `must` binary, checked to be newer than its sources and the built-in plugins beside
/// it newer than theirs. The binary lives in another package, so `CARGO_BIN_EXE_must` is not
/// set for these tests and `cargo test -p must-tests` alone would not rebuild it: without the
/// check, a stale binary from an earlier build would pass or fail tests of code it lacks.
pub fn must_bin() -> PathBuf {
    static CHECKED: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    CHECKED
        .get_or_init(|| {
            let p = build_dir().join("must");
            assert!(
                p.exists(),
                "{} is missing: build the workspace first (scripts/test.sh does)",
                p.display()
            );
            assert_fresh(&p, &HOST_CRATES);
            for skill in BUILT_IN_SKILLS {
                lib_path(&format!("must_skill_{skill}"));
            }
            p
        })
        .clone()
}

/// The light build's `must` (no libtorch: `scripts/light-build.sh`, in `target/light/`),
/// checked to be newer than its sources, and its plugins beside it newer than theirs.
pub fn light_bin() -> PathBuf {
    let dir = build_dir()
        .parent()
        .expect("<target>/<profile>")
        .join("light");
    let p = dir.join("must");
    assert!(
        p.exists(),
        "{} is missing: build it first with `bash scripts/light-build.sh` (scripts/test.sh does)",
        p.display()
    );
    assert_fresh(
        &p,
        &[
            "host",
            "cell",
            "plugins",
            "engine",
            "skill-api",
            "atomic-fs",
        ],
    );
    for skill in BUILT_IN_SKILLS {
        let lib = dir.join(format!(
            "libmust_skill_{skill}.{}",
            std::env::consts::DLL_EXTENSION
        ));
        assert!(lib.exists(), "{} is missing", lib.display());
        assert_fresh(&lib, &[&format!("skills/{skill}"), "skill-api"]);
    }
    p
}

/// Panic unless `built` is newer than every file under the `src` folders of `crates`
/// (paths from the repository root).
pub fn assert_fresh(built: &Path, crates: &[&str]) {
    let sources: Vec<PathBuf> = crates
        .iter()
        .map(|c| repo_root().join(c).join("src"))
        .collect();
    if let Some(source) = newer_source(built, &sources) {
        panic!(
            "{} is older than {}: build the workspace first (scripts/test.sh does)",
            built.display(),
            source.display()
        );
    }
}

/// A file under `source_dirs` modified after `built`, if there is one.
fn newer_source(built: &Path, source_dirs: &[PathBuf]) -> Option<PathBuf> {
    let built_at = modified(built);
    source_dirs
        .iter()
        .filter_map(|d| newest_file(d))
        .find(|(_, at)| *at > built_at)
        .map(|(p, _)| p)
}

fn modified(p: &Path) -> std::time::SystemTime {
    std::fs::metadata(p)
        .and_then(|m| m.modified())
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// The most recently modified file under `dir` and when, if it has any.
fn newest_file(dir: &Path) -> Option<(PathBuf, std::time::SystemTime)> {
    let mut newest: Option<(PathBuf, std::time::SystemTime)> = None;
    for e in std::fs::read_dir(dir).ok()? {
        let p = e.expect("folder entry").path();
        let found = if p.is_dir() {
            newest_file(&p)
        } else {
            let at = modified(&p);
            Some((p, at))
        };
        if let Some((p, at)) = found
            && newest.as_ref().is_none_or(|(_, n)| at > *n)
        {
            newest = Some((p, at));
        }
    }
    newest
}

/// Run `must` with `args` in the repository root.
pub fn must(args: &[&str]) -> Output {
    must_with_env(args, &[])
}

pub fn must_with_env(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut cmd = Command::new(must_bin());
    cmd.args(args).current_dir(repo_root());
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd.output().expect("run must")
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Copy a built library into `dir` under `file_name`.
pub fn copy_lib(name: &str, dir: &Path, file_name: &str) -> PathBuf {
    let to = dir.join(file_name);
    std::fs::copy(lib_path(name), &to).expect("copy plugin");
    to
}

/// The lines of `stderr` that report errors.
pub fn error_lines(o: &Output) -> Vec<String> {
    stderr(o)
        .lines()
        .filter(|l| l.starts_with("error:"))
        .map(str::to_string)
        .collect()
}

/// The one error line of a command that must have failed as a usage error (exit 2).
pub fn one_error(o: &Output) -> String {
    assert_eq!(
        o.status.code(),
        Some(2),
        "stdout: {}\nstderr: {}",
        stdout(o),
        stderr(o)
    );
    let errs = error_lines(o);
    assert_eq!(errs.len(), 1, "{errs:?}");
    errs[0].clone()
}

/// Collect a pick-n-pack dataset of `episodes` episodes into `dir/ds` with `must collect`.
pub fn collect_dataset(dir: &Path, episodes: &str, seed: &str) -> PathBuf {
    let out = dir.join("ds");
    let o = must(&[
        "collect",
        "--task",
        "tasks/pick-n-pack.toml",
        "--episodes",
        episodes,
        "--seed",
        seed,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    out
}

/// The cargo that runs these tests (`CARGO`), or the one on `PATH`.
pub fn cargo() -> Command {
    Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()))
}

/// Build the crate or workspace at `manifest_dir` outside this workspace, as its author
/// would, and return a folder `<target>/NAME` holding its plugins (its own cdylibs) alone.
/// The workspace's lock is copied in first: it pins the same dependency versions, so the
/// build needs no registry. Every such build shares one target folder (`<target>/outside`,
/// kept between runs), whose lock cargo holds while it builds, so that abi_stable and the
/// rest are compiled once for all of them.
pub fn build_outside(manifest_dir: &Path, name: &str) -> PathBuf {
    std::fs::copy(
        repo_root().join("Cargo.lock"),
        manifest_dir.join("Cargo.lock"),
    )
    .expect("copy Cargo.lock");
    let root = build_dir()
        .parent()
        .expect("<target>/<profile>")
        .to_path_buf();
    let build = cargo()
        .args([
            "build",
            "--release",
            "--offline",
            "--message-format",
            "json",
        ])
        .arg("--manifest-path")
        .arg(manifest_dir.join("Cargo.toml"))
        .env("CARGO_TARGET_DIR", root.join("outside"))
        .output()
        .expect("run cargo");
    assert!(
        build.status.success(),
        "{}",
        String::from_utf8_lossy(&build.stderr)
    );
    // The cdylibs of the packages under `manifest_dir`, from cargo's artifact messages.
    let manifest_dir = manifest_dir.canonicalize().expect("the crate's folder");
    let plugins = root.join(name);
    let _ = std::fs::remove_dir_all(&plugins);
    std::fs::create_dir_all(&plugins).expect("create the plugin folder");
    let mut copied = 0;
    for line in String::from_utf8_lossy(&build.stdout).lines() {
        let Ok(m) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        let ours = m["manifest_path"]
            .as_str()
            .is_some_and(|p| Path::new(p).starts_with(&manifest_dir));
        if m["reason"] != "compiler-artifact" || !ours {
            continue;
        }
        for file in m["filenames"].as_array().into_iter().flatten() {
            let file = Path::new(file.as_str().expect("a file name"));
            if file
                .extension()
                .is_some_and(|e| e == std::env::consts::DLL_EXTENSION)
            {
                let to = plugins.join(file.file_name().expect("a file name"));
                std::fs::copy(file, &to).expect("copy a plugin");
                copied += 1;
            }
        }
    }
    assert!(copied > 0, "{} built no cdylib", manifest_dir.display());
    plugins
}

/// Copy the folder `from` to `to`, every file in it and below, leaving out `target/`.
pub fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).expect("create folder");
    for e in std::fs::read_dir(from).expect("read folder") {
        let p = e.expect("folder entry").path();
        let dest = to.join(p.file_name().expect("a name"));
        if p.is_dir() {
            if p.file_name().is_some_and(|n| n != "target") {
                copy_tree(&p, &dest);
            }
        } else {
            std::fs::copy(&p, &dest).expect("copy file");
        }
    }
}

/// The bytes of every file under `dir` that `keep` keeps, by path within `dir`, in path
/// order: what two runs' outputs are compared by.
pub fn files_under(dir: &Path, keep: impl Fn(&Path) -> bool) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).expect("read folder") {
            let p = e.expect("folder entry").path();
            if p.is_dir() {
                todo.push(p);
            } else if keep(&p) {
                let bytes = std::fs::read(&p).expect("read file");
                out.push((p.strip_prefix(dir).expect("below dir").to_path_buf(), bytes));
            }
        }
    }
    out.sort();
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, SystemTime};

    #[test]
    fn a_build_older_than_a_source_file_is_found_stale() {
        let d = tempfile::tempdir().unwrap();
        let src = d.path().join("src/nested");
        std::fs::create_dir_all(&src).unwrap();
        let built = d.path().join("must");
        std::fs::write(&built, b"binary").unwrap();
        let source = src.join("lib.rs");
        std::fs::write(&source, b"fn main() {}").unwrap();
        let set = |p: &Path, t: SystemTime| {
            std::fs::File::options()
                .write(true)
                .open(p)
                .unwrap()
                .set_modified(t)
                .unwrap()
        };
        let now = SystemTime::now();
        set(&source, now - Duration::from_secs(60));
        set(&built, now);
        let dirs = [d.path().join("src")];
        assert_eq!(newer_source(&built, &dirs), None);
        set(&source, now + Duration::from_secs(60));
        assert_eq!(newer_source(&built, &dirs), Some(source));
    }
}
