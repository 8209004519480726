//! The ABI-stable contract between the `must` host and its skill plugins.
//!
//! A skill is a shared library (`cdylib`) that exports one root module, [`SkillMod`].
//! The host loads it at run time, checks its API version and layout, and then talks to the
//! skill only through [`SkillBox`], a trait object of [`Skill`]. Everything that crosses the
//! boundary is plain `#[repr(C)]` data from [`view`] or an `abi_stable` type.
//!
//! A skill author does not touch `abi_stable` directly:
//!
//! 1. implement [`SkillLogic`] (ordinary Rust: a descriptor, a scene sampler, a scripted
//!    expert and a success test) for your type;
//! 2. call [`export_skill!`] with a constructor.
//!
//! The macro exports the root module, the API version symbol, and wraps every call in
//! `catch_unwind`, so a panic in your skill comes back to the host as a [`SkillError`]
//! instead of aborting it.
//!
//! ```ignore
//! use skill_api::prelude::*;
//!
//! #[derive(Default)]
//! struct Wave;
//!
//! impl SkillLogic for Wave { /* … */ }
//!
//! skill_api::export_skill!(Wave::default);
//! ```

// `#[sabi_trait]` expands to impls outside its item; that is abi_stable's design.
#![allow(non_local_definitions)]

/// abi_stable, re-exported so that a plugin's only dependency is `skill-api`: what
/// [`export_skill!`] expands to names it through this path.
pub use abi_stable;

mod context;
pub mod geom;
mod guard;
pub mod rng;
pub mod v1_0;
pub mod view;

use abi_stable::{
    StableAbi, declare_root_module_statics,
    library::RootModule,
    package_version_strings, sabi_trait,
    sabi_types::VersionStrings,
    std_types::{RBox, RResult, RString, RVec},
};

pub use crate::context::{Context, ContextBytes};
pub use crate::guard::{Guarded, guard_call};
pub use crate::view::{
    Action, CellGeometry, CellView, Corner, ExpertStep, ObjectShape, ObjectSpec, ObjectView, Pose,
    SceneSpec, ToolLimits, ToolView, ToteView,
};

/// Everything a skill crate needs, in one import.
pub mod prelude {
    pub use crate::geom::{self, Quat, Vec3};
    pub use crate::rng::SplitMix;
    pub use crate::view::*;
    pub use crate::{Context, Descriptor, HeadSpec, RegressionFloor, SkillLogic};
}

/// Version of this contract: the `major.minor` of this crate's own version (not the
/// workspace's). A host accepts a plugin of its own major and a minor no greater than its
/// own: a plugin built against 1.x loads in every host built with 1.y, y ≥ x.
///
/// 1.1 added [`Context`] (what the host tells a skill about its episode: the object's mass
/// and friction) through [`SkillLogic::set_context`], without changing any 1.0 layout.
pub const API_VERSION: ApiVersion = ApiVersion { major: 1, minor: 1 };

/// Name of the plain symbol every plugin exports with its [`ApiVersion`], read by the host
/// before it checks the root module's layout, so that a mismatch can name both versions.
pub const API_VERSION_SYMBOL: &[u8] = b"MUST_SKILL_API_VERSION\0";

/// A `major.minor` API version.
#[repr(C)]
#[derive(StableAbi, Clone, Copy, Debug, PartialEq, Eq)]
pub struct ApiVersion {
    pub major: u32,
    pub minor: u32,
}

impl std::fmt::Display for ApiVersion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}.{}", self.major, self.minor)
    }
}

impl ApiVersion {
    /// Whether a host of version `self` can load a plugin built against `plugin`: the same
    /// major, and nothing newer than the host knows.
    pub fn accepts(self, plugin: ApiVersion) -> bool {
        self.major == plugin.major && plugin.minor <= self.minor
    }
}

/// The error that crosses the plugin boundary.
#[repr(u8)]
#[derive(StableAbi, Clone, Debug, PartialEq)]
pub enum SkillError {
    /// The skill panicked; the message and location of the panic.
    Panicked(RString),
    /// The skill refused its input (for example an object it cannot handle).
    Invalid(RString),
}

impl std::fmt::Display for SkillError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SkillError::Panicked(m) => write!(f, "panicked: {m}"),
            SkillError::Invalid(m) => write!(f, "{m}"),
        }
    }
}

impl std::error::Error for SkillError {}

/// Shape of a skill's action head: a chunk of `chunk_len` actions of `action_dim` numbers.
#[repr(C)]
#[derive(StableAbi, Clone, Copy, Debug, PartialEq)]
pub struct HeadSpec {
    pub chunk_len: u32,
    pub action_dim: u32,
}

