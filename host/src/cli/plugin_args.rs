//! The plugin folder flags shared by every command that loads skills.

use std::path::PathBuf;

use crate::plugins::{Plugin, Registry, default_plugin_dir};
use crate::task::Task;

#[derive(Debug, Clone, clap::Args)]
pub struct PluginArgs {
    /// A folder of skill plugins (shared libraries) to load; may be given several times.
    /// Only these folders and the build's default plugin folder are searched.
    #[arg(long = "plugins", value_name = "DIR")]
    pub dirs: Vec<PathBuf>,
    /// Do not load the built-in plugins next to the `must` binary.
    #[arg(long)]
    pub no_default_plugins: bool,
}

impl PluginArgs {
    pub fn discover(&self) -> anyhow::Result<Registry> {
        let default = if self.no_default_plugins {
            None
        } else {
            default_plugin_dir()
        };
        Registry::discover(&self.dirs, default.as_deref())
    }

    /// Discover, and refuse if any plugin file failed (every failure printed, the last
    /// one the error).
    pub fn load_all(&self) -> anyhow::Result<Registry> {
        let reg = self.discover()?;
        if let Some((last, rest)) = reg.errors.split_last() {
            for e in rest {
                eprintln!("error: {e}");
            }
            anyhow::bail!("{last}");
        }
        Ok(reg)
    }

    /// Discover, refuse if any plugin file failed, and resolve the task's sequence.
    pub fn load_for_task(&self, task: &Task) -> anyhow::Result<(Registry, Vec<Plugin>)> {
        let reg = self.load_all()?;
        let mut sequence = Vec::new();
        for name in &task.sequence {
            let p = reg.get(name).ok_or_else(|| {
                let known: Vec<&str> = reg.plugins.iter().map(|p| p.name()).collect();
                anyhow::anyhow!(
                    "task file {}: skill `{name}` is not provided by any plugin (found: {})",
                    task.path.display(),
                    if known.is_empty() {
                        "none".to_string()
                    } else {
                        known.join(", ")
                    }
                )
            })?;
            sequence.push(p.clone());
        }
        Ok((reg, sequence))
    }
}
