//! A dataset turned into training tensors: one sample per recorded camera frame.

use std::collections::BTreeMap;

use backbone::{ModelConfig, Normalization, tokenize};
use tch::{Kind, Tensor};

use crate::cell::Image;
use crate::dataset::{Dataset, EpisodeData, segment_bounds};
use crate::episode::{ACTION_DIM, PROPRIO_DIM, to_tool_frame};

/// Every sample of a dataset, in memory.
pub struct Samples {
    pub pick: Tensor,
    pub pack: Tensor,
    /// Standardised proprio (see [`Normalization::proprio`]).
    pub proprio: Tensor,
    pub goal: Tensor,
    /// `[E, 2, H, W]`: each episode's goal image, as recorded.
    pub goal_images: Tensor,
    /// `[S]`: the episode each sample is from (a row of `goal_images`).
    pub episode_of: Tensor,
    /// `[S, N]` progress labels.
    pub progress: Tensor,
    /// `[S, H, A]` normalised chunks, in the tool's frame at the sample, that stop at the end of the acting skill (then repeat
    /// its last action): what that skill's head learns.
    pub skill_chunks: Tensor,
    /// `[S, H, A]` normalised chunks that run on across skills: what a single head learns.
    pub task_chunks: Tensor,
    /// Sample indices per skill (index into the dataset's skills).
    pub by_skill: Vec<Vec<i64>>,
    pub normalization: Normalization,
    /// Mean upper progress bound of each segment, for the skills of several segments.
    pub segment_bounds: BTreeMap<String, Vec<f32>>,
}

