//! Where a model runs: the CPU, or (in a build with the `train` feature, through libtorch) a
//! CUDA device.

/// A device a model can run on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Device {
    Cpu,
    Cuda(usize),
}

impl Device {
    /// How the device is named in output and reports: `cpu` or `cuda:N`.
    pub fn name(self) -> String {
        match self {
            Device::Cpu => "cpu".into(),
            Device::Cuda(i) => format!("cuda:{i}"),
        }
    }

    /// The same device as tch names it.
    #[cfg(feature = "libtorch")]
    pub fn tch(self) -> tch::Device {
        match self {
            Device::Cpu => tch::Device::Cpu,
            Device::Cuda(i) => tch::Device::Cuda(i),
        }
    }
}

/// Give libtorch the machine's cores as its intra-op threads (its own default can
/// oversubscribe a small machine); nothing to do in a build without libtorch.
pub fn init_threads() {
    #[cfg(feature = "libtorch")]
    backbone::init_threads();
}

/// Run `f` with libtorch held to one intra-op thread, on a thread that shares a core with
/// other forward passes; the plain-Rust engine is single-threaded anyway.
pub fn with_one_libtorch_thread<T>(f: impl FnOnce() -> T) -> T {
    #[cfg(feature = "libtorch")]
    tch::set_num_threads(1);
    f()
}

/// libtorch's intra-op threads now, to restore after [`with_one_libtorch_thread`] (whose
/// setting is per process for libtorch's pool).
pub struct LibtorchThreads(#[allow(dead_code)] i32);

impl LibtorchThreads {
    pub fn save() -> LibtorchThreads {
        #[cfg(feature = "libtorch")]
        return LibtorchThreads(tch::get_num_threads());
        #[cfg(not(feature = "libtorch"))]
        LibtorchThreads(1)
    }

    pub fn restore(self) {
        #[cfg(feature = "libtorch")]
        tch::set_num_threads(self.0);
    }
}
