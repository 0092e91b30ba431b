//! The data a config names: open `data.root` in the layout `data.kind` says, generating the
//! built-in weather world there first when it is not yet there (saying where, as an
//! absolute path). A root that holds another layout, or a weather world made with other
//! settings, is an error, never overwritten. With `data.skip_bad` every frame is checked
//! at open, the same pass as `advent-cli data check --skip-bad`, so training skips exactly
//! what the check reports.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use advent_data::synth::{is_generated, synthesize, SynthConfig};
use advent_data::{Dataset, LoadOptions, OnBadInput};

use crate::config::{Config, DataKind};
use crate::error::{Result, TrainError};
use crate::observer::Observer;

/// Opens the data set of `cfg`, generating the weather world on first use.
pub fn open(cfg: &Config, observer: &mut dyn Observer) -> Result<Dataset> {
    open_as(cfg, observer, false)
}

/// Opens the data set a finished run was trained on (`eval`): like [`open`], but a weather
/// world that is no longer at `data.root` is generated again only with a message that says
/// so and names the absolute folder (a relative root is relative to the working directory,
/// which may not be the one the run was trained from).
pub fn open_for_run(cfg: &Config, observer: &mut dyn Observer) -> Result<Dataset> {
    open_as(cfg, observer, true)
}

fn open_as(cfg: &Config, observer: &mut dyn Observer, again: bool) -> Result<Dataset> {
    let root = &cfg.data.root;
    if cfg.data.kind == DataKind::WeatherWorld {
        let synth = cfg.synth_config();
        if !is_generated(root, &synth) {
            let empty = match std::fs::read_dir(root) {
                Ok(mut d) => d.next().is_none(),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => true,
                Err(e) => return Err(TrainError::io(root, e)),
            };
            if !empty {
                return Err(TrainError::config(
                    "data.root",
                    format!(
                        "{} is not empty and does not hold the weather world of data.synth and data.size \
                         ({} sequences × {} frames, {}×{}, seed {}); remove it or choose another data.root",
                        root.display(),
                        synth.sequences,
                        synth.frames,
                        synth.height,
                        synth.width,
                        synth.seed
                    ),
                ));
            }
            if again {
                observer.info(&format!(
                    "the run's weather world is not at {} (data.root = {}); generating it again there: the same \
                     generator, seed and settings give the frames the run was trained on",
                    absolute(root).display(),
                    root.display()
                ));
            }
            generate(root, &synth, observer)?;
        }
    }
    let opts = LoadOptions {
        on_bad_input: if cfg.data.skip_bad { OnBadInput::Skip } else { OnBadInput::Error },
        verify: cfg.data.skip_bad,
    };
    let ds = Dataset::open(root, &opts)?;
    let want = cfg.data.kind.expected_layout();
    if ds.layout != want {
        return Err(TrainError::config(
            "data.kind",
            format!("{} holds the {:?} layout, not {want:?}", root.display(), ds.layout),
        ));
    }
    for w in &ds.warnings {
        observer.info(&format!("skipped {}: {}", w.path.display(), w.message));
    }
    Ok(ds)
}

/// `path` from the root of the file system (relative to the working directory when it is
/// relative; as given if the working directory is unknown).
fn absolute(path: &std::path::Path) -> std::path::PathBuf {
    std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf())
}

fn generate(root: &std::path::Path, synth: &SynthConfig, observer: &mut dyn Observer) -> Result<()> {
    let total = synth.sequences * synth.frames;
    observer.info(&format!(
        "generating the weather world ({} sequences × {} frames, {}×{}) into {}",
        synth.sequences,
        synth.frames,
        synth.height,
        synth.width,
        root.display()
    ));
    let done = AtomicUsize::new(0);
    let result = std::thread::scope(|s| {
        let worker = s.spawn(|| synthesize(root, synth, &|d, _| done.store(d, Ordering::Relaxed)));
        while !worker.is_finished() {
            observer.synth_progress(done.load(Ordering::Relaxed), total);
            std::thread::sleep(Duration::from_millis(100));
        }
        worker.join()
    });
    match result {
        Ok(r) => {
            r?;
        }
        Err(_) => return Err(TrainError::config("data.root", "the weather-world generator panicked")),
    }
    observer.synth_progress(total, total);
    Ok(())
}
