//! Dataset readers, each in the dataset's own on-disk layout.
//!
//! **MMVR** (Rahman et al., ECCV 2024): `P1|P2/dXsY/NNN/FFFFF_{radar,pose,bbox,meta}.npz`.
//!
//! - `_radar.npz`: `hm_hori`, `hm_vert` `(256, 128)` float32 linear power; rows are depth (row 0
//!   is far, 8 m), columns azimuth x in [-1, 4] m / elevation y in [-2, 3] m. `hm_vert` holds NaN.
//! - `_pose.npz`: `kp` `(n, 17, 3)`: COCO-17 image pixels (u, v) and a confidence, 640 x 480.
//! - `_bbox.npz`: `bbox_hori`, `bbox_vert` `(n, 4)` `[col0, row0, col1, row1]` in heatmap pixel
//!   coordinates (edges: a coordinate c on an axis of n bins is the normalised `c / n`).
//!
//! Frames are grouped T at a time ending at the current one; at the start of a segment a missing
//! earlier frame is replaced by the current one (RETR's convention: with T = 4 the segment's
//! second frame is stacked as `[1, 1, 0, 1]`).
//!
//! **HIBER**: `CATEGORY/{HORIZONTAL,VERTICAL}_HEATMAPS/EE_GG/FFFF.npy`, each two consecutive radar
//! frames (20 fps) as `(2, 160, 200)` float64 (older releases: `(160, 200, 2)`), and per sequence
//! `CATEGORY/ANNOTATIONS/{2DPOSE,3DPOSE}/EE_GG.npy` `(frames, n, 14, 2|3)` and
//! `CATEGORY/ANNOTATIONS/BOUNDINGBOX/{HORIZONTAL,VERTICAL}/EE_GG.npy` `(frames, n, 4)`; annotation
//! index i belongs to heatmap file i. The joint order is believed to be the first 14 of
//! OpenPose's COCO-18 (nose, neck, R shoulder, R elbow, R wrist, L shoulder, L elbow, L wrist,
//! R hip, R knee, R ankle, L hip, L knee, L ankle); left and right are unverified.

use std::path::{Path, PathBuf};

use ndarray::{Array2, Array4};

use crate::coords::Calibration;
use crate::error::{Error, Result};
use crate::npy::{read_npy, NpzFile};

/// The labels and heatmaps of one MMVR frame.
#[derive(Clone, Debug)]
pub struct MmvrFrame {
    /// Horizontal heatmap `[256, 128]`, raw power.
    pub hor: Array2<f32>,
    /// Vertical heatmap `[256, 128]`, raw power.
    pub ver: Array2<f32>,
    /// Per person, 17 keypoints `(u, v, confidence)` in image pixels.
    pub keypoints: Vec<[[f32; 3]; 17]>,
    /// Per person, the horizontal-heatmap box `[col0, row0, col1, row1]`.
    pub bbox_hor: Vec<[f32; 4]>,
    /// Per person, the vertical-heatmap box `[col0, row0, col1, row1]`.
    pub bbox_ver: Vec<[f32; 4]>,
    /// Per person, the image box `[u0, v0, u1, v1]` (`bbox_i`), when the file has it.
    pub bbox_image: Vec<[f32; 4]>,
}

/// A 3D box in metric radar coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Box3 {
    /// Centre (x, y, z), metres.
    pub centre: [f64; 3],
    /// Edge lengths along x, y, z, metres.
    pub size: [f64; 3],
}

/// One segment folder (`NNN`) and its frame numbers, sorted.
#[derive(Clone, Debug)]
pub struct MmvrSegment {
    /// The folder.
    pub dir: PathBuf,
    /// Frame numbers that have a `_radar.npz`.
    pub frames: Vec<u32>,
}

