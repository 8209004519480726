//! The MuST model: an Octo-style backbone shared by one L1 action head per skill, and a
//! progress head (paper §IV-A). Each part has its own `VarStore`, so that it can be frozen,
//! saved and loaded alone: `backbone`, `progress`, `heads/<skill>`.

use tch::{Device, Kind, Tensor, nn, nn::Module};

use crate::config::{ModelConfig, VOCAB};
use crate::layers::{AttentionPool, Block, ImageStem, blockwise_mask, goal_features};
pub use engine::file::{HeadInput, PolicyKind, SINGLE_HEAD};

/// One batch of observations.
#[derive(Debug)]
pub struct Observation {
    /// `[B, 2, H, W]` raw images of the picking and packing totes (u8 or float).
    pub pick: Tensor,
    pub pack: Tensor,
    /// `[B, proprio_dim]`.
    pub proprio: Tensor,
    /// `[B, goal_tokens]` instruction token ids (all `<pad>` when the goal is an image).
    pub goal: Tensor,
    /// `[B, 2, H, W]` goal images, for a model with the goal-image path (all zeros where the
    /// goal is an instruction); `None` is every row an instruction.
    pub goal_image: Option<Tensor>,
}

impl Observation {
    /// Random inputs of the model's shapes (for tests and benchmarks): image classes 0–3,
    /// normal proprio, word ids below 10.
    pub fn synthetic(cfg: &ModelConfig, b: i64) -> Observation {
        let img = || {
            Tensor::randint(
                4,
                [b, 2, cfg.image_height, cfg.image_width],
                (Kind::Uint8, Device::Cpu),
            )
        };
        Observation {
            pick: img(),
            pack: img(),
            proprio: Tensor::randn([b, cfg.proprio_dim], (Kind::Float, Device::Cpu)),
            goal: Tensor::randint(10, [b, cfg.goal_tokens], (Kind::Int64, Device::Cpu)),
            goal_image: cfg.goal_image.then(img),
        }
    }

    /// The rows `idx` of every input.
    pub fn index_select(&self, idx: &Tensor) -> Observation {
        Observation {
            pick: self.pick.index_select(0, idx),
            pack: self.pack.index_select(0, idx),
            proprio: self.proprio.index_select(0, idx),
            goal: self.goal.index_select(0, idx),
            goal_image: self.goal_image.as_ref().map(|g| g.index_select(0, idx)),
        }
    }

    pub fn to_device(&self, device: Device) -> Observation {
        Observation {
            pick: self.pick.to_device(device),
            pack: self.pack.to_device(device),
            proprio: self.proprio.to_device(device),
            goal: self.goal.to_device(device),
            goal_image: self.goal_image.as_ref().map(|g| g.to_device(device)),
        }
    }
}

/// Tokenizers and transformer; outputs the readout tokens every head reads.
#[derive(Debug)]
pub struct Backbone {
    pub(crate) pick_stem: ImageStem,
    pub(crate) pack_stem: ImageStem,
    pub(crate) proprio: nn::Linear,
    pub(crate) proprio_pos: Tensor,
    pub(crate) words: nn::Embedding,
    pub(crate) words_pos: Tensor,
    /// The goal image's token: its [`goal_features`] through a linear layer, plus a
    /// position (None in models without the goal-image path).
    pub(crate) goal_image: Option<(nn::Linear, Tensor)>,
    pub(crate) readouts: Tensor,
    pub(crate) layers: Vec<Block>,
    pub(crate) ln: nn::LayerNorm,
    pub(crate) mask: Tensor,
}

