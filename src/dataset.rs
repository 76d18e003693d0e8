//! Datasets to evaluate: raptr's own labelled layout (what `raptr-infer synth` writes), and the
//! [`Source`] that `eval` reads, which also takes MMVR and HIBER in their own layouts
//! ([`crate::data`]). raptr's layout:
//!
//! ```text
//! DIR/dataset.json   {"format": "raptr-dataset", "samples": N, "num_frames": T,
//!                     "hor_shape": [D, W], "ver_shape": [D, H], "joint_names": [...],
//!                     "calibration": {...}}
//! DIR/00000.npz ...  hor [T, D, W], ver [T, D, H] raw power (f32);
//!                    joints [n, K, 3] metric radar coordinates (m, f32);
//!                    keypoints [n, K, 3] image (u, v, visible) when the calibration has a camera;
//!                    boxes [n, 6] 3D boxes in metric radar coordinates (centre xyz, size xyz)
//! ```

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::coords::Calibration;
use crate::data::{
    box_3d, enclosing_box, recording_day, Annotation, Box3, HiberSequence, MmvrFrame, MmvrSegment,
};
use crate::error::{require_file, Error, Result};
use crate::input::Heatmaps;
use crate::npy::{NpzFile, NpzWriter};

/// The `format` value of `dataset.json`.
pub const FORMAT: &str = "raptr-dataset";

/// `dataset.json`: what the samples hold.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetInfo {
    /// Always [`FORMAT`].
    pub format: String,
    /// Number of samples, `00000.npz` to `N-1`.
    pub samples: usize,
    /// Frames per sample.
    pub num_frames: usize,
    /// Horizontal map `[D, W]`.
    pub hor_shape: [usize; 2],
    /// Vertical map `[D, H]`.
    pub ver_shape: [usize; 2],
    /// Joint names, in label order.
    pub joint_names: Vec<String>,
    /// The calibration the labels were made with.
    pub calibration: Calibration,
    /// SHA-256 of each sample file, in index order: an evaluation checks every sample it reads
    /// against it, and the dataset's identity covers them (empty in a dataset written before
    /// they were recorded).
    #[serde(default)]
    pub sample_sha256: Vec<String>,
}

/// What [`write_synthetic`] renders.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SynthOptions {
    /// Number of samples (at least 1).
    pub count: usize,
    /// The seed: the same seed gives the same dataset.
    pub seed: u64,
    /// Most people per sample (at least 1).
    pub max_people: usize,
}

/// Renders `options.count` labelled synthetic scenes ([`crate::synth`]) for a model of `cfg`
/// into `dir` (created; it must not hold a dataset already) in raptr's layout. `dataset.json`
/// comes last, written whole under a temporary name and renamed, so an interrupted run leaves
/// no dataset that looks complete.
pub fn write_synthetic(
    dir: &Path,
    options: &SynthOptions,
    cfg: &Config,
    calib: &Calibration,
) -> Result<()> {
    if cfg.num_joints != 17 {
        return Err(Error::Config(format!(
            "synthetic scenes have COCO-17 skeletons; the model has {} joints",
            cfg.num_joints
        )));
    }
    for (name, value) in [("count", options.count), ("max_people", options.max_people)] {
        if value == 0 {
            return Err(Error::Options(format!("{name} must be at least 1")));
        }
    }
    let index = dir.join("dataset.json");
    if index.exists() {
        return Err(Error::Io {
            path: index,
            source: std::io::Error::new(
                std::io::ErrorKind::AlreadyExists,
                "the folder already holds a dataset",
            ),
        });
    }
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| Error::Io { path, source }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let spec = crate::synth::SceneSpec {
        frames: cfg.num_frames,
        hor_shape: cfg.hor_shape,
        ver_shape: cfg.ver_shape,
        max_people: options.max_people,
        fps: 15.0,
    };
    let [d, w] = cfg.hor_shape;
    let h = cfg.ver_shape[1];
    let (t, k) = (cfg.num_frames, cfg.num_joints);
    let mut sample_sha256 = Vec::with_capacity(options.count);
    for i in 0..options.count {
        let scene = spec.render(options.seed, i as u64, calib);
        let joints: Vec<Vec<[f64; 3]>> = scene.joints.iter().map(|p| p.to_vec()).collect();
        let path = dir.join(format!("{i:05}.npz"));
        let labels = Labels {
            boxes: joints.iter().map(|p| enclosing_box3(p)).collect(),
            keypoints: image_keypoints(&joints, calib),
            joints,
            image_boxes: Vec::new(),
        };
        write_sample(
            &path,
            (&scene.hor, [t, d, w]),
            (&scene.ver, [t, d, h]),
            &labels,
            k,
        )?;
        sample_sha256.push(crate::digest::file_sha256(&path)?);
    }
    let info = DatasetInfo {
        format: FORMAT.into(),
        samples: options.count,
        num_frames: t,
        hor_shape: cfg.hor_shape,
        ver_shape: cfg.ver_shape,
        joint_names: cfg.joint_names.clone(),
        calibration: calib.clone(),
        sample_sha256,
    };
    let partial = dir.join("dataset.json.partial");
    let text = serde_json::to_string_pretty(&info).expect("a dataset index serialises");
    std::fs::write(&partial, text).map_err(io(&partial))?;
    std::fs::rename(&partial, &index).map_err(io(&index))
}

