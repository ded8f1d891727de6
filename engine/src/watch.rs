//! Watch mode: build, then wait for the recipe or any file it reads to
//! change, and rebuild, re-running only stale nodes (the engine's memory
//! cache survives between builds). Parent directories are watched rather
//! than the files, so an editor's write-to-temporary-then-rename save is
//! seen; events for other files in those directories are ignored. A burst
//! of events is debounced into one rebuild: the rebuild starts once no
//! relevant event arrived for the quiet period. As in salsa's lazy-input
//! example, the watcher is registered before files are read, so an edit
//! made during a build is not lost. A recipe that fails to load is
//! reported and watching continues.

use crate::recipe::RecipeErrors;
use crate::run::{Engine, RunError, RunOptions, RunReport};
use notify::{RecursiveMode, Watcher};
use std::collections::BTreeSet;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// What one build produced.
pub enum WatchEvent<'a> {
    /// The recipe loaded and ran (node failures are in the report).
    Built(&'a RunReport),
    /// The recipe failed to load; the old watch set is kept.
    Invalid(&'a RecipeErrors),
    /// The run could not start (unknown target, cache error).
    Failed(&'a RunError),
}

#[derive(Debug, thiserror::Error)]
pub enum WatchError {
    #[error("cannot watch files: {0}")]
    Notify(#[from] notify::Error),
    #[error("the file watcher stopped")]
    Disconnected,
}

/// The default quiet period of the debounce.
pub const DEFAULT_DEBOUNCE: Duration = Duration::from_millis(200);

/// Builds `recipe`, calls `on_event`, and rebuilds on every change until
/// `on_event` returns `Break`.
pub fn watch(
    engine: &Engine,
    recipe: &Path,
    opts: &RunOptions,
    debounce: Duration,
    mut on_event: impl FnMut(WatchEvent<'_>) -> ControlFlow<()>,
) -> Result<(), WatchError> {
    let (tx, rx) = mpsc::channel();
    let mut watcher = notify::recommended_watcher(move |ev: notify::Result<notify::Event>| {
        let _ = tx.send(ev);
    })?;
    let mut dirs: BTreeSet<PathBuf> = BTreeSet::new();
    let mut files: BTreeSet<PathBuf> = BTreeSet::new();
    let watch_files = |list: Vec<PathBuf>,
                       watcher: &mut notify::RecommendedWatcher,
                       dirs: &mut BTreeSet<PathBuf>,
                       files: &mut BTreeSet<PathBuf>|
     -> Result<(), WatchError> {
        for f in list {
            let abs = absolute(&f);
            let dir = abs.parent().map(Path::to_path_buf).unwrap_or_else(|| PathBuf::from("."));
            if dirs.insert(dir.clone()) {
                watcher.watch(&dir, RecursiveMode::NonRecursive)?;
            }
            files.insert(abs);
        }
        Ok(())
    };
    watch_files(vec![recipe.to_path_buf()], &mut watcher, &mut dirs, &mut files)?;
    loop {
        let flow = match engine.load(recipe).and_then(|g| g.check_outputs(&opts.out_dir).map(|()| g)) {
            Ok(graph) => {
                watch_files(graph.watched_files(), &mut watcher, &mut dirs, &mut files)?;
                match engine.run(&graph, opts) {
                    Ok(report) => {
                        let keep = report.nodes.iter().filter_map(|n| n.key.clone()).collect();
                        engine.retain_memory(&keep);
                        on_event(WatchEvent::Built(&report))
                    }
                    Err(e) => on_event(WatchEvent::Failed(&e)),
                }
            }
            Err(errs) => on_event(WatchEvent::Invalid(&errs)),
        };
        if flow.is_break() {
            return Ok(());
        }
        // Wait for a relevant change, then for a quiet period.
        let watched = files.clone();
        let relevant = |ev: &notify::Event| {
            !matches!(ev.kind, notify::EventKind::Access(_))
                && ev.paths.iter().any(|p| watched.contains(p) || watched.contains(&absolute(p)))
        };
        loop {
            match rx.recv() {
                Ok(Ok(ev)) if relevant(&ev) => break,
                Ok(_) => continue,
                Err(_) => return Err(WatchError::Disconnected),
            }
        }
        let mut deadline = Instant::now() + debounce;
        loop {
            match rx.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                Ok(Ok(ev)) if relevant(&ev) => deadline = Instant::now() + debounce,
                Ok(_) => continue,
                Err(mpsc::RecvTimeoutError::Timeout) => break,
                Err(mpsc::RecvTimeoutError::Disconnected) => return Err(WatchError::Disconnected),
            }
        }
    }
}

/// An absolute path with the parent directory canonicalized (the file itself
/// may not exist between an editor's delete and rename).
fn absolute(p: &Path) -> PathBuf {
    let abs = std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
    match (abs.parent(), abs.file_name()) {
        (Some(dir), Some(name)) => dir.canonicalize().map(|d| d.join(name)).unwrap_or(abs),
        _ => abs,
    }
}
