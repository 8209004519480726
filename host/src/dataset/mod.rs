//! Demonstration datasets: recording, progress labels, and the on-disk format.

mod collect;
mod format;
mod labels;

pub use self::collect::{collect, Collected};
pub use self::format::{
    decode_episode, encode_episode, instruction, Dataset, EpisodeData, EpisodeEntry, Manifest, SkillEntry, FORMAT,
    FORMAT_VERSION, MANIFEST,
};
pub use self::labels::{execution_lengths, progress, EpisodeTrace};
