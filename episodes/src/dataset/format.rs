//! The dataset on disk: a folder with `dataset.json` and one safetensors file per episode.
//!
//! ```text
//! DIR/dataset.json             manifest: format, cell version, skills, episodes, shapes
//! DIR/episodes/000000.safetensors
//!     proprio      f32 [T, 8]    tool position, rotation vector, suction on, attached
//!     actions      f32 [T, 7]    commanded position, rotation vector (after the speed limits), suction level (+1 on, -1 off)
//!     skill        i32 [T]       index into the manifest's skills
//!     segment      i32 [T]
//!     contact      u8  [T]
//!     perturbed    u8  [T]       the step ran a perturbed action (not the expert's)
//!     progress     f32 [T, N]    labels of paper §IV-B, one column per skill
//!     object_pose  f32 [T, 7]    privileged: position, quaternion xyzw (debugging only)
//!     pick_images  u8  [K, 2, 48, 60]   every obs_stride steps: height, class mask
//!     pack_images  u8  [K, 2, 48, 60]
//!     goal_image   u8  [2, 48, 60]
//! ```
//! Python reads an episode with `safetensors.numpy.load_file(path)`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use serde::{Deserialize, Serialize};

use crate::cell::{CELL_VERSION, CHANNELS, HEIGHT, Image, WIDTH};
use crate::episode::{ACTION_DIM, PROPRIO_DIM, Perturbation, Recording};

pub const FORMAT: &str = "must-dataset";
/// v2: suction as a level, the `perturbed` flags and the manifest's `perturbation`.
pub const FORMAT_VERSION: u32 = 2;
pub const MANIFEST: &str = "dataset.json";

/// A skill that made the dataset.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SkillEntry {
    pub name: String,
    pub version: String,
    pub segments: Vec<String>,
    /// Longest execution among this skill's demonstrations (`M` of the labels).
    pub max_execution: usize,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EpisodeEntry {
    pub file: String,
    pub seed: u64,
    pub object: String,
    pub goal: String,
    pub steps: usize,
    pub instruction: String,
    /// A world-change redo of the last skill recorded after episode `seed` (see
    /// `must collect --redo`); absent in datasets without redos.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub redo: bool,
    /// Recorded from a disturbance of episode `seed` on (see `must collect --disturb`): the
    /// experts taking the task up again from where the world left it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub disturbed: Option<crate::episode::DisturbKind>,
    /// The order the skills ran in (indices into `skills`), for a task of several
    /// sequences; absent where the episode ran the manifest's `sequence`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sequence: Option<Vec<u16>>,
    /// The start region the episode began in, for a task of several sequences.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub region: Option<String>,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format: String,
    pub format_version: u32,
    pub cell_version: String,
    pub task: String,
    pub seed: u64,
    pub skills: Vec<SkillEntry>,
    /// The task's sequence as indices into `skills`.
    pub sequence: Vec<u16>,
    pub obs_stride: u64,
    /// The perturbations the episodes were recorded under.
    pub perturbation: Perturbation,
    pub image_shape: [usize; 3],
    pub proprio_dim: usize,
    pub action_dim: usize,
    pub episodes: Vec<EpisodeEntry>,
    /// Which part of a sharded collection this is (`collect --shard`); absent for a whole
    /// dataset, which is what `must merge` makes of the parts.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<crate::shard::Shard>,
    /// What the cameras did to the recorded images (`collect --camera-noise`); absent for
    /// the exact camera.
    #[serde(default, skip_serializing_if = "crate::cell::CameraNoise::is_exact")]
    pub camera_noise: crate::cell::CameraNoise,
}

impl Manifest {
    pub fn new(
        task: &str,
        seed: u64,
        skills: Vec<SkillEntry>,
        sequence: Vec<u16>,
        obs_stride: u64,
        perturbation: Perturbation,
    ) -> Manifest {
        Manifest {
            format: FORMAT.into(),
            format_version: FORMAT_VERSION,
            cell_version: CELL_VERSION.into(),
            task: task.into(),
            seed,
            skills,
            sequence,
            obs_stride,
            perturbation,
            image_shape: [CHANNELS, HEIGHT, WIDTH],
            proprio_dim: PROPRIO_DIM,
            action_dim: ACTION_DIM,
            episodes: Vec::new(),
            shard: None,
            camera_noise: crate::cell::CameraNoise::EXACT,
        }
    }
}

/// Numbers' little-endian bytes (`f32::to_le_bytes` and the like), end to end.
///
/// A loop of slice copies rather than a byte iterator: the light build compiles this crate
/// unoptimised, where a chain of iterator adapters costs a call per byte (it made `collect`
/// 60% slower there; docs/experiments.md).
pub(super) fn le_bytes<const N: usize>(v: impl Iterator<Item = [u8; N]>) -> Vec<u8> {
    let mut out = Vec::with_capacity(N * v.size_hint().0);
    for b in v {
        out.extend_from_slice(&b);
    }
    out
}

