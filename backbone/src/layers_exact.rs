//! The weightless stem features in their stacked form ([`crate::layers::FixedFeatures`])
//! against the op-by-op form they replaced, which the shipped models were trained and
//! measured with: the two must agree bit for bit at every batch size, or every report
//! would move.

use tch::{Device, Kind, Tensor};

use crate::layers::{FixedFeatures, spatial_soft_argmax};

fn image_features_op_by_op(raw: &Tensor) -> Tensor {
    let raw = raw.to_kind(Kind::Float);
    let (b, h, w) = (raw.size()[0], raw.size()[2], raw.size()[3]);
    let height = raw.narrow(1, 0, 1) / 255.0;
    let class = raw.narrow(1, 1, 1);
    let obj = class.eq(1.0).to_kind(Kind::Float);
    let tool = class.eq(2.0).to_kind(Kind::Float);
    let goal = class.eq(3.0).to_kind(Kind::Float);
    let opts = (Kind::Float, raw.device());
    let xs = Tensor::linspace(-1.0, 1.0, w, opts)
        .view([1, 1, 1, w])
        .expand([b, 1, h, w], false);
    let ys = Tensor::linspace(-1.0, 1.0, h, opts)
        .view([1, 1, h, 1])
        .expand([b, 1, h, w], false);
    Tensor::cat(&[height, obj, tool, goal, xs, ys], 1)
}

fn object_cloud_op_by_op(features: &Tensor, edges: bool) -> Tensor {
    let (b, h, w) = (features.size()[0], features.size()[2], features.size()[3]);
    let channel = |c: i64| features.narrow(1, c, 1);
    let (height, mask, xs, ys) = (channel(0), channel(1), channel(4), channel(5));
    let sum = |t: &Tensor| t.sum_dim_intlist([1i64, 2, 3].as_slice(), false, Kind::Float);
    let count = sum(&mask);
    let n = &count + 1e-6;
    let mean = |t: &Tensor| sum(&(&mask * t)) / &n;
    let (mx, my, mh) = (mean(&xs), mean(&ys), mean(&height));
    let dx = &xs - mx.view([b, 1, 1, 1]);
    let dy = &ys - my.view([b, 1, 1, 1]);
    let dh = &height - mh.view([b, 1, 1, 1]);
    let cov = |a: &Tensor, c: &Tensor| mean(&(a * c)) * 10.0;
    let (vx, vy) = (mean(&(&dx * &dx)), mean(&(&dy * &dy)));
    let top = (&mask * &height).amax([1i64, 2, 3].as_slice(), false);
    let area = &count * (10.0 / (h * w) as f64);
    let mut out = vec![
        area,
        mx.shallow_clone(),
        my.shallow_clone(),
        mh,
        top,
        &vx * 10.0,
        cov(&dx, &dy),
        &vy * 10.0,
        cov(&dx, &dh),
        cov(&dy, &dh),
        cov(&dh, &dh),
    ];
    if edges {
        let seen = count.gt(0.0).to_kind(Kind::Float);
        let spread = |v: &Tensor| (v * 3.0 + 1e-12).sqrt();
        let (sx, sy) = (spread(&vx), spread(&vy));
        let most = |t: &Tensor| (&mask * (t + 2.0)).amax([1i64, 2, 3].as_slice(), false) - 2.0;
        let least = |t: &Tensor| most(&t.neg()).neg();
        for edge in [
            &mx - &sx,
            &mx + &sx,
            &my - &sy,
            &my + &sy,
            least(&xs),
            most(&xs),
            least(&ys),
            most(&ys),
        ] {
            out.push(edge * &seen);
        }
    }
    Tensor::stack(&out, 1)
}

fn soft_argmax_op_by_op(x: &Tensor) -> Tensor {
    let (b, c, h, w) = x.size4().unwrap();
    let opts = (Kind::Float, x.device());
    let p = x.view([b, c, h * w]).softmax(-1, Kind::Float);
    let xs = Tensor::linspace(-1.0, 1.0, w, opts)
        .view([1, w])
        .expand([h, w], false)
        .reshape([h * w]);
    let ys = Tensor::linspace(-1.0, 1.0, h, opts)
        .view([h, 1])
        .expand([h, w], false)
        .reshape([h * w]);
    let ex = (&p * xs).sum_dim_intlist(-1, false, Kind::Float);
    let ey = (&p * ys).sum_dim_intlist(-1, false, Kind::Float);
    Tensor::cat(&[ex, ey], 1)
}

/// Camera-like images: a floor of random heights, an object in a random rectangle, a few
/// tool and goal pixels, and some frames with nothing in view.
fn images(b: i64, h: i64, w: i64) -> Tensor {
    let heights = Tensor::randint(256, [b, 1, h, w], (Kind::Uint8, Device::Cpu));
    let mut class = vec![0u8; (b * h * w) as usize];
    for (i, frame) in class.chunks_mut((h * w) as usize).enumerate() {
        let i = i as i64;
        if i % 7 == 3 {
            continue;
        }
        let (r0, c0) = (i * 5 % (h - 12), i * 11 % (w - 15));
        for r in r0..r0 + 4 + i % 8 {
            for c in c0..c0 + 3 + i % 12 {
                frame[(r * w + c) as usize] = 1;
            }
        }
        frame[((i * 3 % h) * w + i % w) as usize] = 2;
        frame[((h - 1) * w + i % w) as usize] = 3;
    }
    let class = Tensor::from_slice(&class).view([b, 1, h, w]);
    Tensor::cat(&[heights, class], 1)
}

#[test]
fn the_stacked_features_equal_the_op_by_op_ones_bit_for_bit() {
    tch::manual_seed(7);
    let (h, w) = (48, 60);
    let fixed = FixedFeatures::new(h, w, Device::Cpu);
    for b in [1, 2, 5, 8, 16, 32, 64] {
        let raw = images(b, h, w);
        let features = fixed.image(&raw);
        assert!(
            features.equal(&image_features_op_by_op(&raw)),
            "image features at batch {b}"
        );
        for edges in [false, true] {
            let (new, old) = (
                fixed.cloud(&features, edges),
                object_cloud_op_by_op(&features, edges),
            );
            assert_eq!(new.size(), old.size());
            assert!(
                new.equal(&old),
                "cloud (edges {edges}) at batch {b}:\n{new}\n{old}"
            );
        }
        let maps = Tensor::randn([b, 48, 12, 15], (Kind::Float, Device::Cpu)) * 10.0;
        assert!(
            spatial_soft_argmax(&maps).equal(&soft_argmax_op_by_op(&maps)),
            "soft-argmax at batch {b}"
        );
    }
}