impl MmvrSegment {
    /// Lists the frames of a segment folder.
    pub fn open(dir: &Path) -> Result<Self> {
        let entries = std::fs::read_dir(dir).map_err(|source| Error::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let mut frames = Vec::new();
        for entry in entries {
            let entry = entry.map_err(|source| Error::Io {
                path: dir.to_path_buf(),
                source,
            })?;
            let name = entry.file_name();
            let Some(stem) = name.to_str().and_then(|n| n.strip_suffix("_radar.npz")) else {
                continue;
            };
            if let Ok(frame) = stem.parse::<u32>() {
                frames.push(frame);
            }
        }
        frames.sort_unstable();
        Ok(Self {
            dir: dir.to_path_buf(),
            frames,
        })
    }

    /// The frame numbers stacked for position `index`: `t` frames ending at it, a missing earlier
    /// frame replaced by the current one; an error when the segment has no position `index`.
    pub fn stack(&self, index: usize, t: usize) -> Result<Vec<u32>> {
        if index >= self.frames.len() {
            return Err(Error::Input(format!(
                "{}: no frame at position {index} (the segment has {} frames)",
                self.dir.display(),
                self.frames.len()
            )));
        }
        Ok(crate::window::stacked_positions(index, t)
            .into_iter()
            .map(|i| self.frames[i])
            .collect())
    }

    /// The files position `index` reads: the radar files of its T stacked frames (each once,
    /// oldest first), then its labelled frame's `_pose.npz` and `_bbox.npz`.
    pub fn frame_files(&self, index: usize, t: usize) -> Result<Vec<PathBuf>> {
        let mut frames = self.stack(index, t)?;
        let labelled = self.frames[index];
        frames.sort_unstable();
        frames.dedup();
        let mut files: Vec<PathBuf> = frames
            .iter()
            .map(|f| self.dir.join(format!("{f:05}_radar.npz")))
            .collect();
        for kind in ["pose", "bbox"] {
            files.push(self.dir.join(format!("{labelled:05}_{kind}.npz")));
        }
        Ok(files)
    }

    /// Reads frame `frame` of the segment.
    pub fn frame(&self, frame: u32) -> Result<MmvrFrame> {
        read_frame(&self.dir, frame)
    }

    /// The raw heatmaps `[1, T, 256, 128]` of both views for position `index`.
    pub fn heatmaps(&self, index: usize, t: usize) -> Result<(Array4<f32>, Array4<f32>)> {
        let frames: Vec<(Array2<f32>, Array2<f32>)> = self
            .stack(index, t)?
            .into_iter()
            .map(|f| read_frame_maps(&self.dir, f))
            .collect::<Result<_>>()?;
        let (rows, cols) = frames[0].0.dim();
        let mut hor = Array4::zeros((1, t, rows, cols));
        let mut ver = Array4::zeros((1, t, rows, cols));
        for (k, (h, v)) in frames.iter().enumerate() {
            if h.dim() != (rows, cols) || v.dim() != (rows, cols) {
                return Err(Error::Input(format!(
                    "{}: frames of one segment differ in shape",
                    self.dir.display()
                )));
            }
            hor.slice_mut(ndarray::s![0, k, .., ..]).assign(h);
            ver.slice_mut(ndarray::s![0, k, .., ..]).assign(v);
        }
        Ok((hor, ver))
    }
}

/// The recording day of an MMVR path (`.../d5s2/...` -> 5), which selects the preprocessing.
pub fn recording_day(path: &Path) -> Option<u32> {
    path.components().find_map(|c| {
        let s = c.as_os_str().to_str()?;
        let rest = s.strip_prefix('d')?;
        let (day, session) = rest.split_once('s')?;
        session.parse::<u32>().ok()?;
        day.parse().ok()
    })
}

/// Reads the two heatmaps of frame `frame` (`FFFFF_radar.npz`) of a segment folder.
pub fn read_frame_maps(dir: &Path, frame: u32) -> Result<(Array2<f32>, Array2<f32>)> {
    let radar = dir.join(format!("{frame:05}_radar.npz"));
    let mut npz = NpzFile::open(&radar)?;
    let any = |_: &[usize]| Ok(());
    let hor = npz.read("hm_hori", any)?;
    let ver = npz.read("hm_vert", any)?;
    Ok((
        to_2d(&radar, "hm_hori", hor)?,
        to_2d(&radar, "hm_vert", ver)?,
    ))
}

/// Reads labelled frame `frame` (`FFFFF`) of a segment folder: its heatmaps, keypoints
/// (`_pose.npz`) and boxes (`_bbox.npz`). A missing label file is an error naming it: a frame
/// without one would otherwise be scored as a frame with nobody in it.
pub fn read_frame(dir: &Path, frame: u32) -> Result<MmvrFrame> {
    let file = |kind: &str| dir.join(format!("{frame:05}_{kind}.npz"));
    let (hor, ver) = read_frame_maps(dir, frame)?;
    for kind in ["pose", "bbox"] {
        let path = file(kind);
        if !path.is_file() {
            return Err(Error::Input(format!(
                "{}: missing: an MMVR frame's labels are its _pose.npz and _bbox.npz",
                path.display()
            )));
        }
    }
    let pose = file("pose");
    let (shape, data) = NpzFile::open(&pose)?.read("kp", |_| Ok(()))?;
    if shape.len() != 3 || shape[1] != 17 || shape[2] != 3 {
        return Err(bad(&pose, "kp", &shape, "(n, 17, 3)"));
    }
    let keypoints = data
        .chunks(51)
        .map(|p| std::array::from_fn(|k| [p[3 * k], p[3 * k + 1], p[3 * k + 2]]))
        .collect();
    let (mut bbox_hor, mut bbox_ver) = (Vec::new(), Vec::new());
    let bbox = file("bbox");
    let mut npz = NpzFile::open(&bbox)?;
    for (key, out) in [("bbox_hori", &mut bbox_hor), ("bbox_vert", &mut bbox_ver)] {
        let (shape, data) = npz.read(key, |_| Ok(()))?;
        if shape.len() != 2 || shape[1] != 4 {
            return Err(bad(&bbox, key, &shape, "(n, 4)"));
        }
        *out = data.chunks(4).map(|b| [b[0], b[1], b[2], b[3]]).collect();
    }
    if bbox_hor.len() != bbox_ver.len() {
        return Err(Error::Input(format!(
            "{}: `bbox_hori` has {} boxes, `bbox_vert` {}: one per person in each",
            bbox.display(),
            bbox_hor.len(),
            bbox_ver.len()
        )));
    }
    let mut bbox_image = Vec::new();
    if npz.has("bbox_i") {
        let (shape, data) = npz.read("bbox_i", |_| Ok(()))?;
        if shape.len() != 2 || shape[1] < 4 || shape[0] != bbox_hor.len() {
            return Err(bad(
                &bbox,
                "bbox_i",
                &shape,
                "(n, 4 or 5), n as `bbox_hori`",
            ));
        }
        let width = shape[1];
        bbox_image = data
            .chunks(width)
            .map(|b| [b[0], b[1], b[2], b[3]])
            .collect();
    }
    Ok(MmvrFrame {
        hor,
        ver,
        keypoints,
        bbox_hor,
        bbox_ver,
        bbox_image,
    })
}

/// The axis-aligned box enclosing some 3D points: `(centre, edge lengths)`.
pub fn enclosing_box(points: &[[f64; 3]]) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (
        std::array::from_fn(|a| (lo[a] + hi[a]) / 2.0),
        std::array::from_fn(|a| hi[a] - lo[a]),
    )
}

