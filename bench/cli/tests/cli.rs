//! The `crhf` binary on malformed input: one clear error line naming the file, line and field,
//! and exit code 65 (EX_DATAERR); nothing already written is lost.

use std::fs;
use std::path::Path;
use std::process::Command;

fn crhf(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_crhf"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn copy_example(dst: &Path) {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/flight");
    fs::create_dir_all(dst.join("frames")).unwrap();
    for f in ["run.toml", "frames.csv", "ranges.csv", "truth.csv"] {
        fs::copy(src.join(f), dst.join(f)).unwrap();
    }
    for e in fs::read_dir(src.join("frames")).unwrap() {
        let e = e.unwrap();
        fs::copy(e.path(), dst.join("frames").join(e.file_name())).unwrap();
    }
}

fn error_lines(stderr: &str) -> Vec<&str> {
    stderr.lines().filter(|l| l.contains("error")).collect()
}

#[test]
fn a_good_run_replays_and_reports() {
    let d = tempfile::tempdir().unwrap();
    let run = d.path().join("flight");
    copy_example(&run);
    let (code, out, err) = crhf(&["replay", run.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("3 frames"), "{out}");
    let (code, out, err) = crhf(&["report", run.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("crhf") && out.contains("atda"), "{out}");
}

#[test]
fn missing_file_is_named() {
    let d = tempfile::tempdir().unwrap();
    let run = d.path().join("flight");
    copy_example(&run);
    fs::remove_file(run.join("ranges.csv")).unwrap();
    let (code, _, err) = crhf(&["replay", run.to_str().unwrap()]);
    assert_eq!(code, 65, "{err}");
    let lines = error_lines(&err);
    assert_eq!(lines.len(), 1, "{err}");
    assert!(
        lines[0].contains("ranges.csv") && lines[0].contains("missing"),
        "{err}"
    );
}

#[test]
fn bad_number_names_line_and_field() {
    let d = tempfile::tempdir().unwrap();
    let run = d.path().join("flight");
    copy_example(&run);
    let p = run.join("ranges.csv");
    let text = fs::read_to_string(&p)
        .unwrap()
        .replacen("1.038000", "1.03x", 1);
    fs::write(&p, text).unwrap();
    let (code, _, err) = crhf(&["replay", run.to_str().unwrap()]);
    assert_eq!(code, 65, "{err}");
    let lines = error_lines(&err);
    assert_eq!(lines.len(), 1, "{err}");
    assert!(lines[0].contains("ranges.csv:2: field `d_m`"), "{err}");
}

#[test]
fn unknown_sensor_is_named() {
    let d = tempfile::tempdir().unwrap();
    let run = d.path().join("flight");
    copy_example(&run);
    let p = run.join("ranges.csv");
    let mut text = fs::read_to_string(&p).unwrap();
    text.push_str("0.5,7,1.0,1000\n");
    fs::write(&p, text).unwrap();
    let (code, _, err) = crhf(&["replay", run.to_str().unwrap()]);
    assert_eq!(code, 65, "{err}");
    assert!(
        err.contains("field `sensor`") && err.contains("unknown sensor 7"),
        "{err}"
    );
}

#[test]
fn bad_run_toml_and_missing_image_are_named() {
    let d = tempfile::tempdir().unwrap();
    let run = d.path().join("flight");
    copy_example(&run);
    fs::write(run.join("run.toml"), "[camera]\nwidth = \"wide\"\n").unwrap();
    let (code, _, err) = crhf(&["replay", run.to_str().unwrap()]);
    assert_eq!(code, 65, "{err}");
    assert!(err.contains("run.toml:2"), "{err}");

    let run2 = d.path().join("flight2");
    copy_example(&run2);
    fs::remove_file(run2.join("frames/000001.png")).unwrap();
    let poses = d.path().join("poses.csv");
    let (code, _, err) = crhf(&[
        "replay",
        run2.to_str().unwrap(),
        "--out",
        poses.to_str().unwrap(),
    ]);
    assert_eq!(code, 65, "{err}");
    assert!(err.contains("000001.png"), "{err}");
    // The frame before the bad one was already written and is kept.
    let written = fs::read_to_string(&poses).unwrap();
    assert!(written.lines().any(|l| l.starts_with("0,")), "{written}");
}

#[test]
fn not_a_directory_is_an_error() {
    let (code, _, err) = crhf(&["replay", "/nonexistent/run"]);
    assert_eq!(code, 65, "{err}");
    assert!(err.contains("/nonexistent/run"), "{err}");
}
