//! Renderer speed: one 512×512 frame (4×4 supersampling) against the 50 ms frame period and
//! against libapriltag's detection of the same frame, measured in the same run; and a
//! 1280×720 frame of the cluttered deck through a distorted lens (what `crhf sim --size
//! 1280x720 --deck cluttered` renders live) against the 33 ms period of 30 Hz.

use crhf_estimator::apriltag::{Detector, DetectorOptions};
use crhf_estimator::pose::from_euler_rpy;
use crhf_estimator::{CameraModel, Pose};
use crhf_hw_mocks::render::{OutputFormat, RenderOptions, Renderer};
use crhf_hw_mocks::scene::{TagBoard, TagBoardColours};
use crhf_hw_mocks::world::{PadConfig, RisingCamera, TagConfig, World, WorldConfig};
use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::Translation3;
use std::hint::black_box;
use std::time::{Duration, Instant};

fn pose() -> Pose {
    Pose::from_parts(
        Translation3::new(0.03, -0.02, 1.2),
        from_euler_rpy(0.08, -0.05, 0.4),
    )
}

fn board() -> TagBoard {
    TagBoard::from_family_name("tag36h11", 3, 0.2, 0.6, TagBoardColours::default()).unwrap()
}

fn renderer(dist: bool, format: OutputFormat, threads: usize) -> Renderer {
    let mut cam = CameraModel::paper_default();
    if dist {
        cam.dist = [-0.25, 0.08, 0.001, -0.0008, -0.01];
    }
    let opts = RenderOptions {
        format,
        threads,
        ..Default::default()
    };
    Renderer::new(cam, opts).unwrap()
}

fn median_ms(mut f: impl FnMut(), runs: usize) -> f64 {
    let mut t: Vec<Duration> = (0..runs)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed()
        })
        .collect();
    t.sort();
    t[runs / 2].as_secs_f64() * 1e3
}

fn bench_render(c: &mut Criterion) {
    let b = board();
    let p = pose();
    let mut g = c.benchmark_group("render_512x512_4x4");
    g.sample_size(20);
    for (name, dist, fmt, th) in [
        ("tag_gray", false, OutputFormat::Gray, 1),
        ("tag_rgb", false, OutputFormat::Rgb, 1),
        ("tag_rgb_distorted", true, OutputFormat::Rgb, 1),
        ("tag_rgb_2_threads", false, OutputFormat::Rgb, 2),
    ] {
        let r = renderer(dist, fmt, th);
        g.bench_function(name, |bn| bn.iter(|| black_box(r.render(&p, &b, 1))));
    }
    let cfg = WorldConfig {
        render: RenderOptions {
            noise_sigma: 2.0,
            blur_sigma_px: 0.8,
            ..Default::default()
        },
        ..Default::default()
    };
    let w = World::tof_calibration(&cfg, &PadConfig::default(), RisingCamera::default()).unwrap();
    g.bench_function("pads_rgb_blur_noise", |bn| {
        bn.iter(|| black_box(w.render_at(3, 1.0)))
    });
    g.finish();

    // The summary the integrator reads: render time beside the detector on the same frame.
    let r = renderer(false, OutputFormat::Gray, 1);
    let img = r.render(&p, &b, 1);
    let mut det = Detector::new("tag36h11", &DetectorOptions::default()).unwrap();
    let render_ms = median_ms(|| drop(black_box(r.render(&p, &b, 1))), 15);
    let rgb = renderer(false, OutputFormat::Rgb, 1);
    let rgb_ms = median_ms(|| drop(black_box(rgb.render(&p, &b, 1))), 15);
    let detect_ms = median_ms(|| drop(black_box(det.detect(&img))), 15);
    let flight = World::builtin_flight(&WorldConfig::default(), &TagConfig::default()).unwrap();
    let world_ms = median_ms(|| drop(black_box(flight.frame(5, 20.0))), 15);
    let build_ms = median_ms(|| drop(black_box(renderer(true, OutputFormat::Rgb, 1))), 3);
    println!(
        "\nrender 512x512 4x4: gray {render_ms:.1} ms, rgb {rgb_ms:.1} ms, world frame (rgb) {world_ms:.1} ms; \
         frame period 50 ms -> {:.0} % of it",
        100.0 * rgb_ms / 50.0
    );
    println!(
        "baseline, same frame, same run: libapriltag detect {detect_ms:.1} ms (render/detect = {:.2}); \
         distorted ray cache built once in {build_ms:.0} ms",
        render_ms / detect_ms
    );
}

/// The live 720p sim's frame: the realistic bench's lens (focal lengths of the paper's camera
/// scaled to 1280 px, 1.2 % / 0.9 % off, principal point off centre, radial distortion) looking
/// at the tag board on the cluttered deck from 1.2 m, rendered on both cores.
fn bench_render_720p(c: &mut Criterion) {
    let p = CameraModel::paper_default();
    let s = 1280.0 / p.width as f64;
    let cam = CameraModel {
        width: 1280,
        height: 720,
        fx: p.fx * s * 1.012,
        fy: p.fy * s * 1.009,
        cx: 639.5 + 2.6,
        cy: 359.5 - 1.9,
        dist: [-0.12, 0.035, 0.0006, -0.0004, 0.0],
    };
    let board = board()
        .with_deck(Some(crhf_hw_mocks::clutter::DeckClutter::default()))
        .unwrap();
    let mut g = c.benchmark_group("render_1280x720_cluttered");
    g.sample_size(10);
    let mut line = Vec::new();
    for (name, fmt) in [("gray", OutputFormat::Gray), ("rgb", OutputFormat::Rgb)] {
        let opts = RenderOptions {
            format: fmt,
            threads: 2,
            ..Default::default()
        };
        let r = Renderer::new(cam, opts).unwrap();
        g.bench_function(name, |bn| {
            bn.iter(|| black_box(r.render(&pose(), &board, 1)))
        });
        let ms = median_ms(|| drop(black_box(r.render(&pose(), &board, 1))), 15);
        line.push(format!("{name} {ms:.1} ms"));
    }
    g.finish();
    let opts = RenderOptions {
        format: OutputFormat::Gray,
        threads: 2,
        ..Default::default()
    };
    let build_ms = median_ms(
        || drop(black_box(Renderer::new(cam, opts.clone()).unwrap())),
        3,
    );
    println!(
        "\nrender 1280x720 cluttered deck, distorted, 2 threads: {}; 30 Hz period 33.3 ms; \
         ray cache built in {build_ms:.0} ms",
        line.join(", ")
    );
}

criterion_group!(benches, bench_render, bench_render_720p);
criterion_main!(benches);
