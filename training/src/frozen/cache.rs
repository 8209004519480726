//! The frozen backbone's outputs for every training frame, computed once.
//!
//! With the backbone frozen, a frame's readout tokens never change, so expansion and
//! fine-tuning run the backbone over each frame once and train the new parts from this
//! cache: each step then costs a head's forward and backward pass, not the backbone's.

use backbone::Model;
use tch::{Kind, Tensor};

use crate::train::{GoalDraw, Samples, observation};

/// Frames per backbone pass while filling the cache.
const CACHE_BATCH: i64 = 256;

/// The backbone's output tokens for every sample: the readouts `[S, R, D]` (what action
/// heads read; a view of `tokens` when those are kept), every token `[S, T, D]` when a part
/// that reads them is trained, and the shared progress head's pooled token `[S, D]` (what a
/// fine-tuned row of it reads).
pub struct FeatureCache {
    pub readouts: Tensor,
    pub tokens: Option<Tensor>,
    pub pooled: Option<Tensor>,
}

impl FeatureCache {
    /// Run the frozen backbone (and the shared progress pool) over every sample.
    /// `with_tokens`: keep every token, not only the readouts (about 15 kB a frame).
    pub fn build(
        model: &Model,
        samples: &Samples,
        with_tokens: bool,
        mut tick: impl FnMut(i64),
    ) -> FeatureCache {
        let device = model.device();
        let n = samples.proprio.size()[0];
        let mut readouts = Vec::new();
        let mut tokens = Vec::new();
        let mut pooled = Vec::new();
        tch::no_grad(|| {
            let mut start = 0;
            while start < n {
                let len = CACHE_BATCH.min(n - start);
                let idx = Tensor::arange_start(start, start + len, (Kind::Int64, tch::Device::Cpu));
                // A model that takes goal images sees each frame's goal one way, drawn
                // once per frame: half the cache as images, half as instructions.
                let draw = model.config.goal_image.then_some(GoalDraw {
                    seed: 0,
                    step: 0,
                    rate: 0.5,
                });
                let obs = observation(samples, &idx, tch::Device::Cpu, draw).to_device(device);
                let t = model.backbone.module.forward_tokens(&obs);
                let r = model.backbone.module.readouts_of(&t);
                if let Some(p) = &model.progress {
                    pooled.push(p.module.pooled(&r));
                }
                // With every token kept, the readouts are a view of them (below).
                if with_tokens {
                    tokens.push(t);
                } else {
                    readouts.push(r.contiguous());
                }
                start += len;
                tick(start);
            }
        });
        let tokens = (!tokens.is_empty()).then(|| Tensor::cat(&tokens, 0));
        let readouts = match &tokens {
            Some(t) => model.backbone.module.readouts_of(t),
            None => Tensor::cat(&readouts, 0).to_kind(Kind::Float),
        };
        FeatureCache {
            readouts,
            tokens,
            pooled: (!pooled.is_empty()).then(|| Tensor::cat(&pooled, 0)),
        }
    }

    pub fn len(&self) -> i64 {
        self.readouts.size()[0]
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}
