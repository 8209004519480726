//! The plain-Rust engine ([`engine::native`]) built from a model held here, and its outputs
//! as tensors: what the parity tests and `must bench-model` compare with the tch forward.

use tch::{Kind, Tensor};

use crate::checkpoint::weights_of;
use crate::model::{Model, Observation, Outputs};
pub use engine::native::{NativeBackbone, NativeModel, Parts, Row};

/// `model`'s weights, as the engine would read them from the model's folder.
pub fn native_of(model: &Model) -> NativeModel {
    let parts = Parts {
        backbone: weights_of(&model.backbone.vs, "backbone"),
        progress: model.progress.as_ref().map(|p| {
            (
                weights_of(&p.vs, "progress"),
                model.skills.len() - model.progress_outputs.len(),
            )
        }),
        own_progress: model
            .progress_outputs
            .iter()
            .map(|(n, p)| weights_of(&p.vs, n))
            .collect(),
        overrides: model
            .progress_overrides
            .iter()
            .map(|(n, p)| {
                let column = model.skills.iter().position(|s| s == n).expect("a skill");
                (weights_of(&p.vs, n), column)
            })
            .collect(),
        heads: model
            .heads
            .iter()
            .map(|(n, h)| (weights_of(&h.vs, n), h.module.reads))
            .collect(),
    };
    NativeModel::from_parts(&model.config, parts).expect("a model's own weights fit its config")
}

/// A tensor's values, row-major.
fn values(t: &Tensor) -> Vec<f32> {
    let t = t.detach().to_kind(Kind::Float).contiguous().view([-1]);
    Vec::<f32>::try_from(&t).expect("a float tensor")
}

/// The engine's passes on tensors, shaped as the tch model gives them.
pub trait TensorPasses {
    /// `Backbone::forward_tokens`: every output token `[B, T, D]`.
    fn forward_tokens(&self, obs: &Observation) -> Tensor;
}

impl TensorPasses for NativeBackbone {
    fn forward_tokens(&self, obs: &Observation) -> Tensor {
        let b = obs.proprio.size()[0];
        let (t, d) = self.shape();
        let tokens = self.tokens_of(&HostRows::of(obs).rows());
        Tensor::from_slice(&tokens).view([b, t as i64, d as i64])
    }
}

impl TensorPasses for NativeModel {
    fn forward_tokens(&self, obs: &Observation) -> Tensor {
        let b = obs.proprio.size()[0];
        let (t, d) = self.token_shape();
        let tokens = self.tokens_of(&HostRows::of(obs).rows());
        Tensor::from_slice(&tokens).view([b, t as i64, d as i64])
    }
}

/// [`Model`]'s outputs from the engine.
pub trait ModelPasses {
    /// `Model::forward_all`: the progress (absent for a single-head model) and every head's
    /// chunk.
    fn forward_all(&self, obs: &Observation) -> Outputs;
    /// `Model::progress_upto` of tokens `[B, T, D]`.
    fn progress_upto(&self, tokens: &Tensor, columns: usize) -> Option<Tensor>;
    /// `Model::head_chunk`: head `index`'s normalised chunks `[B, H, A]`.
    fn head_chunk(&self, index: usize, tokens: &Tensor) -> Tensor;
}

impl ModelPasses for NativeModel {
    fn forward_all(&self, obs: &Observation) -> Outputs {
        let tokens = self.forward_tokens(obs);
        Outputs {
            progress: self.progress_upto(&tokens, usize::MAX),
            chunks: (0..self.heads())
                .map(|h| self.head_chunk(h, &tokens))
                .collect(),
        }
    }

    fn progress_upto(&self, tokens: &Tensor, columns: usize) -> Option<Tensor> {
        let b = tokens.size()[0];
        let rows = self.progress_of(&values(tokens), columns)?;
        Some(Tensor::from_slice(&rows).view([b, -1]))
    }

