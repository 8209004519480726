//! Why an episode stopped short: the task failed in the cell, or a plugin failed.

use crate::plugins::PluginFault;

pub(crate) enum Stop {
    /// The episode failed on its own terms (a step limit, a fault in the cell, a model).
    Failed(String),
    /// A call into a plugin failed: it panicked, refused, crashed or hung.
    Plugin(PluginFault),
}

impl From<PluginFault> for Stop {
    fn from(f: PluginFault) -> Stop {
        Stop::Plugin(f)
    }
}

impl From<String> for Stop {
    fn from(s: String) -> Stop {
        Stop::Failed(s)
    }
}

impl Stop {
    /// Record this stop in `out`: its reason, and whether a plugin was at fault.
    pub fn record(self, out: &mut super::Outcome) {
        out.plugin_fault = matches!(self, Stop::Plugin(_));
        out.failure = Some(match self {
            Stop::Failed(s) => s,
            Stop::Plugin(f) => f.to_string(),
        });
    }
}
