//! `--device`, shared by every command that runs the model.

use crate::device::Device;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DeviceChoice {
    /// CUDA when libtorch sees a GPU, else the CPU.
    Auto,
    Cpu,
    /// The first CUDA device; an error where libtorch sees none.
    Cuda,
}

#[derive(Debug, Clone, clap::Args)]
pub struct DeviceArgs {
    /// Where the model runs. The device used is printed and recorded in reports.
    #[arg(long, value_enum, default_value_t = DeviceChoice::Auto)]
    pub device: DeviceChoice,
}

impl DeviceArgs {
    pub fn resolve(&self) -> anyhow::Result<Device> {
        resolve(self.device)
    }
}

#[cfg(feature = "train")]
pub fn resolve(choice: DeviceChoice) -> anyhow::Result<Device> {
    match choice {
        DeviceChoice::Auto if tch::Cuda::is_available() => Ok(Device::Cuda(0)),
        DeviceChoice::Auto | DeviceChoice::Cpu => Ok(Device::Cpu),
        DeviceChoice::Cuda if tch::Cuda::is_available() => Ok(Device::Cuda(0)),
        DeviceChoice::Cuda => anyhow::bail!(
            "--device cuda: libtorch sees no CUDA device here (this libtorch build is {})",
            if tch::utils::has_cuda() {
                "CUDA-enabled"
            } else {
                "CPU-only"
            }
        ),
    }
}

/// A build without libtorch runs on the CPU alone.
#[cfg(not(feature = "train"))]
pub fn resolve(choice: DeviceChoice) -> anyhow::Result<Device> {
    match choice {
        DeviceChoice::Auto | DeviceChoice::Cpu => Ok(Device::Cpu),
        DeviceChoice::Cuda => anyhow::bail!(
            "--device cuda: this build of must has no libtorch (it was built without the `train` feature); build it with `--features train` to run on a GPU"
        ),
    }
}
