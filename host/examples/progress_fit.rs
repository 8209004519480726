//! How well a model's progress output for one skill follows a dataset's labels, per acting
//! skill: `progress_fit MODEL_DIR DATA_DIR SKILL [THETA]`. Mean label and estimate, mean
//! error, and how often the estimate falls below θ where the label is at or above it (what
//! makes ProGSS take a finished skill up again). For debugging.

use must::dataset::Dataset;
use tch::{Kind, Tensor};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let (model, file) = backbone::load(std::path::Path::new(&args[1]), tch::Device::Cpu)?;
    let ds = Dataset::open(std::path::Path::new(&args[2]))?;
    let skill = &args[3];
    let theta: f64 = args.get(4).map_or(Ok(0.97), |t| t.parse())?;
    let s = must::train::load_samples_normalized(&ds, &model.config, Some(&file.normalization))?;
    let col = ds
        .manifest
        .skills
        .iter()
        .position(|x| &x.name == skill)
        .expect("skill in data");
    let out_col = model
        .skills
        .iter()
        .position(|x| x == skill)
        .expect("skill in model") as i64;
    for (k, idx) in s.by_skill.iter().enumerate() {
        if idx.is_empty() {
            continue;
        }
        let idx_t = Tensor::from_slice(idx);
        let obs = backbone::Observation {
            pick: s.pick.index_select(0, &idx_t),
            pack: s.pack.index_select(0, &idx_t),
            proprio: s.proprio.index_select(0, &idx_t),
            goal: s.goal.index_select(0, &idx_t),
            goal_image: None,
        };
        let out = tch::no_grad(|| model.forward_all(&obs));
        let got = out
            .progress
            .expect("MuST")
            .narrow(1, out_col, 1)
            .squeeze_dim(1);
        let want = s
            .progress
            .index_select(0, &idx_t)
            .narrow(1, col as i64, 1)
            .squeeze_dim(1);
        let err = (&got - &want).abs().mean(Kind::Float).double_value(&[]);
        let done = want.ge(theta);
        let missed = done
            .logical_and(&got.lt(theta))
            .sum(Kind::Float)
            .double_value(&[]);
        println!(
            "acting {:<8} frames {:>6}  label {:.3}  estimate {:.3}  |err| {:.3}  below θ though done {:.1}%",
            ds.manifest.skills[k].name,
            idx.len(),
            want.mean(Kind::Float).double_value(&[]),
            got.mean(Kind::Float).double_value(&[]),
            err,
            100.0 * missed / done.sum(Kind::Float).double_value(&[]).max(1.0)
        );
    }
    Ok(())
}
