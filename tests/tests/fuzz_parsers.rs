//! Fuzz tests (proptest, in the normal test run) of the file parsers: run-directory CSV and
//! TOML, calib.toml, motion profiles, the platform file (issue 8). Start from valid files the
//! tools wrote, mutate them (byte flips, truncation, garbage and duplicated lines, huge and
//! non-numeric values), parse: never a panic, and every error names the file it is about.

use crhf_platform::motion::Profile;
use crhf_platform::stewart::geometry::StewartConfig;
use crhf_runs::calib::CalibFile;
use crhf_runs::rundir::{read_poses, read_ranges, read_truth, RunDir};
use proptest::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// A small valid run (flight with calib.toml and poses.csv), made once.
fn template() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let root = Path::new(env!("CARGO_TARGET_TMPDIR"))
            .join(format!("crhf-fuzz-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let scene = crhf_runs::synth::SceneArgs::default();
        let cal = root.join("cal");
        crhf_runs::synth::tof_calibration(
            &cal,
            &scene,
            crhf_hw_mocks::world::RisingCamera {
                start_m: 0.4,
                end_m: 1.6,
                duration_s: 1.0,
                steps: 0,
            },
        )
        .unwrap();
        let flight = root.join("flight");
        crhf_runs::synth::flight(
            &flight,
            &scene,
            Box::new(crhf_runs::synth::dynamic_deck(1.2, 1.0)),
            0.5,
            "fuzz template".into(),
        )
        .unwrap();
        crhf_runs::replay::replay_to_file(&flight, None, None, &flight.join("poses.csv"), 1)
            .unwrap();
        let c = crhf_calibration::calibrate_tof::calibrate(
            &crhf_calibration::calibrate_tof::TofCalibArgs::for_run(&cal),
        )
        .unwrap();
        c.save(&flight.join("calib.toml")).unwrap();
        flight
    })
}

/// One mutation of a text file.
#[derive(Debug, Clone)]
enum Mutation {
    Flip {
        at: usize,
        byte: u8,
    },
    Truncate {
        at: usize,
    },
    InsertLine {
        at_line: usize,
        text: String,
    },
    DuplicateLine {
        line: usize,
    },
    ReplaceField {
        line: usize,
        field: usize,
        text: String,
    },
}

fn nasty_text() -> impl Strategy<Value = String> {
    prop_oneof![
        Just("NaN".to_string()),
        Just("inf".to_string()),
        Just("-1e309".to_string()),
        Just("99999999999999999999999".to_string()),
        Just("".to_string()),
        Just("\u{0}\u{ff}".to_string()),
        Just(",,,,,,,,,,,,".to_string()),
        Just("[[[[".to_string()),
        Just("\"".to_string()),
        Just("18446744073709551616".to_string()),
        "[ -~]{0,40}",
    ]
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        (any::<usize>(), any::<u8>()).prop_map(|(at, byte)| Mutation::Flip { at, byte }),
        any::<usize>().prop_map(|at| Mutation::Truncate { at }),
        (any::<usize>(), nasty_text())
            .prop_map(|(at_line, text)| Mutation::InsertLine { at_line, text }),
        any::<usize>().prop_map(|line| Mutation::DuplicateLine { line }),
        (any::<usize>(), 0usize..12, nasty_text())
            .prop_map(|(line, field, text)| Mutation::ReplaceField { line, field, text }),
    ]
}

fn apply(bytes: &[u8], muts: &[Mutation]) -> Vec<u8> {
    let mut b = bytes.to_vec();
    for m in muts {
        match m {
            Mutation::Flip { at, byte } if !b.is_empty() => {
                let i = at % b.len();
                b[i] = *byte;
            }
            Mutation::Truncate { at } => b.truncate(at % (b.len() + 1)),
            Mutation::InsertLine { at_line, text } => {
                let mut lines: Vec<Vec<u8>> =
                    b.split(|c| *c == b'\n').map(<[u8]>::to_vec).collect();
                let i = at_line % (lines.len() + 1);
                lines.insert(i, text.as_bytes().to_vec());
                b = lines.join(&b'\n');
            }
            Mutation::DuplicateLine { line } => {
                let mut lines: Vec<Vec<u8>> =
                    b.split(|c| *c == b'\n').map(<[u8]>::to_vec).collect();
                let i = line % lines.len();
                let l = lines[i].clone();
                lines.insert(i, l);
                b = lines.join(&b'\n');
            }
            Mutation::ReplaceField { line, field, text } => {
                let mut lines: Vec<Vec<u8>> =
                    b.split(|c| *c == b'\n').map(<[u8]>::to_vec).collect();
                let i = line % lines.len();
                let sep = if lines[i].contains(&b',') { b',' } else { b'=' };
                let mut fields: Vec<Vec<u8>> =
                    lines[i].split(|c| *c == sep).map(<[u8]>::to_vec).collect();
                let f = field % fields.len();
                fields[f] = text.as_bytes().to_vec();
                lines[i] = fields.join(&sep);
                b = lines.join(&b'\n');
            }
            _ => {}
        }
    }
    b
}