/// The 3D box of one person from its two heatmap boxes: x from the horizontal box's columns,
/// y from the vertical box's columns, z from the rows of both (their union).
pub fn box_3d(
    hor: [f32; 4],
    ver: [f32; 4],
    map: [usize; 2],
    lateral: [usize; 2],
    calib: &Calibration,
) -> Box3 {
    let (rows, cols_x, cols_y) = (map[0] as f64, lateral[0] as f64, lateral[1] as f64);
    let [hc0, hr0, hc1, hr1] = hor.map(f64::from);
    let [vc0, vr0, vc1, vr1] = ver.map(f64::from);
    let lo = calib.to_radar([hc0 / cols_x, vc0 / cols_y, hr0.min(vr0) / rows]);
    let hi = calib.to_radar([hc1 / cols_x, vc1 / cols_y, hr1.max(vr1) / rows]);
    Box3 {
        centre: std::array::from_fn(|a| (lo[a] + hi[a]) / 2.0),
        size: std::array::from_fn(|a| (hi[a] - lo[a]).abs()),
    }
}

fn bad(path: &Path, key: &str, shape: &[usize], expected: &str) -> Error {
    Error::Input(format!(
        "{}: key `{key}` has shape {shape:?}, expected {expected}",
        path.display()
    ))
}

