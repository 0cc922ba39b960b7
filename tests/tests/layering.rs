//! The workspace's layers (docs/architecture.md), checked from the manifests and sources: every
//! `bench/` crate depends only on the crates below it, the foundation crates on nothing above
//! them, and the estimator does no I/O. Cargo already refuses a cycle; this refuses a shortcut
//! that skips the documented order (a `runs` that reached up into `daemon`, say).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// The `bench/` crates, lowest first.
const BENCH_ORDER: &[&str] = &[
    "platform",
    "devices",
    "runs",
    "daemon",
    "calibration",
    "eval",
    "cli",
];

/// Crates every `bench/` crate may use: the foundation below the bench.
const FOUNDATION: &[&str] = &[
    "crhf-clock",
    "crhf-estimator",
    "crhf-bridge",
    "crhf-hw-mocks",
];

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The `crhf-*` crates `manifest` names in `[dependencies]` (dev-dependencies may reach further:
/// a test may drive a crate from above, the library may not).
fn crhf_deps(manifest: &Path) -> BTreeSet<String> {
    let text = std::fs::read_to_string(manifest)
        .unwrap_or_else(|e| panic!("reading {}: {e}", manifest.display()));
    let doc: toml::Table = text
        .parse()
        .unwrap_or_else(|e| panic!("{}: {e}", manifest.display()));
    let mut out = BTreeSet::new();
    if let Some(toml::Value::Table(deps)) = doc.get("dependencies") {
        out.extend(deps.keys().filter(|k| k.starts_with("crhf-")).cloned());
    }
    out
}

#[test]
fn bench_crates_depend_only_downward() {
    for (i, name) in BENCH_ORDER.iter().enumerate() {
        let manifest = root().join("bench").join(name).join("Cargo.toml");
        let allowed: BTreeSet<String> = FOUNDATION
            .iter()
            .map(|s| s.to_string())
            .chain(BENCH_ORDER[..i].iter().map(|b| format!("crhf-{b}")))
            .collect();
        let deps = crhf_deps(&manifest);
        let upward: Vec<&String> = deps.difference(&allowed).collect();
        assert!(
            upward.is_empty(),
            "bench/{name} depends on {upward:?}, which are not below it (allowed: {allowed:?})"
        );
    }
}

#[test]
fn every_bench_folder_is_a_layer() {
    let mut found: Vec<String> = std::fs::read_dir(root().join("bench"))
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.path().join("Cargo.toml").exists())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    found.sort();
    let mut expected: Vec<String> = BENCH_ORDER.iter().map(|s| s.to_string()).collect();
    expected.sort();
    assert_eq!(
        found, expected,
        "a crate under bench/ that has no place in the layer order (add it to BENCH_ORDER and docs/architecture.md)"
    );
}

#[test]
fn foundation_crates_do_not_reach_up() {
    let bench: BTreeSet<String> = BENCH_ORDER.iter().map(|b| format!("crhf-{b}")).collect();
    for (dir, allowed) in [
        ("estimator", &[][..]),
        ("bridge", &["crhf-clock"][..]),
        (
            "hw-mocks",
            &["crhf-clock", "crhf-estimator", "crhf-bridge"][..],
        ),
    ] {
        let deps = crhf_deps(&root().join(dir).join("Cargo.toml"));
        for d in &deps {
            assert!(
                allowed.contains(&d.as_str()) && !bench.contains(d),
                "{dir} depends on {d}: the foundation may not use {d}"
            );
        }
    }
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap().filter_map(|e| e.ok()) {
        let p = e.path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

#[test]
fn the_estimator_does_no_io() {
    let mut files = Vec::new();
    rust_files(&root().join("estimator/src"), &mut files);
    assert!(files.len() > 10, "estimator sources not found");
    for f in files {
        let text = std::fs::read_to_string(&f).unwrap();
        // Code before the unit tests (tests may write temporary files).
        let code = text.split("#[cfg(test)]").next().unwrap_or("");
        for (n, line) in code.lines().enumerate() {
            let l = line.trim_start();
            if l.starts_with("//") {
                continue;
            }
            for banned in [
                "std::fs",
                "std::net",
                "std::thread",
                "tokio",
                "serialport",
                "mavlink",
            ] {
                assert!(
                    !l.contains(banned),
                    "{}:{}: the estimator is pure math, but uses {banned}: {line}",
                    f.display(),
                    n + 1
                );
            }
        }
    }
}
