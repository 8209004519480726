//! The MuST model in tch (libtorch): tokenizers, transformer, skill heads, progress head.
//!
//! Today this crate holds the pieces the rest of the workspace already relies on: the
//! libtorch link itself and the device/thread set-up. The model follows (see DESIGN.md).

use tch::{Device, Kind, Tensor};

/// Set libtorch's intra-op threads to the machine's cores (tch defaults to all of libtorch's
/// own guess, which oversubscribes small machines).
pub fn init_threads() -> usize {
    let n = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    tch::set_num_threads(n as i32);
    n
}

/// The device models run on: CUDA when libtorch sees a GPU, else the CPU.
pub fn default_device() -> Device {
    Device::cuda_if_available()
}

/// A one-line description of the linked libtorch, for `must --version`-style reports.
pub fn libtorch_summary() -> String {
    let t = Tensor::ones([2, 2], (Kind::Float, Device::Cpu));
    let ok = t.matmul(&t).sum(Kind::Float).double_value(&[]) == 8.0;
    format!(
        "libtorch linked (cpu matmul {}), cuda available: {}",
        if ok { "ok" } else { "WRONG" },
        tch::Cuda::is_available()
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn libtorch_runs_a_tensor_op() {
        let a = Tensor::from_slice(&[1.0f32, 2.0, 3.0, 4.0]).reshape([2, 2]);
        let b = a.matmul(&a.transpose(0, 1));
        let v: Vec<f32> = b.flatten(0, -1).try_into().unwrap();
        assert_eq!(v, vec![5.0, 11.0, 11.0, 25.0]);
    }

    #[test]
    fn autograd_lowers_a_loss() {
        let w = Tensor::zeros([1], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let mut opt_w = w.shallow_clone();
        let loss = |w: &Tensor| (w - 3.0).square().sum(Kind::Float);
        let before = loss(&w).double_value(&[]);
        for _ in 0..10 {
            let l = loss(&opt_w);
            l.backward();
            tch::no_grad(|| {
                let g = opt_w.grad();
                let _ = opt_w.f_sub_(&(g * 0.1)).unwrap();
                opt_w.grad().zero_();
            });
        }
        assert!(loss(&opt_w).double_value(&[]) < before);
    }
}
