//! Exit codes as README says, judged from outside: each bad input (a file, a field of one, a flag
//! or a device that is not there) is handed to the real `crhf` binary, which must exit with the
//! documented code (65 bad input, 69 device unavailable, 2 usage) and say what is wrong (a phrase
//! of its message), before anything runs. The fixtures are made by the binary itself
//! (`crhf synth`, `crhf calibrate tof`) in a temporary directory.

use crhf_tests::crhf_bin;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// Run directories and a calibration every case starts from.
struct Fixtures {
    _dir: tempfile::TempDir,
    /// A 1 s synthetic flight (20 frames, truth.csv).
    flight: PathBuf,
    /// A synthetic ToF-calibration run, calibrated: its calib.toml.
    calib: PathBuf,
    /// A synthetic camera-calibration run.
    camcal: PathBuf,
}

fn crhf(args: &[&str]) -> std::process::Output {
    Command::new(crhf_bin())
        .args(args)
        .env("CRHF_LOG", "warn")
        .env("NO_COLOR", "1")
        .output()
        .expect("running crhf")
}

fn made(args: &[&str]) {
    let o = crhf(args);
    assert!(
        o.status.success(),
        "crhf {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

fn fixtures() -> Fixtures {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    let s = |p: &Path| p.to_str().unwrap().to_string();
    made(&["synth", "flight", &s(&p("flight")), "--duration", "1"]);
    made(&["synth", "tof-calibration", &s(&p("tofcal"))]);
    made(&["calibrate", "tof", &s(&p("tofcal"))]);
    made(&["synth", "camera-calibration", &s(&p("camcal"))]);
    Fixtures {
        flight: p("flight"),
        calib: p("tofcal").join("calib.toml"),
        camcal: p("camcal"),
        _dir: dir,
    }
}

/// Copy `src` to `dst`, replacing `from` (which must be there) by `to`.
fn edit(src: &Path, dst: &Path, from: &str, to: &str) {
    let text = fs::read_to_string(src).unwrap();
    assert!(text.contains(from), "{} has no {from:?}", src.display());
    fs::write(dst, text.replacen(from, to, 1)).unwrap();
}

/// Copy a run directory (frames too).
fn copy_run(src: &Path, dst: &Path) {
    fs::create_dir_all(dst.join("frames")).unwrap();
    for e in fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_file() {
            fs::copy(e.path(), dst.join(e.file_name())).unwrap();
        }
    }
    for e in fs::read_dir(src.join("frames")).unwrap() {
        let e = e.unwrap();
        fs::copy(e.path(), dst.join("frames").join(e.file_name())).unwrap();
    }
}

/// A camera.toml with these lines in `[camera]`.
const CAMERA_TOML: &str = "[camera]\nwidth = 640\nheight = 480\nfx = 500.0\nfy = 500.0\n\
                           cx = 320.0\ncy = 240.0\ndistortion = [0.1, -0.05, 0.0, 0.0, 0.0]\n";

/// A bench.toml for the real-device daemon: the camera replays the flight fixture.
fn bench_toml(f: &Fixtures) -> String {
    format!(
        "calib = {:?}\n[camera]\naddress = \"replay:{}\"\nwidth = 512\nheight = 512\n\
         [status]\ninterval_s = 0.0\n",
        f.calib.display(),
        f.flight.display()
    )
}

/// What a case runs, given the fixtures and its own empty directory: crhf's arguments.
type MakeArgs = Box<dyn Fn(&Fixtures, &Path) -> Vec<String>>;

/// One bad input: what is run (given the case's own empty directory), the exit code and a
/// phrase the message must contain.
struct Case {
    what: &'static str,
    code: i32,
    phrase: &'static str,
    args: MakeArgs,
}

fn case(
    what: &'static str,
    code: i32,
    phrase: &'static str,
    args: impl Fn(&Fixtures, &Path) -> Vec<String> + 'static,
) -> Case {
    Case {
        what,
        code,
        phrase,
        args: Box::new(args),
    }
}

fn s(p: &Path) -> String {
    p.to_str().unwrap().to_string()
}

fn strs(v: &[&str]) -> Vec<String> {
    v.iter().map(|x| x.to_string()).collect()
}

/// `crhf calibrate camera --import FILE` on a camera file of `text` named `name`.
fn import(name: &'static str, text: String) -> impl Fn(&Fixtures, &Path) -> Vec<String> {
    move |_, d| {
        let p = d.join(name);
        fs::write(&p, &text).unwrap();
        strs(&["calibrate", "camera", "--import", &s(&p), "--out"])
            .into_iter()
            .chain([s(&d.join("out.toml"))])
            .collect()
    }
}

/// `crhf replay FLIGHT --calib C` with the fixture's calib.toml edited.
fn replay_calib(from: &'static str, to: &'static str) -> impl Fn(&Fixtures, &Path) -> Vec<String> {
    move |f, d| {
        let c = d.join("calib.toml");
        edit(&f.calib, &c, from, to);
        vec![
            "replay".into(),
            s(&f.flight),
            "--calib".into(),
            s(&c),
            "--out".into(),
            s(&d.join("poses.csv")),
        ]
    }
}

/// `crhf replay RUN` on a copy of the flight with `file` edited.
fn replay_run(
    file: &'static str,
    from: &'static str,
    to: &'static str,
) -> impl Fn(&Fixtures, &Path) -> Vec<String> {
    move |f, d| {
        let run = d.join("run");
        copy_run(&f.flight, &run);
        edit(&f.flight.join(file), &run.join(file), from, to);
        vec!["replay".into(), s(&run)]
    }
}

/// `crhf run --config bench.toml` with the base bench.toml edited (`from` empty: appended).
fn run_bench(from: &'static str, to: &'static str) -> impl Fn(&Fixtures, &Path) -> Vec<String> {
    move |f, d| {
        let base = bench_toml(f);
        let text = if from.is_empty() {
            format!("{base}{to}")
        } else {
            assert!(base.contains(from), "bench.toml has no {from:?}");
            base.replacen(from, to, 1)
        };
        let p = d.join("bench.toml");
        fs::write(&p, text).unwrap();
        vec!["run".into(), "--config".into(), s(&p)]
    }
}

fn cases() -> Vec<Case> {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let sim_toml = repo.join("docs/bench-sim.toml");
    vec![
        // Camera files, every format `crhf calibrate camera --import` reads.
        case("camera.toml fx < 0", 65, "`fx`", import("camera.toml", CAMERA_TOML.replace("fx = 500.0", "fx = -500.0"))),
        case("camera.toml fy = inf", 65, "`fy`", import("camera.toml", CAMERA_TOML.replace("fy = 500.0", "fy = inf"))),
        case("camera.toml cy outside the image", 65, "outside the image", import("camera.toml", CAMERA_TOML.replace("cy = 240.0", "cy = 900.0"))),
        case("camera.toml NaN k2", 65, "distortion[1]", import("camera.toml", CAMERA_TOML.replace("-0.05", "nan"))),
        case("camera.toml distortion folding the image", 65, "fold", import("camera.toml", CAMERA_TOML.replace("[0.1, -0.05", "[-3.0, 0.0"))),
        case("camera.toml missing cy", 65, "camera.cy", import("camera.toml", CAMERA_TOML.replace("cy = 240.0\n", ""))),
        case("camera.toml wrong type", 65, "camera.toml:3", import("camera.toml", CAMERA_TOML.replace("height = 480", "height = \"x\""))),
        case("camera.toml width 0", 65, "width", import("camera.toml", CAMERA_TOML.replace("width = 640", "width = 0"))),
        case("OpenCV YAML without a size", 65, "--width", import("cam.yaml", "camera_matrix: [500, 0, 320, 0, 500, 240, 0, 0, 1]\ndist_coeffs: [0.1, 0, 0, 0, 0]\n".into())),
        case("OpenCV YAML fx = 0", 65, "`fx`", import("cam.yaml", "image_width: 640\nimage_height: 480\ncamera_matrix: [0, 0, 320, 0, 500, 240, 0, 0, 1]\ndistortion_coefficients: [0.1, 0, 0, 0, 0]\n".into())),
        case("ROS camera_info, 8 coefficients", 65, "plumb_bob", import("cam.yaml", "image_width: 640\nimage_height: 480\ncamera_matrix: [500, 0, 320, 0, 500, 240, 0, 0, 1]\ndistortion_coefficients: [0.1, 0, 0, 0, 0, 0.3, 0, 0]\n".into())),
        case("not a camera file", 65, "not a camera file", import("cam.yaml", "foo: 1\n".into())),
        case("YAML syntax error", 65, "cam.yaml:2", import("cam.yaml", "foo: 1\nbar: [1, 2\n".into())),
        case("camera file missing", 65, "cannot read", |_, d| {
            strs(&["calibrate", "camera", "--import", &s(&d.join("none.toml"))])
        }),
        // calib.toml, as `crhf replay --calib` reads it (issue 14's measurements first).
        case("calib.toml fx = -458.5", 65, "camera.fx", replay_calib("fx = 458.5", "fx = -458.5")),
        case("calib.toml fx = inf", 65, "camera.fx", replay_calib("fx = 458.5", "fx = inf")),
        case("calib.toml fx = 0", 65, "camera.fx", replay_calib("fx = 458.5", "fx = 0.0")),
        case("calib.toml fx = nan", 65, "camera.fx", replay_calib("fx = 458.5", "fx = nan")),
        case("calib.toml cx = nan", 65, "camera.cx", replay_calib("cx = 258.7735", "cx = nan")),
        case("calib.toml NaN k1", 65, "camera.distortion[0]", replay_calib("distortion = [\n    0.0,", "distortion = [\n    nan,")),
        case("calib.toml [tag] size_m = nan", 65, "tag.size_m", replay_calib("size_m = 0.2", "size_m = nan")),
        case("calib.toml [tag] family unknown", 65, "tag.family", replay_calib("family = \"tag36h11\"", "family = \"tag37h11\"")),
        case("calib.toml [tag] id outside the family", 65, "tag.id", replay_calib("id = 3", "id = 600")),
        case("calib.toml sensor 10 m away", 65, "rig.sensors[0].x", replay_calib("x = 0.09687362902255703", "x = 10.0")),
        case("calib.toml table distances not increasing", 65, "tof[0].d_m[1]", replay_calib("d_m = [\n    0.", "d_m = [\n    0.9")),
        case("calib.toml table of a sensor not in the rig", 65, "tof[0].sensor", replay_calib("sensor = 1\n", "sensor = 9\n")),
        case("calib.toml missing", 65, "cannot read", |f, d| {
            strs(&["replay", &s(&f.flight), "--calib", &s(&d.join("none.toml"))])
        }),
        // Run directories.
        case("run.toml fx = -458.5", 65, "camera.fx", replay_run("run.toml", "fx = 458.5", "fx = -458.5")),
        case("run.toml [tag] size_m = nan", 65, "tag.size_m", replay_run("run.toml", "size_m = 0.2", "size_m = nan")),
        case("run.toml unknown kind", 65, "run.toml", replay_run("run.toml", "kind = \"flight\"", "kind = \"fligth\"")),
        case("frames.csv wrong header", 65, "frames.csv", replay_run("frames.csv", "frame,t_s,file", "frame,time,file")),
        case("ranges.csv non-numeric distance", 65, "ranges.csv", replay_run("ranges.csv", "\n0.", "\nx.")),
        case("not a run directory", 65, "not a run directory", |_, d| strs(&["replay", &s(&d.join("nothing"))])),
        case("replay of a camera-calibration run", 65, "run.kind", |f, _| strs(&["replay", &s(&f.camcal)])),
        case("ToF calibration of a flight", 65, "run.kind", |f, d| {
            strs(&["calibrate", "tof", &s(&f.flight), "--out", &s(&d.join("c.toml"))])
        }),
        case("camera calibration of a flight", 65, "run.kind", |f, d| {
            strs(&["calibrate", "camera", &s(&f.flight), "--out", &s(&d.join("c.toml"))])
        }),
        // A run without truth.csv is a real flight and gets its report (exit 0); an empty
        // poses.csv is bad input.
        case("report on an empty poses.csv", 65, "poses.csv: empty file", |f, d| {
            let run = d.join("run");
            copy_run(&f.flight, &run);
            fs::write(run.join("poses.csv"), "").unwrap();
            fs::remove_file(run.join("truth.csv")).unwrap();
            strs(&["report", &s(&run), "--no-plots"])
        }),
        case("report without poses.csv", 65, "poses.csv", |f, _| strs(&["report", &s(&f.flight), "--no-plots"])),
        // bench.toml.
        case("bench.toml unknown key", 65, "unknown key `gait`", run_bench("", "[gait]\nmax_plane_m = 1.0\n")),
        case("bench.toml [tag] size_m = nan", 65, "tag.size_m", run_bench("", "[tag]\nfamily = \"tag36h11\"\nid = 3\nsize_m = nan\n")),
        case("bench.toml [tag] id outside the family", 65, "tag.id", run_bench("", "[tag]\nfamily = \"tag16h5\"\nid = 40\nsize_m = 0.2\n")),
        case("bench.toml [gate] negative limit", 65, "gate.max_plane_m", run_bench("", "[gate]\nmax_plane_m = -1.0\n")),
        case("bench.toml bad MAVLink address", 65, "mavlink.address", run_bench("", "[mavlink]\naddress = \"carrier-pigeon\"\nprofile = \"ardupilot\"\n")),
        case("bench.toml camera of zero width", 65, "camera.width", run_bench("width = 512", "width = 0")),
        case("bench.toml calib missing", 65, "cannot read", run_bench("calib = ", "calib = \"none.toml\"\n#")),
        case("mocked bench, calib.toml fx = nan", 65, "camera.fx", move |f, d| {
            let c = d.join("calib.toml");
            edit(&f.calib, &c, "fx = 458.5", "fx = nan");
            strs(&["validate", "--config", &s(&sim_toml), "--calib", &s(&c), "--out", &s(&d.join("v"))])
        }),
        // Profiles.
        case("profile file missing", 65, "none.toml", |_, d| strs(&["profile", "check", &s(&d.join("none.toml"))])),
        case("profile not TOML", 65, "bad.toml", |_, d| {
            let p = d.join("bad.toml");
            fs::write(&p, "duration_s = [\n").unwrap();
            strs(&["profile", "check", &s(&p)])
        }),
        // Devices that are not there.
        case("ToF probe, no such port", 69, "/dev/crhf-no-such-port", |_, _| {
            strs(&["probe", "tof", "serial:/dev/crhf-no-such-port:115200"])
        }),
        case("Stewart probe, no such port", 69, "/dev/crhf-no-such-port", |_, _| {
            strs(&["probe", "stewart", "serial:/dev/crhf-no-such-port:115200"])
        }),
        case("MAVLink serial port that does not exist", 69, "/dev/crhf-no-such-port", |f, d| {
            strs(&["replay", &s(&f.flight), "--out", &s(&d.join("p.csv")), "--mavlink", "serial:/dev/crhf-no-such-port:57600", "--autopilot", "ardupilot"])
        }),
        case("bench.toml ToF sensor on a port that does not exist", 69, "/dev/crhf-no-such-port", run_bench("", "[[tof]]\naddress = \"serial:/dev/crhf-no-such-port:115200\"\n")),
        case("Stewart controller homed elsewhere", 65, "not this platform's", |_, _| {
            strs(&["probe", "stewart", "sim:stewart?home_offset_mm=5", "--home", "--seconds", "0.2"])
        }),
        // Writing over an earlier run.
        case("synth over an earlier run", 65, "is not empty", |f, d| {
            let run = d.join("run");
            copy_run(&f.flight, &run);
            strs(&["synth", "flight", &s(&run), "--duration", "0.25"])
        }),
        case("synth with a beam cone wider than any ToF sensor's", 65, "field `--footprint-deg`", |_, d| {
            strs(&["synth", "flight", &s(&d.join("wide")), "--duration", "0.25", "--footprint-deg", "30"])
        }),
        case("--force on a folder that is not a run", 65, "no run.toml", |_, d| {
            let dir = d.join("photos");
            fs::create_dir_all(&dir).unwrap();
            fs::write(dir.join("holiday.jpg"), b"x").unwrap();
            strs(&["synth", "flight", &s(&dir), "--duration", "0.25", "--force"])
        }),
        case("crhf run recording into an earlier run", 65, "is not empty", move |f, d| {
            let run = d.join("rec");
            copy_run(&f.flight, &run);
            run_bench("", "")(f, d);
            let p = d.join("bench.toml");
            let text = fs::read_to_string(&p).unwrap();
            fs::write(&p, format!("{text}[record]\ndir = {:?}\n", run.display())).unwrap();
            strs(&["run", "--config", &s(&p)])
        }),
        // Flags.
        case("bad --mavlink address", 65, "carrier-pigeon", |f, d| {
            strs(&["replay", &s(&f.flight), "--out", &s(&d.join("p.csv")), "--mavlink", "carrier-pigeon", "--autopilot", "ardupilot"])
        }),
        case("unknown subcommand", 2, "unrecognized subcommand", |_, _| strs(&["fly"])),
        case("missing argument", 2, "required", |_, _| strs(&["synth", "flight"])),
        case("flag of the wrong type", 2, "invalid value", |_, d| {
            strs(&["synth", "flight", &s(&d.join("x")), "--seed", "abc"])
        }),
        case("unknown --autopilot", 2, "possible values", |f, _| {
            strs(&["replay", &s(&f.flight), "--mavlink", "udpout:127.0.0.1:9", "--autopilot", "inav"])
        }),
    ]
}

#[test]
fn every_bad_input_gets_its_exit_code_and_names_what_is_wrong() {
    let f = fixtures();
    let all = cases();
    assert!(all.len() >= 30, "{} cases", all.len());
    let mut wrong = Vec::new();
    for (i, c) in all.iter().enumerate() {
        let dir = tempfile::tempdir().unwrap();
        let args = (c.args)(&f, dir.path());
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        let t0 = Instant::now();
        let o = crhf(&a);
        let took = t0.elapsed();
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        let code = o.status.code().unwrap_or(-1);
        let ok = code == c.code && err.contains(c.phrase);
        println!(
            "{:>2} {} {:<55} exit {code:>3} in {:>5.1} s",
            i + 1,
            if ok { "ok " } else { "BAD" },
            c.what,
            took.as_secs_f64()
        );
        if !ok {
            wrong.push(format!(
                "{}: crhf {a:?}\n  expected exit {} with {:?}, got exit {code}:\n  {}",
                c.what,
                c.code,
                c.phrase,
                err.trim().replace('\n', "\n  ")
            ));
        }
        // Refused before anything runs: no case may get as far as streaming a flight.
        if took > Duration::from_secs(60) {
            wrong.push(format!("{}: took {took:?}", c.what));
        }
    }
    // --force empties an earlier run: only the new frames are left to score.
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    copy_run(&f.flight, &run);
    let o = crhf(&["synth", "flight", &s(&run), "--duration", "0.25", "--force"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let frames = fs::read_dir(run.join("frames")).unwrap().count();
    let rows = fs::read_to_string(run.join("frames.csv"))
        .unwrap()
        .lines()
        .count()
        - 1;
    assert_eq!((frames, rows), (5, 5), "20 old frames, 5 new");
    // A controller homed 5 mm off the configured home is reported at once, not after the
    // driver's 15 s homing timeout, with its state and legs.
    let t0 = Instant::now();
    let o = crhf(&[
        "probe",
        "stewart",
        "sim:stewart?home_offset_mm=5",
        "--home",
        "--seconds",
        "0.2",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        t0.elapsed() < Duration::from_secs(5),
        "took {:?}: {err}",
        t0.elapsed()
    );
    assert!(err.contains("IDLE") && err.contains("+5.00"), "{err}");
    // Logs to a pipe carry no ANSI colour, NO_COLOR or not.
    let o = Command::new(crhf_bin())
        .args([
            "replay",
            &s(&f.flight),
            "--out",
            &s(&dir.path().join("p.csv")),
        ])
        .args([
            "--mavlink",
            "udpout:127.0.0.1:9",
            "--autopilot",
            "ardupilot",
        ])
        .env("CRHF_LOG", "info")
        .env_remove("NO_COLOR")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success() && err.contains("INFO"), "{err}");
    assert!(!err.contains('\x1b'), "ANSI escapes in piped logs: {err:?}");
    assert!(
        wrong.is_empty(),
        "{} of {} cases wrong:\n{}",
        wrong.len(),
        all.len(),
        wrong.join("\n")
    );
}