fn to_2d(path: &Path, key: &str, (shape, data): (Vec<usize>, Vec<f32>)) -> Result<Array2<f32>> {
    match *shape.as_slice() {
        [rows, cols] => Array2::from_shape_vec((rows, cols), data)
            .map_err(|e| Error::Input(format!("{}: {key}: {e}", path.display()))),
        _ => Err(bad(path, key, &shape, "(rows, cols)")),
    }
}

/// One HIBER sequence (`EE_GG`) of a category folder.
#[derive(Clone, Debug)]
pub struct HiberSequence {
    /// The category folder (`WALK`, `MULTI`, ...).
    pub dir: PathBuf,
    /// The sequence name, `EE_GG`.
    pub name: String,
    /// Heatmap file numbers present in both views, sorted.
    pub files: Vec<u32>,
}

/// A HIBER annotation array: its shape and values.
#[derive(Clone, Debug, PartialEq)]
pub struct Annotation {
    /// `(frames, n, 14, 2|3)` for poses, `(frames, n, 4)` for boxes.
    pub shape: Vec<usize>,
    /// Values, row-major.
    pub data: Vec<f32>,
}

impl HiberSequence {
    /// Lists the heatmap files of sequence `name` in a category folder.
    pub fn open(dir: &Path, name: &str) -> Result<Self> {
        let list = |view: &str| -> Result<Vec<u32>> {
            let folder = dir.join(format!("{view}_HEATMAPS")).join(name);
            let entries = std::fs::read_dir(&folder).map_err(|source| Error::Io {
                path: folder.clone(),
                source,
            })?;
            let mut files: Vec<u32> = entries
                .filter_map(|e| {
                    e.ok()?
                        .file_name()
                        .to_str()?
                        .strip_suffix(".npy")?
                        .parse()
                        .ok()
                })
                .collect();
            files.sort_unstable();
            Ok(files)
        };
        let hor = list("HORIZONTAL")?;
        let ver = list("VERTICAL")?;
        let files = hor
            .into_iter()
            .filter(|f| ver.binary_search(f).is_ok())
            .collect();
        Ok(Self {
            dir: dir.to_path_buf(),
            name: name.to_string(),
            files,
        })
    }

    fn view_frames(&self, view: &str, file: u32) -> Result<Array2Pair> {
        let path = self.heatmap_path(view, file);
        let (shape, data) = read_npy(&path)?;
        match *shape.as_slice() {
            [2, rows, cols] => Ok(Array2Pair::from_frames_first(rows, cols, data)),
            [rows, cols, 2] => Ok(Array2Pair::from_frames_last(rows, cols, &data)),
            _ => Err(bad(
                &path,
                "array",
                &shape,
                "(2, rows, cols) or (rows, cols, 2)",
            )),
        }
    }

    /// The raw heatmaps `[1, T, rows, cols]` of both views for heatmap file position `index`:
    /// the T radar frames ending with that file's second frame, by file number (file `n` holds
    /// radar frames `2n` and `2n + 1`); a frame before the sequence's start, or in a file that
    /// is missing, is replaced by that last frame.
    pub fn heatmaps(&self, index: usize, t: usize) -> Result<(Array4<f32>, Array4<f32>)> {
        let frames = self.stacked_frames(index, t)?;
        let mut out = Vec::with_capacity(2);
        for view in ["HORIZONTAL", "VERTICAL"] {
            let mut files = std::collections::BTreeMap::new();
            for &f in &frames {
                if let std::collections::btree_map::Entry::Vacant(e) = files.entry(f / 2) {
                    e.insert(self.view_frames(view, (f / 2) as u32)?);
                }
            }
            let mut maps: Option<Array4<f32>> = None;
            for (k, &f) in frames.iter().enumerate() {
                let frame = &files[&(f / 2)].frames[f % 2];
                let m =
                    maps.get_or_insert_with(|| Array4::zeros((1, t, frame.nrows(), frame.ncols())));
                if m.shape()[2..] != [frame.nrows(), frame.ncols()] {
                    return Err(Error::Input(format!(
                        "{}: {view} heatmaps of one sequence differ in shape",
                        self.name
                    )));
                }
                m.slice_mut(ndarray::s![0, k, .., ..]).assign(frame);
            }
            out.push(maps.ok_or_else(|| Error::Input("no frames to stack (T = 0)".into()))?);
        }
        let ver = out.pop().expect("two views");
        Ok((out.pop().expect("two views"), ver))
    }

