//! A loaded plugin and live instances of its skill.

use std::path::{Path, PathBuf};

use abi_stable::std_types::RResult;
use skill_api::{
    ApiVersion, CellGeometry, CellView, Corner, ExpertStep, ObjectSpec, SceneSpec, SkillBox,
    SkillDescriptor, SkillError, SkillModRef,
};

use super::registry::validate;

/// A plugin that loaded and passed its checks.
#[derive(Clone)]
pub struct Plugin {
    pub path: PathBuf,
    pub api_version: ApiVersion,
    pub(crate) module: SkillModRef,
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
    skill: SkillBox,
    name: String,
    path: PathBuf,
}

impl SkillHandle {
    pub(crate) fn construct(module: SkillModRef, path: &Path) -> Result<SkillHandle, String> {
        let new = module.new();
        match new() {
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
        self.skill
            .descriptor()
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
        self.skill
            .sample_scene(seed, object, cell, goal)
            .into_result()
            .map_err(|e| self.fault("sample_scene", e))
    }

    pub fn reset(&mut self, view: &CellView) -> Result<(), PluginFault> {
        let r = self.skill.reset(view).into_result();
        r.map_err(|e| self.fault("reset", e))
    }

    pub fn act(&mut self, view: &CellView) -> Result<ExpertStep, PluginFault> {
        let r = self.skill.act(view).into_result();
        r.map_err(|e| self.fault("act", e))
    }

    pub fn success(&self, view: &CellView) -> Result<bool, PluginFault> {
        self.skill
            .success(view)
            .into_result()
            .map_err(|e| self.fault("success", e))
    }

    pub fn segment_success(&self, view: &CellView, segment: u32) -> Result<bool, PluginFault> {
        self.skill
            .segment_success(view, segment)
            .into_result()
            .map_err(|e| self.fault("segment_success", e))
    }
}
