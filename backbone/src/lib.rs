//! The MuST model in tch (libtorch): tokenizers, a block-wise-masked transformer with
//! readout tokens, one L1 action head per skill and a progress head (paper §IV-A), with a
//! checkpoint folder whose parts load and freeze separately. What runs a trained model
//! without libtorch (the file format, the plain-Rust engine) is the `engine` crate, which
//! this one re-exports where the two meet; [`native`] builds that engine from a model here.

pub mod checkpoint;
pub use engine::config;
pub mod layers;
pub mod model;
pub mod native;

pub use crate::checkpoint::{
    CheckpointError, ClosedLoopDefaults, HeadEntry, Made, ModelFile, Normalization, OpenLoop,
    Origin, ProgressEntry, ProgressPart, TrainingInfo, fingerprint, load, read_model_file, save,
    save_with,
};
pub use crate::config::{ModelConfig, VOCAB, tokenize};
pub use crate::model::{
    ActionHead, Backbone, HeadInput, Model, Observation, Outputs, PolicyKind, ProgressHead,
    ProgressOutput, SINGLE_HEAD, parameter_count,
};
pub use engine;

/// Set libtorch's intra-op threads to the machine's cores (libtorch's own default can
/// oversubscribe a small machine).
pub fn init_threads() -> usize {
    let n = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    tch::set_num_threads(n as i32);
    n
}

pub use engine::machine::{flush_denormals, keep_freed_memory};