impl Samples {
    pub fn len(&self) -> usize {
        self.by_skill.iter().map(Vec::len).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Per-dimension mean and standard deviation of rows `dim` apart.
fn stats(rows: &[f32], dim: usize) -> (Vec<f32>, Vec<f32>) {
    let mut sum = vec![0f64; dim];
    let mut sq = vec![0f64; dim];
    for row in rows.chunks(dim) {
        for d in 0..dim {
            sum[d] += row[d] as f64;
            sq[d] += (row[d] as f64).powi(2);
        }
    }
    let n = (rows.len() / dim).max(1) as f64;
    let mean = sum.iter().map(|s| (s / n) as f32).collect();
    // A floor on the spread keeps a near-constant dimension from blowing up.
    let std = (0..dim)
        .map(|d| ((sq[d] / n - (sum[d] / n).powi(2)).max(0.0).sqrt() as f32).max(0.01))
        .collect();
    (mean, std)
}

fn normalize_rows(rows: &mut [f32], norm: &Normalization) {
    for row in rows.chunks_mut(ACTION_DIM) {
        for ((v, mean), std) in row.iter_mut().zip(&norm.action_mean).zip(&norm.action_std) {
            *v = (*v - mean) / std;
        }
    }
}

/// Load every sample of `ds` for a model of `cfg`, normalised by the dataset's own statistics.
pub fn load(ds: &Dataset, cfg: &ModelConfig) -> anyhow::Result<Samples> {
    load_normalized(ds, cfg, None)
}

/// The same, normalised by `norm` when given: a frozen backbone reads proprio and its heads
/// predict actions in the statistics it was trained with, whatever new data comes along.
pub fn load_normalized(
    ds: &Dataset,
    cfg: &ModelConfig,
    norm: Option<&Normalization>,
) -> anyhow::Result<Samples> {
    load_with(ds, cfg, norm, Rows::Steps)
}

/// The samples of `ds` for heads that give the rest of a skill from one look
/// (`must open-loop`): a sample's skill chunk is the skill's remaining demonstrated path,
/// from the sample to the skill's last step, resampled evenly along its length (see
/// [`path_rows`]). A sample whose rest of the skill holds a perturbed step is left out (run
/// open loop, nothing would bring the tool back).
pub fn load_trajectories(
    ds: &Dataset,
    cfg: &ModelConfig,
    norm: &Normalization,
) -> anyhow::Result<Samples> {
    load_with(ds, cfg, Some(norm), Rows::RestOfSkill)
}

/// What a chunk's rows are.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Rows {
    /// The next `chunk_len` steps' actions.
    Steps,
    /// The rest of the skill, resampled along its path onto `chunk_len` rows.
    RestOfSkill,
}

/// Path length a radian of rotation counts as, metres (a turn of the cup as long as a
/// 10 cm move).
const ROTATION_LENGTH: f32 = 0.1;
/// Path length a suction switch counts as, metres: the switch gets rows of its own.
const SUCTION_LENGTH: f32 = 0.02;

/// The steps of `actions` (`[from, to]` of an episode's actions) at `h` points evenly spaced
/// along their path: the distance moved, rotations and suction switches counted as above.
/// Spaced by path rather than by time, the demonstrations line up where their timing
/// differs (a wait while the cup turns, a descent that lasts until it touches), so that a
/// row's regression is not a blur of the phases before and after.
pub fn path_rows(actions: &[[f32; ACTION_DIM]], h: usize) -> Vec<usize> {
    let mut length = vec![0f32; actions.len()];
    for i in 1..actions.len() {
        let (a, b) = (&actions[i - 1], &actions[i]);
        let moved = (0..3).map(|d| (b[d] - a[d]).powi(2)).sum::<f32>().sqrt();
        let turned = (3..6).map(|d| (b[d] - a[d]).powi(2)).sum::<f32>().sqrt();
        let switched = if (a[6] > 0.0) != (b[6] > 0.0) {
            SUCTION_LENGTH
        } else {
            0.0
        };
        length[i] = length[i - 1] + moved + ROTATION_LENGTH * turned + switched;
    }
    let total = length.last().copied().unwrap_or(0.0);
    let mut at = 0;
    (0..h)
        .map(|j| {
            let want = total * j as f32 / (h - 1).max(1) as f32;
            while at + 1 < length.len() && length[at] < want {
                at += 1;
            }
            at
        })
        .collect()
}

fn load_with(
    ds: &Dataset,
    cfg: &ModelConfig,
    norm: Option<&Normalization>,
    rows: Rows,
) -> anyhow::Result<Samples> {
    let episodes = (0..ds.manifest.episodes.len())
        .map(|i| ds.episode(i))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let h = cfg.chunk_len as usize;
    let stride = ds.manifest.obs_stride as usize;
    let n_skills = ds.manifest.skills.len();
    let img = Image::LEN;
    let (mut pick, mut pack, mut proprio, mut goal, mut progress) =
        (vec![], vec![], vec![], vec![], vec![]);
    let (mut goal_images, mut episode_of) = (Vec::with_capacity(episodes.len() * img), vec![]);
    let (mut skill_chunks, mut task_chunks) = (vec![], vec![]);
    let mut by_skill = vec![Vec::new(); n_skills];
    let mut s = 0i64;
    let clean_images = !ds.manifest.camera_noise.is_exact();
    for (i, ep) in episodes.iter().enumerate() {
        let t = ep.actions.len();
        if ep.goal_image.len() != img {
            anyhow::bail!(
                "{}: episode {} has a goal image of {} bytes, not the cell's {img}",
                ds.dir.display(),
                ds.manifest.episodes[i].file,
                ep.goal_image.len()
            );
        }
        goal_images.extend_from_slice(&ep.goal_image);
        let tokens = tokenize(
            &ds.manifest.episodes[i].instruction,
            cfg.goal_tokens as usize,
        );
        for (k, step) in (0..t).step_by(stride).enumerate() {
            let skill = ep.skill[step];
            let skill_end = (step..t).find(|&j| ep.skill[j] != skill).unwrap_or(t);
            // A chunk that holds a perturbed step would teach the perturbation itself.
            let window = match rows {
                Rows::Steps => step..(step + h).min(t),
                Rows::RestOfSkill => step..skill_end,
            };
            if ep.perturbed[window].iter().any(|&p| p) {
                continue;
            }
            // What a noisy camera recorded is cleaned as the closed loop cleans what it
            // sees. The exact camera's renders pass the cleaning unchanged but for a speck in
            // about 1 of 1 300 images, so they are trained on as recorded: the shipped recipe
            // then gives the shipped models bit for bit.
            for (images, out) in [(&ep.pick_images, &mut pick), (&ep.pack_images, &mut pack)] {
                let mut frame = crate::cell::Image {
                    data: images[k * img..(k + 1) * img].to_vec(),
                };
                if clean_images {
                    crate::perception::clean(&mut frame);
                }
                out.extend_from_slice(&frame.data);
            }
            proprio.extend_from_slice(&ep.proprio[step]);
            goal.extend_from_slice(&tokens);
            progress.extend_from_slice(&ep.progress[step]);
            check_step(ds, i, ep, step, h, n_skills)?;
            // Chunks in the frame of the tool as observed (see `to_tool_frame`).
            let here = &ep.proprio[step];
            let along = match rows {
                Rows::Steps => Vec::new(),
                Rows::RestOfSkill => path_rows(&ep.actions[step..skill_end], h),
            };
            for j in 0..h {
                let at = match rows {
                    Rows::Steps => step + j,
                    Rows::RestOfSkill => step + along[j],
                };
                let a = &ep.actions[at.min(skill_end - 1)];
                skill_chunks.extend(to_tool_frame(a, here));
                let a = &ep.actions[at.min(t - 1)];
                task_chunks.extend(to_tool_frame(a, here));
            }
            by_skill[skill as usize].push(s);
            episode_of.push(i as i64);
            s += 1;
        }
    }
    // Statistics of what the heads predict: the single head's chunks cover the skills'.
    let (action_mean, action_std) = stats(&task_chunks, ACTION_DIM);
    let (proprio_mean, proprio_std) = stats(&proprio, PROPRIO_DIM);
    let norm = norm.cloned().unwrap_or(Normalization {
        action_mean,
        action_std,
        proprio_mean,
        proprio_std,
    });
    normalize_rows(&mut skill_chunks, &norm);
    normalize_rows(&mut task_chunks, &norm);
    let proprio: Vec<f32> = proprio
        .chunks(PROPRIO_DIM)
        .flat_map(|p| norm.proprio(p))
        .collect();
    let (ih, iw) = (cfg.image_height, cfg.image_width);
    let segment_bounds = mean_segment_bounds(ds, &episodes);
    Ok(Samples {
        pick: Tensor::from_slice(&pick).view([s, 2, ih, iw]),
        pack: Tensor::from_slice(&pack).view([s, 2, ih, iw]),
        proprio: Tensor::from_slice(&proprio).view([s, cfg.proprio_dim]),
        goal: Tensor::from_slice(&goal)
            .view([s, cfg.goal_tokens])
            .to_kind(Kind::Int64),
        goal_images: Tensor::from_slice(&goal_images).view([episodes.len() as i64, 2, ih, iw]),
        episode_of: Tensor::from_slice(&episode_of),
        progress: Tensor::from_slice(&progress).view([s, n_skills as i64]),
        skill_chunks: Tensor::from_slice(&skill_chunks).view([s, cfg.chunk_len, cfg.action_dim]),
        task_chunks: Tensor::from_slice(&task_chunks).view([s, cfg.chunk_len, cfg.action_dim]),
        by_skill,
        normalization: norm,
        segment_bounds,
    })
}

/// Refuse sample `step` of episode `i` (`ep`) of `ds` if it names a skill the dataset lacks
/// or holds a non-finite number in its proprio, its progress or its chunk of `h` actions.
fn check_step(
    ds: &Dataset,
    i: usize,
    ep: &EpisodeData,
    step: usize,
    h: usize,
    n_skills: usize,
) -> anyhow::Result<()> {
    let skill = ep.skill[step];
    let t = ep.actions.len();
    if skill as usize >= n_skills {
        anyhow::bail!(
            "{}: episode {} names skill {skill} at step {step}, but the dataset has {n_skills} skills",
            ds.dir.display(),
            ds.manifest.episodes[i].file
        );
    }
    let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
    let window = step..(step + h).min(t);
    if !finite(&ep.proprio[step])
        || !finite(&ep.progress[step])
        || !ep.actions[window].iter().all(|a| finite(a))
    {
        anyhow::bail!(
            "{}: episode {} holds a non-finite proprio, action or progress value near step {step}",
            ds.dir.display(),
            ds.manifest.episodes[i].file
        );
    }
    Ok(())
}

/// Per skill of several segments: each segment's upper progress bound, averaged over the
/// episodes where the skill acted (ProGSS compares ρ against them).
fn mean_segment_bounds(ds: &Dataset, episodes: &[EpisodeData]) -> BTreeMap<String, Vec<f32>> {
    let mut out = BTreeMap::new();
    for (i, skill) in ds.manifest.skills.iter().enumerate() {
        let k = skill.segments.len();
        if k < 2 {
            continue;
        }
        let found: Vec<Vec<f32>> = episodes
            .iter()
            .filter_map(|ep| segment_bounds(&ep.skill, &ep.segment, &ep.progress, i, k))
            .collect();
        if found.is_empty() {
            continue;
        }
        let mean = (0..k)
            .map(|j| found.iter().map(|b| b[j]).sum::<f32>() / found.len() as f32)
            .collect();
        out.insert(skill.name.clone(), mean);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(z: f32, suction: f32) -> [f32; ACTION_DIM] {
        [0.0, 0.0, z, 0.0, 0.0, 0.0, suction]
    }

    #[test]
    fn path_rows_space_the_rows_along_the_path_not_in_time() {
        // A wait of 20 steps, a 10 cm descent in 10 steps, the suction on, a 10 cm lift.
        let mut actions = vec![at(0.2, -1.0); 20];
        actions.extend((1..=10).map(|i| at(0.2 - 0.01 * i as f32, -1.0)));
        actions.push(at(0.1, 1.0));
        actions.extend((1..=10).map(|i| at(0.1 + 0.01 * i as f32, 1.0)));
        let rows = path_rows(&actions, 5);
        assert_eq!(rows.len(), 5);
        assert_eq!(rows[0], 0);
        assert_eq!(*rows.last().unwrap(), actions.len() - 1);
        // The wait takes no rows of its own: the second row is already on the way down.
        assert!(actions[rows[1]][2] < 0.2, "{rows:?}");
        // The rows are in order along the path.
        assert!(rows.windows(2).all(|w| w[0] <= w[1]), "{rows:?}");
        // A path that does not move keeps its first step.
        assert_eq!(path_rows(&vec![at(0.2, 1.0); 7], 3), vec![0, 0, 0]);
    }
}