/// The per-skill regression floor: over `episodes` seeded episodes of the skill's own
/// scenes, at least `min_success` (0–1) must succeed.
#[repr(C)]
#[derive(StableAbi, Clone, Copy, Debug, PartialEq)]
pub struct RegressionFloor {
    pub episodes: u32,
    pub min_success: f32,
}

/// What a skill says about itself, as it crosses the boundary.
#[repr(C)]
#[derive(StableAbi, Clone, Debug, PartialEq)]
pub struct SkillDescriptor {
    pub name: RString,
    pub version: RString,
    pub summary: RString,
    /// Segment names in execution order; a one-segment skill has one entry.
    pub segments: RVec<RString>,
    /// ProGSS termination threshold θ on this skill's progress.
    pub threshold: f32,
    pub head: HeadSpec,
    pub regression: RegressionFloor,
    /// Control steps this skill may take in one episode before it counts as failed.
    pub step_limit: u32,
}

/// The plain-Rust form of [`SkillDescriptor`] that a skill author fills in.
#[derive(Clone, Debug, PartialEq)]
pub struct Descriptor {
    pub name: &'static str,
    pub version: &'static str,
    pub summary: &'static str,
    pub segments: &'static [&'static str],
    pub threshold: f32,
    pub head: HeadSpec,
    pub regression: RegressionFloor,
    pub step_limit: u32,
}

impl From<Descriptor> for SkillDescriptor {
    fn from(d: Descriptor) -> Self {
        SkillDescriptor {
            name: d.name.into(),
            version: d.version.into(),
            summary: d.summary.into(),
            segments: d.segments.iter().map(|s| RString::from(*s)).collect(),
            threshold: d.threshold,
            head: d.head,
            regression: d.regression,
            step_limit: d.step_limit,
        }
    }
}

/// What a skill author implements: ordinary Rust, no `abi_stable` in sight.
///
/// The host calls [`reset`](SkillLogic::reset) when the skill becomes active in an episode,
/// then [`act`](SkillLogic::act) once per control step until [`success`](SkillLogic::success)
/// holds or the skill's step limit runs out.
pub trait SkillLogic: Send + 'static {
    fn descriptor(&self) -> Descriptor;
    /// A seeded initial state for an episode of this skill alone.
    fn sample_scene(
        &self,
        seed: u64,
        object: &ObjectSpec,
        cell: &CellGeometry,
        goal: Corner,
    ) -> Result<SceneSpec, String>;
    /// Forget any state from a previous activation.
    fn reset(&mut self, view: &CellView);
    /// The scripted expert: the next action, and which segment it is in.
    fn act(&mut self, view: &CellView) -> ExpertStep;
    /// Whether the skill is done.
    fn success(&self, view: &CellView) -> bool;
    /// Whether segment `segment` (index into `descriptor().segments`) is done. For a
    /// one-segment skill this is [`success`](SkillLogic::success).
    fn segment_success(&self, view: &CellView, segment: u32) -> bool {
        let _ = segment;
        self.success(view)
    }
    /// What the host knows about this episode beyond the views (skill-api 1.1): called once
    /// an episode, before [`reset`](SkillLogic::reset). Ignored unless you need it.
    fn set_context(&mut self, context: &Context) {
        let _ = context;
    }
}

/// The skill trait object that crosses the boundary. Implemented for you by [`Guarded`].
#[sabi_trait]
pub trait Skill: Send {
    fn descriptor(&self) -> RResult<SkillDescriptor, SkillError>;
    fn sample_scene(
        &self,
        seed: u64,
        object: &ObjectSpec,
        cell: &CellGeometry,
        goal: Corner,
    ) -> RResult<SceneSpec, SkillError>;
    fn reset(&mut self, view: &CellView) -> RResult<(), SkillError>;
    fn act(&mut self, view: &CellView) -> RResult<ExpertStep, SkillError>;
    fn success(&self, view: &CellView) -> RResult<bool, SkillError>;
    #[sabi(last_prefix_field)]
    fn segment_success(&self, view: &CellView, segment: u32) -> RResult<bool, SkillError>;
    // New methods go below `last_prefix_field` only, each with a default: a plugin built
    // against an older contract lacks them, and the host's call then runs the default.
    /// 1.1: the episode's [`Context`]. A 1.0 plugin ignores it (this default).
    fn set_context(&mut self, context: ContextBytes) -> RResult<(), SkillError> {
        let _ = context;
        RResult::ROk(())
    }
}

