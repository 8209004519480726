//! Cameras that are not exact: `--camera-noise` is seeded and recorded, a bad spec is one
//! line, and the policy's mask cleaning leaves what the exact camera renders unchanged.

use must::cell::{Camera, CameraNoise, EpisodeCameras, HEIGHT, Image, WIDTH, class};
use must_tests::*;

fn images_of(ds: &std::path::Path) -> Vec<Image> {
    let data = must::dataset::Dataset::open(ds).unwrap();
    let mut out = Vec::new();
    for i in 0..data.manifest.episodes.len() {
        let ep = data.episode(i).unwrap();
        for images in [&ep.pick_images, &ep.pack_images] {
            for chunk in images.chunks(Image::LEN) {
                out.push(Image {
                    data: chunk.to_vec(),
                });
            }
        }
    }
    out
}

#[test]
fn cleaning_leaves_exact_renders_unchanged_and_undoes_stray_pixels() {
    let d = tempfile::tempdir().unwrap();
    let ds = collect_dataset(d.path(), "8", "11");
    let images = images_of(&ds);
    assert!(images.len() > 100);
    let changed = images
        .iter()
        .filter(|img| {
            let mut c = (*img).clone();
            must::perception::clean(&mut c);
            c != **img
        })
        .count();
    // An object entering the view shows as one or two pixels at the image's edge, which
    // cleaning takes for a speck: the one change it makes to exact renders, rarely.
    assert!(
        changed * 500 <= images.len(),
        "{changed} of {} exact renders changed by cleaning",
        images.len()
    );
    // Flipped labels on the exact images: after cleaning, the object's pixels are those
    // of the exact image but for a few next to its boundary.
    let cams = EpisodeCameras::new("flip=0.01".parse().unwrap(), 5);
    let n = HEIGHT * WIDTH;
    let (mut before, mut after) = (0usize, 0usize);
    for (k, img) in images.iter().enumerate() {
        let mut noisy = img.clone();
        cams.apply(Camera::Pick, k as u64, &mut noisy);
        let wrong = |x: &Image| {
            (0..n)
                .filter(|&i| (x.data[n + i] == class::OBJECT) != (img.data[n + i] == class::OBJECT))
                .count()
        };
        before += wrong(&noisy);
        must::perception::clean(&mut noisy);
        after += wrong(&noisy);
    }
    assert!(
        after * 10 < before,
        "cleaning left {after} of {before} wrong object pixels"
    );
}

#[test]
fn noisy_collection_is_seeded_and_recorded_and_bad_specs_are_named() {
    let d = tempfile::tempdir().unwrap();
    let p = |n: &str| d.path().join(n).to_str().unwrap().to_string();
    let args = |out: &str, spec: &str| {
        vec![
            "collect".to_string(),
            "--task".into(),
            "tasks/pick-n-pack.toml".into(),
            "--episodes".into(),
            "1".into(),
            "--seed".into(),
            "4".into(),
            "--camera-noise".into(),
            spec.into(),
            "--out".into(),
            out.into(),
        ]
    };
    for out in ["a", "b"] {
        let o = must(
            &args(&p(out), "realistic")
                .iter()
                .map(String::as_str)
                .collect::<Vec<_>>(),
        );
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let (a, b) = (
        images_of(&d.path().join("a")),
        images_of(&d.path().join("b")),
    );
    assert_eq!(a, b, "a noisy collection is fixed by its seed");
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.path().join("a/dataset.json")).unwrap())
            .unwrap();
    let noise: CameraNoise = serde_json::from_value(manifest["camera_noise"].clone()).unwrap();
    assert_eq!(noise, CameraNoise::REALISTIC);
    // The goal image stays exact: the same as an exact collection's.
    let o = must(
        &args(&p("exact"), "none")
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
    );
    assert!(o.status.success());
    let goal = |dir: &str| {
        must::dataset::Dataset::open(&d.path().join(dir))
            .unwrap()
            .episode(0)
            .unwrap()
            .goal_image
    };
    assert_eq!(goal("a"), goal("exact"));
    assert_ne!(images_of(&d.path().join("exact")), a);
    for (spec, named) in [
        ("blur=1", "blur"),
        ("flip=2", "flip=2"),
        ("shift=-1", "shift=-1"),
    ] {
        let o = must(
            &args(&p("bad"), spec)
                .iter()
                .map(String::as_str)
                .collect::<Vec<_>>(),
        );
        assert_eq!(o.status.code(), Some(2), "{spec}");
        let e = error_lines(&o);
        assert!(e.len() == 1 && e[0].contains(named), "{spec}: {e:?}");
    }
}

/// The numpy port of the cleaning (`backbone/reference/perception.py`), for a user who runs
/// the PyTorch reference on a real camera, cleans as the host does, pixel for pixel.
#[test]
fn the_python_cleaning_matches_the_host_pixel_for_pixel() {
    let python = std::env::var("MUST_PYTHON").expect("MUST_PYTHON is set by scripts/test.sh");
    let d = tempfile::tempdir().unwrap();
    let ds = collect_dataset(d.path(), "1", "21");
    let cams = EpisodeCameras::new(CameraNoise::REALISTIC, 9);
    let noisy: Vec<Image> = images_of(&ds)
        .into_iter()
        .step_by(7)
        .enumerate()
        .map(|(k, mut img)| {
            cams.apply(Camera::Pack, k as u64, &mut img);
            img
        })
        .collect();
    let flat: Vec<u8> = noisy.iter().flat_map(|i| i.data.iter().copied()).collect();
    let shape = vec![noisy.len(), 2, HEIGHT, WIDTH];
    let view = safetensors::tensor::TensorView::new(safetensors::Dtype::U8, shape, &flat).unwrap();
    let (input, output) = (
        d.path().join("in.safetensors"),
        d.path().join("out.safetensors"),
    );
    std::fs::write(
        &input,
        safetensors::serialize([("images", view)], None).unwrap(),
    )
    .unwrap();
    let o = std::process::Command::new(python)
        .arg(repo_root().join("backbone/reference/perception.py"))
        .arg(&input)
        .arg(&output)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let bytes = std::fs::read(&output).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let theirs = st.tensor("images").unwrap();
    for (k, img) in noisy.iter().enumerate() {
        let mut ours = img.clone();
        must::perception::clean(&mut ours);
        assert_eq!(
            &theirs.data()[k * Image::LEN..(k + 1) * Image::LEN],
            &ours.data[..],
            "image {k}"
        );
    }
}
