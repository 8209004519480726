//! The closed loop's passes through libtorch (a build with the `train` feature): the
//! looks of one tick as tensors, the backbone and ρ, then the chosen heads.

use backbone::{Model, Observation};
use tch::{Kind, Tensor};

use super::model_policy::Look;
use crate::cell;

/// A tensor `[B, ...]`'s values row-major, and the values per row.
fn rows_of(t: &Tensor) -> (Vec<f32>, usize) {
    let b = t.size()[0].max(1) as usize;
    let v = Vec::<f32>::try_from(&t.to_kind(Kind::Float).flatten(0, -1)).unwrap_or_default();
    let w = v.len() / b;
    (v, w)
}

/// The backbone's tokens over `looks` (a row each) and the first `columns` of ρ.
pub(super) fn trunk(
    model: &Model,
    looks: &[&Look],
    columns: usize,
) -> (Tensor, Option<(Vec<f32>, usize)>) {
    let cfg = &model.config;
    let b = looks.len() as i64;
    let images = |pick: bool| {
        let mut data = Vec::with_capacity(looks.len() * looks[0].pick.data.len());
        for l in looks {
            data.extend_from_slice(if pick { &l.pick.data } else { &l.pack.data });
        }
        Tensor::from_slice(&data).view([b, 2, cell::HEIGHT as i64, cell::WIDTH as i64])
    };
    let proprio: Vec<f32> = looks
        .iter()
        .flat_map(|l| l.proprio.iter().copied())
        .collect();
    let goal: Vec<i64> = looks.iter().flat_map(|l| l.goal.iter().copied()).collect();
    // Every look of a run gives its goal the same way.
    let goal_image = looks[0].goal_image.is_some().then(|| {
        let data: Vec<u8> = looks
            .iter()
            .flat_map(|l| l.goal_image.as_ref().map_or(&[][..], |g| &g.data[..]))
            .copied()
            .collect();
        Tensor::from_slice(&data).view([b, 2, cell::HEIGHT as i64, cell::WIDTH as i64])
    });
    let obs = Observation {
        pick: images(true),
        pack: images(false),
        proprio: Tensor::from_slice(&proprio).view([b, cfg.proprio_dim]),
        goal: Tensor::from_slice(&goal).view([b, cfg.goal_tokens]),
        goal_image,
    }
    .to_device(model.device());
    let (tokens, progress) = tch::no_grad(|| {
        let tokens = model.backbone.module.forward_tokens(&obs);
        let progress = model.progress_upto(&tokens, columns);
        (tokens, progress)
    });
    (tokens, progress.as_ref().map(rows_of))
}

/// Each row's chosen head on its tokens (`None`: the row needs no chunk): per row, its
/// normalised chunk `H·A` (empty where `None`). Rows that chose the same head share one
/// pass of it; the heads no row chose do not run.
pub(super) fn heads(model: &Model, all: &Tensor, heads: &[Option<usize>]) -> Vec<Vec<f32>> {
    let mut chunks = vec![Vec::new(); heads.len()];
    let mut distinct: Vec<usize> = heads.iter().flatten().copied().collect();
    distinct.sort_unstable();
    distinct.dedup();
    for head in distinct {
        let rows: Vec<usize> = (0..heads.len())
            .filter(|&r| heads[r] == Some(head))
            .collect();
        let tokens = if rows.len() == heads.len() {
            all.shallow_clone()
        } else {
            let index: Vec<i64> = rows.iter().map(|&r| r as i64).collect();
            all.index_select(0, &Tensor::from_slice(&index).to_device(all.device()))
        };
        let (values, w) = rows_of(&tch::no_grad(|| model.head_chunk(head, &tokens)));
        for (i, &r) in rows.iter().enumerate() {
            chunks[r] = values[i * w..(i + 1) * w].to_vec();
        }
    }
    chunks
}
