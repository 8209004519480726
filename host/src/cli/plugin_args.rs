//! The plugin folder flags shared by every command that loads skills.

use std::path::PathBuf;

use crate::plugins::{
    Isolation, Limits, Placement, Plugin, Registry, default_plugin_dir, watchdog,
};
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
    /// Which plugins run out of process, each instance in a child of its own, so that a
    /// crash or hang in one fails its own episodes only: `external` (those from `--plugins`
    /// folders; the built-in ones stay in process), `all`, or `none`. `--isolate` alone is
    /// `all`.
    #[arg(
        long,
        value_enum,
        value_name = "WHICH",
        default_value_t = Isolation::External,
        num_args = 0..=1,
        default_missing_value = "all"
    )]
    pub isolate: Isolation,
    /// Longest one plugin call may take, in seconds. Out of process the child is killed and
    /// the episode fails; in process the run stops with exit status 4 after writing what
    /// it finished.
    #[arg(long, value_name = "SECS", default_value_t = 5.0, value_parser = parse_timeout)]
    pub plugin_timeout: f64,
    /// Memory the child serving an episode's isolated plugins may take beyond its image at
    /// start, in MiB (0: unlimited). An allocation past it fails in the child, which then
    /// dies alone, failing that episode.
    #[arg(long, value_name = "MIB", default_value_t = 1024, value_parser = parse_memory)]
    pub plugin_memory: u64,
}

/// The most `--plugin-memory` can be: one TiB in MiB, far past any machine's memory and
/// well inside a byte count's range.
const MAX_PLUGIN_MEMORY_MIB: u64 = 1 << 20;

fn parse_memory(s: &str) -> Result<u64, String> {
    let v: u64 = s
        .parse()
        .map_err(|_| format!("`{s}` is not a whole number of MiB"))?;
    if v > MAX_PLUGIN_MEMORY_MIB {
        return Err(format!(
            "`{s}` MiB is more than {MAX_PLUGIN_MEMORY_MIB} MiB (1 TiB); 0 means unlimited"
        ));
    }
    Ok(v)
}

/// The longest `--plugin-timeout`: a day. Beyond it a plugin call is a hang all the same,
/// and a longer duration overflows the clock's arithmetic.
const MAX_PLUGIN_TIMEOUT_S: f64 = 86_400.0;

fn parse_timeout(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .parse()
        .map_err(|_| format!("`{s}` is not a number of seconds"))?;
    if v > MAX_PLUGIN_TIMEOUT_S && v.is_finite() {
        return Err(format!(
            "`{s}`: the time-out may be at most {MAX_PLUGIN_TIMEOUT_S} seconds (a day)"
        ));
    }
    if !(v > 0.0 && v.is_finite()) {
        return Err(format!(
            "`{s}`: the time-out must be a positive number of seconds"
        ));
    }
    Ok(v)
}

impl PluginArgs {
    /// Discover the plugins, placed as the flags say, and watch the calls of those in
    /// process from now on.
    pub fn discover(&self) -> anyhow::Result<Registry> {
        let default = if self.no_default_plugins {
            None
        } else {
            default_plugin_dir()
        };
        let timeout = std::time::Duration::from_secs_f64(self.plugin_timeout);
        let placement = Placement {
            isolation: self.isolate,
            limits: Limits {
                timeout,
                memory: self.plugin_memory << 20,
            },
        };
        let reg = Registry::discover_placed(&self.dirs, default.as_deref(), placement)?;
        // After discovery: the zygote is forked while the host has one thread.
        watchdog::arm(timeout);
        Ok(reg)
    }

    /// Discover, and go on with the plugins that loaded. A file that is not a usable plugin
    /// (not a shared library, another API, a crash on loading) is a `warning:` line naming
    /// it and why: one bad file in a folder does not stop a command that never needed it,
    /// and a command that needs a skill no plugin gave names the files that failed (see
    /// [`Registry::missing`]). Two files of one skill are refused (every such pair printed, the
    /// last one the error): which of them would run is in doubt.
    pub fn load_all(&self) -> anyhow::Result<Registry> {
        let reg = self.discover()?;
        let (duplicates, unusable): (Vec<_>, Vec<_>) = reg.errors.iter().partition(|e| e.duplicate);
        for e in unusable {
            eprintln!("warning: {e} (skipped)");
        }
        if let Some((last, rest)) = duplicates.split_last() {
            for e in rest {
                eprintln!("error: {e}");
            }
            anyhow::bail!("{last}");
        }
        Ok(reg)
    }

    /// Discover (as [`load_all`](Self::load_all)) and resolve the task's sequence.
    pub fn load_for_task(&self, task: &Task) -> anyhow::Result<(Registry, Vec<Plugin>)> {
        let reg = self.load_all()?;
        let mut sequence = Vec::new();
        for name in &task.sequence {
            let p = reg.get(name).ok_or_else(|| {
                anyhow::anyhow!("task file {}: {}", task.path.display(), reg.missing(name))
            })?;
            sequence.push(p.clone());
        }
        Ok((reg, sequence))
    }
}
