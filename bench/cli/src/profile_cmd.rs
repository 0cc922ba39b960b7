//! `crhf profile check|plot|run`: dry-run motion profiles against the platform's workspace and
//! limits, draw them, or fly them on a controller (home before and after). No paper equations.

use anyhow::Context;
use crhf_bridge::address::Address;
use crhf_clock::{MonotonicClock, SharedClock};
use crhf_devices::fly::{fly, FlightLog};
use crhf_devices::probe::load_platform;
use crhf_devices::sim::open_stewart;
use crhf_devices::{PlatformController, StewartDriverConfig};
use crhf_platform::motion::{check::CHECK_HZ, check_profile, Profile};
use crhf_runs::profile_plot::plot_profile;
use std::path::PathBuf;
use std::sync::Arc;

/// Subcommands.
#[derive(clap::Subcommand, Debug)]
pub enum ProfileCmd {
    /// Dry-run profiles against the workspace and limits; the first violation (time, axis or leg,
    /// by how much) fails the check (exit 65).
    Check(CheckArgs),
    /// Draw a profile: translations, angles, leg lengths with their limits (PNG).
    Plot(PlotArgs),
    /// Check, then fly a profile on a Stewart controller; homes before and after (and on Ctrl-C).
    Run(RunArgs),
}

/// `crhf profile check`.
#[derive(clap::Args, Debug)]
pub struct CheckArgs {
    /// Profile files (TOML).
    #[arg(required = true)]
    pub profiles: Vec<PathBuf>,
    /// Platform geometry (TOML); default: the built-in bench platform.
    #[arg(long)]
    pub platform: Option<PathBuf>,
    /// Dry-run sample rate (Hz).
    #[arg(long, default_value_t = CHECK_HZ)]
    pub rate_hz: f64,
}

/// `crhf profile plot`.
#[derive(clap::Args, Debug)]
pub struct PlotArgs {
    /// Profile file (TOML).
    pub profile: PathBuf,
    /// Output PNG; default: the profile's file name with `.png`, in the current directory.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Platform geometry (TOML); default: the built-in bench platform.
    #[arg(long)]
    pub platform: Option<PathBuf>,
}

/// `crhf profile run`.
#[derive(clap::Args, Debug)]
pub struct RunArgs {
    /// Profile file (TOML).
    pub profile: PathBuf,
    /// Controller address: `serial:/dev/ttyUSB1:115200` or `sim:stewart`.
    pub address: String,
    /// Platform geometry (TOML); default: the built-in bench platform.
    #[arg(long)]
    pub platform: Option<PathBuf>,
    /// Command rate (Hz).
    #[arg(long, default_value_t = 50.0)]
    pub rate_hz: f64,
}

/// Run the subcommand.
pub fn run(c: ProfileCmd) -> anyhow::Result<()> {
    match c {
        ProfileCmd::Check(a) => check(a),
        ProfileCmd::Plot(a) => {
            let stewart = load_platform(a.platform.as_deref())?;
            let p = Profile::load(&a.profile)?;
            let out = a.out.unwrap_or_else(|| default_plot_path(&a.profile));
            plot_profile(&p, &stewart, &out).map_err(anyhow::Error::msg)?;
            println!("{}: wrote {}", a.profile.display(), out.display());
            Ok(())
        }
        ProfileCmd::Run(a) => tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .context("starting the async runtime")?
            .block_on(run_profile(a)),
    }
}

/// Where `crhf profile plot P` writes without `--out`: P's file name as `.png` in the current
/// directory (never beside the profile, which may be a read-only checkout).
pub fn default_plot_path(profile: &std::path::Path) -> PathBuf {
    PathBuf::from(profile.file_name().unwrap_or(profile.as_os_str())).with_extension("png")
}

/// A file given to `crhf profile check` that is not a profile: a CSV track a profile plays back
/// (`profiles/*` names both). `Some(note)` says why it is skipped and which of the listed
/// profiles play it back, so it is checked through them.
pub fn not_a_profile(path: &std::path::Path, all: &[PathBuf]) -> Option<String> {
    if !path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("csv"))
    {
        return None;
    }
    let name = path.file_name()?.to_string_lossy().to_string();
    let players: Vec<String> = all
        .iter()
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .filter(|p| std::fs::read_to_string(p).is_ok_and(|t| t.contains(&format!("\"{name}\""))))
        .map(|p| p.display().to_string())
        .collect();
    Some(if players.is_empty() {
        "skipped — a .csv track, not a profile (it is checked through the profile that plays it)"
            .to_string()
    } else {
        format!(
            "skipped — a track played back by {}, checked there",
            players.join(", ")
        )
    })
}

