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
    p
}

/// The `must` binary.
pub fn must_bin() -> PathBuf {
    let p = build_dir().join("must");
    assert!(
        p.exists(),
        "{} is missing: build the workspace first (scripts/test.sh does)",
        p.display()
    );
    p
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

/// Build the crate or workspace at `manifest_dir` outside this workspace, as its author
/// would, into `<target>/NAME` (kept between runs), and return its release folder. The
/// workspace's lock is copied in first: it pins the same dependency versions, so the
/// build needs no registry.
pub fn build_outside(manifest_dir: &Path, name: &str) -> PathBuf {
    std::fs::copy(
        repo_root().join("Cargo.lock"),
        manifest_dir.join("Cargo.lock"),
    )
    .expect("copy Cargo.lock");
    let target = build_dir().parent().expect("<target>/<profile>").join(name);
    let build = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()))
        .args(["build", "--release", "--offline", "--manifest-path"])
        .arg(manifest_dir.join("Cargo.toml"))
        .env("CARGO_TARGET_DIR", &target)
        .output()
        .expect("run cargo");
    assert!(
        build.status.success(),
        "{}",
        String::from_utf8_lossy(&build.stderr)
    );
    target.join("release")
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
