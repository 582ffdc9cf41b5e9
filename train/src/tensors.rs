//! A data set's pairs decoded once into memory at model resolution, ready
//! to batch into network tensors (pixels in [-1, 1]).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Result as CandleResult, Tensor};
use rayon::prelude::*;

use phytac_dataset::{Dataset, DatasetError};
use phytac_image::{ImageError, RgbImage};
use phytac_models::pixels::rgb_batch_to_tensor;

/// Largest image a data-set file may hold (a 4K frame).
const MAX_FILE_PIXELS: u64 = 4096 * 4096;

/// Errors of loading a data set into memory.
#[derive(Debug, thiserror::Error)]
pub enum TensorSetError {
    /// The index could not be read.
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    /// An image file could not be read or decoded.
    #[error("{path}: {source}")]
    Image {
        /// The file.
        path: PathBuf,
        /// Why.
        source: ImageError,
    },
    /// Two sets to be joined have different resolutions.
    #[error("cannot join a {}x{} set to a {}x{} one", found.0, found.1, expected.0, expected.1)]
    Resolution {
        /// Width and height of the set joined to.
        expected: (usize, usize),
        /// Width and height of the set joined.
        found: (usize, usize),
    },
    /// An image file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
}

/// One (x_c, x_s) pair as indices into [`TensorSet::images`].
#[derive(Debug, Clone, PartialEq)]
pub struct PairRef {
    /// Trial index in the data set.
    pub trial: usize,
    /// Finger index within the trial.
    pub finger: usize,
    /// Frame number of x_c.
    pub frame: u32,
    /// x_c.
    pub x_c: usize,
    /// x_s (the best frame).
    pub x_s: usize,
    /// The finger's contact-depth image.
    pub depth: usize,
    /// Object mass, g.
    pub mass_g: f32,
    /// Material label.
    pub texture: String,
    /// Gripper command at x_c, mm.
    pub command_mm: Option<f32>,
    /// The trial's lever arm of the centre of mass, mm, when known.
    pub lever_arm_mm: Option<f32>,
    /// Category of the object.
    pub category: String,
    /// Object name.
    pub object: String,
}

/// Every image the pairs of some trials use, resized to `width × height`.
#[derive(Debug, Clone)]
pub struct TensorSet {
    /// Model width.
    pub width: usize,
    /// Model height.
    pub height: usize,
    /// Distinct images, RGB8 interleaved, `height · width · 3` bytes each.
    pub images: Vec<Vec<u8>>,
    /// Which images are contact-depth images (the rest are tactile frames).
    pub is_depth: Vec<bool>,
    /// The pairs.
    pub pairs: Vec<PairRef>,
}

