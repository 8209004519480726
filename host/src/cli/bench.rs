//! `must bench`: control steps per second of the cell without cameras, and the time to
//! render both cameras. Figures for the README come from here.

use std::process::ExitCode;
use std::time::Instant;

use skill_api::{Action, Corner, Pose};

use super::PluginArgs;
use crate::cell::{self, Catalogue, Cell};
use crate::episode::{EpisodeSpec, run_expert};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Control steps to time.
    #[arg(long, value_parser = super::numbers::iterations::<u32>, default_value_t = 3000)]
    pub steps: u32,
    /// Camera renders (of both cameras) to time.
    #[arg(long, value_parser = super::numbers::iterations::<u32>, default_value_t = 200)]
    pub renders: u32,
    /// Object in the cell.
    #[arg(long, default_value = "long-box")]
    pub object: String,
    /// Whole expert episodes to time.
    #[arg(long, value_parser = super::numbers::iterations::<u64>, default_value_t = 8)]
    pub episodes: u64,
    #[command(flatten)]
    pub plugins: PluginArgs,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let catalogue = Catalogue::builtin();
    let object = catalogue.get(&args.object)?.spec.clone();
    let g = cell::geometry();
    let mut c = Cell::new(&object, &cell::flat_scene(&object, 0.3, Corner::TopLeft));
    // The tool sweeps back and forth over both totes, touching nothing: the cost of a step
    // with one resting object and a moving kinematic tool.
    let targets = [[-0.3, 0.1, 0.3], [0.3, -0.1, 0.3]];
    let start = Instant::now();
    for i in 0..args.steps {
        let target = targets[(i / 150) as usize % 2];
        c.step(&Action {
            target: Pose::at(target),
            suction: 0,
        });
    }
    let step_secs = start.elapsed().as_secs_f64();
    let start = Instant::now();
    let mut checksum = 0u64;
    for _ in 0..args.renders {
        let a = cell::render(&c, &g.pick_tote);
        let b = cell::render(&c, &g.pack_tote);
        checksum += a
            .data
            .iter()
            .chain(b.data.iter())
            .map(|&v| v as u64)
            .sum::<u64>();
    }
    let render_secs = start.elapsed().as_secs_f64();

    // Whole expert episodes of the task, one thread: physics with contacts and the suction
    // joint, plus the plugins' expert and success calls every step.
    let episodes = match args.plugins.discover() {
        Ok(reg) => {
            let seq: Option<Vec<_>> = ["flip", "pick", "pack", "push"]
                .iter()
                .map(|n| reg.get(n))
                .collect();
            seq.map(|seq| {
                let start = Instant::now();
                let mut steps = 0;
                for i in 0..args.episodes {
                    let spec = EpisodeSpec {
                        seed: i,
                        object: &object,
                        goal: Corner::ALL[i as usize % 4],
                        step_limit: 4000,
                        hold_steps: 100,
                        obs_stride: 1,
                        perturbation: crate::episode::Perturbation::NONE,
                        redo: 0.0,
                        camera: crate::cell::CameraNoise::EXACT,
                        scene: None,
                        disturbance: None,
                        finish: &[],
                        region: None,
                    };
                    steps += run_expert(&seq, &spec, None).total_steps;
                }
                (steps, start.elapsed().as_secs_f64())
            })
        }
        Err(_) => None,
    };
    println!(
        "cell: {:.0} control steps/s without cameras ({} steps)",
        args.steps as f64 / step_secs,
        args.steps
    );
    println!(
        "cameras: {:.3} ms to render both ({}x{} px each, {} renders, checksum {checksum})",
        render_secs * 1e3 / args.renders as f64,
        cell::WIDTH,
        cell::HEIGHT,
        args.renders
    );
    match episodes {
        Some((steps, secs)) => println!(
            "expert episodes: {:.0} control steps/s over {} pick-n-pack episodes ({steps} steps, one thread, no cameras)",
            steps as f64 / secs,
            args.episodes
        ),
        None => {
            println!("expert episodes: skipped (flip, pick, pack and push plugins not all found)")
        }
    }
    Ok(ExitCode::SUCCESS)
}
