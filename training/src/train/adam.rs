//! Adam (Kingma & Ba) over a model part's variables, with its moments held here rather
//! than inside libtorch.
//!
//! Why not `tch::nn::Adam`: its state lives in a C++ `torch::optim::Adam` that tch cannot
//! read or write, so a resumed run restarted its moments from zero and drifted from the run
//! it continued. These moments are plain tensors: a checkpoint saves them
//! ([`Adam::state`]) and a resume loads them ([`Adam::load_state`]), and the resumed run is
//! the uninterrupted one bit for bit.
//!
//! The update is libtorch's (β₁ = 0.9, β₂ = 0.999, ε = 1e-8, no weight decay, no
//! AMSGrad; per-variable step counts and bias corrections), written with the element-wise
//! operations tch exposes, so it rounds a little differently from the fused C++ one.

use std::collections::HashMap;
use std::path::Path;

use tch::{Kind, Tensor, nn};

const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const EPS: f64 = 1e-8;

/// One trained variable and its moments (created on its first update).
struct Slot {
    name: String,
    param: Tensor,
    moments: Option<Moments>,
}

struct Moments {
    exp_avg: Tensor,
    exp_avg_sq: Tensor,
    /// Updates this variable has had: its bias corrections.
    step: i64,
}

/// Adam over the trainable variables of one [`nn::VarStore`], in name order.
pub struct Adam {
    slots: Vec<Slot>,
}

impl Adam {
    pub fn new(vs: &nn::VarStore) -> Adam {
        let mut vars: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .filter(|(_, t)| t.requires_grad())
            .collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        Adam {
            slots: vars
                .into_iter()
                .map(|(name, param)| Slot {
                    name,
                    param,
                    moments: None,
                })
                .collect(),
        }
    }

    /// Zero the gradients in place (the next backward pass adds to them).
    pub fn zero_grad(&mut self) {
        for s in &mut self.slots {
            s.param.zero_grad();
        }
    }

    /// One update at learning rate `lr` of every variable that has a gradient; one without
    /// (no backward pass has reached it yet) is left as it is, its step count too.
    pub fn step(&mut self, lr: f64) {
        tch::no_grad(|| {
            for s in &mut self.slots {
                let grad = s.param.grad();
                if !grad.defined() {
                    continue;
                }
                let m = s.moments.get_or_insert_with(|| Moments {
                    exp_avg: s.param.zeros_like(),
                    exp_avg_sq: s.param.zeros_like(),
                    step: 0,
                });
                m.step += 1;
                let bias1 = 1.0 - BETA1.powi(m.step as i32);
                let bias2 = 1.0 - BETA2.powi(m.step as i32);
                // m ← β₁m + (1 − β₁)g, v ← β₂v + (1 − β₂)g²
                let _ = m.exp_avg.lerp_(&grad, 1.0 - BETA1);
                let _ = m.exp_avg_sq.lerp_(&(&grad * &grad), 1.0 - BETA2);
                // p ← p − lr/bias1 · m / (√v/√bias2 + ε), the divisor scaled by −bias1/lr
                // so that one addcdiv applies it.
                let step_size = lr / bias1;
                if step_size == 0.0 {
                    continue;
                }
                let mut denom = m.exp_avg_sq.sqrt();
                let _ = denom.g_mul_scalar_(-1.0 / (bias2.sqrt() * step_size));
                let _ = denom.g_add_scalar_(-EPS / step_size);
                let _ = s.param.addcdiv_(&m.exp_avg, &denom);
            }
        });
    }

