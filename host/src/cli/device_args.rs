//! `--device`, shared by every command that runs the model.

use tch::Device;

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

pub fn resolve(choice: DeviceChoice) -> anyhow::Result<Device> {
    match choice {
        DeviceChoice::Auto => Ok(Device::cuda_if_available()),
        DeviceChoice::Cpu => Ok(Device::Cpu),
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

/// How a device is named in output and reports: `cpu` or `cuda:N`.
pub fn device_name(device: Device) -> String {
    match device {
        Device::Cpu => "cpu".into(),
        Device::Cuda(i) => format!("cuda:{i}"),
        other => format!("{other:?}").to_lowercase(),
    }
}