/// The box label of a synthetic person: the box enclosing its joints.
fn enclosing_box3(joints: &[[f64; 3]]) -> Box3 {
    let (centre, size) = enclosing_box(joints);
    Box3 { centre, size }
}

/// Each person's joints in the camera image, `[u, v, 1]`, or `[0, 0, 0]` outside it; none
/// without a camera.
fn image_keypoints(joints: &[Vec<[f64; 3]>], calib: &Calibration) -> Vec<Vec<[f64; 3]>> {
    let Some(cam) = &calib.camera else {
        return Vec::new();
    };
    let inside =
        |[u, v]: [f64; 2]| u >= 0.0 && v >= 0.0 && u < cam.width as f64 && v < cam.height as f64;
    joints
        .iter()
        .map(|p| {
            p.iter()
                .map(|&j| match calib.to_image(j) {
                    Some(uv) if inside(uv) => [uv[0], uv[1], 1.0],
                    _ => [0.0, 0.0, 0.0],
                })
                .collect()
        })
        .collect()
}

/// A dataset folder in raptr's layout.
#[derive(Clone, Debug)]
pub struct Dataset {
    /// The folder.
    pub dir: PathBuf,
    /// Its `dataset.json`.
    pub info: DatasetInfo,
}

impl Dataset {
    /// Opens a dataset folder.
    pub fn open(dir: &Path) -> Result<Self> {
        let meta = dir.join("dataset.json");
        require_file(&meta)?;
        let text = std::fs::read_to_string(&meta).map_err(|source| Error::Io {
            path: meta.clone(),
            source,
        })?;
        let info: DatasetInfo = serde_json::from_str(&text)
            .map_err(|e| Error::Input(format!("{}: {e}", meta.display())))?;
        if !(info.sample_sha256.is_empty() || info.sample_sha256.len() == info.samples) {
            return Err(Error::Input(format!(
                "{}: {} sample digests for {} samples",
                meta.display(),
                info.sample_sha256.len(),
                info.samples
            )));
        }
        if info.format != FORMAT {
            return Err(Error::Input(format!(
                "{}: format {:?}, expected {FORMAT:?}",
                meta.display(),
                info.format
            )));
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            info,
        })
    }

    /// The file of sample `index`.
    pub fn sample_path(&self, index: usize) -> PathBuf {
        self.dir.join(format!("{index:05}.npz"))
    }

    /// The labels of sample `index`.
    pub fn labels(&self, index: usize) -> Result<Labels> {
        read_labels(&self.sample_path(index), self.info.joint_names.len())
    }
}