fn images(v: &[Image]) -> Vec<u8> {
    let mut out = Vec::with_capacity(v.len() * Image::LEN);
    for i in v {
        out.extend_from_slice(&i.data);
    }
    out
}

/// Serialise one episode (with its labels) to safetensors bytes.
pub fn encode_episode(
    rec: &Recording,
    progress: &[Vec<f32>],
    meta: HashMap<String, String>,
) -> anyhow::Result<Vec<u8>> {
    let t = rec.steps.len();
    let n = progress.first().map_or(0, |r| r.len());
    let goal = rec
        .goal_image
        .as_ref()
        .ok_or_else(|| anyhow::anyhow!("episode has no goal image"))?;
    let buffers: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)> = vec![
        (
            "proprio",
            Dtype::F32,
            vec![t, PROPRIO_DIM],
            le_bytes(
                rec.steps
                    .iter()
                    .flat_map(|s| s.proprio)
                    .map(f32::to_le_bytes),
            ),
        ),
        (
            "actions",
            Dtype::F32,
            vec![t, ACTION_DIM],
            le_bytes(
                rec.steps
                    .iter()
                    .flat_map(|s| s.action)
                    .map(f32::to_le_bytes),
            ),
        ),
        (
            "skill",
            Dtype::I32,
            vec![t],
            le_bytes(rec.steps.iter().map(|s| (s.skill as i32).to_le_bytes())),
        ),
        (
            "segment",
            Dtype::I32,
            vec![t],
            le_bytes(rec.steps.iter().map(|s| (s.segment as i32).to_le_bytes())),
        ),
        (
            "contact",
            Dtype::U8,
            vec![t],
            rec.steps.iter().map(|s| s.contact as u8).collect(),
        ),
        (
            "perturbed",
            Dtype::U8,
            vec![t],
            rec.steps.iter().map(|s| s.perturbed as u8).collect(),
        ),
        (
            "progress",
            Dtype::F32,
            vec![t, n],
            le_bytes(progress.iter().flatten().copied().map(f32::to_le_bytes)),
        ),
        (
            "object_pose",
            Dtype::F32,
            vec![t, 7],
            le_bytes(
                rec.steps
                    .iter()
                    .flat_map(|s| s.object_pose)
                    .map(f32::to_le_bytes),
            ),
        ),
        (
            "pick_images",
            Dtype::U8,
            vec![rec.pick_images.len(), CHANNELS, HEIGHT, WIDTH],
            images(&rec.pick_images),
        ),
        (
            "pack_images",
            Dtype::U8,
            vec![rec.pack_images.len(), CHANNELS, HEIGHT, WIDTH],
            images(&rec.pack_images),
        ),
        (
            "goal_image",
            Dtype::U8,
            vec![CHANNELS, HEIGHT, WIDTH],
            goal.data.clone(),
        ),
    ];
    let views = buffers
        .iter()
        .map(|(name, dtype, shape, data)| {
            Ok((*name, TensorView::new(*dtype, shape.clone(), data)?))
        })
        .collect::<Result<Vec<_>, safetensors::SafeTensorError>>()?;
    sorted_header(safetensors::serialize(views, Some(meta))?)
}

/// Safetensors bytes with their JSON header's keys in sorted order, so that a seed fixes an
/// episode file byte for byte: `safetensors::serialize` writes the metadata map in a
/// `HashMap`'s order, which differs from run to run. Only the order of the keys changes
/// (every tensor's offsets are explicit), and the header keeps its length and padding.
pub(super) fn sorted_header(bytes: Vec<u8>) -> anyhow::Result<Vec<u8>> {
    let bad = || anyhow::anyhow!("safetensors bytes without a whole header");
    let len = u64::from_le_bytes(bytes.get(..8).ok_or_else(bad)?.try_into()?) as usize;
    let header = bytes.get(8..8 + len).ok_or_else(bad)?;
    // serde_json's map is a BTreeMap (no `preserve_order` in this workspace): sorted keys.
    let value: serde_json::Value = serde_json::from_slice(header)?;
    let mut sorted = serde_json::to_vec(&value)?;
    anyhow::ensure!(sorted.len() <= len, "a sorted safetensors header grew");
    sorted.resize(len, b' ');
    let mut out = Vec::with_capacity(bytes.len());
    out.extend_from_slice(&bytes[..8]);
    out.extend_from_slice(&sorted);
    out.extend_from_slice(&bytes[8 + len..]);
    Ok(out)
}