    /// The frames (two a heatmap file) that position `index` stacks, oldest first: the T
    /// frames ending at its file's last, a missing one replaced by that last frame.
    fn stacked_frames(&self, index: usize, t: usize) -> Result<Vec<usize>> {
        let Some(&file) = self.files.get(index) else {
            return Err(Error::Input(format!(
                "{}: no heatmap file at position {index} (the sequence has {})",
                self.name,
                self.files.len()
            )));
        };
        let last = 2 * file as usize + 1;
        let present = |frame: usize| {
            u32::try_from(frame / 2).is_ok_and(|f| self.files.binary_search(&f).is_ok())
        };
        Ok((0..t)
            .map(|k| {
                last.checked_sub(t - 1 - k)
                    .filter(|&f| present(f))
                    .unwrap_or(last)
            })
            .collect())
    }

    /// The heatmap files position `index` reads (both views, each file once, oldest first).
    pub fn frame_files(&self, index: usize, t: usize) -> Result<Vec<PathBuf>> {
        let mut numbers: Vec<u32> = self
            .stacked_frames(index, t)?
            .into_iter()
            .map(|f| (f / 2) as u32)
            .collect();
        numbers.dedup();
        Ok(["HORIZONTAL", "VERTICAL"]
            .iter()
            .flat_map(|view| numbers.iter().map(move |&n| self.heatmap_path(view, n)))
            .collect())
    }

    /// Heatmap file `file` of `view` (`HORIZONTAL` or `VERTICAL`).
    fn heatmap_path(&self, view: &str, file: u32) -> PathBuf {
        self.dir
            .join(format!("{view}_HEATMAPS"))
            .join(&self.name)
            .join(format!("{file:04}.npy"))
    }

    /// An annotation of the sequence: `"2DPOSE"`, `"3DPOSE"`, `"BOUNDINGBOX/HORIZONTAL"` or
    /// `"BOUNDINGBOX/VERTICAL"`.
    pub fn annotation(&self, kind: &str) -> Result<Annotation> {
        let path = self
            .dir
            .join("ANNOTATIONS")
            .join(kind)
            .join(format!("{}.npy", self.name));
        let (shape, data) = read_npy(&path)?;
        let ok = match kind {
            "2DPOSE" => shape.len() == 4 && shape[2] == 14 && shape[3] == 2,
            "3DPOSE" => shape.len() == 4 && shape[2] == 14 && shape[3] == 3,
            _ => shape.len() == 3 && shape[2] == 4,
        };
        if !ok {
            return Err(bad(
                &path,
                kind,
                &shape,
                "(frames, n, 14, 2|3) or (frames, n, 4)",
            ));
        }
        Ok(Annotation { shape, data })
    }
}

/// The two radar frames of one HIBER heatmap file.
struct Array2Pair {
    frames: [Array2<f32>; 2],
}

impl Array2Pair {
    fn from_frames_first(rows: usize, cols: usize, data: Vec<f32>) -> Self {
        let (a, b) = data.split_at(rows * cols);
        let frame = |d: &[f32]| {
            Array2::from_shape_vec((rows, cols), d.to_vec()).expect("sized by the shape")
        };
        Self {
            frames: [frame(a), frame(b)],
        }
    }

    fn from_frames_last(rows: usize, cols: usize, data: &[f32]) -> Self {
        let frame =
            |k: usize| Array2::from_shape_fn((rows, cols), |(r, c)| data[(r * cols + c) * 2 + k]);
        Self {
            frames: [frame(0), frame(1)],
        }
    }
}
