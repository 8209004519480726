//! The ranges of the numeric flags, enforced where clap parses them: a value out of range is
//! refused before anything is read or run, in one line naming the flag and the value, and
//! none reaches the code as a size it cannot allocate, a duration it cannot represent or a
//! count that overflows. The bounds are far past any real use; they exist so that a typo of
//! a few extra digits is an error rather than an hour-long or machine-filling run.

/// The most episodes one command may run or record.
pub const MAX_EPISODES: u64 = 1_000_000;
/// The most episodes per goal (and object) an `eval` may run: the run is that times the
/// goals times the objects.
pub const MAX_EPISODES_PER_GOAL: u64 = 10_000;
/// The most training steps.
#[cfg(feature = "train")]
pub const MAX_STEPS: u64 = 100_000_000;
/// The largest batch (rows of a training step or a benchmark pass).
pub const MAX_BATCH: u64 = 65_536;
/// The most threads.
pub const MAX_THREADS: u64 = 1024;
/// The most plots, videos, benchmark iterations, steps or renders of a report or bench.
pub const MAX_ITEMS: u64 = 1_000_000;

/// A whole number from `min` to `max`, as the flag's type (every bound below fits each
/// type it is used with).
fn whole<T: TryFrom<u64>>(s: &str, min: u64, max: u64) -> Result<T, String> {
    let expected = || format!("expected a whole number from {min} to {max}");
    let v: u64 = s.trim().parse().map_err(|_| expected())?;
    if !(min..=max).contains(&v) {
        return Err(expected());
    }
    T::try_from(v).map_err(|_| expected())
}

/// A finite number, at least `min` (above it if `open_min`) and at most `max` (below it if
/// `open_max`).
fn real(s: &str, min: f64, open_min: bool, max: f64, open_max: bool) -> Result<f64, String> {
    let range = format!(
        "a number {} {min} and {} {max}",
        if open_min { "above" } else { "at least" },
        if open_max { "below" } else { "at most" }
    );
    let v: f64 = s.trim().parse().map_err(|_| format!("expected {range}"))?;
    let above = if open_min { v > min } else { v >= min };
    let below = if open_max { v < max } else { v <= max };
    if !(v.is_finite() && above && below) {
        return Err(format!("expected {range}"));
    }
    Ok(v)
}

/// Episodes to run or record: 1 to [`MAX_EPISODES`].
pub fn episodes<T: TryFrom<u64>>(s: &str) -> Result<T, String> {
    whole(s, 1, MAX_EPISODES)
}

/// `eval --episodes-per-goal`: 1 to [`MAX_EPISODES_PER_GOAL`].
pub fn episodes_per_goal(s: &str) -> Result<u64, String> {
    whole(s, 1, MAX_EPISODES_PER_GOAL)
}

#[cfg(feature = "train")]
/// Training steps: 1 to [`MAX_STEPS`].
pub fn steps(s: &str) -> Result<u64, String> {
    whole(s, 1, MAX_STEPS)
}

/// A batch size (rows of a step or pass, or `eval --batch`'s episodes): 1 to
/// [`MAX_BATCH`].
pub fn batch<T: TryFrom<u64>>(s: &str) -> Result<T, String> {
    whole(s, 1, MAX_BATCH)
}

/// A thread count: 1 to [`MAX_THREADS`].
pub fn threads(s: &str) -> Result<i32, String> {
    whole(s, 1, MAX_THREADS)
}

#[cfg(feature = "experiments")]
/// `train --dim`: a token width from 1 to 1024 (that it is a multiple of the attention
/// heads is checked with the model's other settings).
pub fn token_width(s: &str) -> Result<i64, String> {
    whole(s, 1, 1024)
}

#[cfg(feature = "experiments")]
/// `train --layers`: 1 to 32 transformer layers.
pub fn layers(s: &str) -> Result<i64, String> {
    whole(s, 1, 32)
}

/// A count of plots, videos and the like: 0 to [`MAX_ITEMS`].
pub fn items(s: &str) -> Result<usize, String> {
    whole(s, 0, MAX_ITEMS)
}

/// A count of benchmark iterations, steps or renders, or `eval --infer-every`'s control
/// steps (a model refuses more than its chunk holds): 1 to [`MAX_ITEMS`].
pub fn iterations<T: TryFrom<u64>>(s: &str) -> Result<T, String> {
    whole(s, 1, MAX_ITEMS)
}

/// A share or chance: 0 to 1.
pub fn fraction(s: &str) -> Result<f64, String> {
    real(s, 0.0, false, 1.0, false)
}

/// The same, as an `f32`.
pub fn fraction_f32(s: &str) -> Result<f32, String> {
    fraction(s).map(|v| v as f32)
}

#[cfg(feature = "experiments")]
/// A weight-average decay (`train --ema`): at least 0, below 1.
pub fn decay(s: &str) -> Result<f64, String> {
    real(s, 0.0, false, 1.0, true)
}

#[cfg(feature = "train")]
/// A learning rate: above 0, at most 10.
pub fn learning_rate(s: &str) -> Result<f64, String> {
    real(s, 0.0, true, 10.0, false)
}

#[cfg(feature = "train")]
/// A length in steps (`--chunk-decay`): 0 to a million.
pub fn step_length(s: &str) -> Result<f64, String> {
    real(s, 0.0, false, 1e6, false)
}

/// A rate of decay per step (`--ensemble`): 0 to 1000.
#[cfg(feature = "experiments")]
pub fn rate_f32(s: &str) -> Result<f32, String> {
    real(s, 0.0, false, 1000.0, false).map(|v| v as f32)
}

/// `collect --perturb`: excursions per 100 steps, 0 to 100.
pub fn perturb_rate(s: &str) -> Result<f32, String> {
    real(s, 0.0, false, 100.0, false).map(|v| v as f32)
}

/// `collect --perturb-offset`: metres per axis, 0 to 0.2.
pub fn perturb_offset(s: &str) -> Result<f32, String> {
    real(s, 0.0, false, 0.2, false).map(|v| v as f32)
}

/// `serve --idle-timeout`: seconds above 0, at most a day.
pub fn idle_seconds(s: &str) -> Result<f64, String> {
    real(s, 0.0, true, 86_400.0, false)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_are_inclusive_or_open_as_named() {
        assert_eq!(episodes::<u64>("1"), Ok(1));
        assert!(episodes::<u64>("0").is_err() && episodes::<u32>("1000001").is_err());
        assert!(
            episodes::<u64>("-1").is_err()
                && episodes::<u64>("1e3").is_err()
                && episodes::<u64>("").is_err()
        );
        assert_eq!(fraction("1"), Ok(1.0));
        assert!(fraction("NaN").is_err() && fraction("inf").is_err() && fraction("1.01").is_err());
        #[cfg(feature = "experiments")]
        assert!(decay("1").is_err() && decay("0").is_ok());
        assert!(learning_rate("0").is_err() && learning_rate("3e-3").is_ok());
        let e = steps("0").unwrap_err();
        assert!(e.contains("1 to 100000000"), "{e}");
    }
}
