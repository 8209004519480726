//! Plugins out of process: an episode's isolated plugins run in a child process of its
//! own, so that a crash, an abort, a hang or a runaway allocation in one of them fails that
//! episode, never the host's run.
//!
//! - [`zygote`] starts children quickly and safely (a fork server taken while the host is
//!   single-threaded);
//! - [`serve`] is the child's side: the plugin-host mode of the `must` process;
//! - [`child`] is a child as the host sees it: its process, a connection for each of its
//!   plugins, and the faults that name the plugin;
//! - [`pool`] checks each plugin file once and keeps the children started ahead for an
//!   episode's plugins;
//! - [`remote`] is [`RemoteSkill`], an instance in a child, a drop-in for an in-process
//!   skill;
//! - [`wire`] is the bytes between them.

mod child;
mod pool;
mod remote;
mod serve;
pub mod wire;
mod zygote;

use std::sync::{Arc, OnceLock};

pub use self::child::Hello;
pub use self::pool::{ChildPool, Limits, instantiate_group, prestart_group};
pub use self::remote::RemoteSkill;
pub use self::zygote::describe_status;

/// Which plugins run out of process.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Isolation {
    /// Every plugin in the host's process.
    None,
    /// Plugins from `--plugins` folders out of process; the built-in ones (the build's
    /// default folder) in process.
    External,
    /// Every plugin out of process.
    All,
}

/// Whether any plugin of this run is isolated (its episodes then keep their workers).
pub fn in_use() -> bool {
    ZYGOTE.get().is_some()
}

static ZYGOTE: OnceLock<Arc<zygote::Zygote>> = OnceLock::new();

/// The process's zygote, forked on first use (which must come before any thread starts).
pub(crate) fn zygote() -> anyhow::Result<Arc<zygote::Zygote>> {
    if let Some(z) = ZYGOTE.get() {
        return Ok(z.clone());
    }
    let z = Arc::new(zygote::Zygote::start()?);
    Ok(ZYGOTE.get_or_init(|| z).clone())
}