impl Backbone {
    pub fn new(p: nn::Path, cfg: &ModelConfig) -> Backbone {
        let d = cfg.dim;
        let init = nn::Init::Randn {
            mean: 0.0,
            stdev: 0.02,
        };
        Backbone {
            pick_stem: ImageStem::new(&p / "pick_stem", cfg),
            pack_stem: ImageStem::new(&p / "pack_stem", cfg),
            proprio: nn::linear(&p / "proprio", cfg.proprio_dim, d, Default::default()),
            proprio_pos: p.var("proprio_pos", &[1, d], init),
            words: nn::embedding(&p / "words", VOCAB.len() as i64, d, Default::default()),
            words_pos: p.var("words_pos", &[cfg.goal_tokens, d], init),
            goal_image: cfg.goal_image.then(|| {
                (
                    nn::linear(
                        &p / "goal_image",
                        cfg.goal_features(),
                        d,
                        Default::default(),
                    ),
                    p.var("goal_image_pos", &[1, d], init),
                )
            }),
            readouts: p.var("readouts", &[cfg.readouts, d], init),
            layers: (0..cfg.layers)
                .map(|i| Block::new(&p / "layers" / i, cfg))
                .collect(),
            ln: nn::layer_norm(&p / "ln", vec![d], Default::default()),
            mask: blockwise_mask(cfg.task_tokens(), cfg.obs_tokens(), cfg.readouts)
                .to_device(p.device()),
        }
    }

    /// Run the stems' convolutions on channels-last images, the last one as one matrix
    /// product over its patches: the same function, rounded differently, and faster to
    /// train on a CPU (oneDNN's backward passes are quicker in that layout, and a product
    /// beats its strided convolution). Training turns it on for a backbone it trains;
    /// inference keeps the default layout, so that its numbers stay those of earlier builds.
    pub fn set_channels_last(&mut self, on: bool) {
        self.pick_stem.channels_last = on;
        self.pack_stem.channels_last = on;
    }

    /// Observation → readout tokens `[B, R, D]`.
    pub fn forward(&self, obs: &Observation) -> Tensor {
        self.readouts_of(&self.forward_tokens(obs))
    }

    /// The readout tokens `[B, R, D]` of the whole output sequence.
    pub fn readouts_of(&self, tokens: &Tensor) -> Tensor {
        let r = self.readouts.size()[0];
        tokens.narrow(1, tokens.size()[1] - r, r)
    }

    /// Observation → every output token `[B, T, D]` (task, observation, readout), after the
    /// last LayerNorm.
    pub fn forward_tokens(&self, obs: &Observation) -> Tensor {
        let b = obs.proprio.size()[0];
        let mut task = self.words.forward(&obs.goal) + &self.words_pos;
        if let Some((linear, pos)) = &self.goal_image {
            let features = match &obs.goal_image {
                Some(img) => goal_features(img),
                None => Tensor::zeros(
                    [b, linear.ws.size()[1]],
                    (Kind::Float, obs.proprio.device()),
                ),
            };
            let token = (linear.forward(&features) + pos).unsqueeze(1);
            task = Tensor::cat(&[task, token], 1);
        }
        let pick = self.pick_stem.forward(&obs.pick);
        let pack = self.pack_stem.forward(&obs.pack);
        let proprio = (self.proprio.forward(&obs.proprio.to_kind(Kind::Float)) + &self.proprio_pos)
            .unsqueeze(1);
        let readouts = self.readouts.unsqueeze(0).expand([b, -1, -1], false);
        let mut x = Tensor::cat(&[task, pick, pack, proprio, readouts], 1);
        for layer in &self.layers {
            x = layer.forward(&x, &self.mask);
        }
        self.ln.forward(&x)
    }
}

/// An L1 action head: attention pooling, then a two-layer dense network to a chunk
/// `[B, H, A]`. The hidden layer lets a head shape its chunk from the pooled token rather
/// than read it off linearly.
#[derive(Debug)]
pub struct ActionHead {
    pub(crate) pool: AttentionPool,
    pub(crate) hidden: nn::Linear,
    pub(crate) out: nn::Linear,
    pub(crate) chunk_len: i64,
    pub(crate) action_dim: i64,
    /// What the pool attends over: every output token of the backbone, or (as the heads
    /// trained with the backbone do) its readout tokens. The weights are the same shapes
    /// either way; an added skill's head reads every token (see [`ProgressOutput`]).
    pub reads: HeadInput,
}