/// Reads a PNG file and resizes it.
pub fn load_resized(path: &Path, width: u32, height: u32) -> Result<RgbImage, TensorSetError> {
    let bytes = std::fs::read(path).map_err(|source| TensorSetError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    RgbImage::from_png(&bytes, MAX_FILE_PIXELS)
        .and_then(|img| img.resize(width, height))
        .map_err(|source| TensorSetError::Image {
            path: path.to_path_buf(),
            source,
        })
}

impl TensorSet {
    /// Indices of the pairs whose x_c is the earliest frame of its
    /// trajectory (trial and finger): the first-contact queries. O(pairs).
    pub fn first_contact_pairs(&self) -> Vec<usize> {
        let mut earliest: HashMap<(usize, usize), usize> = HashMap::new();
        for (i, p) in self.pairs.iter().enumerate() {
            let e = earliest.entry((p.trial, p.finger)).or_insert(i);
            if p.frame < self.pairs[*e].frame {
                *e = i;
            }
        }
        let mut v: Vec<usize> = earliest.into_values().collect();
        v.sort_unstable();
        v
    }

    /// Decodes the pairs of `trials` (indices into `ds.trials`) at
    /// `width × height`, in parallel. Each distinct file is decoded once.
    pub fn load(
        ds: &Dataset,
        trials: &[usize],
        width: usize,
        height: usize,
    ) -> Result<Self, TensorSetError> {
        let keep: std::collections::HashSet<usize> = trials.iter().copied().collect();
        let mut index: HashMap<PathBuf, usize> = HashMap::new();
        let mut files: Vec<(PathBuf, bool)> = Vec::new();
        let mut intern = |p: &Path, depth: bool, files: &mut Vec<(PathBuf, bool)>| {
            *index.entry(p.to_path_buf()).or_insert_with(|| {
                files.push((p.to_path_buf(), depth));
                files.len() - 1
            })
        };
        let mut pairs = Vec::new();
        for p in ds.pairs().into_iter().filter(|p| keep.contains(&p.trial)) {
            let t = &ds.trials[p.trial];
            let x_c = intern(&p.x_c, false, &mut files);
            let x_s = intern(&p.x_s, false, &mut files);
            let depth = intern(&p.contact_depth, true, &mut files);
            pairs.push(PairRef {
                trial: p.trial,
                finger: p.finger,
                frame: p.frame,
                x_c,
                x_s,
                depth,
                mass_g: p.mass_g as f32,
                texture: p.texture,
                command_mm: p.command_mm.map(|c| c as f32),
                lever_arm_mm: p.lever_arm_mm.map(|r| r as f32),
                category: t.category.clone(),
                object: t.object.clone(),
            });
        }
        let images = files
            .par_iter()
            .map(|(path, _)| load_resized(path, width as u32, height as u32).map(|i| i.data))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            width,
            height,
            images,
            is_depth: files.iter().map(|(_, d)| *d).collect(),
            pairs,
        })
    }

    /// Moves `other`'s images and pairs into this set (another data set's
    /// trials trained beside this one's): its image indices are shifted past
    /// this set's images and its trial indices by `trial_offset`, which
    /// must exceed every trial index here so that trajectories stay
    /// distinct. O(other's pairs); the images move, none is copied.
    pub fn append(&mut self, other: TensorSet, trial_offset: usize) -> Result<(), TensorSetError> {
        if (other.width, other.height) != (self.width, self.height) {
            return Err(TensorSetError::Resolution {
                expected: (self.width, self.height),
                found: (other.width, other.height),
            });
        }
        let base = self.images.len();
        self.images.extend(other.images);
        self.is_depth.extend(other.is_depth);
        self.pairs.extend(other.pairs.into_iter().map(|p| PairRef {
            trial: p.trial + trial_offset,
            x_c: p.x_c + base,
            x_s: p.x_s + base,
            depth: p.depth + base,
            ..p
        }));
        Ok(())
    }

    /// Distinct texture labels of the pairs, sorted.
    pub fn textures(&self) -> Vec<String> {
        let mut t: Vec<String> = self.pairs.iter().map(|p| p.texture.clone()).collect();
        t.sort();
        t.dedup();
        t
    }

    /// Images `idx` as a `[B, 3, H, W]` tensor in [-1, 1].
    pub fn batch(&self, idx: &[usize], device: &Device) -> CandleResult<Tensor> {
        let imgs: Vec<&[u8]> = idx.iter().map(|&i| self.images[i].as_slice()).collect();
        rgb_batch_to_tensor(&imgs, self.width, self.height, device)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn pair(trial: usize, finger: usize, frame: u32) -> PairRef {
        test_pair(trial, finger, frame, 0, 0)
    }

    /// A pair of the given trajectory and images, every other field empty.
    pub(crate) fn test_pair(
        trial: usize,
        finger: usize,
        frame: u32,
        x_c: usize,
        x_s: usize,
    ) -> PairRef {
        PairRef {
            trial,
            finger,
            frame,
            x_c,
            x_s,
            depth: 0,
            mass_g: 1.0,
            texture: String::new(),
            command_mm: None,
            lever_arm_mm: None,
            category: String::new(),
            object: String::new(),
        }
    }

    #[test]
    fn first_contact_pairs_are_the_earliest_frame_of_each_finger_trial() {
        let set = TensorSet {
            width: 1,
            height: 1,
            images: Vec::new(),
            is_depth: Vec::new(),
            // Out of order within a trajectory, and two fingers of trial 0.
            pairs: vec![
                pair(0, 0, 7),
                pair(0, 0, 5),
                pair(0, 1, 5),
                pair(0, 0, 9),
                pair(3, 0, 12),
                pair(0, 1, 6),
            ],
        };
        assert_eq!(set.first_contact_pairs(), vec![1, 2, 4]);
    }

    #[test]
    fn an_appended_set_keeps_its_pairs_images_and_trajectories_apart() {
        let set = |images: Vec<Vec<u8>>, pairs| TensorSet {
            width: 1,
            height: 1,
            is_depth: vec![false; images.len()],
            images,
            pairs,
        };
        let mut a = set(
            vec![vec![1, 1, 1], vec![2, 2, 2]],
            vec![test_pair(0, 0, 3, 0, 1)],
        );
        // Trial 0 of the other data set, the same finger and frame: only the
        // offset keeps it a trajectory of its own.
        let b = set(
            vec![vec![7, 7, 7], vec![8, 8, 8], vec![9, 9, 9]],
            vec![test_pair(0, 0, 3, 2, 1), test_pair(0, 0, 4, 0, 1)],
        );
        a.append(b, 1).unwrap();
        assert_eq!(a.images.len(), 5);
        let images = |p: &PairRef| (a.images[p.x_c][0], a.images[p.x_s][0]);
        assert_eq!(images(&a.pairs[0]), (1, 2));
        assert_eq!(images(&a.pairs[1]), (9, 8));
        assert_eq!(images(&a.pairs[2]), (7, 8));
        assert_eq!(a.first_contact_pairs(), vec![0, 1]);
        let wide = TensorSet {
            width: 2,
            ..set(Vec::new(), Vec::new())
        };
        assert!(matches!(
            a.append(wide, 2),
            Err(TensorSetError::Resolution { .. })
        ));
    }
}
