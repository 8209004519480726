//! `must map-sequences`: give a trained MuST the map of a task's demonstrated sequences
//! (the paper's Alg. 1), which ProGSS follows to choose an ordering.

use std::path::PathBuf;
use std::process::ExitCode;

use crate::dataset::Dataset;
use crate::progss::SequenceMap;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The trained model (its `sequences/<task>.json` is written or replaced).
    #[arg(long, value_name = "DIR")]
    pub model: PathBuf,
    /// Demonstrations of a task of several sequences (`must collect` of a task file with
    /// `starts`): each episode's progress labels, tagged with the ordering it ran.
    #[arg(long, value_name = "DIR")]
    pub data: PathBuf,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let file = crate::engine::file::read_model_file(&args.model)?;
    let ds = Dataset::open(&args.data)?;
    if let Some(missing) = ds
        .manifest
        .skills
        .iter()
        .find(|s| !file.skills.contains(&s.name))
    {
        anyhow::bail!(
            "{}: has no head for `{}`, a skill of {}",
            args.model.display(),
            missing.name,
            args.data.display()
        );
    }
    let map = SequenceMap::from_dataset(&ds)?;
    let path = map.save(&args.model)?;
    println!(
        "wrote {}: {} progress points of orderings {}",
        path.display(),
        map.points.len(),
        map.orderings
            .iter()
            .map(|o| o.join(">"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(ExitCode::SUCCESS)
}