    fn head_chunk(&self, index: usize, tokens: &Tensor) -> Tensor {
        let b = tokens.size()[0];
        let [h, a] = self.chunk_shape(index);
        let values = values(tokens);
        let chunks: Vec<f32> = values
            .chunks_exact(self.sample_len())
            .flat_map(|sample| self.chunk_of(index, sample))
            .collect();
        Tensor::from_slice(&chunks).view([b, h as i64, a as i64])
    }
}

/// An observation's tensors as the host holds them (byte images, values, token ids), to
/// lend out as [`Row`]s.
pub struct HostRows {
    samples: usize,
    pick: Vec<u8>,
    pack: Vec<u8>,
    proprio: Vec<f32>,
    goal: Vec<i64>,
    goal_image: Option<Vec<u8>>,
}

impl HostRows {
    pub fn of(obs: &Observation) -> HostRows {
        let bytes = |t: &Tensor| {
            Vec::<u8>::try_from(&t.to_kind(Kind::Uint8).contiguous().view([-1]))
                .expect("byte images")
        };
        HostRows {
            samples: obs.proprio.size()[0] as usize,
            pick: bytes(&obs.pick),
            pack: bytes(&obs.pack),
            proprio: values(&obs.proprio),
            goal: Vec::<i64>::try_from(&obs.goal.contiguous().view([-1])).expect("token ids"),
            goal_image: obs.goal_image.as_ref().map(bytes),
        }
    }

