//! `crhf report` on calibration runs (issue 9 item 3): a ToF calibration made with the renderer
//! gets one pixel-vs-distance figure per sensor (samples, PCHIP, a/d + c) and a residual figure;
//! a camera calibration its per-view reprojection errors; each an index.html whose links resolve.

use crhf_calibration::calibrate_camera::{run as calibrate_camera, CameraCalibArgs};
use crhf_calibration::calibrate_tof::{calibrate, TofCalibArgs};
use crhf_hw_mocks::world::RisingCamera;
use crhf_runs::report::{run as report, ReportArgs};
use crhf_runs::report_calib::{
    read_views_csv, sensor_png, views_csv_for, FIT_RGB, PCHIP_RGB, TOF_RESIDUALS_PNG, USED_RGB,
    VIEWS_PNG,
};
use crhf_runs::synth::SceneArgs;
use crhf_runs::synth_camera::{write_camera_calibration_run, CameraSynthOptions};
use std::path::Path;

/// An RGB triple.
type Rgb = (u8, u8, u8);

/// Every `href` / `src` of the page, which must all be files beside it.
fn links(html: &str) -> Vec<String> {
    let mut out = Vec::new();
    for key in ["href=\"", "src=\""] {
        let mut rest = html;
        while let Some(i) = rest.find(key) {
            rest = &rest[i + key.len()..];
            let end = rest.find('"').unwrap();
            out.push(rest[..end].to_string());
            rest = &rest[end..];
        }
    }
    out
}

/// Decoded size, and how many pixels are (within 30 per channel) each of `colours`.
fn png_stats(p: &Path, colours: &[Rgb]) -> ((u32, u32), Vec<usize>) {
    let img = image::open(p)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        .to_rgb8();
    let mut n = vec![0; colours.len()];
    for px in img.pixels() {
        for (k, c) in colours.iter().enumerate() {
            let near = |a: u8, b: u8| (a as i32 - b as i32).abs() <= 30;
            if near(px.0[0], c.0) && near(px.0[1], c.1) && near(px.0[2], c.2) {
                n[k] += 1;
            }
        }
    }
    (img.dimensions(), n)
}

fn check_index(dir: &Path, expect: &[String]) {
    let html = std::fs::read_to_string(dir.join("index.html")).unwrap();
    let l = links(&html);
    for f in expect {
        assert!(l.contains(f), "index.html does not link {f}: {l:?}");
    }
    for f in &l {
        assert!(
            dir.join(f).is_file(),
            "index.html links {f}, which is missing"
        );
    }
}

#[test]
fn tof_calibration_report_draws_every_sensor_and_the_residuals() {
    let tmp = tempfile::tempdir().unwrap();
    let cal = tmp.path().join("tof_calibration");
    crhf_runs::synth::tof_calibration(&cal, &SceneArgs::default(), RisingCamera::default())
        .unwrap();
    let c = calibrate(&TofCalibArgs::for_run(&cal)).unwrap();
    c.save(&cal.join("calib.toml")).unwrap();
    report(ReportArgs {
        run: cal.clone(),
        poses: None,
        plots: None,
        no_plots: false,
        calib: None,
    })
    .unwrap();
    let dir = cal.join("report");
    let mut expect: Vec<String> = c.tof.iter().map(|t| sensor_png(t.sensor)).collect();
    assert_eq!(expect.len(), 4);
    expect.push(TOF_RESIDUALS_PNG.into());
    check_index(&dir, &expect);
    // A constant-speed rise cannot tell the ToF latency, and the page says so.
    let html = std::fs::read_to_string(dir.join("index.html")).unwrap();
    assert!(
        html.contains("ToF latency") && html.contains("constant speed"),
        "{html}"
    );
    for t in &c.tof {
        // Both curves are drawn, not just the frame: hundreds of pixels of each colour.
        let (_, n) = png_stats(
            &dir.join(sensor_png(t.sensor)),
            &[PCHIP_RGB, FIT_RGB, (0, 0, 0)],
        );
        assert!(
            n[0] > 300 && n[1] > 300,
            "sensor {}: PCHIP / fit pixels {n:?}",
            t.sensor
        );
    }
    let (_, n) = png_stats(&dir.join(TOF_RESIDUALS_PNG), &[FIT_RGB]);
    assert!(n[0] > 4 * 2 * 20, "residual dots: {} red pixels", n[0]);

    // A calibration run without calib.toml: a clear error naming the file.
    std::fs::remove_file(cal.join("calib.toml")).unwrap();
    let e = report(ReportArgs {
        run: cal.clone(),
        poses: None,
        plots: None,
        no_plots: true,
        calib: None,
    })
    .unwrap_err();
    assert!(format!("{e:#}").contains("calib.toml"), "{e:#}");
}

#[test]
fn camera_calibration_report_draws_the_per_view_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("cc");
    write_camera_calibration_run(&run, 5, &CameraSynthOptions::default()).unwrap();
    calibrate_camera(CameraCalibArgs {
        run: Some(run.clone()),
        out: None,
        yaml: None,
        no_yaml: true,
        residuals_png: None,
        fix_k3: false,
        zero_tangential: false,
        aspect_ratio: None,
        estimate_skew: false,
        keep_outliers: false,
        import: None,
        live: None,
        board: "10x7".into(),
        square_m: 0.07,
        min_views: 15,
        max_views: 40,
        timeout_s: 300.0,
        record: None,
        camera: Default::default(),
        kalibr_camera: None,
        width: None,
        height: None,
    })
    .unwrap();
    let camera_toml = run.join("camera.toml");
    let views = read_views_csv(&views_csv_for(&camera_toml)).unwrap();
    let frames = crhf_runs::rundir::RunDir::open(&run).unwrap().frames.len();
    assert_eq!(views.len(), frames, "one row per frame");
    // The overall RMS is the RMS over the used views' corners (same corner count per view).
    let used: Vec<f64> = views
        .iter()
        .filter(|v| v.status == "used")
        .map(|v| v.rms_px.unwrap())
        .collect();
    assert!(used.len() >= 10, "{} views used", used.len());
    let (_, meta) = crhf_runs::camera_file::read_camera_toml(&camera_toml).unwrap();
    let rms = meta.unwrap().rms_px.unwrap();
    let from_views = (used.iter().map(|r| r * r).sum::<f64>() / used.len() as f64).sqrt();
    assert!(
        (from_views - rms).abs() < 1e-3 * rms.max(1e-3) + 1e-6,
        "views give {from_views}, camera.toml {rms}"
    );

    report(ReportArgs {
        run: run.clone(),
        poses: None,
        plots: None,
        no_plots: false,
        calib: None,
    })
    .unwrap();
    let dir = run.join("report");
    check_index(&dir, &[VIEWS_PNG.to_string()]);
    let (_, n) = png_stats(&dir.join(VIEWS_PNG), &[USED_RGB]);
    // Bars are tall (the smallest RMS is a good fraction of the largest) and wide.
    assert!(n[0] > 20_000, "{} bar pixels", n[0]);
}