/// The labels of one sample file of raptr's layout, people of `k` joints.
pub fn read_labels(path: &Path, k: usize) -> Result<Labels> {
    let fail = |m: String| Error::Input(format!("{}: {m}", path.display()));
    let mut npz = NpzFile::open(path)?;
    let people = |shape: &[usize]| match *shape {
        [_, kk, 3] if kk == k => Ok(()),
        _ => Err(format!("has shape {shape:?}, expected [n, {k}, 3]")),
    };
    let (shape, joints) = npz.read("joints", people)?;
    let group = |data: &[f32]| -> Vec<Vec<[f64; 3]>> {
        data.chunks(3 * k)
            .map(|p| {
                p.chunks(3)
                    .map(|j| [j[0] as f64, j[1] as f64, j[2] as f64])
                    .collect()
            })
            .collect()
    };
    let joints = group(&joints);
    let keypoints = if npz.has("keypoints") {
        let (kshape, kp) = npz.read("keypoints", people)?;
        if kshape[0] != shape[0] {
            return Err(fail(format!(
                "{} keypoint sets for {} people",
                kshape[0], shape[0]
            )));
        }
        group(&kp)
    } else {
        Vec::new()
    };
    let boxes = if npz.has("boxes") {
        let n = shape[0];
        let check = |b: &[usize]| match *b {
            [m, 6] if m == n => Ok(()),
            _ => Err(format!("has shape {b:?}, expected [{n}, 6]")),
        };
        let (_, b) = npz.read("boxes", check)?;
        b.chunks(6)
            .map(|b| Box3 {
                centre: [b[0] as f64, b[1] as f64, b[2] as f64],
                size: [b[3] as f64, b[4] as f64, b[5] as f64],
            })
            .collect()
    } else {
        Vec::new()
    };
    Ok(Labels {
        joints,
        keypoints,
        boxes,
        image_boxes: Vec::new(),
    })
}

/// Writes one sample file (the heatmaps and labels) of a dataset.
/// `k` is the number of joints per person (the label arrays are `[n, k, 3]`, also for n = 0).
pub fn write_sample(
    path: &Path,
    hor: (&[f32], [usize; 3]),
    ver: (&[f32], [usize; 3]),
    labels: &Labels,
    k: usize,
) -> Result<()> {
    let io = |e: std::io::Error| Error::Io {
        path: path.to_path_buf(),
        source: e,
    };
    let mut npz = NpzWriter::create(path).map_err(io)?;
    let mut put =
        |name: &str, shape: &[usize], data: &[f32]| npz.put(name, shape, data.iter().copied());
    put("hor", &hor.1, hor.0).map_err(io)?;
    put("ver", &ver.1, ver.0).map_err(io)?;
    let flat = |people: &[Vec<[f64; 3]>]| -> Vec<f32> {
        people
            .iter()
            .flatten()
            .flatten()
            .map(|&v| v as f32)
            .collect()
    };
    put(
        "joints",
        &[labels.joints.len(), k, 3],
        &flat(&labels.joints),
    )
    .map_err(io)?;
    if !labels.keypoints.is_empty() {
        put(
            "keypoints",
            &[labels.keypoints.len(), k, 3],
            &flat(&labels.keypoints),
        )
        .map_err(io)?;
    }
    if !labels.boxes.is_empty() {
        let boxes: Vec<f32> = labels
            .boxes
            .iter()
            .flat_map(|b| b.centre.iter().chain(&b.size).map(|&v| v as f32))
            .collect();
        put("boxes", &[labels.boxes.len(), 6], &boxes).map_err(io)?;
    }
    npz.finish().map_err(io)?;
    Ok(())
}

/// The labels of one frame; a dataset has joints, boxes, or both.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Labels {
    /// Per person, K joints in metric radar coordinates (empty where the dataset has none).
    pub joints: Vec<Vec<[f64; 3]>>,
    /// Per person, K image keypoints `(u, v, visible)`; empty without them.
    pub keypoints: Vec<Vec<[f64; 3]>>,
    /// Per person, a 3D box in metric radar coordinates (MMVR); empty without them.
    pub boxes: Vec<Box3>,
    /// Per person, the image box `[u0, v0, u1, v1]` in pixels (MMVR's `bbox_i`); empty without.
    pub image_boxes: Vec<[f64; 4]>,
}

impl Labels {
    /// Number of labelled people.
    pub fn people(&self) -> usize {
        self.joints.len().max(self.boxes.len())
    }
}

/// A dataset to evaluate, in any of the layouts raptr reads: its own, MMVR's or HIBER's.
#[derive(Clone, Debug)]
pub enum Source {
    /// raptr's layout (`dataset.json`).
    Raptr(Box<Dataset>),
    /// MMVR segment folders (each holding `FFFFF_radar.npz` files).
    Mmvr(Vec<MmvrSegment>),
    /// HIBER sequences with their annotations.
    Hiber(Vec<HiberSource>),
}

/// One HIBER sequence and its labels, read once.
#[derive(Clone, Debug)]
pub struct HiberSource {
    /// The sequence.
    pub sequence: HiberSequence,
    /// `3DPOSE`, `(frames, n, 14, 3)`.
    pub poses_3d: Annotation,
    /// `2DPOSE`, `(frames, n, 14, 2)`, when present.
    pub poses_2d: Option<Annotation>,
}