    pub fn rows(&self) -> Vec<Row<'_>> {
        let b = self.samples.max(1);
        let (image, p, g) = (
            self.pick.len() / b,
            self.proprio.len() / b,
            self.goal.len() / b,
        );
        (0..self.samples)
            .map(|i| Row {
                pick: &self.pick[i * image..][..image],
                pack: &self.pack[i * image..][..image],
                proprio: &self.proprio[i * p..][..p],
                goal: &self.goal[i * g..][..g],
                goal_image: self.goal_image.as_ref().map(|v| &v[i * image..][..image]),
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;
    use crate::model::Backbone;
    use tch::{Device, Kind, nn};

    /// The native form of a backbone alone.
    fn native_backbone(vs: &nn::VarStore, cfg: &ModelConfig) -> NativeBackbone {
        let mut w = crate::checkpoint::weights_of(vs, "backbone");
        NativeBackbone::load(&mut w, cfg).expect("a backbone the config describes")
    }

    #[test]
    fn the_native_forward_matches_the_tch_forward_to_rounding() {
        tch::manual_seed(7);
        let cfg = ModelConfig::small();
        let vs = nn::VarStore::new(Device::Cpu);
        let backbone = Backbone::new(vs.root(), &cfg);
        let native = native_backbone(&vs, &cfg);
        for b in [1, 3] {
            let obs = Observation::synthetic(&cfg, b);
            let want = tch::no_grad(|| backbone.forward_tokens(&obs));
            let got = native.forward_tokens(&obs);
            assert_eq!(got.size(), want.size());
            let diff = (&got - &want).abs().max().double_value(&[]);
            assert!(diff < 1e-4, "batch {b}: largest difference {diff}");
        }
    }

    #[test]
    fn an_instruction_only_row_and_a_goal_image_row_match_the_tch_forward() {
        tch::manual_seed(9);
        let cfg = ModelConfig::small();
        assert!(cfg.goal_image);
        let vs = nn::VarStore::new(Device::Cpu);
        let backbone = Backbone::new(vs.root(), &cfg);
        let native = native_backbone(&vs, &cfg);
        let mut obs = Observation::synthetic(&cfg, 2);
        let with_image = tch::no_grad(|| backbone.forward_tokens(&obs));
        obs.goal_image = None;
        let without = tch::no_grad(|| backbone.forward_tokens(&obs));
        // The goal image is read: the task tokens differ with and without it.
        let task = cfg.task_tokens();
        assert!(!with_image.narrow(1, 0, task).allclose(
            &without.narrow(1, 0, task),
            1e-4,
            1e-4,
            false
        ));
        let diff = (native.forward_tokens(&obs) - &without)
            .abs()
            .max()
            .double_value(&[]);
        assert!(diff < 1e-4, "largest difference {diff}");
        // A blank goal image is the same as none.
        obs.goal_image = Some(Tensor::zeros(
            [2, 2, cfg.image_height, cfg.image_width],
            (Kind::Uint8, Device::Cpu),
        ));
        let blank = tch::no_grad(|| backbone.forward_tokens(&obs));
        assert!(blank.equal(&without));
    }

    #[test]
    fn the_native_forward_matches_the_shipped_models() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
        for name in ["default", "single-head"] {
            let (model, _) = crate::load(&root.join(name), Device::Cpu).expect("a shipped model");
            let native = native_of(&model);
            tch::manual_seed(3);
            let obs = Observation::synthetic(&model.config, 4);
            let want = tch::no_grad(|| model.forward_all(&obs));
            let got = native.forward_all(&obs);
            // Both engines must give the same outputs, not just agree where both give one:
            // a progress head or a chunk that one side leaves out fails here.
            assert_eq!(
                got.progress.is_some(),
                want.progress.is_some(),
                "{name}: one engine has no progress output"
            );
            assert_eq!(
                want.progress.is_some(),
                name == "default",
                "{name}: progress head"
            );
            if let (Some(g), Some(w)) = (&got.progress, &want.progress) {
                let diff = (g - w).abs().max().double_value(&[]);
                assert!(diff < 1e-4, "{name}: progress differs by {diff}");
            }
            assert_eq!(got.chunks.len(), want.chunks.len(), "{name}: heads");
            assert!(!want.chunks.is_empty(), "{name}: no heads");
            for (g, w) in got.chunks.iter().zip(&want.chunks) {
                let diff = (g - w).abs().max().double_value(&[]);
                assert!(diff < 1e-4, "{name}: a chunk differs by {diff}");
            }
        }
    }

    /// The engine's own loader reads a model's folder into the same weights as a model
    /// loaded here: the names and shapes it asks for are the files'.
    #[test]
    fn the_engine_reads_the_shipped_models_as_tch_loads_them() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
        for name in ["default", "base", "single-head"] {
            let dir = root.join(name);
            let (model, _) = crate::load(&dir, Device::Cpu).expect("a shipped model");
            let (read, _) = NativeModel::load(&dir).expect("the engine reads it");
            let obs = Observation::synthetic(&model.config, 2);
            let (want, got) = (native_of(&model).forward_all(&obs), read.forward_all(&obs));
            let same = |a: &Tensor, b: &Tensor| a.equal(b);
            assert_eq!(want.progress.is_some(), got.progress.is_some(), "{name}");
            if let (Some(w), Some(g)) = (&want.progress, &got.progress) {
                assert!(same(w, g), "{name}: progress");
            }
            assert!(want.chunks.iter().zip(&got.chunks).all(|(w, g)| same(w, g)));
        }
    }

    #[test]
    fn a_rows_tokens_do_not_depend_on_the_rows_beside_it() {
        tch::manual_seed(5);
        let cfg = ModelConfig::small();
        let vs = nn::VarStore::new(Device::Cpu);
        let _backbone = Backbone::new(vs.root(), &cfg);
        let native = native_backbone(&vs, &cfg);
        let obs = Observation::synthetic(&cfg, 3);
        let together = native.tokens_of(&HostRows::of(&obs).rows());
        let per_row = together.len() / 3;
        for i in 0..3 {
            let alone = native.tokens_of(
                &HostRows::of(&Observation {
                    pick: obs.pick.narrow(0, i, 1),
                    pack: obs.pack.narrow(0, i, 1),
                    proprio: obs.proprio.narrow(0, i, 1),
                    goal: obs.goal.narrow(0, i, 1),
                    goal_image: obs.goal_image.as_ref().map(|g| g.narrow(0, i, 1)),
                })
                .rows(),
            );
            let beside = &together[i as usize * per_row..][..per_row];
            // Bit for bit: a batched evaluation must give each episode batch 1's numbers.
            assert!(
                alone
                    .iter()
                    .zip(beside)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "row {i} differs when computed with the others"
            );
        }
    }