impl ActionHead {
    pub fn new(p: nn::Path, cfg: &ModelConfig) -> ActionHead {
        ActionHead {
            pool: AttentionPool::new(&p / "pool", cfg.dim, cfg.heads),
            hidden: nn::linear(
                &p / "hidden",
                cfg.dim,
                cfg.head_hidden(),
                Default::default(),
            ),
            out: nn::linear(
                &p / "out",
                cfg.head_hidden(),
                cfg.chunk_len * cfg.action_dim,
                Default::default(),
            ),
            chunk_len: cfg.chunk_len,
            action_dim: cfg.action_dim,
            reads: HeadInput::Readouts,
        }
    }

    /// What the head reads (readouts or every token, see [`ActionHead::reads`]) →
    /// normalised action chunk.
    pub fn forward(&self, input: &Tensor) -> Tensor {
        let b = input.size()[0];
        let h = self.hidden.forward(&self.pool.forward(input)).gelu("none");
        self.out
            .forward(&h)
            .view([b, self.chunk_len, self.action_dim])
    }
}

/// The progress head: attention pooling, then one output in [0, 1] per skill.
#[derive(Debug)]
pub struct ProgressHead {
    pub(crate) pool: AttentionPool,
    pub(crate) out: nn::Linear,
}

impl ProgressHead {
    pub fn new(p: nn::Path, cfg: &ModelConfig, skills: i64) -> ProgressHead {
        ProgressHead {
            pool: AttentionPool::new(&p / "pool", cfg.dim, cfg.heads),
            out: nn::linear(&p / "out", cfg.dim, skills, Default::default()),
        }
    }

    /// Readouts → progress `[B, N]`.
    pub fn forward(&self, readouts: &Tensor) -> Tensor {
        self.out.forward(&self.pool.forward(readouts)).sigmoid()
    }
}

/// One skill's own progress output, for a skill added to a trained model (`must expand`):
/// its own attention pool over every output token of the frozen backbone (not only the
/// readouts), a hidden layer, and one output in [0, 1]. Nothing it has is shared, so adding
/// or training it leaves every other skill's progress as it was, bit for bit.
///
/// Why every token: the readouts were shaped for the skills trained with them. Read from
/// them alone, the added skill's progress fell below θ in 9% of the next skill's frames,
/// and ProGSS took the finished skill up again (docs/experiments.md, "Adding a skill on a frozen backbone"); the observation
/// tokens still carry what the readouts dropped, such as where the object lies in the tote.
#[derive(Debug)]
pub struct ProgressOutput {
    pub(crate) pool: AttentionPool,
    pub(crate) hidden: nn::Linear,
    pub(crate) out: nn::Linear,
}

impl ProgressOutput {
    pub fn new(p: nn::Path, cfg: &ModelConfig) -> ProgressOutput {
        ProgressOutput {
            pool: AttentionPool::new(&p / "pool", cfg.dim, cfg.heads),
            hidden: nn::linear(
                &p / "hidden",
                cfg.dim,
                cfg.head_hidden(),
                Default::default(),
            ),
            out: nn::linear(&p / "out", cfg.head_hidden(), 1, Default::default()),
        }
    }

    /// Every output token `[B, T, D]` → this skill's progress `[B, 1]`.
    pub fn forward(&self, tokens: &Tensor) -> Tensor {
        self.logits(tokens).sigmoid()
    }

    /// The same before the sigmoid.
    pub fn logits(&self, tokens: &Tensor) -> Tensor {
        let h = self.hidden.forward(&self.pool.forward(tokens)).gelu("none");
        self.out.forward(&h)
    }
}

