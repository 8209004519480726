//! `--batch`: how many consecutive model episodes form a block that steps in lockstep,
//! sharing each forward pass.

#[derive(Debug, Clone, clap::Args)]
pub struct BatchArgs {
    /// Model episodes in a block: the run's episodes go in blocks of N consecutive ones,
    /// each block's episodes stepping side by side and sharing every forward pass. 1 runs
    /// each episode alone, exactly as before batching; a larger batch may round differently
    /// in the forward pass (results are fixed by the seed and the batch, whatever the shard
    /// or a resumed run holds).
    #[arg(long = "batch", value_name = "N", default_value_t = 8, value_parser = parse_batch)]
    pub size: usize,
}

fn parse_batch(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(n) if n >= 1 => Ok(n),
        _ => Err(format!(
            "`{s}`: the batch is a whole number of episodes, at least 1"
        )),
    }
}
