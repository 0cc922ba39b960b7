//! CRHF math per frame (plane, intrinsics from touch points, back-projection, Kabsch — no tag
//! detection) beside the AprilTag detector's own time on the same rendered frames.
//! Target (docs/targets.md): ≤ 20 µs per frame. Run: `cargo bench -p crhf-eval --bench crhf_math`.

use crhf_estimator::apriltag::{Detector, DetectorOptions};
use crhf_estimator::crhf::{solve_frame, CrhfOptions, RigSensor};
use crhf_estimator::tof::{TofSample, TofTable};
use crhf_hw_mocks::world::{SineDeck, TagConfig, World, WorldConfig};
use criterion::{black_box, criterion_group, Criterion};
use std::time::Instant;

struct Fixture {
    world: World,
    frames: Vec<(crhf_estimator::Image, Vec<Option<f64>>)>,
    rig: Vec<RigSensor>,
    tables: Vec<Option<TofTable>>,
}

fn fixture() -> Fixture {
    let cfg = WorldConfig::default();
    let world = World::flight(&cfg, &TagConfig::default(), Box::new(SineDeck::builtin())).unwrap();
    let rig: Vec<RigSensor> = cfg
        .rig
        .iter()
        .map(|m| RigSensor {
            position: m.pos.into(),
            direction: m.dir.into(),
        })
        .collect();
    let cam = *world.camera();
    let tables = rig
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let samples: Vec<TofSample> = (0..80)
                .map(|k| {
                    let d = 0.3 + 0.02 * k as f64;
                    let p = cam.project(&s.touch_point(d)).unwrap();
                    TofSample {
                        d_m: d,
                        u_px: p.x,
                        v_px: p.y,
                    }
                })
                .collect();
            TofTable::from_samples(i as u8 + 1, &samples, 0.0).ok()
        })
        .collect();
    let frames = (0..20u64)
        .map(|i| {
            let t = i as f64 * 0.5;
            let ranges = world.ranges_at(t, i).iter().map(|r| r.d_m).collect();
            (world.render_at(i, t), ranges)
        })
        .collect();
    Fixture {
        world,
        frames,
        rig,
        tables,
    }
}

fn benches(c: &mut Criterion) {
    let f = fixture();
    let cam = *f.world.camera();
    let mut det = Detector::new("tag36h11", &DetectorOptions::default()).unwrap();
    let dets: Vec<_> = f
        .frames
        .iter()
        .map(|(img, _)| det.detect(img).into_iter().next().unwrap())
        .collect();
    let opts = CrhfOptions::default();
    // The CRHF math of frame k (its detected corners and ranges), as the estimator runs it.
    let solve = |k: usize| {
        solve_frame(
            &cam,
            &f.rig,
            &f.tables,
            &f.frames[k].1,
            Some(&dets[k].corners),
            0.2,
            &opts,
        )
    };
    c.bench_function("crhf_math_per_frame", |b| {
        let mut i = 0;
        b.iter(|| {
            let k = i % f.frames.len();
            i += 1;
            black_box(solve(k))
        })
    });
    c.bench_function("apriltag_detect_512x512", |b| {
        let mut i = 0;
        b.iter(|| {
            let k = i % f.frames.len();
            i += 1;
            black_box(det.detect(&f.frames[k].0))
        })
    });
    // The figure beside its baseline, measured in this same run.
    let n_math = 20_000;
    let t0 = Instant::now();
    for i in 0..n_math {
        let k = i % f.frames.len();
        black_box(solve(k));
    }
    let math_us = t0.elapsed().as_secs_f64() * 1e6 / n_math as f64;
    let n_det = 40;
    let t0 = Instant::now();
    for i in 0..n_det {
        black_box(det.detect(&f.frames[i % f.frames.len()].0));
    }
    let det_us = t0.elapsed().as_secs_f64() * 1e6 / n_det as f64;
    println!(
        "\nCRHF math per frame: {math_us:.2} µs (target ≤ 20 µs; paper: 30 ms for one PCHIP query)\n\
         AprilTag detector, same frames: {det_us:.0} µs  → CRHF math is {:.3}% of detection",
        100.0 * math_us / det_us
    );
}

criterion_group!(crhf_math, benches);

fn main() {
    crhf_math();
    Criterion::default().configure_from_args().final_summary();
}
