//! `must expand` adds a skill and changes nothing else: every other tensor, every other
//! skill's outputs on the same inputs, and a task that does not use the skill, episode for
//! episode. And bad requests (of expand and finetune) are refused in one line, with nothing
//! written.

use std::path::{Path, PathBuf};

use backbone::{ModelConfig, Observation};
use must_tests::*;
use tch::Device;

use super::model_files::*;

/// `models/base` expanded with center on a few episodes and steps.
fn small_expansion(dir: &Path) -> PathBuf {
    let out = dir.join("expanded");
    ok(&[
        "expand",
        "--model",
        "models/base",
        "--skill",
        "center",
        "--task",
        "tasks/center-n-pack.toml",
        "--out",
        out.to_str().unwrap(),
        "--episodes",
        "4",
        "--steps",
        "80",
        "--seed",
        "3",
    ]);
    out
}

#[test]
fn expansion_adds_a_head_and_a_progress_output_and_changes_nothing_else() {
    let source = repo_root().join("models/base");
    let before = file_bytes(&source);
    let dir = tempfile::tempdir().unwrap();
    let out = small_expansion(dir.path());
    assert_eq!(before, file_bytes(&source), "the source model was changed");

    let (old, new) = (tensors(&source), tensors(&out));
    for (name, t) in &old {
        assert!(same(t, &new[name]), "{name} changed");
    }
    let added: Vec<&String> = new.keys().filter(|k| !old.contains_key(*k)).collect();
    assert!(
        added
            .iter()
            .any(|k| k.starts_with("heads/center.safetensors:"))
    );
    assert!(
        added
            .iter()
            .any(|k| k.starts_with("progress/center.safetensors:"))
    );
    assert!(
        added.iter().all(|k| k.contains("center.safetensors:")),
        "{added:?}"
    );

    let toml = model_toml(&out);
    assert_eq!(
        toml["heads"]["center"]["origin"]["made"].as_str(),
        Some("expanded")
    );
    assert_eq!(
        toml["heads"]["center"]["origin"]["task"].as_str(),
        Some("tasks/center-n-pack.toml")
    );
    assert_eq!(toml["progress"]["center"]["part"].as_str(), Some("own"));
    assert_eq!(toml["progress"]["flip"]["part"].as_str(), Some("shared"));
    // The heads it kept keep their records (how each was made) as the source had them.
    assert_eq!(toml["heads"]["flip"], model_toml(&source)["heads"]["flip"]);
    assert!(toml["heads"]["flip"].get("origin").is_some());
    let (first, last) = first_and_last_loss(&out, 10);
    assert!(
        last < first,
        "the new head's loss did not fall: {first} -> {last}"
    );

    // The other skills' outputs on the same inputs, bit for bit.
    let (a, _) = backbone::load(&source, Device::Cpu).unwrap();
    let (b, _) = backbone::load(&out, Device::Cpu).unwrap();
    tch::manual_seed(9);
    let obs = Observation::synthetic(&ModelConfig::small(), 5);
    let (oa, ob) = tch::no_grad(|| (a.forward_all(&obs), b.forward_all(&obs)));
    for (i, (name, _)) in a.heads.iter().enumerate() {
        let j = b.head_index(name).unwrap();
        assert!(same(&oa.chunks[i], &ob.chunks[j]), "{name}'s chunk changed");
    }
    let (pa, pb) = (oa.progress.unwrap(), ob.progress.unwrap());
    assert_eq!(pb.size(), [5, 5]);
    assert!(
        same(&pa, &pb.narrow(1, 0, 4)),
        "the old skills' progress changed"
    );
}

#[test]
fn a_task_without_the_added_skill_runs_episode_for_episode_as_before() {
    // What `must expand` writes now, and the shipped pair (models/default is models/base
    // expanded with center): both must leave the pick-n-pack episodes as they were.
    let dir = tempfile::tempdir().unwrap();
    let fresh = small_expansion(dir.path());
    let report = |model: &str| -> serde_json::Value {
        let out = dir.path().join(model.replace('/', "_"));
        ok(&[
            "eval",
            "--task",
            "tasks/pick-n-pack.toml",
            "--policy",
            "model",
            "--model",
            model,
            "--episodes-per-goal",
            "1",
            "--seed",
            "77",
            "--out",
            out.to_str().unwrap(),
        ]);
        let text = std::fs::read_to_string(out.join("report.json")).unwrap();
        serde_json::from_str(&text).unwrap()
    };
    let a = report("models/base");
    let episodes = a["episode_results"].as_array().unwrap();
    assert_eq!(episodes.len(), 4);
    assert!(
        episodes
            .iter()
            .all(|e| !e["inferences"].as_array().unwrap().is_empty())
    );
    // Every inference's choice, ρ and action, and every outcome.
    for expanded in [fresh.to_str().unwrap(), "models/default"] {
        let b = report(expanded);
        assert_eq!(a["episode_results"], b["episode_results"], "{expanded}");
        assert_eq!(a["closed_loop"], b["closed_loop"], "{expanded}");
    }
}

