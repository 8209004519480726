//! Demonstration datasets: recording, progress labels, and the on-disk format.

mod collect;
mod format;
mod join;
mod labels;
mod merge;

pub use self::collect::{CollectPlan, Collected, collect};
pub use self::format::{
    Dataset, EpisodeData, EpisodeEntry, FORMAT, FORMAT_VERSION, MANIFEST, Manifest, SkillEntry,
    decode_episode, encode_episode,
};
pub use self::join::join;
pub use self::labels::{EpisodeTrace, execution_lengths, progress, segment_bounds};
pub use self::merge::merge;
pub use crate::task::instruction;
