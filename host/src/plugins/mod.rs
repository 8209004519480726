//! Skill plugins: discovery, ABI checks, and calls into skills that a panic, a crash or a
//! hang in them cannot turn into the host's failure.

pub mod isolate;
pub(crate) mod registry;
mod skill;
pub mod watchdog;

pub use self::isolate::{Isolation, Limits};
pub use self::registry::{LoadError, Placement, Registry, default_plugin_dir, load};
pub use self::skill::{FaultKind, Plugin, PluginFault, SkillHandle, instantiate_all, prestart};