/// One episode read back.
#[derive(Clone, Debug)]
pub struct EpisodeData {
    pub proprio: Vec<[f32; PROPRIO_DIM]>,
    pub actions: Vec<[f32; ACTION_DIM]>,
    pub skill: Vec<i32>,
    pub segment: Vec<i32>,
    pub contact: Vec<bool>,
    pub perturbed: Vec<bool>,
    /// `[T][N]`.
    pub progress: Vec<Vec<f32>>,
    pub pick_images: Vec<u8>,
    pub pack_images: Vec<u8>,
    pub goal_image: Vec<u8>,
    pub metadata: HashMap<String, String>,
}

pub(super) fn tensor<'a>(
    st: &'a SafeTensors,
    name: &str,
    dtype: Dtype,
    shape: &[usize],
    file: &Path,
) -> anyhow::Result<TensorView<'a>> {
    let t = st
        .tensor(name)
        .map_err(|_| anyhow::anyhow!("{}: missing tensor `{name}`", file.display()))?;
    if t.dtype() != dtype || t.shape() != shape {
        anyhow::bail!(
            "{}: tensor `{name}` is {:?} {:?}, expected {:?} {:?}",
            file.display(),
            t.dtype(),
            t.shape(),
            dtype,
            shape
        );
    }
    Ok(t)
}

fn f32s(data: &[u8]) -> Vec<f32> {
    data.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

pub(super) fn i32s(data: &[u8]) -> Vec<i32> {
    data.chunks_exact(4)
        .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// Read and check one episode file against its manifest entry.
pub fn decode_episode(
    file: &Path,
    entry: &EpisodeEntry,
    manifest: &Manifest,
) -> anyhow::Result<EpisodeData> {
    let bytes = std::fs::read(file).map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| {
        anyhow::anyhow!(
            "{}: truncated or corrupt safetensors file ({e})",
            file.display()
        )
    })?;
    let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| {
        anyhow::anyhow!(
            "{}: truncated or corrupt safetensors file ({e})",
            file.display()
        )
    })?;
    let metadata = header.metadata().clone().unwrap_or_default();
    let cell = metadata
        .get("cell_version")
        .map(String::as_str)
        .unwrap_or("none");
    if cell != CELL_VERSION {
        anyhow::bail!(
            "{}: recorded by cell version `{cell}`, this host's cell is `{CELL_VERSION}`",
            file.display()
        );
    }
    let t = entry.steps;
    let n = manifest.skills.len();
    let k = t.div_ceil(manifest.obs_stride as usize);
    let [c, h, w] = manifest.image_shape;
    let proprio = f32s(tensor(&st, "proprio", Dtype::F32, &[t, PROPRIO_DIM], file)?.data());
    let actions = f32s(tensor(&st, "actions", Dtype::F32, &[t, ACTION_DIM], file)?.data());
    let progress = f32s(tensor(&st, "progress", Dtype::F32, &[t, n], file)?.data());
    Ok(EpisodeData {
        proprio: proprio
            .chunks_exact(PROPRIO_DIM)
            .map(|c| c.try_into().unwrap())
            .collect(),
        actions: actions
            .chunks_exact(ACTION_DIM)
            .map(|c| c.try_into().unwrap())
            .collect(),
        skill: i32s(tensor(&st, "skill", Dtype::I32, &[t], file)?.data()),
        segment: i32s(tensor(&st, "segment", Dtype::I32, &[t], file)?.data()),
        contact: tensor(&st, "contact", Dtype::U8, &[t], file)?
            .data()
            .iter()
            .map(|&b| b != 0)
            .collect(),
        perturbed: tensor(&st, "perturbed", Dtype::U8, &[t], file)?
            .data()
            .iter()
            .map(|&b| b != 0)
            .collect(),
        progress: progress
            .chunks_exact(n.max(1))
            .map(|c| c.to_vec())
            .collect(),
        pick_images: tensor(&st, "pick_images", Dtype::U8, &[k, c, h, w], file)?
            .data()
            .to_vec(),
        pack_images: tensor(&st, "pack_images", Dtype::U8, &[k, c, h, w], file)?
            .data()
            .to_vec(),
        goal_image: tensor(&st, "goal_image", Dtype::U8, &[c, h, w], file)?
            .data()
            .to_vec(),
        metadata,
    })
}

/// A dataset folder, opened and checked.
#[derive(Clone, Debug)]
pub struct Dataset {
    pub dir: PathBuf,
    pub manifest: Manifest,
}