/// Copy the template run with `file` mutated; returns the copy's path.
fn mutated_run(file: &str, muts: &[Mutation]) -> (tempfile::TempDir, PathBuf) {
    let src = template();
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    std::fs::create_dir_all(run.join("frames")).unwrap();
    for entry in std::fs::read_dir(src).unwrap() {
        let p = entry.unwrap().path();
        if p.is_file() {
            std::fs::copy(&p, run.join(p.file_name().unwrap())).unwrap();
        }
    }
    for entry in std::fs::read_dir(src.join("frames")).unwrap() {
        let p = entry.unwrap().path();
        // Frames are only decoded by replay; the readers check that they exist.
        std::fs::copy(&p, run.join("frames").join(p.file_name().unwrap())).unwrap();
    }
    let bytes = std::fs::read(src.join(file)).unwrap();
    std::fs::write(run.join(file), apply(&bytes, muts)).unwrap();
    (dir, run)
}

fn names(err: &str, file: &str) -> bool {
    err.contains(file)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 160, ..ProptestConfig::default() })]

    #[test]
    fn run_directory_readers_never_panic_and_name_the_file(
        which in 0usize..4,
        muts in prop::collection::vec(mutation(), 1..4),
    ) {
        let file = ["run.toml", "frames.csv", "ranges.csv", "truth.csv"][which];
        let (_keep, run) = mutated_run(file, &muts);
        match RunDir::open(&run) {
            Ok(rd) => {
                // Accepted: every value the reader kept is finite where docs/run-directory.md says so.
                prop_assert!(rd.ranges.iter().all(|r| r.t_s.is_finite()));
                prop_assert!(rd.ranges.iter().all(|r| r.d_m.is_none_or(|d| d.is_finite())));
            }
            Err(e) => {
                let msg = e.to_string();
                prop_assert!(names(&msg, file), "{file}: error does not name the file: {msg}");
            }
        }
        if file == "truth.csv" {
            if let Err(e) = read_truth(&run.join(file)) {
                prop_assert!(names(&e.to_string(), file), "{e}");
            }
        }
        if file == "ranges.csv" {
            if let Err(e) = read_ranges(&run.join(file), 4) {
                prop_assert!(names(&e.to_string(), file), "{e}");
            }
        }
    }

    #[test]
    fn poses_and_calib_readers_never_panic_and_name_the_file(
        which in 0usize..2,
        muts in prop::collection::vec(mutation(), 1..4),
    ) {
        let file = ["poses.csv", "calib.toml"][which];
        let (_keep, run) = mutated_run(file, &muts);
        let path = run.join(file);
        let err = if which == 0 {
            read_poses(&path).err().map(|e| e.to_string())
        } else {
            CalibFile::load(&path).err().map(|e| e.to_string())
        };
        if let Some(msg) = err {
            prop_assert!(names(&msg, file), "error does not name the file: {msg}");
        }
    }

    #[test]
    fn profile_and_platform_parsers_never_panic(
        which in 0usize..2,
        muts in prop::collection::vec(mutation(), 1..4),
    ) {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        if which == 0 {
            let src = std::fs::read(root.join("profiles/sea-state-3.toml")).unwrap();
            let text = String::from_utf8_lossy(&apply(&src, &muts)).into_owned();
            let _ = Profile::from_toml(&text, &root.join("profiles"), "fuzzed.toml");
        } else {
            let doc = std::fs::read_to_string(root.join("docs/profiles.md")).unwrap();
            let block = doc
                .split("## The platform file")
                .nth(1)
                .and_then(|s| s.split("```toml").nth(1))
                .and_then(|s| s.split("```").next())
                .unwrap()
                .to_string();
            let text = String::from_utf8_lossy(&apply(block.as_bytes(), &muts)).into_owned();
            if let Ok(cfg) = StewartConfig::from_toml(&text) {
                // Whatever parses was validated: it builds a platform without panicking.
                let _ = crhf_platform::stewart::Stewart::new(cfg);
            }
        }
    }
}

#[test]
fn a_bad_number_is_reported_with_file_line_and_field() {
    let (_keep, run) = mutated_run(
        "ranges.csv",
        &[Mutation::ReplaceField {
            line: 2,
            field: 2,
            text: "1.2.3".into(),
        }],
    );
    let msg = RunDir::open(&run).unwrap_err().to_string();
    assert!(msg.contains("ranges.csv:3") && msg.contains("d_m"), "{msg}");
    println!("{msg}");
}
