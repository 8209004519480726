//! A loaded plugin and live instances of its skill.

use std::path::{Path, PathBuf};

use abi_stable::std_types::RResult;
use skill_api::{
    ApiVersion, CellGeometry, CellView, Corner, ExpertStep, ObjectSpec, SceneSpec, SkillBox,
    SkillDescriptor, SkillError, SkillModRef, v1_0,
};

/// A plugin's root module, by the contract it was built against: a 1.0 plugin is checked
/// against and called through the frozen 1.0 layouts (see `skill_api::v1_0`).
#[derive(Clone, Copy)]
pub(crate) enum Module {
    V1_0(v1_0::SkillModRef),
    Current(SkillModRef),
}

/// A live skill object, by contract.
enum SkillObject {
    V1_0(v1_0::SkillBox),
    Current(SkillBox),
}

/// Call `$method` on whichever contract's object `$obj` holds.
macro_rules! dispatch {
    ($obj:expr, $method:ident ( $($arg:expr),* )) => {
        match $obj {
            SkillObject::V1_0(s) => s.$method($($arg),*),
            SkillObject::Current(s) => s.$method($($arg),*),
        }
    };
}

use super::registry::validate;

/// A plugin that loaded and passed its checks.
#[derive(Clone)]
pub struct Plugin {
    pub path: PathBuf,
    pub api_version: ApiVersion,
    pub(crate) module: Module,
    pub descriptor: SkillDescriptor,
}

impl std::fmt::Debug for Plugin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Plugin")
            .field("path", &self.path)
            .field("name", &self.name())
            .finish()
    }
}

impl Plugin {
    /// Refuse, naming the file, a plugin whose declared action chunk is not the shape the
    /// heads of `model` (a model of config `cfg`) give.
    pub fn check_head_shape(&self, cfg: &backbone::ModelConfig, model: &str) -> anyhow::Result<()> {
        let head = self.descriptor.head;
        if head.chunk_len as i64 != cfg.chunk_len || head.action_dim as i64 != cfg.action_dim {
            anyhow::bail!(
                "{}: skill `{}` declares a head of {} x {} actions, but the heads of {model} are {} x {}",
                self.path.display(),
                self.name(),
                head.chunk_len,
                head.action_dim,
                cfg.chunk_len,
                cfg.action_dim
            );
        }
        Ok(())
    }

    pub fn name(&self) -> &str {
        self.descriptor.name.as_str()
    }

    pub fn version(&self) -> &str {
        self.descriptor.version.as_str()
    }

    pub fn segments(&self) -> Vec<String> {
        self.descriptor
            .segments
            .iter()
            .map(|s| s.to_string())
            .collect()
    }

    /// A fresh instance of the skill.
    pub fn instantiate(&self) -> Result<SkillHandle, PluginFault> {
        SkillHandle::construct(self.module, &self.path).map_err(|message| PluginFault {
            skill: self.name().to_string(),
            path: self.path.clone(),
            call: "new",
            message,
        })
    }
}

/// A call into a plugin that failed: it panicked or refused its input.
#[derive(Debug, Clone, PartialEq)]
pub struct PluginFault {
    pub skill: String,
    pub path: PathBuf,
    pub call: &'static str,
    pub message: String,
}

impl std::fmt::Display for PluginFault {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}: skill `{}` failed in {}: {}",
            self.path.display(),
            self.skill,
            self.call,
            self.message
        )
    }
}

impl std::error::Error for PluginFault {}

/// One live instance of a skill. Every call returns a [`PluginFault`] instead of panicking.
pub struct SkillHandle {
    skill: SkillObject,
    name: String,
    path: PathBuf,
}

impl SkillHandle {
    pub(crate) fn construct(module: Module, path: &Path) -> Result<SkillHandle, String> {
        let made = match module {
            Module::V1_0(m) => match (m.new())() {
                RResult::ROk(s) => RResult::ROk(SkillObject::V1_0(s)),
                RResult::RErr(e) => RResult::RErr(e),
            },
            Module::Current(m) => match (m.new())() {
                RResult::ROk(s) => RResult::ROk(SkillObject::Current(s)),
                RResult::RErr(e) => RResult::RErr(e),
            },
        };
        match made {
            RResult::ROk(skill) => {
                let mut h = SkillHandle {
                    skill,
                    name: String::new(),
                    path: path.to_path_buf(),
                };
                if let Ok(d) = h.descriptor() {
                    h.name = d.name.to_string();
                }
                Ok(h)
            }
            RResult::RErr(e) => Err(format!("constructing the skill failed: {e}")),
        }
    }

    fn fault(&self, call: &'static str, e: SkillError) -> PluginFault {
        PluginFault {
            skill: self.name.clone(),
            path: self.path.clone(),
            call,
            message: e.to_string(),
        }
    }

    pub fn descriptor(&self) -> Result<SkillDescriptor, PluginFault> {
        dispatch!(&self.skill, descriptor())
            .into_result()
            .map_err(|e| self.fault("descriptor", e))
    }

    /// The descriptor, validated, with failures as one line for discovery.
    pub(crate) fn descriptor_checked(&self) -> Result<SkillDescriptor, String> {
        let d = self
            .descriptor()
            .map_err(|f| format!("descriptor failed: {}", f.message))?;
        validate(&d)?;
        Ok(d)
    }

    pub fn sample_scene(
        &self,
        seed: u64,
        object: &ObjectSpec,
        cell: &CellGeometry,
        goal: Corner,
    ) -> Result<SceneSpec, PluginFault> {
        dispatch!(&self.skill, sample_scene(seed, object, cell, goal))
            .into_result()
            .map_err(|e| self.fault("sample_scene", e))
    }

    /// Tell the skill about its episode (skill-api 1.1; a 1.0 plugin ignores it).
    pub fn set_context(&mut self, context: &skill_api::Context) -> Result<(), PluginFault> {
        let r = match &mut self.skill {
            // A 1.0 skill has no context to take.
            SkillObject::V1_0(_) => Ok(()),
            SkillObject::Current(s) => s.set_context(context.as_bytes()).into_result(),
        };
        r.map_err(|e| self.fault("set_context", e))
    }

    pub fn reset(&mut self, view: &CellView) -> Result<(), PluginFault> {
        let r = dispatch!(&mut self.skill, reset(view)).into_result();
        r.map_err(|e| self.fault("reset", e))
    }

    pub fn act(&mut self, view: &CellView) -> Result<ExpertStep, PluginFault> {
        let r = dispatch!(&mut self.skill, act(view)).into_result();
        r.map_err(|e| self.fault("act", e))
    }

    pub fn success(&self, view: &CellView) -> Result<bool, PluginFault> {
        dispatch!(&self.skill, success(view))
            .into_result()
            .map_err(|e| self.fault("success", e))
    }

    pub fn segment_success(&self, view: &CellView, segment: u32) -> Result<bool, PluginFault> {
        dispatch!(&self.skill, segment_success(view, segment))
            .into_result()
            .map_err(|e| self.fault("segment_success", e))
    }
}