#[test]
fn bad_requests_are_refused_in_one_line_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("new");
    let o = out.to_str().unwrap();
    let expand = |model: &str, skill: &str, task: &str| {
        refused(&[
            "expand", "--model", model, "--skill", skill, "--task", task, "--out", o,
        ])
    };
    let e = expand("models/default", "center", "tasks/center-n-pack.toml");
    assert!(
        e.contains("models/default")
            && e.contains("already has a head for `center`")
            && e.contains("--force"),
        "{e}"
    );
    let e = expand("models/base", "center", "tasks/pick-n-pack.toml");
    assert!(
        e.contains("tasks/pick-n-pack.toml") && e.contains("does not contain `center`"),
        "{e}"
    );
    let e = refused(&[
        "finetune",
        "--model",
        "models/base",
        "--skill",
        "center",
        "--out",
        o,
    ]);
    assert!(
        e.contains("models/base")
            && e.contains("no head for `center`")
            && e.contains("must expand"),
        "{e}"
    );
    // A single head has one head, `all`, and no progress output; it learns whole tasks.
    let single = |extra: &[&str]| {
        let mut args = vec!["finetune", "--model", "models/single-head", "--out", o];
        args.extend_from_slice(extra);
        refused(&args)
    };
    let e = single(&["--skill", "push", "--task", "tasks/pick-n-pack.toml"]);
    assert!(
        e.contains("--skill push") && e.contains("--skill all"),
        "{e}"
    );
    let e = single(&[
        "--skill",
        "all",
        "--with-progress",
        "--task",
        "tasks/pick-n-pack.toml",
    ]);
    assert!(
        e.contains("models/single-head") && e.contains("no progress head"),
        "{e}"
    );
    let e = single(&["--skill", "all"]);
    assert!(e.contains("--task or --data"), "{e}");
    let e = refused(&[
        "expand",
        "--model",
        "models/single-head",
        "--skill",
        "center",
        "--task",
        "tasks/center-n-pack.toml",
        "--out",
        o,
    ]);
    assert!(e.contains("no skill heads to add to"), "{e}");
    // A task with a skill the model has not learnt.
    let task = dir.path().join("two.toml");
    std::fs::write(
        &task,
        "name='two'\nsequence=['center','pick']\ngoals=['top-left']\nobjects=['long-box']\nstep_limit=2000\nhold_steps=1\n",
    )
    .unwrap();
    let e = refused(&[
        "finetune",
        "--model",
        "models/base",
        "--skill",
        "pick",
        "--task",
        task.to_str().unwrap(),
        "--out",
        o,
    ]);
    assert!(
        e.contains("two.toml") && e.contains("`center` is untrained"),
        "{e}"
    );
    // A plugin whose head is not the model's shape.
    let plugins = dir.path().join("plugins");
    std::fs::create_dir(&plugins).unwrap();
    copy_lib("fixture_odd_head", &plugins, "libodd.so");
    let odd_task = dir.path().join("odd.toml");
    std::fs::write(
        &odd_task,
        "name='odd'\nsequence=['odd']\ngoals=['top-left']\nobjects=['long-box']\nstep_limit=20\nhold_steps=1\n",
    )
    .unwrap();
    let e = refused(&[
        "expand",
        "--model",
        "models/base",
        "--skill",
        "odd",
        "--task",
        odd_task.to_str().unwrap(),
        "--out",
        o,
        "--plugins",
        plugins.to_str().unwrap(),
    ]);
    assert!(
        e.contains("libodd.so") && e.contains("20 x 7") && e.contains("50 x 7"),
        "{e}"
    );
    // A model whose backbone does not match its recorded fingerprint.
    let broken = dir.path().join("broken");
    copy_tree(&repo_root().join("models/base"), &broken);
    let text = std::fs::read_to_string(broken.join("model.toml")).unwrap();
    let fp = model_toml(&broken)["backbone_fingerprint"]
        .as_str()
        .unwrap()
        .to_string();
    std::fs::write(
        broken.join("model.toml"),
        text.replacen(&fp, "0123456789abcdef", 1),
    )
    .unwrap();
    let e = expand(
        broken.to_str().unwrap(),
        "center",
        "tasks/center-n-pack.toml",
    );
    assert!(
        e.contains("backbone.safetensors") && e.contains("fingerprint"),
        "{e}"
    );
    // An output that exists is never replaced.
    std::fs::create_dir(&out).unwrap();
    std::fs::write(out.join("keep"), "mine").unwrap();
    let e = expand("models/base", "center", "tasks/center-n-pack.toml");
    assert!(e.contains(o) && e.contains("already exists"), "{e}");
    assert_eq!(std::fs::read_to_string(out.join("keep")).unwrap(), "mine");
    std::fs::remove_dir_all(&out).unwrap();
    // Nothing else was left behind.
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

#[test]
fn a_write_that_runs_out_of_room_leaves_no_model_behind() {
    // A file-size limit on the run (as a full disk would) makes the model's first weights
    // file fail to write: one error line, exit status 2, and neither the model nor a
    // temporary sibling is left. The demonstrations are collected first, without a limit.
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("ds");
    ok(&[
        "collect",
        "--task",
        "tasks/center-n-pack.toml",
        "--episodes",
        "2",
        "--out",
        data.to_str().unwrap(),
    ]);
    let out = dir.path().join("new");
    let script = format!(
        "trap '' XFSZ; ulimit -f 100; exec '{}' expand --model models/base --skill center \
         --task tasks/center-n-pack.toml --data '{}' --steps 5 --out '{}'",
        must_bin().display(),
        data.display(),
        out.display()
    );
    let o = std::process::Command::new("sh")
        .arg("-c")
        .arg(&script)
        .current_dir(repo_root())
        .output()
        .unwrap();
    // A failure of the machine, not of the request: exit status 5.
    assert_eq!(o.status.code(), Some(5), "{}{}", stdout(&o), stderr(&o));
    let errs = error_lines(&o);
    assert_eq!(errs.len(), 1, "{errs:?}");
    assert!(errs[0].contains(out.to_str().unwrap()), "{errs:?}");
    let left: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(left, ["ds"], "{left:?}");
}
