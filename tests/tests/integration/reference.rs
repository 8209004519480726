//! The Rust model against the independent PyTorch reference in `backbone/reference/`: the
//! same checkpoint and inputs must give the same outputs (max abs difference ≤ 1e-4).

use std::path::Path;

use backbone::{Model, ModelConfig, Observation, PolicyKind, fingerprint};
use must_tests::repo_root;
use tch::{Device, Kind, Tensor};

fn inputs(cfg: &ModelConfig, b: i64, seed: i64) -> Observation {
    tch::manual_seed(seed);
    let img = || {
        Tensor::randint(
            4,
            [b, 2, cfg.image_height, cfg.image_width],
            (Kind::Uint8, Device::Cpu),
        )
    };
    let (pick, pack) = (img(), img());
    // Heights span 0..255 in the first channel, classes 0..3 in the second.
    let pick = Tensor::cat(
        &[
            Tensor::randint(
                256,
                [b, 1, cfg.image_height, cfg.image_width],
                (Kind::Uint8, Device::Cpu),
            ),
            pick.narrow(1, 1, 1),
        ],
        1,
    );
    Observation {
        pick,
        pack,
        proprio: Tensor::randn([b, cfg.proprio_dim], (Kind::Float, Device::Cpu)),
        goal: Tensor::randint(10, [b, cfg.goal_tokens], (Kind::Int64, Device::Cpu)),
        goal_image: cfg.goal_image.then(img),
    }
}

/// Run the model on inputs, write inputs and outputs, and let Python compare.
fn check(model_dir: &Path, seed: i64) {
    let (model, _) = backbone::load(model_dir, Device::Cpu).unwrap();
    let obs = inputs(&model.config, 3, seed);
    let r = tch::no_grad(|| model.backbone.module.forward(&obs));
    let out = tch::no_grad(|| model.forward_all(&obs));
    let mut tensors: Vec<(String, Tensor)> = vec![
        ("pick".into(), obs.pick.shallow_clone()),
        ("pack".into(), obs.pack.shallow_clone()),
        ("proprio".into(), obs.proprio.shallow_clone()),
        ("goal".into(), obs.goal.shallow_clone()),
        ("readouts".into(), r),
    ];
    if let Some(g) = &obs.goal_image {
        tensors.push(("goal_image".into(), g.shallow_clone()));
    }
    if let Some(p) = out.progress {
        tensors.push(("progress".into(), p));
    }
    for ((name, _), chunk) in model.heads.iter().zip(out.chunks) {
        tensors.push((format!("chunk.{name}"), chunk));
    }
    let dir = tempfile::tempdir().unwrap();
    let io = dir.path().join("io.safetensors");
    let tensors: Vec<(String, Tensor)> = tensors
        .into_iter()
        .map(|(n, t)| (n, t.contiguous()))
        .collect();
    Tensor::write_safetensors(&tensors, &io).unwrap();
    let python = std::env::var("MUST_PYTHON").expect("MUST_PYTHON is set by scripts/test.sh");
    let script = repo_root().join("backbone/reference/parity.py");
    let o = std::process::Command::new(python)
        .arg(&script)
        .arg(model_dir)
        .arg(&io)
        .arg("1e-4")
        .output()
        .unwrap();
    let said = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "{}: {said}", model_dir.display());
    eprintln!("{}: {said}", model_dir.display());
}

fn random_model(kind: PolicyKind, seed: i64) -> tempfile::TempDir {
    tch::manual_seed(seed);
    let skills: Vec<String> = ["flip", "pick", "pack", "push"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let model = Model::new(ModelConfig::small(), kind, skills.clone(), Device::Cpu);
    let fp = fingerprint(&model.backbone.vs);
    let file = backbone::ModelFile {
        format: backbone::checkpoint::FORMAT.into(),
        format_version: backbone::checkpoint::FORMAT_VERSION,
        policy: kind.name().into(),
        skills,
        backbone_fingerprint: fp.clone(),
        config: model.config.clone(),
        normalization: backbone::Normalization::identity(7, 8),
        training: backbone::TrainingInfo {
            dataset: "random".into(),
            seed: seed as u64,
            step: 0,
            steps: 0,
            batch_size: 0,
            learning_rate: 0.0,
            skill_weights: Default::default(),
            ema: None,
            chunk_decay: None,
            mixed_batches: false,
            goal_image_rate: None,
        },
        segment_bounds: Default::default(),
        closed_loop: None,
        open_loop: None,
        progress: Default::default(),
        heads: model
            .heads
            .iter()
            .map(|(n, _)| {
                (
                    n.clone(),
                    backbone::HeadEntry {
                        backbone_fingerprint: fp.clone(),
                        skill_version: String::new(),
                        origin: None,
                        reads: None,
                    },
                )
            })
            .collect(),
    };
    let dir = tempfile::tempdir().unwrap();
    backbone::save(&model, &file, &dir.path().join("m")).unwrap();
    dir
}

#[test]
fn a_random_must_model_matches_the_reference() {
    let d = random_model(PolicyKind::Must, 11);
    check(&d.path().join("m"), 5);
}

#[test]
fn a_random_single_head_model_matches_the_reference() {
    let d = random_model(PolicyKind::SingleHead, 12);
    check(&d.path().join("m"), 6);
}

#[test]
fn the_shipped_models_match_the_reference() {
    for name in ["default", "single-head"] {
        let dir = repo_root().join("models").join(name);
        assert!(
            dir.join("model.toml").exists(),
            "{} is missing: the shipped models are part of the repo",
            dir.display()
        );
        check(&dir, 7);
    }
}
