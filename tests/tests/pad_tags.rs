//! A pad carrying several tags (issue 16, `[[tag.extra]]`): the deck 0.8 m off the optical
//! axis puts the main tag out of the frame for the whole flight; two smaller tags on its pad
//! stay in view. The estimator places the main tag from them and reports its pose, scored
//! against the renderer's truth of the main tag; the same run with `[[tag.extra]]` taken out of
//! run.toml finds nothing.

use crhf_calibration::calibrate_tof::synthetic;
use crhf_estimator::pad::PadTag;
use crhf_estimator::roi::DetectorMode;
use crhf_hw_mocks::world::RisingCamera;
use crhf_runs::replay::{replay_to_file, replay_to_file_with, ReplayOverrides};
use crhf_runs::rundir::{read_poses, read_run_toml, read_truth, write_toml};
use crhf_runs::synth::{dynamic_deck, flight_timed, SceneArgs, TofTimingArgs};
use crhf_tests::scored as method;
use std::path::Path;

/// `secs` of the dynamic deck at 1.2 m, its centre 0.8 m off the optical axis: the main tag
/// never in the frame, a pad tag at (0.8, 0) of its frame under the camera.
fn off_axis_flight(run: &Path, scene: &SceneArgs, secs: f64) {
    let mut deck = dynamic_deck(1.2, 1.0);
    deck.nominal_m[0] -= 0.8;
    flight_timed(
        run,
        scene,
        &TofTimingArgs::default(),
        Box::new(deck),
        secs,
        "pad tags, the deck off axis".into(),
    )
    .unwrap();
}

#[test]
fn a_main_tag_out_of_the_frame_is_placed_from_its_pads_other_tags() {
    let dir = tempfile::tempdir().unwrap();
    let ideal = SceneArgs::default();
    let calib = synthetic(&dir.path().join("cal"), &ideal, RisingCamera::default()).unwrap();
    let scene = SceneArgs {
        extra_tag: vec![
            PadTag {
                id: 5,
                size_m: 0.1,
                x_m: 0.8,
                y_m: 0.0,
            },
            PadTag {
                id: 6,
                size_m: 0.06,
                x_m: 0.62,
                y_m: 0.2,
            },
        ],
        ..ideal
    };
    let run = dir.path().join("flight");
    off_axis_flight(&run, &scene, 6.0);
    let meta = read_run_toml(&run.join("run.toml")).unwrap();
    assert_eq!(meta.tag.as_ref().unwrap().ids(), vec![3, 5, 6]);

    replay_to_file(&run, Some(&calib), None, &run.join("poses.csv"), 2).unwrap();
    let roi = ReplayOverrides {
        mode: Some(DetectorMode::Roi),
        ..Default::default()
    };
    replay_to_file_with(&run, Some(&calib), None, &run.join("roi.csv"), 1, roi).unwrap();
    let atda = method(&run, "poses.csv", "atda");
    for (poses, m) in [
        ("poses.csv", "crhf"),
        ("poses.csv", "fused"),
        ("roi.csv", "fused"),
    ] {
        let a = method(&run, poses, m);
        let [x, y, z] = a.mae_t.map(|v| v * 1e3);
        let [roll, pitch, yaw] = a.mae_r.map(f64::to_degrees);
        println!(
            "{poses} {m}: {}/{} scored, x {x:.3} y {y:.3} z {z:.3} mm, roll {roll:.3} pitch \
             {pitch:.3} yaw {yaw:.3}°",
            a.scored, a.frames
        );
        assert!(
            a.scored * 100 >= a.frames * 98,
            "{m}: {} of {}",
            a.scored,
            a.frames
        );
        // Tilt and depth from the ToF plane, carried 0.8 m: ≈ 0.05° → 0.7 mm in z.
        assert!(x < 0.5 && y < 0.5 && z < 1.5, "{m}: {x} {y} {z} mm");
        assert!(
            roll < 0.1 && pitch < 0.1 && yaw < 0.05,
            "{m}: {roll} {pitch} {yaw}°"
        );
        // The image alone extrapolates the small tags' weak tilt over the lever.
        assert!(
            z * 3.0 < atda.mae_t[2] * 1e3,
            "{m} z {z} mm vs ATDA {:?}",
            atda.mae_t
        );
    }

    // run.toml without the pad's other tags: the main tag is never seen.
    let mut one = meta.clone();
    one.tag.as_mut().unwrap().extra.clear();
    write_toml(&run.join("run.toml"), &one).unwrap();
    replay_to_file(&run, Some(&calib), None, &run.join("one.csv"), 2).unwrap();
    let f = method(&run, "one.csv", "fused");
    assert_eq!(f.scored, 0, "{f:?}");
}

