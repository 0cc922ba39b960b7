//! `crhf export`: a synthesised, calibrated and replayed run written to MCAP, read back by an
//! independent reader (Python `mcap` + `mcap-protobuf-support`, tests/peers/mcap_read.py) that
//! decodes every message of every channel. Checked against the run directory's own files: the
//! channel names and schemas, one message per row, and every fused pose equal to poses.csv.

use crhf_calibration::calibrate_tof::{calibrate, synthetic, TofCalibArgs};
use crhf_hw_mocks::world::RisingCamera;
use crhf_runs::mcap_export::{channels::TOPICS, export, mavlink_csv};
use crhf_runs::replay::replay_to_file;
use crhf_runs::rundir::{pose_fields, read_poses, RunDir};
use crhf_runs::synth::{dynamic_deck, flight, tof_calibration, SceneArgs};
use crhf_tests::{peer_script, python, require_python};
use serde_json::Value;
use std::path::Path;
use std::process::Command;

fn read_back(mcap: &Path) -> Value {
    let out = Command::new(python())
        .arg(peer_script("mcap_read.py"))
        .arg(mcap)
        .output()
        .expect("running the Python MCAP reader");
    assert!(
        out.status.success(),
        "mcap_read.py failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("the reader prints one JSON object")
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with mcap, mcap_protobuf"
)]
fn an_exported_run_reads_back_in_an_independent_reader_row_for_row() {
    require_python(
        "an_exported_run_reads_back_in_an_independent_reader_row_for_row",
        "mcap, mcap_protobuf",
    );
    let dir = tempfile::tempdir().unwrap();
    let scene = SceneArgs::default();
    let cal = dir.path().join("cal");
    tof_calibration(&cal, &scene, RisingCamera::default()).unwrap();
    let calib = calibrate(&TofCalibArgs::for_run(&cal)).unwrap();
    let run = dir.path().join("flight");
    flight(
        &run,
        &scene,
        Box::new(dynamic_deck(1.2, 1.0)),
        2.0,
        "mcap test".into(),
    )
    .unwrap();
    calib.save(&run.join("calib.toml")).unwrap();
    replay_to_file(
        &run,
        Some(&run.join("calib.toml")),
        None,
        &run.join("poses.csv"),
        2,
    )
    .unwrap();
    let poses = read_poses(&run.join("poses.csv")).unwrap();
    // What a daemon would have sent: every valid fused estimate, 12 ms after capture.
    let mut mav = mavlink_csv::COLUMNS.join(",") + "\n";
    for p in poses.iter().filter(|p| p.method == "fused" && p.valid) {
        mav += &format!(
            "{:.6},{:.6},{},nominal,{},1.2000\n",
            p.t_s,
            p.t_s + 0.012,
            p.frame,
            pose_fields(p.pose.as_ref().unwrap())
        );
    }
    std::fs::write(run.join("mavlink.csv"), &mav).unwrap();

    let out = run.join("run.mcap");
    let summary = export(&run, &out).unwrap();
    let got = read_back(&out);
    let rd = RunDir::open(&run).unwrap();

    // Every topic of the table is in the file with its schema, but /platform: MCAP writes a
    // channel with its first message, and a synthesised run has no platform.
    let channels = got["channels"].as_object().unwrap();
    assert_eq!(channels.len(), TOPICS.len() - 1, "{channels:?}");
    for (topic, schema) in TOPICS.iter().filter(|t| t.0 != "/platform") {
        assert_eq!(channels[*topic], *schema, "{topic}");
    }
    let topics = &got["topics"];
    let count = |t: &str| topics[t]["count"].as_u64().unwrap_or(0);
    for (topic, schema) in TOPICS {
        if count(topic) > 0 {
            let enc = if schema.starts_with("foxglove.") {
                ("protobuf", "protobuf")
            } else {
                ("jsonschema", "json")
            };
            assert_eq!(topics[topic]["schema_encoding"], enc.0, "{topic}");
            assert_eq!(topics[topic]["message_encoding"], enc.1, "{topic}");
        }
    }

    // One message per row of each file.
    let valid = |m: &str| {
        poses
            .iter()
            .filter(|p| p.method == m && p.valid && p.pose.is_some())
            .count() as u64
    };
    assert_eq!(rd.frames.len(), 40);
    assert_eq!(count("/camera/image"), rd.frames.len() as u64);
    assert_eq!(count("/camera/annotations"), rd.frames.len() as u64);
    assert_eq!(count("/tof"), rd.ranges.len() as u64);
    assert_eq!(count("/truth"), rd.truth.as_ref().unwrap().len() as u64);
    assert_eq!(count("/mavlink/landing_target"), valid("fused"));
    assert_eq!(count("/tf"), rd.frames.len() as u64);
    for m in ["crhf", "atda", "fused"] {
        assert!(valid(m) > 30, "{m}: {} valid of 40", valid(m));
        assert_eq!(count(&format!("/pose/{m}")), valid(m), "{m}");
    }
    assert_eq!(count("/platform"), 0, "no platform in a synthesised run");
    assert!(count("/log") >= 1);
    // The calibration once a second of frames: t = 0, 1.0 (the 2 s run's frames end at 1.95).
    assert_eq!(count("/camera/calibration"), 2);
    for (t, n) in &summary.counts {
        assert_eq!(count(t), *n, "{t}: the export's own count");
    }

    // Decoded content against the files.
    let first = &got["first"];
    let k = first["/camera/calibration"]["k"].as_array().unwrap();
    let cam = calib.camera_model();
    assert!((k[0].as_f64().unwrap() - cam.fx).abs() < 1e-9);
    assert!((k[2].as_f64().unwrap() - cam.cx).abs() < 1e-9);
    assert_eq!(first["/camera/image"]["format"], "png");
    assert_eq!(first["/camera/image"]["png"], true);
    let children: Vec<&str> = first["/tf"]["children"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_str().unwrap())
        .collect();
    assert_eq!(children, ["tof1", "tof2", "tof3", "tof4", "tag"]);
    let texts = first["/camera/annotations"]["texts"].as_array().unwrap();
    assert!(texts.iter().any(|t| t == "tag 3"), "{texts:?}");
    assert!(texts.iter().any(|t| t == "ToF 1"), "{texts:?}");
    assert_eq!(
        first["/tof"]["sensor"].as_u64().unwrap(),
        rd.ranges[0].sensor as u64
    );

    // Every fused pose equal to poses.csv, at its frame's capture time.
    let fused = got["fused"].as_array().unwrap();
    let rows: Vec<_> = poses
        .iter()
        .filter(|p| p.method == "fused" && p.valid)
        .collect();
    assert_eq!(fused.len(), rows.len());
    for (m, r) in fused.iter().zip(&rows) {
        let m: Vec<f64> = m
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(m[0], (r.t_s * 1e9).round(), "frame {} log time", r.frame);
        let p = r.pose.unwrap();
        let t = p.translation.vector;
        let q = crhf_estimator::pose::quat_wxyz(&p);
        let want = [t.x, t.y, t.z, q[0], q[1], q[2], q[3]];
        for k in 0..7 {
            assert!(
                (m[1 + k] - want[k]).abs() < 1e-12,
                "frame {} field {k}: {} vs {}",
                r.frame,
                m[1 + k],
                want[k]
            );
        }
    }
    assert_eq!(got["ordered"], true, "messages in log-time order");
}

