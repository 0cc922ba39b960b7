//! `CRHF_SKIP_PY=1` at build time sets `cfg(crhf_skip_py)`, which marks every Python-peer test
//! ignored with its reason (tests/src/lib.rs, `require_python`): skipped tests are reported as
//! ignored, never as passed.

fn main() {
    println!("cargo::rustc-check-cfg=cfg(crhf_skip_py)");
    println!("cargo::rerun-if-env-changed=CRHF_SKIP_PY");
    if std::env::var("CRHF_SKIP_PY").as_deref() == Ok("1") {
        println!("cargo::rustc-cfg=crhf_skip_py");
    }
}