    /// The moments and step counts, named `{prefix}{variable}.exp_avg`, `.exp_avg_sq` and
    /// `.step`, for a checkpoint.
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for s in &self.slots {
            if let Some(m) = &s.moments {
                let name = format!("{prefix}{}", s.name);
                out.push((format!("{name}.exp_avg"), m.exp_avg.shallow_clone()));
                out.push((format!("{name}.exp_avg_sq"), m.exp_avg_sq.shallow_clone()));
                out.push((format!("{name}.step"), Tensor::from_slice(&[m.step])));
            }
        }
        out
    }

    /// Take up the moments [`state`](Adam::state) saved under `prefix`; `file` names where
    /// they came from in an error. A variable with no saved moments starts afresh, as it did
    /// in the saved run (it had not been updated yet).
    pub fn load_state(
        &mut self,
        saved: &HashMap<String, Tensor>,
        prefix: &str,
        file: &Path,
    ) -> anyhow::Result<()> {
        for s in &mut self.slots {
            let name = format!("{prefix}{}", s.name);
            let get = |what: &str| saved.get(&format!("{name}.{what}"));
            let (Some(exp_avg), Some(exp_avg_sq), Some(step)) =
                (get("exp_avg"), get("exp_avg_sq"), get("step"))
            else {
                s.moments = None;
                continue;
            };
            let size = s.param.size();
            for (what, t) in [("exp_avg", exp_avg), ("exp_avg_sq", exp_avg_sq)] {
                if t.size() != size || t.kind() != s.param.kind() {
                    anyhow::bail!(
                        "{}: {name}.{what} is {:?} {:?}, the variable is {:?} {:?}",
                        file.display(),
                        t.kind(),
                        t.size(),
                        s.param.kind(),
                        size
                    );
                }
            }
            let step = match (step.kind(), step.numel()) {
                (Kind::Int64, 1) => step.int64_value(&[0]),
                _ => anyhow::bail!("{}: {name}.step is not one integer", file.display()),
            };
            if step < 1 {
                anyhow::bail!(
                    "{}: {name}.step is {step}, not a step count",
                    file.display()
                );
            }
            let device = s.param.device();
            s.moments = Some(Moments {
                exp_avg: exp_avg.to_device(device).copy(),
                exp_avg_sq: exp_avg_sq.to_device(device).copy(),
                step,
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::{Module, OptimizerConfig};

    fn store(seed: i64) -> (nn::VarStore, nn::Linear) {
        tch::manual_seed(seed);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let lin = nn::linear(vs.root() / "lin", 6, 3, Default::default());
        (vs, lin)
    }

    fn loss(lin: &nn::Linear, i: i64) -> Tensor {
        tch::manual_seed(100 + i);
        let x = Tensor::randn([16, 6], (Kind::Float, tch::Device::Cpu));
        let y = Tensor::randn([16, 3], (Kind::Float, tch::Device::Cpu));
        (lin.forward(&x) - y).abs().mean(Kind::Float)
    }

    #[test]
    fn updates_as_libtorch_adam_does() {
        let (ours_vs, ours_lin) = store(3);
        let (theirs_vs, theirs_lin) = store(3);
        let mut ours = Adam::new(&ours_vs);
        let mut theirs = nn::Adam::default().build(&theirs_vs, 1e-2).unwrap();
        for i in 0..20 {
            let lr = 1e-2 / (1.0 + i as f64);
            ours.zero_grad();
            loss(&ours_lin, i).backward();
            ours.step(lr);
            theirs.zero_grad();
            loss(&theirs_lin, i).backward();
            theirs.set_lr(lr);
            theirs.step();
        }
        for (a, b) in [
            (&ours_lin.ws, &theirs_lin.ws),
            (
                ours_lin.bs.as_ref().unwrap(),
                theirs_lin.bs.as_ref().unwrap(),
            ),
        ] {
            let diff = (a - b).abs().max().double_value(&[]);
            assert!(diff < 1e-5, "ours and libtorch's differ by {diff}");
        }
        assert!(!ours_lin.ws.allclose(&store(3).1.ws, 1e-4, 1e-4, false));
    }

    #[test]
    fn a_resumed_optimiser_continues_bit_for_bit() {
        let (vs, lin) = store(5);
        let mut whole = Adam::new(&vs);
        let (cut_vs, cut_lin) = store(5);
        let mut cut = Adam::new(&cut_vs);
        for i in 0..6 {
            for (opt, lin) in [(&mut whole, &lin), (&mut cut, &cut_lin)] {
                opt.zero_grad();
                loss(lin, i).backward();
                opt.step(1e-2);
            }
        }
        // The cut run's state, saved and taken up by a fresh optimiser.
        let saved: HashMap<String, Tensor> = cut.state("p/").into_iter().collect();
        assert_eq!(saved.len(), 6);
        let mut resumed = Adam::new(&cut_vs);
        resumed
            .load_state(&saved, "p/", Path::new("state"))
            .unwrap();
        for i in 6..12 {
            for (opt, lin) in [(&mut whole, &lin), (&mut resumed, &cut_lin)] {
                opt.zero_grad();
                loss(lin, i).backward();
                opt.step(1e-2);
            }
        }
        assert!(
            lin.ws.equal(&cut_lin.ws)
                && lin.bs.as_ref().unwrap().equal(cut_lin.bs.as_ref().unwrap())
        );
        // Restarted moments (what a resume did before) take another path.
        let (fresh_vs, fresh_lin) = store(5);
        let mut a = Adam::new(&fresh_vs);
        for i in 0..12 {
            if i == 6 {
                a = Adam::new(&fresh_vs);
            }
            a.zero_grad();
            loss(&fresh_lin, i).backward();
            a.step(1e-2);
        }
        assert!(!fresh_lin.ws.equal(&lin.ws));
    }

    #[test]
    fn saved_state_of_another_shape_is_refused_naming_the_variable() {
        let (vs, lin) = store(1);
        let mut opt = Adam::new(&vs);
        opt.zero_grad();
        loss(&lin, 0).backward();
        opt.step(1e-3);
        let mut saved: HashMap<String, Tensor> = opt.state("").into_iter().collect();
        saved.insert(
            "lin.weight.exp_avg".into(),
            Tensor::zeros([2], (Kind::Float, tch::Device::Cpu)),
        );
        let e = Adam::new(&vs)
            .load_state(&saved, "", Path::new("opt.safetensors"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("opt.safetensors") && e.contains("lin.weight.exp_avg"),
            "{e}"
        );
    }
}