#[test]
fn a_bad_row_names_its_file_line_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("flight");
    flight(
        &run,
        &SceneArgs::default(),
        Box::new(dynamic_deck(1.2, 1.0)),
        0.2,
        "bad".into(),
    )
    .unwrap();
    std::fs::write(
        run.join("mavlink.csv"),
        mavlink_csv::COLUMNS.join(",") + "\n0.0,0.01,0,nominal,0,0,oops,1,0,0,0,\n",
    )
    .unwrap();
    let e = export(&run, &run.join("run.mcap")).unwrap_err();
    let msg = format!("{e:#}");
    assert!(
        msg.contains("mavlink.csv:2") && msg.contains("z_m"),
        "{msg}"
    );
    assert_eq!(crhf_cli::exit_code_for(&e), 65);
}

#[test]
#[cfg_attr(
    crhf_skip_py,
    ignore = "CRHF_SKIP_PY=1 at build time: needs python3 with mcap, mcap_protobuf"
)]
fn a_daemon_recording_writes_its_mcap_at_close() {
    require_python(
        "a_daemon_recording_writes_its_mcap_at_close",
        "mcap, mcap_protobuf",
    );
    let dir = tempfile::tempdir().unwrap();
    let scene = SceneArgs::default();
    let calib = synthetic(&dir.path().join("cal"), &scene, RisingCamera::default()).unwrap();
    let bench = crhf_daemon::mock_bench::MockBenchArgs::flight(scene, 2.0);
    let run = dir.path().join("flight");
    let rt = crhf_daemon::runtime().unwrap();
    let (r, _) = rt
        .block_on(crhf_daemon::mock_bench::fly_live(&bench, &calib, &run))
        .unwrap();
    let rec = r.record.as_ref().expect("recorded");
    assert_eq!(rec.mcap.as_deref(), Some(run.join("run.mcap").as_path()));
    let got = read_back(&run.join("run.mcap"));
    let count = |t: &str| got["topics"][t]["count"].as_u64().unwrap_or(0);
    let poses = read_poses(&run.join("poses.csv")).unwrap();
    let valid = poses
        .iter()
        .filter(|p| p.method == "fused" && p.valid)
        .count() as u64;
    assert!(valid > 10, "{valid} valid fused frames");
    assert_eq!(count("/pose/fused"), valid);
    assert_eq!(count("/camera/image"), rec.frames);
    assert_eq!(count("/tof"), rec.ranges);
    assert_eq!(count("/truth"), rec.truth);
    assert_eq!(count("/mavlink/landing_target"), rec.mavlink);
    assert!(rec.mavlink > 10, "{} targets sent", rec.mavlink);
    // The platform's feedback, every $FB: state, legs and FK, as platform.csv holds it.
    assert!(rec.platform > 10, "{} feedback rows", rec.platform);
    assert_eq!(count("/platform"), rec.platform);
    let fb =
        crhf_runs::mcap_export::platform_csv::read_platform(&run.join("platform.csv")).unwrap();
    assert_eq!(fb.len() as u64, rec.platform);
    assert!(fb
        .iter()
        .all(|r| r.fk.is_some() && r.legs_m.iter().all(|l| *l > 0.1)));
    let first = &got["first"]["/platform"];
    assert_eq!(first["legs_m"].as_array().map(Vec::len), Some(6), "{first}");
    assert!(
        first["state"].is_string() && first["fk"]["z_m"].is_number(),
        "{first}"
    );
    // Health events (if any) and the mode changes of the fused estimate on /log.
    let events = crhf_runs::mcap_export::events::read_events(&run.join("events.csv")).unwrap();
    assert!(count("/log") > events.len() as u64);
}

