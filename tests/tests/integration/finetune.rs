//! `must finetune` changes one skill and nothing else: a head and its progress output, its
//! progress output alone, a fresh output of its own, or a single head's one head; and the
//! model records where the demonstrations came from.

use std::path::Path;

use backbone::{ModelConfig, Observation};
use must_tests::*;
use tch::Device;

use super::model_files::*;

/// `must finetune` of `skill` in `source` on 3 collected episodes, with `flags`, into `out`.
fn small_finetune(source: &Path, skill: &str, flags: &[&str], out: &Path) {
    let (source, out) = (source.to_str().unwrap(), out.to_str().unwrap());
    let mut args = vec![
        "finetune",
        "--model",
        source,
        "--skill",
        skill,
        "--episodes",
        "3",
        "--out",
        out,
    ];
    args.extend_from_slice(flags);
    ok(&args);
}

/// What a finetune of pick changed: every tensor outside the shared progress layer that
/// differs, and whether pick's row of that layer did (every other row must be as it was).
fn pick_changes(source: &Path, out: &Path) -> (Vec<String>, bool) {
    let (old, new) = (tensors(source), tensors(out));
    assert_eq!(
        old.keys().collect::<Vec<_>>(),
        new.keys().collect::<Vec<_>>()
    );
    let pick_row = 1; // skills = [flip, pick, pack, push, center]
    let (mut changed, mut row_changed) = (Vec::new(), false);
    for (name, t) in &old {
        let n = &new[name];
        if name == "progress.safetensors:out.weight" || name == "progress.safetensors:out.bias" {
            for row in 0..t.size()[0] {
                let (a, b) = (t.get(row), n.get(row));
                if row == pick_row {
                    row_changed |= !same(&a, &b);
                } else {
                    assert!(same(&a, &b), "{name}: row {row} changed");
                }
            }
        } else if !same(t, n) {
            changed.push(name.clone());
        }
    }
    (changed, row_changed)
}

#[test]
fn finetuning_one_skill_changes_only_its_head_and_its_progress_row() {
    let source = repo_root().join("models/default");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("tuned");
    small_finetune(
        &source,
        "pick",
        &["--with-progress", "--steps", "60", "--lr", "3e-3"],
        &out,
    );
    let (changed, row_changed) = pick_changes(&source, &out);
    assert!(row_changed, "pick's row was not trained");
    assert!(
        !changed.is_empty()
            && changed
                .iter()
                .all(|n| n.starts_with("heads/pick.safetensors:")),
        "{changed:?}"
    );

    let (a, _) = backbone::load(&source, Device::Cpu).unwrap();
    let (b, fb) = backbone::load(&out, Device::Cpu).unwrap();
    tch::manual_seed(4);
    let obs = Observation::synthetic(&ModelConfig::small(), 5);
    let (oa, ob) = tch::no_grad(|| (a.forward_all(&obs), b.forward_all(&obs)));
    for (i, (name, _)) in a.heads.iter().enumerate() {
        if name != "pick" {
            assert!(same(&oa.chunks[i], &ob.chunks[i]), "{name}'s chunk changed");
        }
    }
    let (pa, pb) = (oa.progress.unwrap(), ob.progress.unwrap());
    for col in [0, 2, 3, 4] {
        assert!(
            same(&pa.narrow(1, col, 1), &pb.narrow(1, col, 1)),
            "progress column {col} changed"
        );
    }
    let origin = fb.head_origin("pick").unwrap();
    assert_eq!(origin.made, backbone::Made::Finetuned);
    assert_eq!(origin.previous.unwrap().made, backbone::Made::Trained);
    assert_eq!(fb.progress["pick"].origin.made, backbone::Made::Finetuned);
}

#[test]
fn refining_progress_alone_changes_only_its_row_and_keeps_the_head() {
    // `finetune --progress-only`: pick's row of the shared head learns, its head and the
    // head's record are the source's bit for bit (the shipped refinement on drops).
    let source = repo_root().join("models/default");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("row");
    small_finetune(
        &source,
        "pick",
        &["--progress-only", "--steps", "80", "--lr", "3e-3"],
        &out,
    );
    let (changed, row_changed) = pick_changes(&source, &out);
    assert!(row_changed, "pick's row was not trained");
    assert!(changed.is_empty(), "{changed:?}");
    let (first, last) = first_and_last(&out, 2, 10);
    assert!(last < first, "pick's progress loss {first} -> {last}");
    // The kept head is measured, not trained: its loss is logged and stays level.
    let (a_first, a_last) = first_and_last(&out, 1, 10);
    assert!(a_first > 0.0 && a_last > 0.0, "{a_first} {a_last}");
    let (src, tuned) = (model_toml(&source), model_toml(&out));
    assert_eq!(src["heads"]["pick"], tuned["heads"]["pick"]);
    assert_eq!(
        tuned["progress"]["pick"]["origin"]["made"].as_str(),
        Some("finetuned")
    );
    // A single head has no progress output to refine.
    let e = refused(&[
        "finetune",
        "--model",
        "models/single-head",
        "--skill",
        "all",
        "--progress-only",
        "--task",
        "tasks/pick-n-pack.toml",
        "--out",
        dir.path().join("single").to_str().unwrap(),
    ]);
    assert!(e.contains("--progress-only"), "{e}");
}

