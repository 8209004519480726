//! `--batch`: how many model episodes step in lockstep, sharing each forward pass.

#[derive(Debug, Clone, clap::Args)]
pub struct BatchArgs {
    /// Model episodes run side by side in lockstep, every inference of a tick served by one
    /// batched forward pass. 1 runs one episode at a time, exactly as before batching; a
    /// larger batch may round differently in the forward pass (its results are fixed by the
    /// seed and the batch).
    #[arg(long = "batch", value_name = "N", default_value_t = 16, value_parser = parse_batch)]
    pub size: usize,
}

fn parse_batch(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(n) if n >= 1 => Ok(n),
        _ => Err(format!("`{s}`: the batch is a whole number of episodes, at least 1")),
    }
}
