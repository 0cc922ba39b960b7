//! Cross-crate integration tests live in `tests/tests/`; this library holds what several of them
//! share: running the independent Python peers (tests/peers/) and reading what they print, and
//! scoring a replayed run against its truth.

use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{self, Receiver};
use std::time::{Duration, Instant};

/// The Python interpreter for the peers (`CRHF_PYTHON`, default `python3`).
pub fn python() -> String {
    std::env::var("CRHF_PYTHON").unwrap_or_else(|_| "python3".into())
}

/// A peer script under tests/peers/.
pub fn peer_script(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("peers")
        .join(name)
}

/// Fail the calling test unless python can import `modules` (comma-separated, e.g.
/// `"pymavlink, numpy"`): a Python-peer test that did not run must never count as passed.
/// To leave these tests out, build with `CRHF_SKIP_PY=1` (tests/build.rs sets `cfg(crhf_skip_py)`):
/// each is then marked ignored with its reason (`#[cfg_attr(crhf_skip_py, ignore = "…")]`), and
/// cargo reports it as ignored, not passed.
pub fn require_python(test: &str, modules: &str) {
    let probe = Command::new(python())
        .args(["-c", &format!("import {modules}")])
        .env("MAVLINK20", "1")
        .output();
    let why = match probe {
        Ok(o) if o.status.success() => return,
        Ok(o) => format!(
            "python3 lacks {modules}: {}",
            String::from_utf8_lossy(&o.stderr).trim()
        ),
        Err(e) => format!("cannot run {}: {e}", python()),
    };
    panic!(
        "{test}: {why}. Install with `bash scripts/setup.sh --python`, or build the tests with \
         CRHF_SKIP_PY=1 to mark the Python-peer tests ignored"
    );
}

/// A running Python peer: its stdout lines arrive on a channel; killed on drop.
pub struct PythonPeer {
    child: Child,
    lines: Receiver<String>,
    /// Every line read so far (the `PORT` line excepted).
    pub seen: Vec<String>,
}

impl PythonPeer {
    /// Start `script` with `args` (MAVLink 2 selected for pymavlink).
    pub fn spawn(script: &Path, args: &[String]) -> PythonPeer {
        let mut child = Command::new(python())
            .arg(script)
            .args(args)
            .env("MAVLINK20", "1")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap_or_else(|e| panic!("spawn {}: {e}", script.display()));
        let out = child.stdout.take().expect("peer stdout");
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        PythonPeer {
            child,
            lines: rx,
            seen: Vec::new(),
        }
    }

    /// Read (and echo) whatever the peer has printed so far.
    pub fn drain(&mut self) {
        while let Ok(l) = self.lines.try_recv() {
            println!("peer: {l}");
            self.seen.push(l);
        }
    }

    /// The `PORT n` line a listening peer prints first (fails the test after 20 s or if the peer
    /// exits).
    pub fn port(&mut self) -> u16 {
        let deadline = Instant::now() + Duration::from_secs(20);
        while Instant::now() < deadline {
            if let Ok(l) = self.lines.recv_timeout(Duration::from_millis(100)) {
                println!("peer: {l}");
                if let Some(p) = l.strip_prefix("PORT ") {
                    return p.trim().parse().expect("port number");
                }
                self.seen.push(l);
            }
            if let Ok(Some(st)) = self.child.try_wait() {
                self.drain();
                panic!("peer exited early ({st}): {:?}", self.seen);
            }
        }
        panic!("peer printed no PORT line");
    }

    /// The rest of the first line seen starting with `prefix`.
    pub fn line(&self, prefix: &str) -> Option<&str> {
        self.seen.iter().find_map(|l| l.strip_prefix(prefix))
    }

    /// The peer process (to wait for its exit).
    pub fn child(&mut self) -> &mut Child {
        &mut self.child
    }
}

impl Drop for PythonPeer {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// The tag trajectory tests/peers/autopilot.py and signed_autopilot.py check against
/// (`tag_in_camera` there): tag pose in the camera frame at `t` s.
pub fn peer_tag_in_camera(t: f64) -> Isometry3<f64> {
    let p = Translation3::new(
        0.15 + 0.10 * (1.3 * t).sin(),
        -0.10 + 0.08 * (0.9 * t).cos(),
        2.50 + 0.30 * (0.5 * t).sin(),
    );
    // R = Rz(yaw)·Ry(pitch)·Rx(roll), docs/conventions.md.
    let q = UnitQuaternion::from_euler_angles(-0.05, 0.1 * t.sin(), 0.4 + 0.2 * t);
    Isometry3::from_parts(p, q)
}

/// The `crhf` binary of this workspace: `$CRHF_BIN`, else the one beside this test's `deps/`
/// directory, brought up to date there first by `cargo build -p crhf-cli --bin crhf` (once per
/// test process; a no-op when current), so no test judges a binary older than the sources.
pub fn crhf_bin() -> PathBuf {
    static BIN: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    BIN.get_or_init(build_crhf_bin).clone()
}

fn build_crhf_bin() -> PathBuf {
    if let Some(p) = std::env::var_os("CRHF_BIN") {
        return PathBuf::from(p);
    }
    // target/<profile>/deps/<test>-… → target/<profile>/crhf
    let exe = std::env::current_exe().expect("the test's own path");
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("tests run from target/<profile>/deps")
        .to_path_buf();
    let bin = dir.join(format!("crhf{}", std::env::consts::EXE_SUFFIX));
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let mut cmd = Command::new(cargo);
    cmd.args(["build", "--quiet", "-p", "crhf-cli", "--bin", "crhf"]);
    cmd.current_dir(env!("CARGO_MANIFEST_DIR"));
    if dir.file_name().is_some_and(|n| n == "release") {
        cmd.arg("--release");
    }
    if let Some(target) = dir.parent() {
        cmd.env("CARGO_TARGET_DIR", target);
    }
    let st = cmd
        .status()
        .expect("running cargo build for the crhf binary");
    assert!(st.success(), "cargo build -p crhf-cli --bin crhf failed");
    assert!(bin.is_file(), "{} not built", bin.display());
    bin
}

/// A number field of a flat JSON object line (`"key": value`), as the peers print them.
pub fn json_number(json: &str, key: &str) -> Option<f64> {
    let at = json.find(&format!("\"{key}\":"))? + key.len() + 3;
    let rest = json[at..].trim_start();
    let end = rest.find([',', '}']).unwrap_or(rest.len());
    rest[..end].trim().parse().ok()
}

/// The accuracy of method `m` in `run`'s poses file `poses` against its truth.csv (panics,
/// naming the method, when it has no rows).
pub fn scored(run: &Path, poses: &str, m: &str) -> crhf_runs::report::MethodAccuracy {
    crhf_runs::report::accuracy(
        &crhf_runs::rundir::read_poses(&run.join(poses)).unwrap(),
        &crhf_runs::rundir::read_truth(&run.join("truth.csv")).unwrap(),
    )
    .into_iter()
    .find(|a| a.method == m)
    .unwrap_or_else(|| panic!("no {m} rows"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_numbers_are_read_by_key_with_or_without_spaces() {
        let j = r#"{"sent": 12, "offset_s":-0.25,"last": 3.5e-3}"#;
        assert_eq!(json_number(j, "sent"), Some(12.0));
        assert_eq!(json_number(j, "offset_s"), Some(-0.25));
        assert_eq!(json_number(j, "last"), Some(3.5e-3));
        assert_eq!(json_number(j, "missing"), None);
    }
}
