//! Print a model-driven episode:
//! `trace_model MODEL_DIR SEED [INFER_EVERY [GOAL [HYSTERESIS [ENSEMBLE_DECAY]]]]`, the skill
//! sequence from `MUST_SEQUENCE` (default `flip,pick,pack,push`). For debugging.

use must::cell::{self, Catalogue, Cell};
use must::plugins::{Registry, default_plugin_dir};
use skill_api::{Corner, geom};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::PathBuf::from(&args[1]);
    let seed: u64 = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(0);
    let every: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(50);
    let goal = match args.get(4).map(String::as_str) {
        Some("top-right") => Corner::TopRight,
        Some("bottom-left") => Corner::BottomLeft,
        Some("bottom-right") => Corner::BottomRight,
        _ => Corner::TopLeft,
    };
    let hysteresis: f32 = args.get(5).map(|s| s.parse()).transpose()?.unwrap_or(0.0);
    let ensemble: Option<f32> = args.get(6).map(|s| s.parse()).transpose()?;
    let plugin_dir = default_plugin_dir().map(|d| d.parent().unwrap().to_path_buf());
    let reg = Registry::discover(&[], plugin_dir.as_deref())?;
    let names = std::env::var("MUST_SEQUENCE").unwrap_or_else(|_| "flip,pick,pack,push".into());
    let seq: Vec<_> = names.split(',').map(|n| reg.get(n).unwrap()).collect();
    let (model, file) = backbone::load(&dir, tch::Device::Cpu)?;
    let policy = must::eval::model::bind(
        &model,
        &file,
        &dir,
        &seq,
        &reg.plugins,
        must::eval::model::LoopSettings {
            infer_every: every,
            ensemble,
            hysteresis,
            thresholds: Vec::new(),
            skill_hysteresis: Vec::new(),
        },
    )?;
    let object = Catalogue::builtin().get("long-box")?.spec.clone();
    let spec = must::episode::EpisodeSpec {
        seed,
        object: &object,
        goal,
        step_limit: 1500,
        hold_steps: 100,
        obs_stride: 1,
        perturbation: must::episode::Perturbation::NONE,
        redo: 0.0,
        camera: must::cell::CameraNoise::EXACT,
        scene: None,
    };
    let scene = seq[0]
        .instantiate()
        .unwrap()
        .sample_scene(seed, &object, &cell::geometry(), spec.goal)
        .unwrap();
    let c = Cell::new(&object, &scene);
    println!(
        "start obj {:?} tool {:?}",
        c.view().object.pose,
        c.view().tool.pose
    );
    // What the model never sees: the object's pose, how far it is from square, and its gaps
    // to the goal corner's walls (push succeeds within 5° and 2 cm).
    let (out, _) = must::episode::run_model_observed(&seq, &policy, &spec, |seen| {
        let (view, i) = (seen.view, seen.inference);
        let r = |v: [f32; 3]| v.map(|x| (x * 1000.0).round() / 1000.0);
        let obj = &view.object;
        let gaps = geom::corner_gaps(view);
        println!(
            "{:>5} {:?} {:?} tool {:?} -> {:?} suction {} | obj {:?} attached {} square {:+.1}° gaps {:?} cm",
            i.step,
            i.chosen,
            i.progress
                .iter()
                .map(|x| (x * 100.0).round() / 100.0)
                .collect::<Vec<_>>(),
            r(i.tool),
            r(i.target),
            i.suction,
            r(obj.pose.pos),
            view.tool.attached,
            geom::yaw_to_square(geom::long_axis_yaw(obj)).to_degrees(),
            gaps.map(|g| (g * 1000.0).round() / 10.0),
        );
    });
    println!("{:?}", out);
    Ok(())
}