impl ProgressHead {
    /// The pooled token the outputs read, `[B, D]` (frozen when one row is fine-tuned).
    pub fn pooled(&self, readouts: &Tensor) -> Tensor {
        self.pool.forward(readouts)
    }

    /// The shared output layer: one row per skill trained with the backbone.
    pub fn out_layer(&self) -> &nn::Linear {
        &self.out
    }
}

/// A part of the model with its own parameters.
pub struct Part<M> {
    pub vs: nn::VarStore,
    pub module: M,
}

impl<M> Part<M> {
    fn new(device: Device, build: impl FnOnce(nn::Path) -> M) -> Part<M> {
        let vs = nn::VarStore::new(device);
        let module = build(vs.root());
        Part { vs, module }
    }
}

/// The whole model.
pub struct Model {
    pub config: ModelConfig,
    pub kind: PolicyKind,
    /// Skills in progress-head order (for a MuST model, also one head each).
    pub skills: Vec<String>,
    pub backbone: Part<Backbone>,
    pub progress: Option<Part<ProgressHead>>,
    /// Progress outputs of their own, for the skills added after the backbone was trained
    /// (`must expand`), in `skills` order after the shared head's skills.
    pub progress_outputs: Vec<(String, Part<ProgressOutput>)>,
    /// Progress outputs of their own read in place of the shared head's rows of skills
    /// trained with the backbone (`must finetune --own-progress`); those rows stay as they
    /// were trained, unread.
    pub progress_overrides: Vec<(String, Part<ProgressOutput>)>,
    /// Action heads by name, in `skills` order (`all` for a single-head model).
    pub heads: Vec<(String, Part<ActionHead>)>,
}

/// Everything one forward pass gives.
pub struct Outputs {
    /// `[B, N]`, absent for a single-head model.
    pub progress: Option<Tensor>,
    /// One normalised chunk `[B, H, A]` per head, in head order.
    pub chunks: Vec<Tensor>,
}

impl Model {
    /// A freshly initialised model. `tch::manual_seed` before this fixes the weights.
    pub fn new(
        config: ModelConfig,
        kind: PolicyKind,
        skills: Vec<String>,
        device: Device,
    ) -> Model {
        let backbone = Part::new(device, |p| Backbone::new(p, &config));
        let (progress, head_names) = match kind {
            PolicyKind::Must => (
                Some(Part::new(device, |p| {
                    ProgressHead::new(p, &config, skills.len() as i64)
                })),
                skills.clone(),
            ),
            PolicyKind::SingleHead => (None, vec![SINGLE_HEAD.to_string()]),
        };
        let heads = head_names
            .into_iter()
            .map(|n| {
                let part = Part::new(device, |p| ActionHead::new(p, &config));
                (n, part)
            })
            .collect();
        Model {
            config,
            kind,
            skills,
            backbone,
            progress,
            progress_outputs: Vec::new(),
            progress_overrides: Vec::new(),
            heads,
        }
    }

    /// A MuST model whose shared progress head covers `shared` and whose `own` skills (added
    /// later) have progress outputs of their own: the layout of an expanded checkpoint.
    pub fn with_own_progress(
        config: ModelConfig,
        shared: Vec<String>,
        own: &[String],
        device: Device,
    ) -> Model {
        let mut model = Model::new(config, PolicyKind::Must, shared, device);
        for name in own {
            model.add_skill(name);
        }
        model
    }

    /// Add a skill to a MuST model: a fresh action head and a progress output of its own,
    /// appended after every existing skill. Nothing that exists changes. `tch::manual_seed`
    /// before this fixes the new weights.
    pub fn add_skill(&mut self, name: &str) {
        assert_eq!(
            self.kind,
            PolicyKind::Must,
            "only a MuST model has skills to add"
        );
        let device = self.device();
        let config = &self.config;
        let mut head = Part::new(device, |p| ActionHead::new(p, config));
        head.module.reads = HeadInput::Tokens;
        let progress = Part::new(device, |p| ProgressOutput::new(p, config));
        self.skills.push(name.to_string());
        self.heads.push((name.to_string(), head));
        self.progress_outputs.push((name.to_string(), progress));
    }

