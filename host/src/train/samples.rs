//! A dataset turned into training tensors: one sample per recorded camera frame.

use backbone::{ModelConfig, Normalization, tokenize};
use tch::{Kind, Tensor};

use crate::cell::Image;
use crate::dataset::{Dataset, EpisodeData};
use crate::episode::ACTION_DIM;

/// Every sample of a dataset, in memory.
pub struct Samples {
    pub pick: Tensor,
    pub pack: Tensor,
    pub proprio: Tensor,
    pub goal: Tensor,
    /// `[S, N]` progress labels.
    pub progress: Tensor,
    /// `[S, H, A]` normalised chunks that stop at the end of the acting skill (then repeat
    /// its last action): what that skill's head learns.
    pub skill_chunks: Tensor,
    /// `[S, H, A]` normalised chunks that run on across skills: what a single head learns.
    pub task_chunks: Tensor,
    /// Sample indices per skill (index into the dataset's skills).
    pub by_skill: Vec<Vec<i64>>,
    pub normalization: Normalization,
}

impl Samples {
    pub fn len(&self) -> usize {
        self.by_skill.iter().map(Vec::len).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Per-dimension mean and standard deviation of every recorded action.
fn action_stats(episodes: &[EpisodeData]) -> Normalization {
    let mut sum = [0f64; ACTION_DIM];
    let mut sq = [0f64; ACTION_DIM];
    let mut n = 0f64;
    for ep in episodes {
        for a in &ep.actions {
            for d in 0..ACTION_DIM {
                sum[d] += a[d] as f64;
                sq[d] += (a[d] as f64).powi(2);
            }
            n += 1.0;
        }
    }
    let mean: Vec<f32> = sum.iter().map(|s| (s / n) as f32).collect();
    // A floor on the spread keeps a near-constant dimension from blowing up.
    let std: Vec<f32> = (0..ACTION_DIM)
        .map(|d| ((sq[d] / n - (sum[d] / n).powi(2)).max(0.0).sqrt() as f32).max(0.01))
        .collect();
    Normalization {
        action_mean: mean,
        action_std: std,
    }
}

/// Load every sample of `ds` for a model of `cfg`.
pub fn load(ds: &Dataset, cfg: &ModelConfig) -> anyhow::Result<Samples> {
    // Decode every episode once: the statistics and the samples both need them.
    let episodes = (0..ds.manifest.episodes.len())
        .map(|i| ds.episode(i))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let norm = action_stats(&episodes);
    let h = cfg.chunk_len as usize;
    let stride = ds.manifest.obs_stride as usize;
    let n_skills = ds.manifest.skills.len();
    let img = Image::LEN;
    let (mut pick, mut pack, mut proprio, mut goal, mut progress) =
        (vec![], vec![], vec![], vec![], vec![]);
    let (mut skill_chunks, mut task_chunks) = (vec![], vec![]);
    let mut by_skill = vec![Vec::new(); n_skills];
    let mut s = 0i64;
    let normalize = |a: &[f32; ACTION_DIM]| {
        (0..ACTION_DIM)
            .map(|d| (a[d] - norm.action_mean[d]) / norm.action_std[d])
            .collect::<Vec<_>>()
    };
    for (i, ep) in episodes.iter().enumerate() {
        let t = ep.actions.len();
        let tokens = tokenize(
            &ds.manifest.episodes[i].instruction,
            cfg.goal_tokens as usize,
        );
        for (k, step) in (0..t).step_by(stride).enumerate() {
            pick.extend_from_slice(&ep.pick_images[k * img..(k + 1) * img]);
            pack.extend_from_slice(&ep.pack_images[k * img..(k + 1) * img]);
            proprio.extend_from_slice(&ep.proprio[step]);
            goal.extend_from_slice(&tokens);
            progress.extend_from_slice(&ep.progress[step]);
            let skill = ep.skill[step];
            let skill_end = (step..t).find(|&j| ep.skill[j] != skill).unwrap_or(t);
            for j in 0..h {
                skill_chunks.extend(normalize(&ep.actions[(step + j).min(skill_end - 1)]));
                task_chunks.extend(normalize(&ep.actions[(step + j).min(t - 1)]));
            }
            by_skill[skill as usize].push(s);
            s += 1;
        }
    }
    let (ih, iw) = (cfg.image_height, cfg.image_width);
    Ok(Samples {
        pick: Tensor::from_slice(&pick).view([s, 2, ih, iw]),
        pack: Tensor::from_slice(&pack).view([s, 2, ih, iw]),
        proprio: Tensor::from_slice(&proprio).view([s, cfg.proprio_dim]),
        goal: Tensor::from_slice(&goal)
            .view([s, cfg.goal_tokens])
            .to_kind(Kind::Int64),
        progress: Tensor::from_slice(&progress).view([s, n_skills as i64]),
        skill_chunks: Tensor::from_slice(&skill_chunks).view([s, cfg.chunk_len, cfg.action_dim]),
        task_chunks: Tensor::from_slice(&task_chunks).view([s, cfg.chunk_len, cfg.action_dim]),
        by_skill,
        normalization: norm,
    })
}