    #[test]
    fn the_native_model_matches_forward_all_to_rounding() {
        tch::manual_seed(11);
        let cfg = ModelConfig::small();
        let skills = ["flip", "pick", "pack"].map(String::from).to_vec();
        let mut model =
            crate::Model::new(cfg.clone(), crate::PolicyKind::Must, skills, Device::Cpu);
        // An added skill: its head reads every token, its progress is an output of its own.
        model.add_skill("center");
        // A shared skill whose progress is read from an output of its own.
        model.add_progress_override("pick");
        let native = native_of(&model);
        for b in [1, 2] {
            let obs = Observation::synthetic(&cfg, b);
            let want = tch::no_grad(|| model.forward_all(&obs));
            let got = native.forward_all(&obs);
            let (w, g) = (want.progress.unwrap(), got.progress.unwrap());
            assert_eq!(g.size(), w.size());
            let diff = (&g - &w).abs().max().double_value(&[]);
            assert!(diff < 1e-4, "batch {b}: progress differs by {diff}");
            assert_eq!(got.chunks.len(), want.chunks.len());
            for (g, w) in got.chunks.iter().zip(&want.chunks) {
                assert_eq!(g.size(), w.size());
                let diff = (g - w).abs().max().double_value(&[]);
                assert!(diff < 1e-4, "batch {b}: a chunk differs by {diff}");
            }
            // The pieces eval runs: the tokens, some progress columns, one head.
            let tokens = native.forward_tokens(&obs);
            let want_tokens = tch::no_grad(|| model.backbone.module.forward_tokens(&obs));
            for columns in [2, 4] {
                let g = native.progress_upto(&tokens, columns).unwrap();
                let w = tch::no_grad(|| model.progress_upto(&want_tokens, columns)).unwrap();
                assert_eq!(g.size(), w.size(), "{columns} columns");
                assert!((&g - &w).abs().max().double_value(&[]) < 1e-4);
            }
            for head in [0, 3] {
                let g = native.head_chunk(head, &tokens);
                let w = tch::no_grad(|| model.head_chunk(head, &want_tokens));
                assert!(
                    (&g - &w).abs().max().double_value(&[]) < 1e-4,
                    "head {head}"
                );
            }
        }
    }

    /// An override replaces its skill's column and nothing else: every other column is
    /// the shared head's (or an added skill's) number, bit for bit, in tch and in the engine.
    #[test]
    fn an_override_replaces_its_column_alone() {
        tch::manual_seed(12);
        let cfg = ModelConfig::small();
        let skills = ["flip", "pick", "pack"].map(String::from).to_vec();
        let mut model =
            crate::Model::new(cfg.clone(), crate::PolicyKind::Must, skills, Device::Cpu);
        model.add_skill("center");
        let obs = Observation::synthetic(&cfg, 2);
        let before = tch::no_grad(|| model.forward_all(&obs)).progress.unwrap();
        let native_before = native_of(&model).forward_all(&obs).progress.unwrap();
        model.add_progress_override("flip");
        let after = tch::no_grad(|| model.forward_all(&obs)).progress.unwrap();
        let native_after = native_of(&model).forward_all(&obs).progress.unwrap();
        let tokens = tch::no_grad(|| model.backbone.module.forward_tokens(&obs));
        let own = tch::no_grad(|| model.progress_overrides[0].1.module.forward(&tokens));
        assert!(
            after.narrow(1, 0, 1).equal(&own),
            "flip reads its own output"
        );
        assert!(!after.narrow(1, 0, 1).equal(&before.narrow(1, 0, 1)));
        assert!(after.narrow(1, 1, 3).equal(&before.narrow(1, 1, 3)));
        assert!(
            native_after
                .narrow(1, 1, 3)
                .equal(&native_before.narrow(1, 1, 3))
        );
        let diff = (&native_after - &after).abs().max().double_value(&[]);
        assert!(diff < 1e-4, "the engine's override differs by {diff}");
    }
}