#[cfg(test)]
mod layers_exact;

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Tensor};

    #[test]
    fn libtorch_runs_a_tensor_op() {
        let a = Tensor::from_slice(&[1.0f32, 2.0, 3.0, 4.0]).reshape([2, 2]);
        let b = a.matmul(&a.transpose(0, 1));
        let v: Vec<f32> = b.flatten(0, -1).try_into().unwrap();
        assert_eq!(v, vec![5.0, 11.0, 11.0, 25.0]);
    }

    fn batch(cfg: &ModelConfig, b: i64) -> Observation {
        Observation::synthetic(cfg, b)
    }

    #[test]
    fn forward_shapes() {
        tch::manual_seed(0);
        let cfg = ModelConfig::small();
        let skills: Vec<String> = ["flip", "pick"].iter().map(|s| s.to_string()).collect();
        let m = Model::new(cfg.clone(), PolicyKind::Must, skills, Device::Cpu);
        let out = tch::no_grad(|| m.forward_all(&batch(&cfg, 3)));
        assert_eq!(out.progress.as_ref().unwrap().size(), [3, 2]);
        assert_eq!(out.chunks.len(), 2);
        assert_eq!(out.chunks[0].size(), [3, cfg.chunk_len, cfg.action_dim]);
        let p = out.progress.unwrap();
        assert!(p.min().double_value(&[]) >= 0.0 && p.max().double_value(&[]) <= 1.0);
    }

    /// Training's layout (channels-last stems) computes the same function as inference's.
    #[test]
    fn the_training_layout_gives_the_inference_layouts_tokens() {
        tch::manual_seed(3);
        let cfg = ModelConfig::small();
        let skills: Vec<String> = ["flip", "pick"].iter().map(|s| s.to_string()).collect();
        let mut m = Model::new(cfg.clone(), PolicyKind::Must, skills, Device::Cpu);
        let obs = batch(&cfg, 5);
        let plain = tch::no_grad(|| m.backbone.module.forward_tokens(&obs));
        m.backbone.module.set_channels_last(true);
        let training = tch::no_grad(|| m.backbone.module.forward_tokens(&obs));
        let gap = (plain - training).abs().max().double_value(&[]);
        assert!(gap < 1e-5, "largest difference {gap}");
    }

    #[test]
    fn the_cloud_finds_an_axis_aligned_objects_edges() {
        // A 10 x 6 pixel object in a 48 x 60 image (rows 20..26, columns 30..40).
        let (h, w) = (48i64, 60i64);
        let mut raw = vec![0f32; (2 * h * w) as usize];
        for r in 20..26 {
            for c in 30..40 {
                raw[(h * w + r * w + c) as usize] = 1.0;
                raw[(r * w + c) as usize] = 100.0;
            }
        }
        let raw = Tensor::from_slice(&raw).view([1, 2, h, w]);
        let f = crate::layers::image_features(&raw);
        let cloud = crate::layers::object_cloud(&f, true);
        assert_eq!(cloud.size(), [1, 19]);
        let v: Vec<f32> = cloud.flatten(0, -1).try_into().unwrap();
        let x = |c: f32| -1.0 + 2.0 * c / (w - 1) as f32;
        let y = |r: f32| -1.0 + 2.0 * r / (h - 1) as f32;
        // From the moments: the pixels' centres spread half a pixel past the outermost ones.
        let close = |a: f32, b: f32| (a - b).abs() < 0.01;
        assert!(
            close(v[11], x(29.5)) && close(v[12], x(39.5)),
            "{:?}",
            &v[11..13]
        );
        assert!(
            close(v[13], y(19.5)) && close(v[14], y(25.5)),
            "{:?}",
            &v[13..15]
        );
        // The outermost pixels' centres.
        let exact = [x(30.0), x(39.0), y(20.0), y(25.0)];
        assert!(
            v[15..].iter().zip(exact).all(|(a, b)| (a - b).abs() < 1e-5),
            "{v:?}"
        );
        // Without edges the summary is the first 11 numbers; nothing in view gives zeros.
        let plain: Vec<f32> = crate::layers::object_cloud(&f, false)
            .flatten(0, -1)
            .try_into()
            .unwrap();
        assert_eq!(plain[..], v[..11]);
        let empty =
            crate::layers::image_features(&Tensor::zeros([1, 2, h, w], tch::kind::FLOAT_CPU));
        let e: Vec<f32> = crate::layers::object_cloud(&empty, true)
            .flatten(0, -1)
            .try_into()
            .unwrap();
        assert!(e.iter().all(|&z| z == 0.0), "{e:?}");
    }

    #[test]
    fn readouts_do_not_leak_into_observations() {
        // Through the model, not the mask's entries: changing the readout embeddings
        // changes only the readout tokens, and changing the observation changes the
        // observation and readout tokens but never the task's.
        tch::manual_seed(3);
        let cfg = ModelConfig::small();
        let m = Model::new(cfg.clone(), PolicyKind::Must, vec!["a".into()], Device::Cpu);
        let obs = Observation::synthetic(&cfg, 2);
        let tokens =
            |m: &Model, o: &Observation| tch::no_grad(|| m.backbone.module.forward_tokens(o));
        let before = tokens(&m, &obs);
        let (task, obs_n, r) = (cfg.task_tokens(), cfg.obs_tokens(), cfg.readouts);
        let part = |t: &Tensor, from: i64, n: i64| t.narrow(1, from, n);
        tch::no_grad(|| {
            let mut vars = m.backbone.vs.variables();
            let readouts = vars.get_mut("readouts").expect("a readouts variable");
            // Random, not constant: LayerNorm removes a constant shift of a token.
            let _ = readouts.g_add_(&Tensor::randn_like(readouts));
        });
        let after = tokens(&m, &obs);
        assert!(part(&before, 0, task + obs_n).equal(&part(&after, 0, task + obs_n)));
        assert!(!part(&before, task + obs_n, r).allclose(
            &part(&after, task + obs_n, r),
            1e-4,
            1e-4,
            false
        ));
        let mut other = Observation::synthetic(&cfg, 2);
        other.goal = obs.goal.shallow_clone();
        other.goal_image = obs.goal_image.as_ref().map(|g| g.shallow_clone());
        let moved = tokens(&m, &other);
        assert!(
            part(&after, 0, task).equal(&part(&moved, 0, task)),
            "the task sees no observation"
        );
        assert!(!part(&after, task, obs_n).allclose(&part(&moved, task, obs_n), 1e-4, 1e-4, false));
    }

    #[test]
    fn checkpoint_round_trip_and_fingerprint_check() {
        tch::manual_seed(1);
        let cfg = ModelConfig::small();
        let skills: Vec<String> = ["flip", "pick"].iter().map(|s| s.to_string()).collect();
        let m = Model::new(cfg.clone(), PolicyKind::Must, skills.clone(), Device::Cpu);
        let fp = fingerprint(&m.backbone.vs);
        let file = ModelFile {
            format: checkpoint::FORMAT.into(),
            format_version: checkpoint::FORMAT_VERSION,
            policy: "must".into(),
            skills: skills.clone(),
            backbone_fingerprint: fp.clone(),
            config: cfg.clone(),
            normalization: Normalization::identity(7, 8),
            training: TrainingInfo {
                dataset: "none".into(),
                seed: 1,
                step: 0,
                steps: 0,
                batch_size: 1,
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
            heads: skills
                .iter()
                .map(|s| {
                    (
                        s.clone(),
                        HeadEntry {
                            backbone_fingerprint: fp.clone(),
                            skill_version: "0.1.0".into(),
                            origin: None,
                            reads: None,
                        },
                    )
                })
                .collect(),
        };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m");
        save(&m, &file, &path).unwrap();
        let (back, _) = load(&path, Device::Cpu).unwrap();
        let obs = batch(&cfg, 2);
        let (a, b) = tch::no_grad(|| (m.forward_all(&obs), back.forward_all(&obs)));
        assert!(a.chunks[1].allclose(&b.chunks[1], 0.0, 0.0, false));

        // A head trained on another backbone is refused.
        let mut other = file.clone();
        other.heads.get_mut("pick").unwrap().backbone_fingerprint = "0123456789abcdef".into();
        std::fs::write(path.join("model.toml"), toml::to_string(&other).unwrap()).unwrap();
        let e = load(&path, Device::Cpu).err().unwrap().to_string();
        assert!(
            e.contains("pick.safetensors") && e.contains("0123456789abcdef"),
            "{e}"
        );

        // An unknown field in model.toml is refused, naming the file.
        std::fs::write(
            path.join("model.toml"),
            format!("{}\ncolour = 1\n", toml::to_string(&file).unwrap()),
        )
        .unwrap();
        let e = load(&path, Device::Cpu).err().unwrap().to_string();
        assert!(e.contains("model.toml") && e.contains("colour"), "{e}");

        // Segment bounds round-trip; falling ones are refused, naming the skill.
        let mut staged = file.clone();
        staged.segment_bounds.insert("pick".into(), vec![0.6, 1.0]);
        std::fs::write(path.join("model.toml"), toml::to_string(&staged).unwrap()).unwrap();
        assert_eq!(load(&path, Device::Cpu).unwrap().1, staged);
        staged.segment_bounds.insert("pick".into(), vec![0.6, 0.4]);
        std::fs::write(path.join("model.toml"), toml::to_string(&staged).unwrap()).unwrap();
        let e = load(&path, Device::Cpu).err().unwrap().to_string();
        assert!(
            e.contains("model.toml") && e.contains("segment_bounds.pick"),
            "{e}"
        );

        // A truncated weights file is refused, naming the file.
        std::fs::write(path.join("model.toml"), toml::to_string(&file).unwrap()).unwrap();
        let w = path.join("heads/flip.safetensors");
        let bytes = std::fs::read(&w).unwrap();
        std::fs::write(&w, &bytes[..bytes.len() / 3]).unwrap();
        let e = load(&path, Device::Cpu).err().unwrap().to_string();
        assert!(
            e.contains("flip.safetensors") && e.contains("corrupt"),
            "{e}"
        );
    }
}