    /// Give a skill of the shared progress head a progress output of its own (every token,
    /// as an added skill's), read in place of its shared row from now on. Nothing that
    /// exists changes. `tch::manual_seed` before this fixes the new weights.
    pub fn add_progress_override(&mut self, name: &str) {
        let shared = self.skills.len() - self.progress_outputs.len();
        assert!(
            self.progress.is_some() && self.skills[..shared].iter().any(|s| s == name),
            "only a skill of the shared progress head can have its row overridden"
        );
        assert!(
            self.override_index(name).is_none(),
            "`{name}` already has a progress output of its own"
        );
        let device = self.device();
        let config = &self.config;
        let progress = Part::new(device, |p| ProgressOutput::new(p, config));
        self.progress_overrides.push((name.to_string(), progress));
    }

    /// Index into `progress_overrides` of a shared skill's own progress output, if any.
    pub fn override_index(&self, name: &str) -> Option<usize> {
        self.progress_overrides.iter().position(|(n, _)| n == name)
    }

    /// Replace a skill's action head with a freshly initialised one reading every token
    /// (`expand --force`).
    pub fn reset_head(&mut self, index: usize) {
        let device = self.device();
        let config = &self.config;
        self.heads[index].1 = Part::new(device, |p| ActionHead::new(p, config));
        self.heads[index].1.module.reads = HeadInput::Tokens;
    }

    /// What head `index` reads, taken from `tokens` (every output token).
    pub fn head_input(&self, index: usize, tokens: &Tensor) -> Tensor {
        match self.heads[index].1.module.reads {
            HeadInput::Tokens => tokens.shallow_clone(),
            HeadInput::Readouts => self.backbone.module.readouts_of(tokens),
        }
    }

    /// Index into `progress_outputs` of a skill's own progress output, if it has one.
    pub fn own_progress_index(&self, name: &str) -> Option<usize> {
        self.progress_outputs.iter().position(|(n, _)| n == name)
    }

    /// Progress `[B, N]` in `skills` order from the backbone's output tokens: the shared
    /// head's outputs (read from the readouts), then each own output (absent for a
    /// single-head model).
    pub fn progress_from(&self, tokens: &Tensor) -> Option<Tensor> {
        self.progress_upto(tokens, self.skills.len())
    }

    /// [`progress_from`](Self::progress_from)'s first `columns` columns at least (the shared
    /// head's, then as many own outputs as it takes): the same numbers, without computing
    /// the own outputs of skills a task does not run.
    pub fn progress_upto(&self, tokens: &Tensor, columns: usize) -> Option<Tensor> {
        let readouts = self.backbone.module.readouts_of(tokens);
        let mut shared = self.progress.as_ref()?.module.forward(&readouts);
        if !self.progress_overrides.is_empty() {
            let mut columns: Vec<Tensor> = (0..shared.size()[1])
                .map(|i| shared.narrow(1, i, 1))
                .collect();
            for (name, p) in &self.progress_overrides {
                let i = self
                    .skills
                    .iter()
                    .position(|s| s == name)
                    .expect("an override names a skill");
                columns[i] = p.module.forward(tokens);
            }
            shared = Tensor::cat(&columns, 1);
        }
        let own = columns.saturating_sub(shared.size()[1] as usize);
        if own == 0 {
            return Some(shared);
        }
        let mut parts = vec![shared];
        parts.extend(
            self.progress_outputs
                .iter()
                .take(own)
                .map(|(_, p)| p.module.forward(tokens)),
        );
        Some(Tensor::cat(&parts, 1))
    }

