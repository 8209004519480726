//! Print one expert episode step by step: `cargo run --release --example trace -- SEED [OBJECT] [GOAL] [EVERY]`.
//! For debugging experts and the cell.

use must::cell::{self, Catalogue, Cell};
use must::plugins::{Registry, default_plugin_dir};
use skill_api::Corner;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let seed: u64 = args.get(1).map(|s| s.parse()).transpose()?.unwrap_or(0);
    let object = args.get(2).cloned().unwrap_or_else(|| "long-box".into());
    let goal = args
        .get(3)
        .and_then(|g| Corner::from_name(g))
        .unwrap_or(Corner::TopLeft);
    let every: u64 = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(10);
    let dir = default_plugin_dir().map(|d| d.parent().unwrap().to_path_buf());
    let reg = Registry::discover(&[], dir.as_deref())?;
    for e in &reg.errors {
        eprintln!("error: {e}");
    }
    let object = Catalogue::builtin().get(&object)?.spec.clone();
    let names = ["flip", "pick", "pack", "push"];
    let mut skills: Vec<_> = names
        .iter()
        .map(|n| reg.get(n).expect(n).instantiate().unwrap())
        .collect();
    let scene = skills[0]
        .sample_scene(seed, &object, &cell::geometry(), goal)
        .unwrap();
    let mut c = Cell::new(&object, &scene);
    for (k, s) in skills.iter_mut().enumerate() {
        s.reset(&c.view()).unwrap();
        let mut n = 0;
        loop {
            let v = c.view();
            if s.success(&v).unwrap() || n > 900 {
                println!("== {} done={} after {n} steps", names[k], n <= 900);
                break;
            }
            let a = s.act(&v).unwrap();
            if n % every == 0 {
                let o = &v.object;
                println!(
                    "{:>5} {} seg{} tool {:?} rot {:?} tgt {:?} suc {} att {} con {} | obj {:?} rot {:?} tilt {:.3} v {:.3}",
                    v.step,
                    names[k],
                    a.segment,
                    v.tool.pose.pos.map(|x| (x * 1000.0).round() / 1000.0),
                    v.tool.pose.rot.map(|x| (x * 100.0).round() / 100.0),
                    a.action.target.pos.map(|x| (x * 1000.0).round() / 1000.0),
                    a.action.suction,
                    v.tool.attached as u8,
                    v.tool.in_contact as u8,
                    o.pose.pos.map(|x| (x * 1000.0).round() / 1000.0),
                    o.pose.rot.map(|x| (x * 100.0).round() / 100.0),
                    skill_api::geom::rest(o).tilt,
                    skill_api::geom::speed(o)
                );
            }
            c.step(&a.action);
            n += 1;
            if let Some(f) = c.fault() {
                println!("fault: {f}");
                return Ok(());
            }
        }
    }
    Ok(())
}
