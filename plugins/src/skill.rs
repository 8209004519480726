//! A loaded plugin and live instances of its skill.

use std::path::{Path, PathBuf};
use std::sync::Arc;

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

/// A live skill object: in process by contract, or in a child.
enum SkillObject {
    V1_0(v1_0::SkillBox),
    Current(SkillBox),
    Remote(RemoteSkill),
}

/// Call `$method` on whichever object `$handle` holds: in process under the watchdog (the
/// boundary's `RResult` made a [`PluginFault`]), or in its child.
macro_rules! dispatch {
    ($handle:expr, $method:ident ( $($arg:expr),* )) => {{
        let h = $handle;
        let call = stringify!($method);
        let r = match &mut h.skill {
            SkillObject::V1_0(s) => {
                let _watched = watchdog::enter(&h.path, &h.name, call);
                s.$method($($arg),*).into_result()
            }
            SkillObject::Current(s) => {
                let _watched = watchdog::enter(&h.path, &h.name, call);
                s.$method($($arg),*).into_result()
            }
            SkillObject::Remote(s) => return s.$method($($arg),*),
        };
        r.map_err(|e| h.fault(call, e))
    }};
}

use super::isolate::{ChildPool, RemoteSkill, instantiate_group, prestart_group};
use super::registry::validate;
use super::watchdog;

/// Where a plugin's code runs.
#[derive(Clone)]
pub(crate) enum Backend {
    /// Loaded into the host's process.
    Local(Module),
    /// In child processes, one per episode for the episode's isolated plugins.
    Isolated(Arc<ChildPool>),
}

/// A plugin that loaded and passed its checks.
#[derive(Clone)]
pub struct Plugin {
    pub path: PathBuf,
    pub api_version: ApiVersion,
    pub(crate) backend: Backend,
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
    /// heads of `model` give, `[chunk_len, action_dim]`.
    pub fn check_head_shape(&self, shape: [i64; 2], model: &str) -> anyhow::Result<()> {
        let head = self.descriptor.head;
        let [chunk_len, action_dim] = shape;
        if head.chunk_len as i64 != chunk_len || head.action_dim as i64 != action_dim {
            anyhow::bail!(
                "{}: skill `{}` declares a head of {} x {} actions, but the heads of {model} are {} x {}",
                self.path.display(),
                self.name(),
                head.chunk_len,
                head.action_dim,
                chunk_len,
                action_dim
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

    /// Whether the plugin runs out of process.
    pub fn isolated(&self) -> bool {
        matches!(self.backend, Backend::Isolated(_))
    }

    /// A fresh instance of the skill, in process or in a child of its own.
    pub fn instantiate(&self) -> Result<SkillHandle, PluginFault> {
        let mut one = instantiate_all(&[self])?;
        Ok(one.pop().expect("one plugin, one instance"))
    }

    /// A fresh instance in this process (what a child serving the plugin makes).
    pub(crate) fn instantiate_local(&self) -> Result<SkillHandle, PluginFault> {
        let Backend::Local(module) = self.backend else {
            unreachable!("an isolated plugin is instantiated in its child");
        };
        SkillHandle::construct(module, &self.path).map_err(|message| PluginFault {
            skill: self.name().to_string(),
            path: self.path.clone(),
            call: "new",
            message,
            kind: FaultKind::Error,
        })
    }
}

/// The child pools of `sequence`'s isolated plugins, in order.
fn isolated_pools(sequence: &[&Plugin]) -> Vec<Arc<ChildPool>> {
    sequence
        .iter()
        .filter_map(|p| match &p.backend {
            Backend::Isolated(pool) => Some(pool.clone()),
            Backend::Local(_) => None,
        })
        .collect()
}

/// Start in the background, at most `ahead` at a time, the children that the next
/// `episodes` episodes of `sequence` will take (nothing when none of its plugins is
/// isolated); see [`super::isolate::prestart_group`].
pub fn prestart(sequence: &[&Plugin], episodes: usize, ahead: usize) {
    prestart_group(&isolated_pools(sequence), episodes, ahead);
}

/// A fresh instance of each plugin of `sequence` (an episode's), in order: the in-process
/// ones here, the isolated ones together in one child (see [`super::isolate`]).
pub fn instantiate_all(sequence: &[&Plugin]) -> Result<Vec<SkillHandle>, PluginFault> {
    let mut remote = instantiate_group(&isolated_pools(sequence))?.into_iter();
    sequence
        .iter()
        .map(|p| match &p.backend {
            Backend::Local(_) => p.instantiate_local(),
            Backend::Isolated(_) => Ok(SkillHandle {
                skill: SkillObject::Remote(remote.next().expect("one instance a pool")),
                name: p.name().to_string(),
                path: p.path.clone(),
            }),
        })
        .collect()
}

/// How a call into a plugin failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultKind {
    /// The skill panicked or refused its input (and said so).
    Error,
    /// Its process died (a signal, an abort, an exit) or sent nonsense.
    Crashed,
    /// The call did not return within `--plugin-timeout`.
    TimedOut,
}

/// A call into a plugin that failed: it panicked, refused its input, crashed or hung.
#[derive(Debug, Clone, PartialEq)]
pub struct PluginFault {
    pub skill: String,
    pub path: PathBuf,
    pub call: &'static str,
    pub message: String,
    pub kind: FaultKind,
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
                // Named by the file until the skill says its name.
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
            kind: FaultKind::Error,
        }
    }

