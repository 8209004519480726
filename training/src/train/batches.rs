//! Which sample rows each training step sees, by batch mode. Every step's rows are a
//! function of the seed and the step alone, so a resumed run draws the batches it would
//! have drawn.

use std::collections::BTreeMap;

use backbone::PolicyKind;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use skill_api::prelude::SplitMix;
use tch::Tensor;

use super::samples::Samples;
use super::trainer::TrainOptions;

/// The order in which MuST's batches visit the skills, repeated: round `r` visits every
/// skill whose weight is above `r`, so with no weights it is plain alternation.
fn skill_schedule(
    trained: &[usize],
    names: &[String],
    weights: &BTreeMap<String, u32>,
) -> Vec<usize> {
    let weight = |i: usize| weights.get(&names[i]).copied().unwrap_or(1);
    let rounds = trained.iter().map(|&i| weight(i)).max().unwrap_or(1);
    (0..rounds)
        .flat_map(|r| trained.iter().copied().filter(move |&i| weight(i) > r))
        .collect()
}

/// A seeded batch of sample indices for one step (independent of earlier steps, so a resumed
/// run draws the batches it would have drawn).
pub fn batch_indices(pool: &[i64], batch: i64, seed: u64, step: u64) -> Vec<i64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ step.wrapping_mul(SplitMix::GOLDEN));
    (0..batch)
        .map(|_| pool[rng.random_range(0..pool.len())])
        .collect()
}

/// How a mixed batch of `batch` samples is shared between the trained skills: in
/// proportion to their weights (largest remainders take the rounding), at least one each.
fn mixed_shares(
    trained: &[usize],
    names: &[String],
    weights: &BTreeMap<String, u32>,
    batch: i64,
) -> Vec<(usize, i64)> {
    let weight = |i: usize| weights.get(&names[i]).copied().unwrap_or(1) as f64;
    let total: f64 = trained.iter().map(|&i| weight(i)).sum();
    let exact: Vec<f64> = trained
        .iter()
        .map(|&i| batch as f64 * weight(i) / total)
        .collect();
    let mut shares: Vec<i64> = exact.iter().map(|x| x.floor() as i64).collect();
    let mut order: Vec<usize> = (0..trained.len()).collect();
    order.sort_by(|&a, &b| {
        (exact[b] - exact[b].floor())
            .total_cmp(&(exact[a] - exact[a].floor()))
            .then(a.cmp(&b))
    });
    let left = batch - shares.iter().sum::<i64>();
    for &k in order.iter().take(left.max(0) as usize) {
        shares[k] += 1;
    }
    trained
        .iter()
        .zip(shares)
        .map(|(&i, n)| (i, n.max(1)))
        .collect()
}

/// One step's batch: the rows each head it trains sees, one run of rows per head, and the
/// action targets they index.
pub(super) struct Batch<'a> {
    pub(super) parts: Vec<(usize, Vec<i64>)>,
    pub(super) chunks: &'a Tensor,
}

/// Which rows each step trains on, by batch mode: MuST alternating between skills (the
/// paper's batch training), MuST with every skill in every batch (`--mixed-batches`), or
/// the single head on rows of every skill.
pub(super) struct Batches<'a> {
    samples: &'a Samples,
    opts: &'a TrainOptions,
    /// Alternation: the skill of each step, repeated.
    schedule: Vec<usize>,
    /// Mixed batches: each skill's rows per batch.
    shares: Vec<(usize, i64)>,
    /// Single head: every row.
    all: Vec<i64>,
}

impl<'a> Batches<'a> {
    pub(super) fn new(
        samples: &'a Samples,
        skills: &[String],
        opts: &'a TrainOptions,
    ) -> Batches<'a> {
        let trained: Vec<usize> = (0..samples.by_skill.len())
            .filter(|&i| !samples.by_skill[i].is_empty())
            .collect();
        Batches {
            samples,
            opts,
            schedule: skill_schedule(&trained, skills, &opts.skill_weights),
            shares: mixed_shares(&trained, skills, &opts.skill_weights, opts.batch_size),
            all: samples.by_skill.iter().flatten().copied().collect(),
        }
    }

    pub(super) fn at(&self, step: u64) -> Batch<'a> {
        match self.opts.policy {
            PolicyKind::Must if self.opts.mixed_batches => self.mixed(step),
            PolicyKind::Must => self.alternating(step),
            PolicyKind::SingleHead => self.single_head(step),
        }
    }

    fn alternating(&self, step: u64) -> Batch<'a> {
        let skill = self.schedule[step as usize % self.schedule.len()];
        let rows = batch_indices(
            &self.samples.by_skill[skill],
            self.opts.batch_size,
            self.opts.seed,
            step,
        );
        Batch {
            parts: vec![(skill, rows)],
            chunks: &self.samples.skill_chunks,
        }
    }

    fn mixed(&self, step: u64) -> Batch<'a> {
        let parts = self
            .shares
            .iter()
            .map(|&(skill, n)| {
                // Each skill draws from its own stream, so a share's rows do not depend on
                // the other shares.
                let stream =
                    self.opts.seed ^ (skill as u64 + 1).wrapping_mul(0xD1B5_4A32_D192_ED03);
                (
                    skill,
                    batch_indices(&self.samples.by_skill[skill], n, stream, step),
                )
            })
            .collect();
        Batch {
            parts,
            chunks: &self.samples.skill_chunks,
        }
    }

    fn single_head(&self, step: u64) -> Batch<'a> {
        let rows = batch_indices(&self.all, self.opts.batch_size, self.opts.seed, step);
        Batch {
            parts: vec![(0, rows)],
            chunks: &self.samples.task_chunks,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mixed_shares_fill_the_batch_by_weight() {
        let names: Vec<String> = ["flip", "pick", "pack", "push"].map(String::from).into();
        let none = BTreeMap::new();
        assert_eq!(
            mixed_shares(&[0, 1, 2, 3], &names, &none, 64),
            [(0, 16), (1, 16), (2, 16), (3, 16)]
        );
        let push2 = BTreeMap::from([("push".to_string(), 2)]);
        // 10 × 1/5 = 2 each, 4 for push; 11 leaves one over for the largest remainder.
        assert_eq!(
            mixed_shares(&[0, 1, 2, 3], &names, &push2, 10),
            [(0, 2), (1, 2), (2, 2), (3, 4)]
        );
        let shares = mixed_shares(&[0, 1, 2, 3], &names, &push2, 11);
        assert_eq!(shares.iter().map(|s| s.1).sum::<i64>(), 11);
        assert_eq!(shares[3], (3, 5));
        // A batch smaller than the skills still gives every skill a row.
        assert!(
            mixed_shares(&[0, 1, 2, 3], &names, &none, 2)
                .iter()
                .all(|s| s.1 == 1)
        );
    }

    #[test]
    fn the_schedule_alternates_and_repeats_weighted_skills() {
        let names: Vec<String> = ["flip", "pick", "pack", "push"].map(String::from).into();
        let none = BTreeMap::new();
        assert_eq!(skill_schedule(&[0, 1, 2, 3], &names, &none), [0, 1, 2, 3]);
        let push2 = BTreeMap::from([("push".to_string(), 2)]);
        assert_eq!(
            skill_schedule(&[0, 1, 2, 3], &names, &push2),
            [0, 1, 2, 3, 3]
        );
        // A skill with no samples stays out whatever its weight.
        assert_eq!(skill_schedule(&[0, 1, 2], &names, &push2), [0, 1, 2]);
    }
}
