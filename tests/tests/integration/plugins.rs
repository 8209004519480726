//! Plugin drop-in and misbehaving plugins: each bad file gives one line naming it, and the
//! host never aborts.

use must_tests::*;

fn dir() -> tempfile::TempDir {
    tempfile::tempdir().unwrap()
}

#[test]
fn builtin_skills_are_listed_with_api_version_and_segments() {
    let o = must(&["skills", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let names: Vec<&str> = v["skills"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["center", "flip", "pack", "pick", "push"]);
    let push = &v["skills"][4];
    assert_eq!(
        push["segments"],
        serde_json::json!(["orientation", "position"])
    );
    assert_eq!(push["api_version"], skill_api::API_VERSION.to_string());
    assert!(push["threshold"].as_f64().unwrap() > 0.0);
}

#[test]
fn a_dropped_in_plugin_is_discovered_from_its_folder() {
    let d = dir();
    copy_lib("fixture_panicky", d.path(), "libpanicky.so");
    let o = must_with_env(
        &["skills", "--plugins", d.path().to_str().unwrap()],
        &[("MUST_PANICKY_AT", "never")],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("panicky"), "{}", stdout(&o));
}

#[test]
fn a_file_that_is_not_a_plugin_is_named_and_skipped() {
    let d = dir();
    std::fs::write(d.path().join("libjunk.so"), b"this is not an ELF file").unwrap();
    std::fs::write(
        d.path().join("README.txt"),
        b"ignored: not a shared library",
    )
    .unwrap();
    let o = must(&["skills", "--plugins", d.path().to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let errs = error_lines(&o);
    assert_eq!(errs.len(), 1, "{errs:?}");
    assert!(
        errs[0].contains("libjunk.so") && errs[0].contains("not a loadable shared library"),
        "{errs:?}"
    );
    assert!(stdout(&o).contains("flip"), "good plugins are still listed");
}

/// One bad file in a plugin folder stops no command that does not need it: it is a
/// warning naming the file, and a task whose skill is missing names it among the files
/// that could not be loaded.
#[test]
fn a_bad_file_in_a_plugin_folder_is_skipped_by_a_task_that_does_not_need_it() {
    let d = dir();
    std::fs::write(d.path().join("libjunk.so"), b"this is not an ELF file").unwrap();
    let plugins = d.path().to_str().unwrap();
    let out = d.path().join("eval");
    let o = must(&[
        "eval",
        "--task",
        "tasks/pick-n-pack.toml",
        "--episodes-per-goal",
        "1",
        "--plugins",
        plugins,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let warned = stderr(&o)
        .lines()
        .filter(|l| l.starts_with("warning:") && l.contains("libjunk.so"))
        .count();
    assert_eq!(warned, 1, "{}", stderr(&o));
    let task = d.path().join("wave.toml");
    std::fs::write(
        &task,
        "name='w'\nsequence=['wave']\ngoals=['top-left']\nobjects=['long-box']\nstep_limit=80\nhold_steps=1\n",
    )
    .unwrap();
    let o = must(&[
        "eval",
        "--task",
        task.to_str().unwrap(),
        "--plugins",
        plugins,
        "--out",
        d.path().join("eval-wave").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let errs = error_lines(&o);
    assert_eq!(errs.len(), 1, "{errs:?}");
    assert!(
        errs[0].contains("skill `wave`")
            && errs[0].contains("could not load")
            && errs[0].contains("libjunk.so"),
        "{errs:?}"
    );
}

#[test]
fn a_plugin_of_another_api_major_is_refused_with_both_versions() {
    let d = dir();
    copy_lib("fixture_future_api", d.path(), "libfuture.so");
    let o = must(&["skills", "--plugins", d.path().to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let errs = error_lines(&o);
    assert_eq!(errs.len(), 1, "{errs:?}");
    assert!(
        errs[0].contains("libfuture.so")
            && errs[0].contains("2.0")
            && errs[0].contains(&skill_api::API_VERSION.to_string()),
        "{errs:?}"
    );
}

#[test]
fn a_shared_library_without_the_version_symbol_is_not_a_plugin() {
    let d = dir();
    // Any shared library that is not a plugin will do: the unwinder's libgcc_s, which
    // every Rust test process has loaded (found where the loader put it, on any
    // distribution), and which a second copy of does no harm.
    let maps = std::fs::read_to_string("/proc/self/maps").unwrap();
    let lib = maps
        .lines()
        .filter_map(|l| l.split_whitespace().nth(5))
        .find(|p| {
            p.rsplit('/')
                .next()
                .is_some_and(|n| n.starts_with("libgcc_s.so"))
        })
        .expect("the test process has libgcc_s loaded");
    std::fs::copy(lib, d.path().join("libgcc-copy.so")).unwrap();
    let o = must(&["skills", "--plugins", d.path().to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let errs = error_lines(&o);
    assert!(
        errs.iter()
            .any(|e| e.contains("libgcc-copy.so") && e.contains("not a must skill plugin")),
        "{errs:?}"
    );
}

#[test]
fn two_plugins_with_one_skill_name_are_refused() {
    let d = dir();
    copy_lib("must_skill_flip", d.path(), "libflip-copy.so");
    let o = must(&["skills", "--plugins", d.path().to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let errs = error_lines(&o);
    assert_eq!(errs.len(), 1, "{errs:?}");
    assert!(
        errs[0].contains("skill `flip` is already provided by")
            && errs[0].contains("libflip-copy.so"),
        "{errs:?}"
    );
}

#[test]
fn a_missing_plugin_folder_is_a_usage_error() {
    let o = must(&["skills", "--plugins", "/nonexistent/plugins"]);
    assert_eq!(o.status.code(), Some(2));
    let errs = error_lines(&o);
    assert_eq!(errs.len(), 1);
    assert!(errs[0].contains("/nonexistent/plugins"), "{errs:?}");
}

#[test]
fn a_plugin_that_panics_while_loading_is_reported_not_fatal() {
    for call in ["new", "descriptor"] {
        let d = dir();
        copy_lib("fixture_panicky", d.path(), "libpanicky.so");
        let o = must_with_env(
            &["skills", "--plugins", d.path().to_str().unwrap()],
            &[("MUST_PANICKY_AT", call)],
        );
        assert_eq!(o.status.code(), Some(2), "{call}: {}", stderr(&o));
        let errs = error_lines(&o);
        assert_eq!(errs.len(), 1, "{call}: {errs:?}");
        assert!(
            errs[0].contains("libpanicky.so") && errs[0].contains(&format!("panics in {call}")),
            "{errs:?}"
        );
        assert!(
            stdout(&o).contains("flip"),
            "the host went on listing the other skills"
        );
    }
}

#[test]
fn a_plugin_that_panics_during_an_episode_fails_that_episode_only() {
    for call in ["sample_scene", "reset", "act", "success"] {
        let d = dir();
        copy_lib("fixture_panicky", d.path(), "libpanicky.so");
        let task = d.path().join("panicky.toml");
        std::fs::write(
            &task,
            "name='p'\nsequence=['panicky']\ngoals=['top-left']\nobjects=['long-box']\nstep_limit=50\nhold_steps=1\n",
        )
        .unwrap();
        let out = d.path().join("eval");
        let o = must_with_env(
            &[
                "eval",
                "--task",
                task.to_str().unwrap(),
                "--episodes-per-goal",
                "2",
                "--plugins",
                d.path().to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ],
            &[("MUST_PANICKY_AT", call)],
        );
        // Every episode failed through the plugin: the run finishes and says so (status 3).
        assert_eq!(
            o.status.code(),
            Some(3),
            "{call}: the host must not abort: {}",
            stderr(&o)
        );
        let report: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap())
                .unwrap();
        assert_eq!(report["task_completion"], 0.0);
        assert_eq!(report["plugin_faults"], 2);
        let failure = report["episode_results"][0]["failure"].as_str().unwrap();
        assert!(
            failure.contains(&format!("panics in {call}")) && failure.contains("libpanicky.so"),
            "{failure}"
        );
    }
}

#[test]
fn the_default_folder_named_again_is_not_a_duplicate_of_itself() {
    let folder = build_dir();
    let relative = folder
        .strip_prefix(repo_root())
        .unwrap_or(&folder)
        .to_path_buf();
    // The build folder also holds the test fixtures, which are refused for their own
    // reasons; none of the built-in plugins may be reported as a duplicate.
    let o = must(&["skills", "--plugins", relative.to_str().unwrap()]);
    let dups: Vec<String> = error_lines(&o)
        .into_iter()
        .filter(|e| e.contains("already provided"))
        .collect();
    assert!(dups.is_empty(), "{dups:?}");
    assert_eq!(
        stdout(&o).matches("libmust_skill_pick").count(),
        1,
        "{}",
        stdout(&o)
    );
}