#[test]
fn the_shipped_layout_binds_only_to_topics_the_export_writes() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/foxglove-layout.json");
    let layout: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let mut refs = Vec::new();
    fn walk(v: &Value, out: &mut Vec<String>) {
        match v {
            Value::Object(m) => m.iter().for_each(|(k, v)| {
                if k.starts_with('/') {
                    out.push(k.clone());
                }
                walk(v, out)
            }),
            Value::Array(a) => a.iter().for_each(|v| walk(v, out)),
            Value::String(s) if s.starts_with('/') => out.push(s.clone()),
            _ => {}
        }
    }
    walk(&layout, &mut refs);
    assert!(refs.len() > 10, "{refs:?}");
    let panels: Vec<&str> = layout["configById"]
        .as_object()
        .unwrap()
        .keys()
        .map(|k| k.split('!').next().unwrap())
        .collect();
    for p in ["Image", "3D", "Plot"] {
        assert!(panels.contains(&p), "{panels:?}");
    }
    for r in &refs {
        // A message path: the topic, then `.field…`.
        let topic = r.split('.').next().unwrap();
        assert!(
            TOPICS.iter().any(|(t, _)| *t == topic),
            "layout refers to {r}, not a topic of the export"
        );
    }
}

#[test]
fn a_run_without_truth_still_gets_a_report() {
    // A landing has no truth.csv: the report shows what the estimators did, what was sent and
    // how the ToF sensors were, and exits 0.
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("flight");
    flight(
        &run,
        &SceneArgs::default(),
        Box::new(dynamic_deck(1.2, 1.0)),
        1.0,
        "no truth".into(),
    )
    .unwrap();
    replay_to_file(&run, None, None, &run.join("poses.csv"), 2).unwrap();
    std::fs::remove_file(run.join("truth.csv")).unwrap();
    let poses = read_poses(&run.join("poses.csv")).unwrap();
    let mut mav = mavlink_csv::COLUMNS.join(",") + "\n";
    for (k, p) in poses
        .iter()
        .filter(|p| p.method == "atda" && p.valid)
        .enumerate()
    {
        // Latencies 10, 20, 30 ms in turn.
        let lat = 0.010 * (1 + k % 3) as f64;
        mav += &format!(
            "{:.6},{:.6},{},nominal,{},\n",
            p.t_s,
            p.t_s + lat,
            p.frame,
            pose_fields(p.pose.as_ref().unwrap())
        );
    }
    std::fs::write(run.join("mavlink.csv"), &mav).unwrap();
    let out = Command::new(crhf_tests::crhf_bin())
        .arg("report")
        .arg(&run)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let sent = mav.lines().count() - 1;
    assert!(text.contains(&format!("{sent} LANDING_TARGET")), "{text}");
    assert!(text.contains("p50 20.0 ms"), "{text}");
    let rd = RunDir::open(&run).unwrap();
    let n1 = rd.ranges.iter().filter(|r| r.sensor == 1).count();
    assert!(
        text.lines().any(|l| l
            .split_whitespace()
            .take(2)
            .eq(["1".to_string(), n1.to_string()].iter().map(String::as_str))),
        "sensor 1 with {n1} readings: {text}"
    );
    let html = std::fs::read_to_string(run.join("report/index.html")).unwrap();
    assert!(html.contains("estimates.png") && html.contains("timeline"));
    assert!(run.join("report/estimates.png").is_file());
}
