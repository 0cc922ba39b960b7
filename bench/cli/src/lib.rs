//! The `crhf` binary's library half: clap arguments, logging, dispatch and the `crhf sim`
//! command; the work itself lives in the `bench/` crates below (docs/architecture.md).

pub mod benchmarks;
pub mod logging;
pub mod profile_cmd;
pub mod sim;

use crhf_platform::{ErrorKind, KindedError};

/// The kind of one cause of an error chain, when it is a bench crate's error type (one downcast
/// per crate: platform, devices, runs, calibration; daemon and eval raise those crates' errors)
/// or the bridge's address parser's error, which is bad input.
fn kind_of(cause: &(dyn std::error::Error + 'static)) -> Option<ErrorKind> {
    fn kinded<E: KindedError + 'static>(
        c: &(dyn std::error::Error + 'static),
    ) -> Option<ErrorKind> {
        c.downcast_ref::<E>().map(KindedError::error_kind)
    }
    kinded::<crhf_platform::Error>(cause)
        .or_else(|| kinded::<crhf_devices::DeviceError>(cause))
        .or_else(|| kinded::<crhf_runs::rundir::RunDirError>(cause))
        .or_else(|| kinded::<crhf_calibration::validate::ValidationFailed>(cause))
        .or_else(|| {
            cause
                .downcast_ref::<crhf_bridge::address::AddressError>()
                .map(|_| ErrorKind::BadInput)
        })
        .or_else(|| {
            // A MAVLink link that cannot open: an unresolvable host or a missing serial port is
            // a device unavailable (69); an address that is not MAVLink is bad input.
            cause
                .downcast_ref::<crhf_bridge::link::LinkError>()
                .map(|e| match e.is_unavailable() {
                    true => ErrorKind::Unavailable,
                    false => ErrorKind::BadInput,
                })
        })
}

/// Map an error chain to a process exit code: the first cause whose kind is not
/// [`ErrorKind::Other`] decides (README's exit-code table); otherwise 1.
pub fn exit_code_for(e: &anyhow::Error) -> u8 {
    e.chain()
        .filter_map(kind_of)
        .find(|k| *k != ErrorKind::Other)
        .unwrap_or(ErrorKind::Other)
        .exit_code()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crhf_devices::{DeviceError, DeviceErrorKind};
    use crhf_platform::error::{DATA_ERR, FAILURE, UNAVAILABLE, VALIDATION_FAILED};
    use std::path::Path;

    /// An error of no bench crate whose cause is the one inside.
    #[derive(Debug)]
    struct Wrapper(DeviceError);

    impl std::fmt::Display for Wrapper {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str("wrapper")
        }
    }

    impl std::error::Error for Wrapper {
        fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
            Some(&self.0)
        }
    }

    fn code(e: impl std::error::Error + Send + Sync + 'static) -> u8 {
        exit_code_for(&anyhow::Error::new(e).context("doing something"))
    }

    #[test]
    fn every_crate_error_gives_its_kind_exit_code_through_context() {
        let bad_run = crhf_runs::rundir::RunDirError::file(Path::new("run.toml"), "broken");
        assert_eq!(code(bad_run), DATA_ERR);
        let bad_profile =
            crhf_platform::motion::Profile::from_toml("x", Path::new("."), "p.toml").unwrap_err();
        assert_eq!(code(bad_profile), DATA_ERR);
        assert_eq!(
            code(DeviceError::new("d", DeviceErrorKind::Config, "bad")),
            DATA_ERR
        );
        assert_eq!(
            code(DeviceError::new("d", DeviceErrorKind::Timeout, "silent")),
            UNAVAILABLE
        );
        let address = "carrier-pigeon"
            .parse::<crhf_bridge::address::Address>()
            .unwrap_err();
        assert_eq!(code(address), DATA_ERR);
        let failed = crhf_calibration::validate::ValidationFailed {
            method: "crhf".into(),
            failing: vec!["x".into()],
            report: "validate.txt".into(),
        };
        assert_eq!(code(failed), VALIDATION_FAILED);
        assert_eq!(exit_code_for(&anyhow::anyhow!("no kind")), FAILURE);
    }

    #[test]
    fn kind_other_exits_1_and_causes_are_looked_through() {
        // A camera file error is bad input (exit 65, README's table) ...
        let d = tempfile::tempdir().unwrap();
        let yaml = d.path().join("x.yaml");
        std::fs::write(&yaml, "foo: 1\n").unwrap();
        let cam = crhf_runs::camera_file::import_camera(&yaml, &Default::default()).unwrap_err();
        assert_eq!(code(cam), DATA_ERR);
        // ... forward kinematics failing is of kind Other (exit 1).
        let fk =
            crhf_platform::Error::from(crhf_platform::stewart::FkError::Singular { iterations: 1 });
        assert_eq!(code(fk), FAILURE);
        let lost = DeviceError::new("d", DeviceErrorKind::Disconnected, "gone");
        // A device error under an error of no bench crate still decides.
        assert_eq!(code(Wrapper(lost)), UNAVAILABLE);
    }
}