/// A split file: paths relative to the dataset folder, one a line (`#` starts a comment), each
/// naming a segment or sequence or a folder above some (a day, a participant, a category).
struct Split {
    file: PathBuf,
    entries: Vec<(String, PathBuf)>,
}

impl Split {
    fn read(file: &Path, dir: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(file).map_err(|source| Error::Io {
            path: file.to_path_buf(),
            source,
        })?;
        let entries = text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty() && !l.starts_with('#'))
            .map(|l| (l.to_string(), dir.join(l)))
            .collect();
        Ok(Self {
            file: file.to_path_buf(),
            entries,
        })
    }

    /// The items (segments or sequences, at `path`) that some entry names or lies above; an
    /// error listing the entries that match none. Without a split, every item.
    fn select<T>(
        split: Option<&Self>,
        items: Vec<T>,
        path: impl Fn(&T) -> PathBuf,
    ) -> Result<Vec<T>> {
        let Some(split) = split else {
            return Ok(items);
        };
        let unmatched: Vec<&str> = split
            .entries
            .iter()
            .filter(|(_, entry)| !items.iter().any(|i| path(i).starts_with(entry)))
            .map(|(line, _)| line.as_str())
            .collect();
        if !unmatched.is_empty() || split.entries.is_empty() {
            return Err(Error::Input(format!(
                "split {}: entries that match no segment or sequence: {}",
                split.file.display(),
                if unmatched.is_empty() {
                    "(the file lists none)".to_string()
                } else {
                    unmatched.join(", ")
                }
            )));
        }
        Ok(items
            .into_iter()
            .filter(|i| split.entries.iter().any(|(_, e)| path(i).starts_with(e)))
            .collect())
    }
}

/// One sample of a [`Source`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SampleRef {
    /// A name for messages and reports: the file or folder it comes from.
    pub name: String,
    /// The recording day (MMVR), which selects the preprocessing.
    pub day: Option<u32>,
    part: usize,
    position: usize,
}

impl SampleRef {
    /// The sample's position in its segment or sequence (in raptr's layout: its index).
    pub fn position(&self) -> usize {
        self.position
    }
}

/// Folders below `root` (itself included, at most `depth` levels down), sorted.
fn folders(root: &Path, depth: usize) -> Vec<PathBuf> {
    let mut out = vec![root.to_path_buf()];
    if depth > 0 {
        if let Ok(entries) = std::fs::read_dir(root) {
            let mut subs: Vec<PathBuf> = entries
                .filter_map(|e| e.ok())
                .map(|e| e.path())
                .filter(|p| p.is_dir())
                .collect();
            subs.sort();
            for s in subs {
                out.extend(folders(&s, depth - 1));
            }
        }
    }
    out
}

impl Source {
    /// Opens `dir`: raptr's layout when it has `dataset.json`, else MMVR when folders below it
    /// hold `*_radar.npz` frames, else HIBER when categories below it hold `HORIZONTAL_HEATMAPS`.
    /// `split`, when given, keeps only the MMVR segments (or HIBER sequences) it names, one path
    /// relative to `dir` per line.
    pub fn open(dir: &Path, split: Option<&Path>) -> Result<Self> {
        if dir.join("dataset.json").is_file() {
            if let Some(split) = split {
                return Err(Error::Input(format!(
                    "split {}: {} is in raptr's layout, which has no segments to split",
                    split.display(),
                    dir.display()
                )));
            }
            return Ok(Source::Raptr(Box::new(Dataset::open(dir)?)));
        }
        require_dir(dir)?;
        let split = split.map(|path| Split::read(path, dir)).transpose()?;
        let all = folders(dir, 4);
        let mut segments = Vec::new();
        for folder in &all {
            let segment = MmvrSegment::open(folder)?;
            if !segment.frames.is_empty() {
                segments.push(segment);
            }
        }
        if !segments.is_empty() {
            let segments = Split::select(split.as_ref(), segments, |s| s.dir.clone())?;
            return Ok(Source::Mmvr(segments));
        }
        let mut found = Vec::new();
        for category in all
            .iter()
            .filter(|f| f.join("HORIZONTAL_HEATMAPS").is_dir())
        {
            for seq_dir in folders(&category.join("HORIZONTAL_HEATMAPS"), 1)
                .into_iter()
                .skip(1)
            {
                let name = seq_dir
                    .file_name()
                    .and_then(|n| n.to_str())
                    .unwrap_or_default()
                    .to_string();
                found.push((category.clone(), name));
            }
        }
        if !found.is_empty() {
            let kept = Split::select(split.as_ref(), found, |(c, name)| c.join(name))?;
            let mut sequences = Vec::new();
            for (category, name) in kept {
                let sequence = HiberSequence::open(&category, &name)?;
                let poses_3d = sequence.annotation("3DPOSE")?;
                let poses_2d = sequence.annotation("2DPOSE").ok();
                sequences.push(HiberSource {
                    sequence,
                    poses_3d,
                    poses_2d,
                });
            }
            return Ok(Source::Hiber(sequences));
        }
        Err(Error::Input(format!(
            "{}: no dataset.json, no MMVR frames (*_radar.npz) and no HIBER category (HORIZONTAL_HEATMAPS) below it",
            dir.display()
        )))
    }