    pub fn descriptor(&mut self) -> Result<SkillDescriptor, PluginFault> {
        dispatch!(self, descriptor())
    }

    /// The descriptor, validated, with failures as one line for discovery.
    pub(crate) fn descriptor_checked(&mut self) -> Result<SkillDescriptor, String> {
        let d = self
            .descriptor()
            .map_err(|f| format!("descriptor failed: {}", f.message))?;
        validate(&d)?;
        Ok(d)
    }

    pub fn sample_scene(
        &mut self,
        seed: u64,
        object: &ObjectSpec,
        cell: &CellGeometry,
        goal: Corner,
    ) -> Result<SceneSpec, PluginFault> {
        dispatch!(self, sample_scene(seed, object, cell, goal))
    }

    /// Tell the skill about its episode (skill-api 1.1; a 1.0 plugin ignores it).
    pub fn set_context(&mut self, context: &skill_api::Context) -> Result<(), PluginFault> {
        let r = match &mut self.skill {
            // A 1.0 skill has no context to take.
            SkillObject::V1_0(_) => Ok(()),
            SkillObject::Current(s) => {
                let _watched = watchdog::enter(&self.path, &self.name, "set_context");
                // SAFETY: `context` is borrowed for this whole call, the bytes' only use.
                s.set_context(unsafe { context.as_bytes() }).into_result()
            }
            SkillObject::Remote(s) => return s.set_context(context),
        };
        r.map_err(|e| self.fault("set_context", e))
    }

    pub fn reset(&mut self, view: &CellView) -> Result<(), PluginFault> {
        dispatch!(self, reset(view))
    }

    pub fn act(&mut self, view: &CellView) -> Result<ExpertStep, PluginFault> {
        dispatch!(self, act(view))
    }

    pub fn success(&mut self, view: &CellView) -> Result<bool, PluginFault> {
        dispatch!(self, success(view))
    }

    pub fn segment_success(&mut self, view: &CellView, segment: u32) -> Result<bool, PluginFault> {
        dispatch!(self, segment_success(view, segment))
    }

    /// Ask an isolated skill for `view`'s tests ahead of the calls that read them, so that
    /// several children work at once; nothing for a skill in process.
    pub fn prefetch_tests(&mut self, view: &CellView) {
        if let SkillObject::Remote(s) = &mut self.skill {
            s.prefetch_tests(view);
        }
    }

    /// Ask an isolated skill for the tests of each of `views` in one exchange, ahead of the
    /// calls that read them (see `RemoteSkill::prefetch_tests_many` for when a caller may);
    /// nothing for a skill in process.
    pub fn prefetch_tests_many(&mut self, views: &[CellView]) {
        if let SkillObject::Remote(s) = &mut self.skill {
            s.prefetch_tests_many(views);
        }
    }

    /// [`prefetch_tests_many`](Self::prefetch_tests_many) for each of `skills` (an episode's),
    /// the isolated ones that share a child in one exchange with it.
    pub fn prefetch_tests_many_of(skills: &mut [SkillHandle], views: &[CellView]) {
        let mut remote: Vec<&mut RemoteSkill> = skills
            .iter_mut()
            .filter_map(|h| match &mut h.skill {
                SkillObject::Remote(s) => Some(s),
                _ => None,
            })
            .collect();
        while let Some(first) = remote.pop() {
            let (mut group, rest): (Vec<_>, Vec<_>) =
                remote.into_iter().partition(|s| s.shares_child_with(first));
            remote = rest;
            group.push(first);
            RemoteSkill::prefetch_tests_group(&mut group, views);
        }
    }

    /// For an isolated skill, ask for `view`'s tests and the `act` that follows them in one
    /// exchange (see `RemoteSkill::prefetch_act` for when a caller may); nothing in process.
    pub fn prefetch_act(&mut self, view: &CellView, unless_success: bool) {
        if let SkillObject::Remote(s) = &mut self.skill {
            s.prefetch_act(view, unless_success);
        }
    }
}
