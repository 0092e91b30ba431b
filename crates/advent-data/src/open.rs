//! [`Dataset::open`]: recognises a data set's layout from its root folder and hands it to
//! the right loader (what the loaders share is in [`crate::loader`]). The rules for
//! splitting and naming sequences are documented on [`Dataset::open`].
//!
//! Nothing here prints; nothing panics on bad input.

use std::fs;
use std::path::Path;

use crate::dataset::{Dataset, Layout, LoadOptions};
use crate::error::{DataError, Result};
use crate::loader::list_dir;
use crate::manifest::MANIFEST_FILE;
use crate::{apollo, carla, cityscapes};

impl Dataset {
    /// Opens the data set at `root`, whatever its layout ([`Dataset::detect_layout`]),
    /// with the loader of that layout ([`carla::open`], [`apollo::open`],
    /// [`cityscapes::open`]).
    ///
    /// Every loader cuts a sequence wherever its frames are not consecutive: a gap in the
    /// recording's numbering, or a frame dropped under [`OnBadInput::Skip`](crate::OnBadInput::Skip) (frames are
    /// never glued across a hole). A sequence that stays whole keeps its name; one that
    /// falls into several parts has each part named `NAME@NNNNNN`, `NNNNNN` being the
    /// [`Frame::index`](crate::dataset::Frame::index) of the part's first frame with at least six digits (CARLA's
    /// `%06d`): `Town 01 run@000100`, `Town 01 run@000105`. Parts stay in their
    /// sequence's place, in frame order; sequences are sorted by name. Bad input is an
    /// error naming the file, or under [`OnBadInput::Skip`](crate::OnBadInput::Skip) a [`Warning`](crate::dataset::Warning) in
    /// [`Dataset::warnings`]; with [`LoadOptions::verify`] every frame and label is
    /// decoded once, in parallel, and checked for corruption, size and label values.
    pub fn open(root: &Path, opts: &LoadOptions) -> Result<Dataset> {
        match Dataset::detect_layout(root)? {
            Layout::Carla => carla::open(root, opts),
            Layout::Apollo => apollo::open(root, opts),
            Layout::Cityscapes => cityscapes::open(root, opts),
        }
    }

    /// Recognises the layout of the data set at `root`: a `manifest.toml` or
    /// `<sequence>/rgb/` folders (also inside `train/`, `val/`, `test/`) are CARLA;
    /// `<road>_ins/` or `<road>_seg/` folders holding `ColorImage/` are ApolloScape;
    /// `leftImg8bit_sequence/` is Cityscapes. An empty root is
    /// [`DataError::EmptyFolder`]; anything else a [`DataError::Layout`] naming the root
    /// and what was looked for.
    pub fn detect_layout(root: &Path) -> Result<Layout> {
        let meta = fs::metadata(root).map_err(|e| DataError::io(root, e))?;
        if !meta.is_dir() {
            return Err(DataError::layout(root, "not a folder: a data set is a folder"));
        }
        if root.join(MANIFEST_FILE).is_file() {
            return Ok(Layout::Carla);
        }
        if root.join(cityscapes::IMAGE_DIR).is_dir() {
            return Ok(Layout::Cityscapes);
        }
        let entries = list_dir(root, None)?;
        if entries.iter().any(|e| e.is_dir && apollo::is_road_dir(&e.name) && e.path.join(apollo::COLOR_DIR).is_dir()) {
            return Ok(Layout::Apollo);
        }
        let has_rgb = |dir: &Path| dir.join(carla::RGB_DIR).is_dir();
        for e in entries.iter().filter(|e| e.is_dir) {
            if has_rgb(&e.path) {
                return Ok(Layout::Carla);
            }
            if carla::SPLIT_DIRS.contains(&e.name.as_str()) && list_dir(&e.path, None)?.iter().any(|s| has_rgb(&s.path))
            {
                return Ok(Layout::Carla);
            }
        }
        if entries.is_empty() {
            return Err(DataError::EmptyFolder { path: root.to_path_buf(), what: "no data set in it".into() });
        }
        Err(DataError::layout(
            root,
            "no known data set layout: looked for manifest.toml or <sequence>/rgb/ (CARLA), \
             <road>_ins/ or <road>_seg/ with ColorImage/ (ApolloScape), leftImg8bit_sequence/ (Cityscapes)",
        ))
    }
}