    /// Head `index`'s normalised chunks `[B, H, A]` from the backbone's output tokens.
    pub fn head_chunk(&self, index: usize, tokens: &Tensor) -> Tensor {
        self.heads[index]
            .1
            .module
            .forward(&self.head_input(index, tokens))
    }

    pub fn device(&self) -> Device {
        self.backbone.vs.device()
    }

    pub fn head_index(&self, name: &str) -> Option<usize> {
        self.heads.iter().position(|(n, _)| n == name)
    }

    /// Backbone, progress head and every action head.
    pub fn forward_all(&self, obs: &Observation) -> Outputs {
        let tokens = self.backbone.module.forward_tokens(obs);
        let r = self.backbone.module.readouts_of(&tokens);
        Outputs {
            progress: self.progress_from(&tokens),
            chunks: self
                .heads
                .iter()
                .map(|(_, h)| match h.module.reads {
                    HeadInput::Readouts => h.module.forward(&r),
                    HeadInput::Tokens => h.module.forward(&tokens),
                })
                .collect(),
        }
    }

    /// A model of the same layout holding copies of these weights (not shared with them):
    /// a data-parallel training worker's own model.
    pub fn replica(&self) -> Model {
        let device = self.device();
        let own: Vec<String> = self
            .progress_outputs
            .iter()
            .map(|(n, _)| n.clone())
            .collect();
        let mut copy = match self.kind {
            PolicyKind::Must => {
                let shared = self.skills[..self.skills.len() - own.len()].to_vec();
                Model::with_own_progress(self.config.clone(), shared, &own, device)
            }
            PolicyKind::SingleHead => {
                Model::new(self.config.clone(), self.kind, self.skills.clone(), device)
            }
        };
        for (name, _) in &self.progress_overrides {
            copy.add_progress_override(name);
        }
        copy.backbone.module.pick_stem.channels_last = self.backbone.module.pick_stem.channels_last;
        copy.backbone.module.pack_stem.channels_last = self.backbone.module.pack_stem.channels_last;
        for ((_, mine), (_, theirs)) in copy.heads.iter_mut().zip(&self.heads) {
            mine.module.reads = theirs.module.reads;
        }
        let sources = self.named_parts();
        for ((name, dst), (_, src)) in copy.named_parts_mut().into_iter().zip(sources) {
            dst.copy(src)
                .unwrap_or_else(|e| panic!("a replica's {name} has another layout: {e}"));
        }
        copy
    }

    /// [`named_parts`](Self::named_parts), each store mutable.
    pub fn named_parts_mut(&mut self) -> Vec<(String, &mut nn::VarStore)> {
        let mut v = vec![("backbone".to_string(), &mut self.backbone.vs)];
        if let Some(p) = &mut self.progress {
            v.push(("progress".to_string(), &mut p.vs));
        }
        for (n, p) in self
            .progress_outputs
            .iter_mut()
            .chain(self.progress_overrides.iter_mut())
        {
            v.push((format!("progress/{n}"), &mut p.vs));
        }
        for (n, h) in &mut self.heads {
            v.push((format!("heads/{n}"), &mut h.vs));
        }
        v
    }

    /// Every variable of every part, with its part prefix, e.g. `heads/pick:out.weight`.
    pub fn named_parts(&self) -> Vec<(String, &nn::VarStore)> {
        let mut v = vec![("backbone".to_string(), &self.backbone.vs)];
        if let Some(p) = &self.progress {
            v.push(("progress".to_string(), &p.vs));
        }
        for (n, p) in self.progress_outputs.iter().chain(&self.progress_overrides) {
            v.push((format!("progress/{n}"), &p.vs));
        }
        for (n, h) in &self.heads {
            v.push((format!("heads/{n}"), &h.vs));
        }
        v
    }
}

/// Number of parameters in a store.
pub fn parameter_count(vs: &nn::VarStore) -> i64 {
    vs.trainable_variables()
        .iter()
        .map(|t| t.numel() as i64)
        .sum()
}