#[test]
fn a_bad_pad_tag_in_run_toml_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("flight");
    let scene = SceneArgs::default();
    flight_timed(
        &run,
        &scene,
        &TofTimingArgs::default(),
        Box::new(dynamic_deck(1.2, 1.0)),
        0.2,
        "one tag".into(),
    )
    .unwrap();
    let path = run.join("run.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    let bad = text.replace(
        "size_m = 0.2\n",
        "size_m = 0.2\n\n[[tag.extra]]\nid = 3\nsize_m = 0.1\nx_m = 0.5\ny_m = 0.0\n",
    );
    assert_ne!(bad, text);
    std::fs::write(&path, bad).unwrap();
    let e = crhf_runs::rundir::RunDir::open(&run)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("tag.extra[1].id") && e.contains("run.toml"),
        "{e}"
    );
}

#[test]
fn the_daemon_places_the_main_tag_from_its_pad_as_replay_does() {
    // `crhf run` on a replay camera (no ToF: ATDA and the fused image-only pose), `[tag]` with
    // the pad's other tags in bench.toml: the main tag, out of the frame, is placed where it is
    // (x ≈ −0.8 m); without them in bench.toml, nothing is.
    let dir = tempfile::tempdir().unwrap();
    let scene = SceneArgs {
        extra_tag: vec![PadTag {
            id: 5,
            size_m: 0.1,
            x_m: 0.8,
            y_m: 0.0,
        }],
        ..SceneArgs::default()
    };
    let run = dir.path().join("flight");
    off_axis_flight(&run, &scene, 2.0);
    let calib = synthetic(
        &dir.path().join("cal"),
        &SceneArgs::default(),
        RisingCamera::default(),
    )
    .unwrap();
    let live = |name: &str, extra: &str| {
        let rec = dir.path().join(name);
        let cfg = dir.path().join(format!("{name}.toml"));
        std::fs::write(
            &cfg,
            format!(
                "calib = {calib:?}\nduration_s = 4.0\n[tag]\nfamily = \"tag36h11\"\nid = 3\n\
                 size_m = 0.2\n{extra}[camera]\naddress = \"replay:{}\"\nwidth = 512\n\
                 height = 512\n[record]\ndir = {rec:?}\n",
                run.display()
            ),
        )
        .unwrap();
        crhf_daemon::run(
            crhf_daemon::RunArgs {
                config: cfg,
                duration: None,
                force: false,
                foxglove: None,
            },
            crhf_calibration::SECTIONS,
        )
        .expect("crhf run");
        read_poses(&rec.join("poses.csv")).unwrap()
    };
    let rows = live(
        "pad",
        "[[tag.extra]]\nid = 5\nsize_m = 0.1\nx_m = 0.8\ny_m = 0.0\n",
    );
    let atda: Vec<_> = rows.iter().filter(|r| r.method == "atda").collect();
    let valid: Vec<_> = atda.iter().filter(|r| r.valid).collect();
    assert!(atda.len() >= 20, "{} frames estimated", atda.len());
    assert!(
        valid.len() * 10 >= atda.len() * 9,
        "{} of {}",
        valid.len(),
        atda.len()
    );
    // Scored against the flight's truth of the main tag, frame by frame in order (the daemon
    // stamps frames on its own clock; every frame was estimated): the median error, as one
    // small tag alone gives the image a weak tilt (its ambiguity flips a few frames), carried
    // 0.8 m.
    let truth = read_truth(&run.join("truth.csv")).unwrap();
    assert_eq!(atda.len(), truth.len(), "a frame dropped");
    let first = atda.iter().map(|r| r.frame).min().unwrap();
    let median_err = |k: usize| {
        let mut v: Vec<f64> = valid
            .iter()
            .map(|r| {
                let t = &truth[(r.frame - first) as usize];
                (r.pose.unwrap().translation.vector[k] - t.pose.translation.vector[k]).abs()
            })
            .collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (ex, ez) = (median_err(0), median_err(2));
    println!(
        "main tag placed: median error x {:.1} mm, z {:.1} mm",
        ex * 1e3,
        ez * 1e3
    );
    assert!(ex < 0.01 && ez < 0.05, "x {ex} m, z {ez} m off");
    let rows = live("one", "");
    assert!(
        rows.iter().all(|r| !r.valid),
        "nothing placed without the pad"
    );
}

#[test]
fn a_tracked_window_finds_the_main_tag_again_as_it_comes_back_into_the_frame() {
    // The deck sways 0.25 m across the frame's edge: the main tag leaves and comes back twice
    // while a pad tag stays in view. Searching windows only, the finder must see the main tag
    // again on the frames a whole-frame search sees it (not stay on the placed one).
    use crhf_estimator::apriltag::DetectorOptions;
    use crhf_estimator::roi::TagFinder;
    use crhf_hw_mocks::world::Sine;
    let dir = tempfile::tempdir().unwrap();
    let scene = SceneArgs {
        extra_tag: vec![PadTag {
            id: 5,
            size_m: 0.1,
            x_m: 0.55,
            y_m: 0.0,
        }],
        ..SceneArgs::default()
    };
    let mut deck = dynamic_deck(1.2, 1.0);
    deck.nominal_m[0] -= 0.55;
    deck.x.push(Sine {
        amplitude: 0.25,
        period_s: 4.0,
        phase_rad: 0.0,
    });
    let run = dir.path().join("flight");
    flight_timed(
        &run,
        &scene,
        &TofTimingArgs::default(),
        Box::new(deck),
        8.0,
        "the main tag in and out of the frame".into(),
    )
    .unwrap();
    let rd = crhf_runs::rundir::RunDir::open(&run).unwrap();
    let tag = rd.meta.tag.clone().unwrap();
    let seen = |mode: DetectorMode| -> Vec<bool> {
        let opts = DetectorOptions {
            mode,
            ..DetectorOptions::default()
        };
        let mut f = TagFinder::new(&tag.family, &opts).unwrap();
        rd.frames
            .iter()
            .map(|fr| {
                let img = rd.load_frame(fr).unwrap();
                let d = f
                    .find_main(&img, fr.t_s, &tag)
                    .expect("the pad is always in view");
                d.pad.is_none()
            })
            .collect()
    };
    let (full, roi) = (seen(DetectorMode::Full), seen(DetectorMode::Roi));
    let n = full.len();
    let main_full = full.iter().filter(|s| **s).count();
    let main_roi = roi.iter().filter(|s| **s).count();
    println!("main tag seen in {main_full} (full) and {main_roi} (ROI) of {n} frames");
    assert!(
        main_full * 5 > n && main_full * 5 < 4 * n,
        "{main_full} of {n}"
    );
    // A frame may differ where the tag is half in the frame (a window's edge against the
    // whole frame's decimated search), not more.
    let differ = full.iter().zip(&roi).filter(|(a, b)| a != b).count();
    assert!(
        differ <= 4,
        "{differ} frames differ: full {full:?} roi {roi:?}"
    );
}