    /// The layout's name: `raptr`, `mmvr` or `hiber`.
    pub fn layout(&self) -> &'static str {
        match self {
            Source::Raptr(_) => "raptr",
            Source::Mmvr(_) => "mmvr",
            Source::Hiber(_) => "hiber",
        }
    }

    /// Every sample, in a fixed order (sharding slices this list).
    pub fn samples(&self) -> Vec<SampleRef> {
        match self {
            Source::Raptr(d) => (0..d.info.samples)
                .map(|i| SampleRef {
                    name: d.sample_path(i).display().to_string(),
                    day: None,
                    part: 0,
                    position: i,
                })
                .collect(),
            Source::Mmvr(segments) => segments
                .iter()
                .enumerate()
                .flat_map(|(s, seg)| {
                    let day = recording_day(&seg.dir);
                    seg.frames.iter().enumerate().map(move |(i, f)| SampleRef {
                        name: seg
                            .dir
                            .join(format!("{f:05}_radar.npz"))
                            .display()
                            .to_string(),
                        day,
                        part: s,
                        position: i,
                    })
                })
                .collect(),
            Source::Hiber(seqs) => seqs
                .iter()
                .enumerate()
                .flat_map(|(s, h)| {
                    let seq = &h.sequence;
                    seq.files.iter().enumerate().map(move |(i, f)| SampleRef {
                        name: seq
                            .dir
                            .join("HORIZONTAL_HEATMAPS")
                            .join(&seq.name)
                            .join(format!("{f:04}.npy"))
                            .display()
                            .to_string(),
                        day: None,
                        part: s,
                        position: i,
                    })
                })
                .collect(),
        }
    }

    /// The files sample `s` is read from, stacking `t` frames: raptr's sample file; MMVR's
    /// radar files of the stacked frames and the labelled frame's label files; HIBER's heatmap
    /// files of both views.
    pub fn sample_files(&self, s: &SampleRef, t: usize) -> Result<Vec<PathBuf>> {
        match self {
            Source::Raptr(d) => Ok(vec![d.sample_path(s.position)]),
            Source::Mmvr(segments) => segments[s.part].frame_files(s.position, t),
            Source::Hiber(seqs) => seqs[s.part].sequence.frame_files(s.position, t),
        }
    }

    /// SHA-256 of the bytes of sample `s`'s files ([`Source::sample_files`], one after
    /// another). In raptr's layout it must be the digest `dataset.json` records for the
    /// sample: a sample that changed since it was written is an error.
    pub fn sample_sha256(&self, s: &SampleRef, t: usize) -> Result<String> {
        let digest = crate::digest::files_sha256(&self.sample_files(s, t)?)?;
        if let Source::Raptr(d) = self {
            if let Some(recorded) = d.info.sample_sha256.get(s.position) {
                if *recorded != digest {
                    return Err(Error::Input(format!(
                        "{}: its SHA-256 is {digest}, dataset.json records {recorded}: the \
                         sample is not the one the dataset was written with",
                        s.name
                    )));
                }
            }
        }
        Ok(digest)
    }

    /// A digest of the whole dataset's content where the dataset records one (raptr's layout:
    /// the SHA-256 of its recorded sample digests); `None` for MMVR and HIBER, whose content a
    /// shard knows only for the samples it reads.
    pub fn content_sha256(&self) -> Option<String> {
        match self {
            Source::Raptr(d) if !d.info.sample_sha256.is_empty() => Some(crate::digest::sha256(
                d.info.sample_sha256.join("\n").as_bytes(),
            )),
            _ => None,
        }
    }

    /// The labels' joint names, where the dataset fixes them.
    pub fn joint_names(&self) -> Option<Vec<String>> {
        match self {
            Source::Raptr(d) => Some(d.info.joint_names.clone()),
            Source::Mmvr(_) | Source::Hiber(_) => None,
        }
    }

    /// The raw heatmaps `[1, T, D, L]` and labels of one sample; MMVR boxes go through `calib`.
    pub fn load(
        &self,
        s: &SampleRef,
        cfg: &Config,
        calib: &Calibration,
    ) -> Result<(Heatmaps, Labels)> {
        let t = cfg.num_frames;
        let (hor, ver, labels) = match self {
            Source::Raptr(d) => {
                let maps = crate::input::read_npz(d.sample_path(s.position), cfg)?;
                return Ok((maps, d.labels(s.position)?));
            }
            Source::Mmvr(segments) => {
                let seg = &segments[s.part];
                let (hor, ver) = seg.heatmaps(s.position, t)?;
                let frame = seg.frame(seg.frames[s.position])?;
                (hor, ver, mmvr_labels(&frame, cfg, calib))
            }
            Source::Hiber(seqs) => {
                let h = &seqs[s.part];
                let (hor, ver) = h.sequence.heatmaps(s.position, t)?;
                // Annotation index i labels heatmap file number i, whatever files are missing.
                let file = h.sequence.files[s.position] as usize;
                let rows = |a: &Annotation, kind: &str, c: usize| -> Result<Vec<Vec<[f64; 3]>>> {
                    let per_frame = a.shape[1] * 14 * c;
                    let start = file * per_frame;
                    let d = a.data.get(start..start + per_frame).ok_or_else(|| {
                        Error::Input(format!(
                            "{}: {kind} of {} has {} frames, no label for heatmap file {file:04}",
                            s.name, h.sequence.name, a.shape[0]
                        ))
                    })?;
                    Ok(d.chunks(14 * c)
                        .map(|p| {
                            p.chunks(c)
                                .map(|j| {
                                    [
                                        j[0] as f64,
                                        j[1] as f64,
                                        if c == 3 { j[2] as f64 } else { 1.0 },
                                    ]
                                })
                                .collect()
                        })
                        .collect())
                };
                let joints = rows(&h.poses_3d, "3DPOSE", 3)?;
                let keypoints = match &h.poses_2d {
                    Some(a) => rows(a, "2DPOSE", 2)?,
                    None => Vec::new(),
                };
                (
                    hor,
                    ver,
                    Labels {
                        joints,
                        keypoints,
                        boxes: Vec::new(),
                        image_boxes: Vec::new(),
                    },
                )
            }
        };
        let expect = |name: &str, got: &[usize], want: [usize; 2]| {
            if got[2..] != want {
                return Err(Error::Input(format!(
                    "{}: {name} maps are {:?}, the model expects {want:?}",
                    s.name,
                    &got[2..]
                )));
            }
            Ok(())
        };
        expect("horizontal", hor.shape(), cfg.hor_shape)?;
        expect("vertical", ver.shape(), cfg.ver_shape)?;
        Ok((Heatmaps { hor, ver }, labels))
    }
}

/// The labels of an MMVR frame: its keypoints, and 3D boxes from its two heatmap boxes through
/// `calib`.
pub fn mmvr_labels(frame: &MmvrFrame, cfg: &Config, calib: &Calibration) -> Labels {
    let lateral = [cfg.hor_shape[1], cfg.ver_shape[1]];
    let boxes = frame
        .bbox_hor
        .iter()
        .zip(&frame.bbox_ver)
        .map(|(h, v)| box_3d(*h, *v, cfg.hor_shape, lateral, calib))
        .collect();
    let keypoints = frame
        .keypoints
        .iter()
        .map(|p| {
            p.iter()
                .map(|k| [k[0] as f64, k[1] as f64, if k[2] > 0.0 { 1.0 } else { 0.0 }])
                .collect()
        })
        .collect();
    Labels {
        joints: Vec::new(),
        keypoints,
        boxes,
        image_boxes: frame.bbox_image.iter().map(|b| b.map(f64::from)).collect(),
    }
}

fn require_dir(dir: &Path) -> Result<()> {
    std::fs::read_dir(dir)
        .map(|_| ())
        .map_err(|source| Error::Io {
            path: dir.to_path_buf(),
            source,
        })
}
