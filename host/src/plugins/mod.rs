//! Skill plugins: discovery, ABI checks, and panic-safe calls into loaded skills.

mod registry;
mod skill;

pub use self::registry::{LoadError, Registry, default_plugin_dir, load};
pub use self::skill::{Plugin, PluginFault, SkillHandle};
