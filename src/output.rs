//! Writing results: output folders that appear whole or not at all.
//!
//! ```
//! let dir = tempfile::tempdir().unwrap();
//! let target = dir.path().join("run");
//! let out = gaptdar::output::OutDir::create(&target, false)?;
//! std::fs::write(out.path().join("metrics.json"), "{}").unwrap();
//! assert!(!target.exists()); // nothing there until the run is complete
//! out.commit()?;
//! assert!(target.join("metrics.json").is_file());
//! # Ok::<(), gaptdar::Error>(())
//! ```

use crate::{Error, Result};
use std::path::{Path, PathBuf};

/// An output folder written atomically: everything goes into a hidden sibling (`.<name>.partial-<pid>`), which
/// [`OutDir::commit`] renames onto the final path (replacing an earlier run's folder whole, so no stale file of
/// it survives). Dropped without a commit (an error), the partial folder is removed: a failed run leaves nothing.
#[derive(Debug)]
pub struct OutDir {
    target: PathBuf,
    partial: PathBuf,
    committed: bool,
}

impl OutDir {
    /// Creates the partial folder beside `target`; with `replace` false an existing `target` is an error. A
    /// `target` that exists and is not a folder, or a parent that cannot be written, is an error naming the path
    /// — before any work is done.
    pub fn create(target: &Path, replace: bool) -> Result<OutDir> {
        if target.exists() && !replace {
            return Err(Error::invalid(format!(
                "{} exists; pass --force to replace it",
                target.display()
            )));
        }
        if target.exists() && !target.is_dir() {
            return Err(Error::invalid(format!(
                "{} exists and is not a folder",
                target.display()
            )));
        }
        let name = target
            .file_name()
            .ok_or_else(|| Error::invalid(format!("{} names no folder", target.display())))?
            .to_string_lossy()
            .to_string();
        let parent = match target.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        std::fs::create_dir_all(&parent).map_err(|e| Error::io(&parent, e))?;
        let partial = parent.join(format!(".{name}.partial-{}", std::process::id()));
        if partial.exists() {
            std::fs::remove_dir_all(&partial).map_err(|e| Error::io(&partial, e))?;
        }
        std::fs::create_dir_all(&partial).map_err(|e| Error::io(&partial, e))?;
        Ok(OutDir {
            target: target.to_path_buf(),
            partial,
            committed: false,
        })
    }

    /// Where to write now.
    pub fn path(&self) -> &Path {
        &self.partial
    }

    /// The final path (where the files will be after the commit).
    pub fn target(&self) -> &Path {
        &self.target
    }

    /// Moves the finished folder onto the target path (an earlier folder there is replaced).
    pub fn commit(mut self) -> Result<()> {
        if self.target.exists() {
            std::fs::remove_dir_all(&self.target).map_err(|e| Error::io(&self.target, e))?;
        }
        std::fs::rename(&self.partial, &self.target).map_err(|e| Error::io(&self.target, e))?;
        self.committed = true;
        Ok(())
    }
}

impl Drop for OutDir {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.partial);
        }
    }
}
