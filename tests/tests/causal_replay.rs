//! Causal alignment (issue 16): the live daemon estimates each frame from the ToF readings
//! stamped up to its capture time, without waiting for later ones; `crhf replay` feeds the
//! recorded readings by their stamps and reproduces the live poses bit for bit, with the
//! tracked-window (ROI) detector as with the full-frame one.

use crhf_calibration::calibrate_tof::synthetic;
use crhf_daemon::mock_bench::{fly_live_with, MockBenchArgs};
use crhf_estimator::align::Alignment;
use crhf_estimator::frame::EstimatorOptions;
use crhf_estimator::roi::DetectorMode;
use crhf_hw_mocks::world::RisingCamera;
use crhf_runs::replay::{replay_to_file_with, ReplayOverrides, TofLatency};
use crhf_runs::synth::SceneArgs;
use std::collections::BTreeMap;
use std::path::Path;

fn pose_lines(p: &Path) -> BTreeMap<String, Vec<String>> {
    let mut by: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for l in std::fs::read_to_string(p).unwrap().lines().skip(1) {
        let m = l.split(',').nth(2).unwrap().to_string();
        by.entry(m).or_default().push(l.to_string());
    }
    by
}

#[test]
fn a_causal_flight_replays_bit_for_bit() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = SceneArgs {
        bench: Some("ideal".into()),
        ..SceneArgs::default()
    };
    let calib = synthetic(&tmp.path().join("cal"), &scene, RisingCamera::default()).unwrap();
    let bench = MockBenchArgs::flight(scene, 4.0);
    let rt = crhf_daemon::runtime().unwrap();
    for mode in [DetectorMode::Roi, DetectorMode::Full] {
        let mut opts = EstimatorOptions {
            alignment: Alignment::Causal,
            ..EstimatorOptions::default()
        };
        opts.detector.mode = mode;
        let flight = tmp.path().join(format!("{mode:?}"));
        let (r, _) = rt
            .block_on(fly_live_with(&bench, &calib, &flight, opts))
            .unwrap();
        assert!(r.frames_estimated > 40, "{} frames", r.frames_estimated);
        assert!(r.crhf_valid as f64 > 0.8 * r.frames_estimated as f64);
        let replayed = tmp.path().join(format!("{mode:?}.csv"));
        replay_to_file_with(
            &flight,
            None,
            Some(&flight.join("estimator.toml")),
            &replayed,
            2,
            ReplayOverrides {
                latency: TofLatency::AsRecorded,
                ..Default::default()
            },
        )
        .unwrap();
        let live = pose_lines(&flight.join("poses.csv"));
        let again = pose_lines(&replayed);
        assert_eq!(live.len(), 3, "{:?}", live.keys());
        for (m, rows) in &live {
            assert_eq!(rows.len() as u64, r.frames_estimated, "{mode:?} {m}");
            assert_eq!(
                rows, &again[m],
                "{mode:?} {m}: replay differs from the live run"
            );
        }
    }
}