impl Dataset {
    /// Open a dataset: the manifest must parse, be of this format and cell version, and
    /// every episode file it lists must be present with a readable header.
    pub fn open(dir: &Path) -> anyhow::Result<Dataset> {
        let path = dir.join(MANIFEST);
        let text = std::fs::read_to_string(&path).map_err(|e| {
            anyhow::anyhow!(
                "{}: not a dataset or truncated (cannot read {MANIFEST}: {e})",
                dir.display()
            )
        })?;
        let manifest: Manifest = serde_json::from_str(&text)
            .map_err(|e| anyhow::anyhow!("{}: malformed manifest ({e})", path.display()))?;
        if manifest.format != FORMAT || manifest.format_version != FORMAT_VERSION {
            anyhow::bail!(
                "{}: format `{}` v{}, expected `{FORMAT}` v{FORMAT_VERSION}",
                path.display(),
                manifest.format,
                manifest.format_version
            );
        }
        if manifest.cell_version != CELL_VERSION {
            anyhow::bail!(
                "{}: made by cell version `{}`, this host's cell is `{CELL_VERSION}`",
                dir.display(),
                manifest.cell_version
            );
        }
        if manifest.episodes.is_empty() {
            anyhow::bail!("{}: the dataset has no episodes", dir.display());
        }
        if manifest.obs_stride == 0 {
            anyhow::bail!(
                "{}: obs_stride is 0; images are recorded every obs_stride steps, at least 1",
                path.display()
            );
        }
        if manifest.image_shape != [CHANNELS, HEIGHT, WIDTH] {
            anyhow::bail!(
                "{}: image_shape {:?} is not this cell's camera image {:?}",
                path.display(),
                manifest.image_shape,
                [CHANNELS, HEIGHT, WIDTH]
            );
        }
        for e in &manifest.episodes {
            let file = dir.join(&e.file);
            let bytes = std::fs::read(&file).map_err(|err| {
                anyhow::anyhow!(
                    "{}: truncated dataset, episode {} is missing ({err})",
                    dir.display(),
                    e.file
                )
            })?;
            SafeTensors::deserialize(&bytes).map_err(|err| {
                anyhow::anyhow!(
                    "{}: truncated or corrupt safetensors file ({err})",
                    file.display()
                )
            })?;
        }
        Ok(Dataset {
            dir: dir.to_path_buf(),
            manifest,
        })
    }

    /// Refuse a dataset whose skills differ from `skills` (name, version) in order; a
    /// later patch of a skill than the one that recorded it fits (`plugins::version_fits`).
    pub fn check_skills(&self, skills: &[(String, String)]) -> anyhow::Result<()> {
        let have: Vec<(String, String)> = self
            .manifest
            .skills
            .iter()
            .map(|s| (s.name.clone(), s.version.clone()))
            .collect();
        let fits = have.len() == skills.len()
            && have
                .iter()
                .zip(skills)
                .all(|((hn, hv), (n, v))| hn == n && crate::plugins::version_fits(hv, v));
        if !fits {
            let fmt = |v: &[(String, String)]| {
                v.iter()
                    .map(|(n, v)| format!("{n} {v}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            anyhow::bail!(
                "{}: made by skills [{}], but the loaded plugins are [{}]",
                self.dir.display(),
                fmt(&have),
                fmt(skills)
            );
        }
        Ok(())
    }

    pub fn episode(&self, i: usize) -> anyhow::Result<EpisodeData> {
        let e = &self.manifest.episodes[i];
        decode_episode(&self.dir.join(&e.file), e, &self.manifest)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sorted_header_reads_back_the_same_and_repeats_byte_for_byte() {
        let data = [1u8, 2, 3, 4, 5, 6, 7, 8];
        let bytes = |meta: Vec<(&str, &str)>| {
            let meta: HashMap<String, String> = meta
                .into_iter()
                .map(|(k, v)| (k.into(), v.into()))
                .collect();
            let view = TensorView::new(Dtype::U8, vec![2, 4], &data).unwrap();
            sorted_header(safetensors::serialize([("x", view)], Some(meta)).unwrap()).unwrap()
        };
        // The same map built in two orders (and so, often, iterated in two orders).
        let keys = [("task", "t"), ("seed", "9"), ("object", "o"), ("goal", "g")];
        let a = bytes(keys.to_vec());
        // Without the sorting, 8 maps all iterating in one order of 24 would be a fluke.
        for _ in 0..8 {
            assert_eq!(a, bytes(keys.iter().rev().copied().collect()));
        }
        let st = SafeTensors::deserialize(&a).unwrap();
        assert_eq!(st.tensor("x").unwrap().data(), &data);
        let (_, header) = SafeTensors::read_metadata(&a).unwrap();
        assert_eq!(header.metadata().as_ref().unwrap()["seed"], "9");
    }
}