fn check(a: CheckArgs) -> anyhow::Result<()> {
    let stewart = load_platform(a.platform.as_deref())?;
    let mut first_err: Option<anyhow::Error> = None;
    for path in &a.profiles {
        if let Some(note) = not_a_profile(path, &a.profiles) {
            println!("{}: {note}", path.display());
            continue;
        }
        let result = Profile::load(path)
            .map_err(anyhow::Error::from)
            .and_then(|p| {
                check_profile(&p, &stewart, a.rate_hz)
                    .map(|r| (p, r))
                    .map_err(|v| anyhow::Error::new(v).context(path.display().to_string()))
            });
        match result {
            Ok((p, r)) => {
                let pk = |v: f64, ang: bool| if ang { v.to_degrees() } else { v * 1000.0 };
                println!(
                    "{}: ok — {:?}, {:.1} s, {} samples; peaks z {:.1} mm, roll {:.2}°, pitch {:.2}°; \
                     |v| z {:.1} mm/s; closest approach to a leg limit {:.1} {}",
                    path.display(),
                    p.name(),
                    r.duration_s,
                    r.samples,
                    pk(r.peak_pose.z, false),
                    pk(r.peak_pose.roll, true),
                    pk(r.peak_pose.pitch, true),
                    pk(r.peak_velocity.z, false),
                    r.min_clearance,
                    if matches!(stewart.config().actuator, crhf_platform::stewart::Actuator::Linear { .. }) { "mm" } else { "deg" }
                );
            }
            Err(e) => {
                println!("{}: FAILED — {e:#}", path.display());
                first_err.get_or_insert(e);
            }
        }
    }
    match first_err {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

async fn run_profile(a: RunArgs) -> anyhow::Result<()> {
    let stewart = load_platform(a.platform.as_deref())?;
    let profile = Profile::load(&a.profile)?;
    let report = check_profile(&profile, &stewart, CHECK_HZ)
        .map_err(|v| anyhow::Error::new(v).context(a.profile.display().to_string()))?;
    println!(
        "{}: checked ({} samples)",
        a.profile.display(),
        report.samples
    );
    let addr: Address = a.address.parse()?;
    let clock: SharedClock = Arc::new(MonotonicClock::new());
    let mut d = open_stewart(
        &addr,
        stewart,
        StewartDriverConfig::default(),
        clock.clone(),
    )
    .await?;
    d.home_platform().await?;
    let mut log = FlightLog::default();
    let flown = tokio::select! {
        r = fly(&profile, &mut d, clock.as_ref(), a.rate_hz, &mut log) => r.map_err(anyhow::Error::from),
        _ = tokio::signal::ctrl_c() => {
            let _ = d.stop().await;
            Err(anyhow::anyhow!("interrupted"))
        }
    };
    let worst = log
        .feedback
        .iter()
        .filter_map(|f| {
            let p = f.pose?;
            let t = log.commanded.iter().rev().find(|c| c.0 <= f.t_s)?.1;
            Some(p.sub(&profile.sample(t).pose).z.abs())
        })
        .fold(0.0, f64::max);
    println!(
        "flew {} commands, {} feedback samples; largest heave lag {:.2} mm",
        log.commanded.len(),
        log.feedback.len(),
        worst * 1000.0
    );
    // Home on the way out whatever happened.
    let homed = d.home_platform().await;
    let _ = d.shutdown().await;
    flown?;
    homed?;
    println!("home reached");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn the_shipped_profiles_csv_is_skipped_naming_its_player_and_plots_land_here() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../profiles");
        let all: Vec<PathBuf> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        let csv = dir.join("recorded-deck.csv");
        assert!(all.contains(&csv));
        let note = not_a_profile(&csv, &all).unwrap();
        assert!(note.contains("recorded-deck.toml"), "{note}");
        for p in all
            .iter()
            .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        {
            assert_eq!(not_a_profile(p, &all), None, "{}", p.display());
        }
        // A mistyped profile name is not skipped: loading it fails as before.
        assert_eq!(not_a_profile(Path::new("deck.tml"), &all), None);
        assert_eq!(
            default_plot_path(&dir.join("calm.toml")),
            PathBuf::from("calm.png")
        );
    }
}
