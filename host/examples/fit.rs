//! How closely a model's chunks follow the demonstrations of a dataset, per skill:
//! `fit MODEL_DIR DATA_DIR`. Position error in cm over the first 10 and all chunk steps,
//! and how often the suction command agrees. For debugging.

use must::dataset::Dataset;
use tch::{Kind, Tensor};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let (model, file) = backbone::load(std::path::Path::new(&args[1]), tch::Device::Cpu)?;
    let ds = Dataset::open(std::path::Path::new(&args[2]))?;
    let s = must::train::load_samples(&ds, &model.config)?;
    let dn = &s.normalization;
    let mn = &file.normalization;
    let denorm = |t: &Tensor, n: &backbone::Normalization| {
        let std = Tensor::from_slice(&n.action_std);
        let mean = Tensor::from_slice(&n.action_mean);
        t * std + mean
    };
    for (k, idx) in s.by_skill.iter().enumerate() {
        if idx.is_empty() {
            continue;
        }
        let idx_t = Tensor::from_slice(idx);
        let obs = backbone::Observation {
            pick: s.pick.index_select(0, &idx_t).to_kind(Kind::Float),
            pack: s.pack.index_select(0, &idx_t).to_kind(Kind::Float),
            proprio: s.proprio.index_select(0, &idx_t),
            goal: s.goal.index_select(0, &idx_t),
            goal_image: None,
        };
        let out = tch::no_grad(|| model.forward_all(&obs));
        let head = if out.chunks.len() > 1 { k } else { 0 };
        let chunks = if out.chunks.len() > 1 {
            &s.skill_chunks
        } else {
            &s.task_chunks
        };
        let err = (&out.chunks[head] - chunks.index_select(0, &idx_t)).abs();
        let l1 = err.mean(Kind::Float).double_value(&[]);
        let per_dim = err.mean_dim([0i64, 1].as_slice(), false, Kind::Float);
        println!(
            "normalised L1 {l1:.4} per dim {:?}",
            Vec::<f32>::try_from(&per_dim).unwrap()
        );
        let pred = denorm(&out.chunks[head], mn);
        let truth = denorm(&chunks.index_select(0, &idx_t), dn);
        let pos_err = (pred.narrow(2, 0, 3) - truth.narrow(2, 0, 3))
            .square()
            .sum_dim_intlist([2i64].as_slice(), false, Kind::Float)
            .sqrt();
        let e10 = pos_err.narrow(1, 0, 10).mean(Kind::Float).double_value(&[]) * 100.0;
        let e50 = pos_err.mean(Kind::Float).double_value(&[]) * 100.0;
        let sp = pred.narrow(2, 6, 1);
        let st = truth.narrow(2, 6, 1);
        let sign = |t: &Tensor| t.gt(0.5).to_kind(Kind::Int) - t.lt(-0.5).to_kind(Kind::Int);
        let agree = sign(&sp)
            .eq_tensor(&sign(&st))
            .to_kind(Kind::Float)
            .mean(Kind::Float);
        println!(
            "{:>5}: {:>5} samples  pos err first10 {:.2} cm  all {:.2} cm  suction agree {:.1}%",
            ds.manifest.skills[k].name,
            idx.len(),
            e10,
            e50,
            agree.double_value(&[]) * 100.0
        );
    }
    Ok(())
}
