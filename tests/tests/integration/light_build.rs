//! The build without libtorch (`scripts/light-build.sh`): it links no libtorch, stays
//! small, has no tch in its dependency tree, refuses what needs libtorch in one line, and
//! gives the same report as the full build, episode for episode.

use std::path::Path;
use std::process::{Command, Output};

use must_tests::{cargo, light_bin, must_bin, repo_root};

fn run(bin: &Path, args: &[&str]) -> Output {
    Command::new(bin)
        .args(args)
        .current_dir(repo_root())
        .output()
        .expect("run must")
}

/// `bin`'s main job, one episode per goal of MuST (`models/default`), into `out`, with
/// `extra` flags.
fn main_job(bin: &Path, out: &Path, extra: &[&str]) -> Output {
    let out = out.to_str().expect("utf-8 path");
    let mut args = vec![
        "eval",
        "--task",
        "tasks/pick-n-pack.toml",
        "--policy",
        "model",
        "--model",
        "models/default",
        "--episodes-per-goal",
        "1",
        "--out",
        out,
    ];
    args.extend_from_slice(extra);
    run(bin, &args)
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn the_light_binary_links_no_libtorch_and_is_small() {
    let bin = light_bin();
    let ldd = Command::new("ldd").arg(&bin).output().expect("run ldd");
    let libs = String::from_utf8_lossy(&ldd.stdout).into_owned();
    assert!(ldd.status.success(), "ldd: {}", stderr(&ldd));
    assert!(libs.contains("libc.so"), "ldd lists no libc: {libs}");
    for torch in ["libtorch", "libc10", "libgomp", "libstdc++"] {
        assert!(
            !libs.contains(torch),
            "the light build links {torch}:\n{libs}"
        );
    }
    let size = std::fs::metadata(&bin).expect("the binary").len();
    assert!(
        size <= 25 << 20,
        "the light binary is {size} bytes, over 25 MiB"
    );
    // The full build, which the same check must tell apart, does link libtorch.
    let full = Command::new("ldd")
        .arg(must_bin())
        .output()
        .expect("run ldd");
    assert!(String::from_utf8_lossy(&full.stdout).contains("libtorch"));
}

/// `cargo tree` of this workspace with `args`, one package a line, formatted by `format`.
fn cargo_tree(args: &[&str], format: &str) -> String {
    let out = cargo()
        .args(["tree", "--locked", "--offline"])
        .args(args)
        .args(["--prefix", "none", "--format", format])
        .current_dir(repo_root())
        .output()
        .expect("run cargo tree");
    assert!(out.status.success(), "cargo tree: {}", stderr(&out));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The crates `must` is built from, without its default features and with `features`.
fn dependency_tree(features: &[&str]) -> String {
    let mut args = vec!["-p", "must", "-e", "normal", "--no-default-features"];
    for f in features {
        args.extend(["--features", f]);
    }
    cargo_tree(&args, "{p}")
}

#[test]
fn the_light_builds_dependency_tree_has_no_tch() {
    let names = |tree: &str| -> Vec<String> {
        tree.lines()
            .filter_map(|l| l.split_whitespace().next().map(str::to_string))
            .collect()
    };
    let light = names(&dependency_tree(&[]));
    assert!(light.iter().any(|n| n == "engine"), "{light:?}");
    for heavy in ["tch", "torch-sys", "backbone"] {
        assert!(
            !light.iter().any(|n| n == heavy),
            "the light build depends on {heavy}"
        );
    }
    let full = names(&dependency_tree(&["train"]));
    assert!(full.iter().any(|n| n == "torch-sys"), "{full:?}");
}

/// Each package of a `cargo tree` selection (`args`, over the `edges` kinds of dependency)
/// and its features (build scripts' own dependencies are resolved apart, and left out).
fn features_of(edges: &str, args: &[&str]) -> std::collections::BTreeMap<String, String> {
    let mut all = vec!["-e", edges];
    all.extend_from_slice(args);
    cargo_tree(&all, "{p}|{f}")
        .lines()
        .filter_map(|l| {
            let (p, f) = l.trim_end_matches(" (*)").split_once('|')?;
            let mut p = p.split_whitespace();
            let name = format!("{} {}", p.next()?, p.next()?);
            Some((name, f.trim_end_matches(" (*)").to_string()))
        })
        .collect()
}

#[test]
fn the_light_build_shares_the_full_builds_dependencies() {
    // scripts/test.sh builds the light build first, in the release profile, and the full
    // build then reuses every dependency the two share: only if its features are the same in
    // both (workspace-hack/ turns on in the light build what the full build turns on).
    let light = features_of(
        "normal",
        &[
            "-p",
            "must",
            "--no-default-features",
            "-p",
            "must-skill-flip",
            "-p",
            "must-skill-pick",
            "-p",
            "must-skill-pack",
            "-p",
            "must-skill-push",
            "-p",
            "must-skill-center",
        ],
    );
    // The workspace build with its tests, whose dev-dependencies count too.
    let full = features_of("normal,dev", &["--workspace"]);
    let differ: Vec<String> = light
        .iter()
        .filter(|(name, _)| !name.starts_with("must ") && !name.starts_with("episodes "))
        .filter_map(|(name, f)| {
            let other = full.get(name)?;
            (other != f).then(|| format!("{name}: light [{f}], full [{other}]"))
        })
        .collect();
    assert!(
        differ.is_empty(),
        "add these features to workspace-hack/Cargo.toml:\n{}",
        differ.join("\n")
    );
    assert!(
        light.keys().any(|k| k.starts_with("rapier3d ")),
        "{light:?}"
    );
}

#[test]
fn the_light_build_refuses_what_needs_libtorch_in_one_line() {
    let bin = light_bin();
    let dir = tempfile::tempdir().expect("temp dir");
    let out = dir.path().join("eval");
    let train = run(&bin, &["train", "--data", "data/x", "--out", "models/x"]);
    assert_eq!(train.status.code(), Some(2), "{}", stderr(&train));
    assert!(stderr(&train).contains("unrecognized subcommand 'train'"));
    for (flag, value) in [("--inference", "libtorch"), ("--device", "cuda")] {
        let o = main_job(&bin, &out, &[flag, value]);
        let e = stderr(&o);
        assert!(!o.status.success());
        assert_eq!(e.trim().lines().count(), 1, "{e}");
        assert!(e.contains(flag) && e.contains("--features train"), "{e}");
        assert!(!out.exists(), "a refused run wrote {}", out.display());
    }
}

/// A report as JSON (it holds no times: the same episodes give the same report).
fn report_of(report: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(report).expect("a report");
    serde_json::from_str(&text).expect("json")
}

#[test]
fn the_light_build_gives_the_full_builds_report() {
    let dir = tempfile::tempdir().expect("temp dir");
    let mut reports = Vec::new();
    for (name, bin) in [("light", light_bin()), ("full", must_bin())] {
        let out = dir.path().join(name);
        let extra = ["--model", "models/single-head", "--seed", "1000"];
        let o = main_job(&bin, &out, &extra);
        assert!(o.status.success(), "{name}: {}", stderr(&o));
        reports.push(report_of(&out.join("report.json")));
    }
    let episodes = |r: &serde_json::Value| r["episode_results"].as_array().map(Vec::len);
    assert_eq!(episodes(&reports[0]), Some(4));
    assert_eq!(episodes(&reports[0]["baselines"][0]), Some(4));
    assert_eq!(reports[0], reports[1], "the two builds' reports differ");
}