/// An owned, boxed [`Skill`] trait object.
pub type SkillBox = Skill_TO<'static, RBox<()>>;

/// The root module every skill plugin exports.
#[repr(C)]
#[derive(StableAbi)]
#[sabi(kind(Prefix(prefix_ref = SkillModRef)))]
#[sabi(missing_field(panic))]
pub struct SkillMod {
    /// The API version this plugin was built against.
    pub api_version: ApiVersion,
    /// Make a fresh instance of the skill.
    #[sabi(last_prefix_field)]
    pub new: extern "C" fn() -> RResult<SkillBox, SkillError>,
    // New fields go below `last_prefix_field` only.
}

impl RootModule for SkillModRef {
    declare_root_module_statics! {SkillModRef}
    const BASE_NAME: &'static str = "must_skill";
    const NAME: &'static str = "must_skill";
    // abi_stable compares only the major of versions from 1.0 on: this crate's own version,
    // so that a workspace release never refuses plugins built against the same contract.
    const VERSION_STRINGS: VersionStrings = package_version_strings!();
}

/// The symbol abi_stable's loader looks up in a plugin (`abi_stable::library::
/// ROOT_MODULE_LOADER_NAME`), spelled out because [`export_skill!`] must name it in
/// `export_name` (a test checks they agree).
#[doc(hidden)]
pub const ROOT_MODULE_LOADER_SYMBOL: &str = "_1as_0lib_1header_0root_bmodule_bloader";

/// Export a [`SkillLogic`] implementation as a plugin.
///
/// `$ctor` is any expression callable with no arguments that returns the skill, e.g.
/// `MySkill::default`. Generates the root module, the API version symbol and the
/// panic-catching constructor.
#[macro_export]
macro_rules! export_skill {
    ($ctor:expr) => {
        /// The API version this plugin was built against, read by the host before loading.
        #[unsafe(no_mangle)]
        pub static MUST_SKILL_API_VERSION: $crate::ApiVersion = $crate::API_VERSION;

        // What `#[abi_stable::export_root_module]` expands to, written against the
        // re-exported `abi_stable` so that the plugin needs no dependency of its own on it.
        #[unsafe(export_name = "_1as_0lib_1header_0root_bmodule_bloader")]
        pub static __MUST_SKILL_LIB_HEADER: $crate::abi_stable::library::LibHeader = {
            extern "C" fn erased_module() -> $crate::abi_stable::library::RootModuleResult {
                $crate::abi_stable::library::__call_root_module_loader(__must_skill_module)
            }
            // SAFETY: the constructor returns the root module of type `SkillModRef`, which is
            // the type whose layout the header records (abi_stable's own expansion).
            unsafe {
                $crate::abi_stable::library::LibHeader::from_constructor::<$crate::SkillModRef>(
                    erased_module,
                    $crate::abi_stable::library::CheckTypeLayout::Yes,
                )
            }
        };

        fn __must_skill_module() -> $crate::SkillModRef {
            use $crate::abi_stable::prefix_type::PrefixTypeTrait;
            $crate::SkillMod {
                api_version: $crate::API_VERSION,
                new: __must_new_skill,
            }
            .leak_into_prefix()
        }

        // `guard_call` catches any panic, so nothing unwinds across the boundary.
        extern "C" fn __must_new_skill()
        -> $crate::abi_stable::std_types::RResult<$crate::SkillBox, $crate::SkillError> {
            $crate::guard_call(|| $crate::Guarded::boxed($ctor()))
        }
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_api_version_is_this_crates_own_version() {
        let major: u32 = env!("CARGO_PKG_VERSION_MAJOR").parse().unwrap();
        let minor: u32 = env!("CARGO_PKG_VERSION_MINOR").parse().unwrap();
        assert_eq!(API_VERSION, ApiVersion { major, minor });
        assert!(
            major >= 1,
            "abi_stable checks the minor of 0.x versions too"
        );
    }

    #[test]
    fn the_loader_symbol_is_abi_stables() {
        assert_eq!(
            ROOT_MODULE_LOADER_SYMBOL,
            abi_stable::library::ROOT_MODULE_LOADER_NAME
        );
    }

    #[test]
    fn a_host_loads_plugins_of_its_major_up_to_its_minor() {
        let host = ApiVersion { major: 1, minor: 3 };
        assert!(host.accepts(ApiVersion { major: 1, minor: 0 }));
        assert!(host.accepts(ApiVersion { major: 1, minor: 3 }));
        assert!(!host.accepts(ApiVersion { major: 1, minor: 4 }));
        assert!(!host.accepts(ApiVersion { major: 2, minor: 0 }));
    }
}
