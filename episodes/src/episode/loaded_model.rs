//! A trained model as the closed loop runs it: its `model.toml` and the engine that computes
//! its passes, plain Rust on a CPU or (in a build with the `train` feature) libtorch.

use std::path::Path;

use engine::{ModelConfig, ModelFile, NativeModel, PolicyKind};

use crate::device::Device;

/// What computes a closed loop's inferences (`--inference`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Engine {
    /// Plain Rust on the CPU, libtorch on a GPU.
    Auto,
    /// Plain Rust (the `engine` crate), CPU only.
    Native,
    /// libtorch, through tch (a build with the `train` feature).
    Libtorch,
}

impl Engine {
    /// The engine `self` comes to for a model on `device`, as reports name it.
    pub fn resolve(self, device: Device) -> anyhow::Result<Engine> {
        let resolved = match (self, device) {
            (Engine::Auto, Device::Cpu) => Engine::Native,
            (Engine::Auto, _) => Engine::Libtorch,
            (Engine::Native, Device::Cpu) | (Engine::Libtorch, _) => self,
            (Engine::Native, d) => anyhow::bail!(
                "--inference native runs on the CPU only, and the model is on {}; use --inference libtorch or --device cpu",
                d.name()
            ),
        };
        if resolved == Engine::Libtorch && !cfg!(feature = "libtorch") {
            anyhow::bail!(
                "--inference libtorch: this build of must has no libtorch (it was built without the `train` feature); use --inference native, or build it with `--features train`"
            );
        }
        Ok(resolved)
    }

    pub fn name(self) -> &'static str {
        match self {
            Engine::Auto => "auto",
            Engine::Native => "native",
            Engine::Libtorch => "libtorch",
        }
    }
}

/// The network that computes a loaded model's passes.
pub enum Net {
    Native(NativeModel),
    #[cfg(feature = "libtorch")]
    Libtorch(backbone::Model),
}

/// A model folder loaded for the closed loop.
pub struct LoadedModel {
    pub file: ModelFile,
    pub kind: PolicyKind,
    pub config: ModelConfig,
    /// Skills in progress-head order.
    pub skills: Vec<String>,
    /// Action heads in order: one per skill of a MuST model, [`SINGLE_HEAD`](engine::SINGLE_HEAD) for a
    /// single-head one.
    pub heads: Vec<String>,
    pub net: Net,
}

impl LoadedModel {
    /// The model in `dir`, for `engine` (resolved) on `device`.
    pub fn load(dir: &Path, device: Device, engine: Engine) -> anyhow::Result<LoadedModel> {
        let (net, file) = match engine {
            #[cfg(feature = "libtorch")]
            Engine::Libtorch => {
                let (model, file) = backbone::load(dir, device.tch())?;
                (Net::Libtorch(model), file)
            }
            _ => {
                debug_assert_eq!(device, Device::Cpu, "the native engine runs on the CPU");
                let (model, file) = NativeModel::load(dir)?;
                (Net::Native(model), file)
            }
        };
        let kind = file.kind(&dir.join(engine::file::MODEL_FILE))?;
        Ok(LoadedModel {
            kind,
            config: file.config.clone(),
            skills: file.skills.clone(),
            heads: file.head_names(kind),
            net,
            file,
        })
    }

    /// Index of a skill's action head.
    pub fn head_index(&self, name: &str) -> Option<usize> {
        self.heads.iter().position(|h| h == name)
    }

    /// The engine computing this model's passes.
    pub fn engine(&self) -> Engine {
        match self.net {
            Net::Native(_) => Engine::Native,
            #[cfg(feature = "libtorch")]
            Net::Libtorch(_) => Engine::Libtorch,
        }
    }
}