#[test]
fn an_own_progress_output_replaces_a_shared_row_and_nothing_else() {
    // `finetune --own-progress`: flip's progress is learnt afresh over every token and read
    // in place of its row of the shared head, which is kept as it was.
    let source = repo_root().join("models/default");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("own");
    small_finetune(&source, "flip", &["--own-progress", "--steps", "80"], &out);
    let (old, new) = (tensors(&source), tensors(&out));
    let added: Vec<_> = new.keys().filter(|k| !old.contains_key(*k)).collect();
    assert!(
        !added.is_empty()
            && added
                .iter()
                .all(|k| k.starts_with("progress/flip.safetensors:")),
        "{added:?}"
    );
    for (name, t) in &old {
        if !name.starts_with("heads/flip.safetensors:") {
            assert!(same(t, &new[name]), "{name} changed");
        }
    }
    let toml = model_toml(&out);
    assert_eq!(toml["progress"]["flip"]["part"].as_str(), Some("override"));
    assert_eq!(toml["progress"]["pick"]["part"].as_str(), Some("shared"));
    let (first, last) = first_and_last(&out, 2, 10);
    assert!(last < first, "flip's progress loss {first} -> {last}");

    // Every other column reads as before; flip's is the new output's, in tch and engine.
    let (a, _) = backbone::load(&source, Device::Cpu).unwrap();
    let (b, _) = backbone::load(&out, Device::Cpu).unwrap();
    let (engine, _) = backbone::native::NativeModel::load(&out).unwrap();
    tch::manual_seed(4);
    let obs = Observation::synthetic(&ModelConfig::small(), 3);
    let (pa, pb) = tch::no_grad(|| {
        (
            a.forward_all(&obs).progress.unwrap(),
            b.forward_all(&obs).progress.unwrap(),
        )
    });
    assert!(same(&pa.narrow(1, 1, 4), &pb.narrow(1, 1, 4)));
    assert!(!same(&pa.narrow(1, 0, 1), &pb.narrow(1, 0, 1)));
    use backbone::native::ModelPasses;
    let pe = engine.forward_all(&obs).progress.unwrap();
    assert!((&pe - &pb).abs().max().double_value(&[]) < 1e-4);

    // It is given once; after that it is refined where it lives.
    let e = refused(&[
        "finetune",
        "--model",
        out.to_str().unwrap(),
        "--skill",
        "flip",
        "--own-progress",
        "--out",
        dir.path().join("again").to_str().unwrap(),
    ]);
    assert!(
        e.contains("already has a progress output of its own"),
        "{e}"
    );
}

#[test]
fn finetuning_a_single_head_changes_only_its_head() {
    // The baseline refined as MuST's skills are (paper §IV-C, frozen backbone): its one
    // head, `all`, on every skill's steps of a task's demonstrations.
    let source = repo_root().join("models/single-head");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("tuned");
    ok(&[
        "finetune",
        "--model",
        source.to_str().unwrap(),
        "--skill",
        "all",
        "--task",
        "tasks/pick-n-pack.toml",
        "--episodes",
        "2",
        "--steps",
        "40",
        "--lr",
        "3e-3",
        "--out",
        out.to_str().unwrap(),
    ]);
    let (old, new) = (tensors(&source), tensors(&out));
    assert_eq!(
        old.keys().collect::<Vec<_>>(),
        new.keys().collect::<Vec<_>>()
    );
    let mut changed = 0;
    for (name, t) in &old {
        if name.starts_with("heads/all.safetensors:") {
            changed += usize::from(!same(t, &new[name]));
        } else {
            assert!(same(t, &new[name]), "{name} changed");
        }
    }
    assert!(changed > 0, "the single head was not trained");
    let (_, file) = backbone::load(&out, Device::Cpu).unwrap();
    let origin = file.head_origin("all").unwrap();
    assert_eq!(origin.made, backbone::Made::Finetuned);
    assert!(file.progress.is_empty(), "{:?}", file.progress);
    assert_eq!(file.heads["all"].skill_version, "");
}

#[test]
fn a_head_refined_on_a_dataset_records_the_dataset_s_task() {
    // The model's record of where a refined head's demonstrations came from names the
    // dataset's task, not the skill's own sampler (which `--data` does not use).
    let dir = tempfile::tempdir().unwrap();
    let data = collect_dataset(dir.path(), "1", "3");
    let out = dir.path().join("tuned");
    ok(&[
        "finetune",
        "--model",
        "models/base",
        "--skill",
        "pick",
        "--data",
        data.to_str().unwrap(),
        "--steps",
        "4",
        "--out",
        out.to_str().unwrap(),
    ]);
    let toml = model_toml(&out);
    let origin = &toml["heads"]["pick"]["origin"];
    assert_eq!(origin["task"].as_str(), Some("pick-n-pack"), "{origin:?}");
    assert_eq!(
        origin["dataset"].as_str(),
        Some(data.to_str().unwrap()),
        "{origin:?}"
    );
}
