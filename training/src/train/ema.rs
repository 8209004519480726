//! An exponential moving average of the weights, the model a run ships.
//!
//! Why: the last optimiser step leaves the weights wherever the last few noisy batches threw
//! them, and the closed loop pays for that noise in millimetres at the wall. The average over
//! the last thousand or so steps sits nearer the middle of where training wandered. The raw
//! weights keep training; the average only watches them.

use backbone::Model;
use tch::Tensor;

/// Shadow copies of every parameter of a model, by part and name.
pub struct Ema {
    decay: f64,
    updates: u64,
    /// `(the parameter, its average)`, in a fixed order over the model's parts.
    pairs: Vec<(Tensor, Tensor)>,
}

/// Every parameter of `model` with its part-qualified name, in a stable order.
fn parameters(model: &Model) -> Vec<(String, Tensor)> {
    let mut stores = vec![("backbone".to_string(), &model.backbone.vs)];
    if let Some(p) = &model.progress {
        stores.push(("progress".to_string(), &p.vs));
    }
    for (name, h) in &model.heads {
        stores.push((format!("heads.{name}"), &h.vs));
    }
    let mut out = Vec::new();
    for (part, vs) in stores {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        out.extend(vars.into_iter().map(|(n, t)| (format!("{part}/{n}"), t)));
    }
    out
}

impl Ema {
    /// An average that starts at `model`'s weights, or at `start`'s where given (a resumed
    /// run's saved average, which must have the same parameters).
    pub fn new(model: &Model, decay: f64, updates: u64, start: Option<&Model>) -> Self {
        let from = start.map(parameters);
        let pairs = parameters(model)
            .into_iter()
            .enumerate()
            .map(|(i, (name, var))| {
                let init = match &from {
                    Some(f) => {
                        assert_eq!(f[i].0, name, "the saved average has other parameters");
                        &f[i].1
                    }
                    None => &var,
                };
                let shadow = init.detach().copy();
                (var, shadow)
            })
            .collect();
        Ema {
            decay,
            updates,
            pairs,
        }
    }

    /// Fold the current weights in. Early on the decay is smaller, so that the average is
    /// not dominated by the random initialisation.
    pub fn update(&mut self) {
        let n = self.updates as f64;
        let d = self.decay.min((1.0 + n) / (10.0 + n));
        tch::no_grad(|| {
            for (var, shadow) in &mut self.pairs {
                let _ = shadow.lerp_(&*var, 1.0 - d);
            }
        });
        self.updates += 1;
    }

    /// Exchange the model's weights with the average (twice is a no-op): to save or
    /// evaluate the average, then to carry on training the raw weights.
    pub fn swap(&mut self) {
        tch::no_grad(|| {
            for (var, shadow) in &mut self.pairs {
                let raw = var.copy();
                var.copy_(shadow);
                shadow.copy_(&raw);
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use backbone::{ModelConfig, PolicyKind};
    use tch::Device;

    fn first_weight(model: &Model) -> f64 {
        parameters(model)[0].1.flatten(0, -1).double_value(&[0])
    }

    #[test]
    fn the_average_trails_the_weights_and_swaps_back() {
        let model = Model::new(
            ModelConfig::small(),
            PolicyKind::Must,
            vec!["a".into()],
            Device::Cpu,
        );
        let mut ema = Ema::new(&model, 0.5, 100, None);
        let w0 = first_weight(&model);
        tch::no_grad(|| {
            let _ = parameters(&model)[0].1.g_add_scalar_(1.0);
        });
        ema.update();
        // Halfway between the old and the new weight.
        ema.swap();
        assert!((first_weight(&model) - (w0 + 0.5)).abs() < 1e-5);
        ema.swap();
        assert!((first_weight(&model) - (w0 + 1.0)).abs() < 1e-5);
    }
}
