//! The contract as released in skill-api 1.0, frozen: the root module and the skill trait a
//! plugin built against 1.0 exports. abi_stable refuses a plugin whose vtable is shorter
//! than the host's, so a host that grew the trait (1.1 added `set_context`) checks a 1.0
//! plugin against these layouts instead, read off the version symbol, and calls it through
//! them. The view types are shared: none of the 1.0 ones has changed, and none may.
//!
//! Never edit this module; a later minor that grows the trait again freezes 1.1 beside it.

use abi_stable::{
    StableAbi, declare_root_module_statics,
    library::RootModule,
    sabi_trait,
    sabi_types::VersionStrings,
    std_types::{RBox, RResult},
};

use crate::view::{CellGeometry, CellView, Corner, ExpertStep, ObjectSpec, SceneSpec};
use crate::{ApiVersion, SkillDescriptor, SkillError};

/// The 1.0 skill trait object.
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
}

/// An owned, boxed 1.0 [`Skill`] trait object.
pub type SkillBox = Skill_TO<'static, RBox<()>>;

/// The 1.0 root module.
#[repr(C)]
#[derive(StableAbi)]
#[sabi(kind(Prefix(prefix_ref = SkillModRef)))]
#[sabi(missing_field(panic))]
pub struct SkillMod {
    pub api_version: ApiVersion,
    #[sabi(last_prefix_field)]
    pub new: extern "C" fn() -> RResult<SkillBox, SkillError>,
}

impl RootModule for SkillModRef {
    declare_root_module_statics! {SkillModRef}
    const BASE_NAME: &'static str = "must_skill";
    const NAME: &'static str = "must_skill";
    const VERSION_STRINGS: VersionStrings = VersionStrings::new("1.0.0");
}
