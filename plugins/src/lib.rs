//! The plugin host: skill plugins found in folders and loaded at run time (abi_stable over
//! libloading), their ABI and contract checked, and every call into a skill made so that a
//! panic, a crash, a hang or a runaway allocation in it cannot become the host's failure:
//! in process behind `catch_unwind` and a watchdog, or out of process in a child of its own
//! (`isolate`: forked from a zygote, spoken to over pipes).

mod compat;
pub mod isolate;
pub mod listing;
pub mod registry;
mod skill;
pub mod watchdog;

pub use self::compat::version_fits;
pub use self::isolate::{Isolation, Limits};
pub use self::registry::{LoadError, Placement, Registry, default_plugin_dir, load};
pub use self::skill::{FaultKind, Plugin, PluginFault, SkillHandle, instantiate_all, prestart};
