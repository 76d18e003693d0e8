//! The MMVR reader on the real frame in `weights/fixtures/mmvr-sample/`.

use std::path::{Path, PathBuf};

use npyz::WriterBuilder;
use raptr::data::{box_3d, read_frame, recording_day, MmvrSegment};
use raptr::Calibration;

fn sample() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/fixtures/mmvr-sample")
}

fn calibration() -> Calibration {
    Calibration::load(Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/fixtures/calib.json"))
        .unwrap()
}

#[test]
fn reads_the_real_frame() {
    let frame = read_frame(&sample(), 383).unwrap();
    assert_eq!(frame.hor.dim(), (256, 128));
    assert_eq!(frame.ver.dim(), (256, 128));
    assert_eq!(frame.ver.iter().filter(|v| v.is_nan()).count(), 63);
    assert_eq!(frame.hor.iter().filter(|v| v.is_nan()).count(), 0);
    assert_eq!(frame.keypoints.len(), 1);
    assert!(frame.keypoints[0]
        .iter()
        .all(|k| (0.0..640.0).contains(&k[0]) && (0.0..480.0).contains(&k[1])));
    assert_eq!(frame.bbox_hor, vec![[32.0, 167.0, 48.0, 190.5]]);
    assert_eq!(frame.bbox_ver, vec![[24.5, 167.0, 67.5, 190.5]]);
}

#[test]
fn the_3d_box_follows_both_heatmap_boxes() {
    let frame = read_frame(&sample(), 383).unwrap();
    let b = box_3d(
        frame.bbox_hor[0],
        frame.bbox_ver[0],
        [256, 128],
        [128, 128],
        &calibration(),
    );
    // x: columns 32..48 of 128 over [-1, 4] m -> 0.25..0.875; y: 24.5..67.5 over [-2, 3] m ->
    // -1.043..0.637; z: rows 167..190.5 of 256 over [8, 0] m -> 2.781..2.047.
    let close = |a: f64, b: f64| assert!((a - b).abs() < 1e-9, "{a} vs {b}");
    close(b.centre[0], 0.5625);
    close(b.size[0], 0.625);
    close(b.centre[1], (-1.04296875 + 0.63671875) / 2.0);
    close(b.size[1], 1.6796875);
    close(b.centre[2], (2.78125 + 2.046875) / 2.0);
    close(b.size[2], 0.734375);
}

#[test]
fn segments_stack_frames_like_retr() {
    let seg = MmvrSegment::open(&sample()).unwrap();
    assert_eq!(seg.frames, vec![383]);
    assert_eq!(seg.stack(0, 4).unwrap(), vec![383; 4]);
    let (hor, ver) = seg.heatmaps(0, 4).unwrap();
    assert_eq!(hor.shape(), &[1, 4, 256, 128]);
    assert_eq!(ver.shape(), &[1, 4, 256, 128]);
    let synthetic = MmvrSegment {
        dir: sample(),
        frames: vec![0, 1, 2, 3, 4],
    };
    assert_eq!(synthetic.stack(1, 4).unwrap(), vec![1, 1, 0, 1]);
    assert_eq!(synthetic.stack(0, 4).unwrap(), vec![0, 0, 0, 0]);
    assert_eq!(synthetic.stack(4, 4).unwrap(), vec![1, 2, 3, 4]);
}

#[test]
fn recording_days_come_from_the_path() {
    assert_eq!(
        recording_day(Path::new("mmvr/P1/d5s2/000/00383_radar.npz")),
        Some(5)
    );
    assert_eq!(recording_day(Path::new("mmvr/P2/d12s1/003")), Some(12));
    assert_eq!(recording_day(Path::new("mmvr/sample/00383")), None);
}

#[test]
fn a_missing_or_broken_frame_is_an_error_naming_it() {
    let err = read_frame(&sample(), 1).unwrap_err().to_string();
    assert!(err.contains("00001_radar.npz"), "{err}");
    let dir = std::env::temp_dir().join(format!("raptr-data-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("00007_radar.npz"), b"not a zip").unwrap();
    let err = read_frame(&dir, 7).unwrap_err().to_string();
    assert!(
        err.contains("00007_radar.npz") && err.contains("not a readable .npz"),
        "{err}"
    );
}

fn write_npy(path: &Path, shape: &[u64], data: &[f64]) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let file = std::fs::File::create(path).unwrap();
    let mut w = npyz::WriteOptions::<f64>::new()
        .default_dtype()
        .shape(shape)
        .writer(file)
        .begin_nd()
        .unwrap();
    w.extend(data.iter().copied()).unwrap();
    w.finish().unwrap();
}

/// A HIBER-layout category with one sequence of 3 heatmap files of 4 x 5 maps. Value of
/// radar frame f at (r, c): 100 f + 10 r + c (horizontal), negated (vertical). The
/// horizontal files use `(2, rows, cols)`, the vertical ones the older `(rows, cols, 2)`.
fn hiber_fixture(root: &Path) {
    let value = |f: usize, r: usize, c: usize| (100 * f + 10 * r + c) as f64;
    for file in 0..3 {
        let mut first = Vec::new();
        let mut last = Vec::new();
        for k in 0..2 {
            for r in 0..4 {
                for c in 0..5 {
                    first.push(value(2 * file + k, r, c));
                }
            }
        }
        for r in 0..4 {
            for c in 0..5 {
                for k in 0..2 {
                    last.push(-value(2 * file + k, r, c));
                }
            }
        }
        write_npy(
            &root.join(format!("WALK/HORIZONTAL_HEATMAPS/01_02/{file:04}.npy")),
            &[2, 4, 5],
            &first,
        );
        write_npy(
            &root.join(format!("WALK/VERTICAL_HEATMAPS/01_02/{file:04}.npy")),
            &[4, 5, 2],
            &last,
        );
    }
    let pose: Vec<f64> = (0..3 * 14 * 3).map(|i| i as f64 / 10.0).collect();
    write_npy(
        &root.join("WALK/ANNOTATIONS/3DPOSE/01_02.npy"),
        &[3, 1, 14, 3],
        &pose,
    );
    write_npy(
        &root.join("WALK/ANNOTATIONS/BOUNDINGBOX/HORIZONTAL/01_02.npy"),
        &[3, 1, 3],
        &[0.0; 9],
    );
}

mod hiber_reader {
    use super::hiber_fixture as fixture;
    use raptr::data::HiberSequence;

    #[test]
    fn reads_both_layouts_and_stacks_frames() {
        let root = std::env::temp_dir().join(format!("raptr-hiber-{}", std::process::id()));
        fixture(&root);
        let seq = HiberSequence::open(&root.join("WALK"), "01_02").unwrap();
        assert_eq!(seq.files, vec![0, 1, 2]);
        // File 2 holds radar frames 4 and 5: T = 4 ends with frames 2, 3, 4, 5.
        let (hor, ver) = seq.heatmaps(2, 4).unwrap();
        assert_eq!(hor.shape(), &[1, 4, 4, 5]);
        for (k, f) in [2, 3, 4, 5].into_iter().enumerate() {
            assert_eq!(hor[[0, k, 3, 4]], (100 * f + 34) as f32);
            assert_eq!(ver[[0, k, 1, 2]], -((100 * f + 12) as f32));
        }
        // At the start, frames before the first are replaced by the last one (frame 1).
        let (hor, _) = seq.heatmaps(0, 4).unwrap();
        let firsts: Vec<f32> = (0..4).map(|k| hor[[0, k, 0, 0]]).collect();
        assert_eq!(firsts, vec![100.0, 100.0, 0.0, 100.0]);
        let pose = seq.annotation("3DPOSE").unwrap();
        assert_eq!(pose.shape, vec![3, 1, 14, 3]);
        assert_eq!(pose.data[5], 0.5);
        let err = seq
            .annotation("BOUNDINGBOX/HORIZONTAL")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("01_02.npy") && err.contains("[3, 1, 3]"),
            "{err}"
        );
        let err = seq.annotation("2DPOSE").unwrap_err().to_string();
        assert!(err.contains("2DPOSE/01_02.npy"), "{err}");
    }
}

#[test]
fn hiber_and_mmvr_sources_load_samples_with_labels() {
    use raptr::dataset::Source;
    let root = std::env::temp_dir().join(format!("raptr-source-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    hiber_fixture(&root);
    let source = Source::open(&root, None).unwrap();
    let samples = source.samples();
    assert_eq!(samples.len(), 3);
    let json = serde_json::json!({
        "num_frames": 4, "hor_shape": [4, 5], "ver_shape": [4, 5], "num_joints": 14,
        "backbone_width": 4, "d_model": 32, "ffn_dim": 64, "num_heads": 4, "num_levels": 3,
        "enc_layers": 1, "pose_layers": 1, "joint_layers": 1, "num_queries": 2, "enc_points": 1,
        "joint_points": 1, "view_selection": true, "joint_names": vec!["j"; 14],
    });
    let cfg = raptr::Config::from_json(&json.to_string()).unwrap();
    let (maps, labels) = source.load(&samples[2], &cfg, &calibration()).unwrap();
    assert_eq!(maps.hor.shape(), &[1, 4, 4, 5]);
    assert_eq!(labels.joints.len(), 1);
    assert_eq!(
        labels.joints[0][0],
        [84.0 / 10.0, 85.0 / 10.0, 86.0 / 10.0].map(|v: f64| (v as f32) as f64)
    );
    let wrong = raptr::Config::from_json(
        &json
            .to_string()
            .replace("[4, 5]", "[8, 5]")
            .replace("[4,5]", "[8,5]"),
    )
    .unwrap();
    let err = source
        .load(&samples[0], &wrong, &calibration())
        .unwrap_err()
        .to_string();
    assert!(err.contains("the model expects [8, 5]"), "{err}");
    let mmvr = Source::open(&sample(), None).unwrap();
    assert_eq!(mmvr.samples().len(), 1);
}

/// The small config of the HIBER fixture's 4 x 5 maps.
fn hiber_config() -> raptr::Config {
    let json = serde_json::json!({
        "num_frames": 4, "hor_shape": [4, 5], "ver_shape": [4, 5], "num_joints": 14,
        "backbone_width": 4, "d_model": 32, "ffn_dim": 64, "num_heads": 4, "num_levels": 3,
        "enc_layers": 1, "pose_layers": 1, "joint_layers": 1, "num_queries": 2, "enc_points": 1,
        "joint_points": 1, "view_selection": true, "joint_names": vec!["j"; 14],
    });
    raptr::Config::from_json(&json.to_string()).unwrap()
}

/// A missing heatmap file shifted every later label by one (labels were taken by position in
/// the file list, the annotations are indexed by file number), and stacked the wrong frames.
#[test]
fn hiber_labels_and_frames_follow_file_numbers_when_a_file_is_missing() {
    use raptr::dataset::Source;
    let root = std::env::temp_dir().join(format!("raptr-hiber-gap-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    hiber_fixture(&root);
    for view in ["HORIZONTAL", "VERTICAL"] {
        std::fs::remove_file(root.join(format!("WALK/{view}_HEATMAPS/01_02/0001.npy"))).unwrap();
    }
    let source = Source::open(&root, None).unwrap();
    let samples = source.samples();
    assert_eq!(samples.len(), 2);
    let (maps, labels) = source
        .load(&samples[1], &hiber_config(), &calibration())
        .unwrap();
    // Annotation frame 2 (values 84..86 / 10), not frame 1.
    assert_eq!(labels.joints[0][0], [8.4f32, 8.5, 8.6].map(f64::from));
    // File 2 holds radar frames 4 and 5; frames 2 and 3 (file 1) are missing, so they are
    // replaced by frame 5, as at a sequence start.
    let firsts: Vec<f32> = (0..4).map(|k| maps.hor[[0, k, 0, 0]]).collect();
    assert_eq!(firsts, vec![500.0, 500.0, 400.0, 500.0]);
}

#[test]
fn hiber_frame_without_a_label_is_an_error_naming_it() {
    use raptr::dataset::Source;
    let root = std::env::temp_dir().join(format!("raptr-hiber-short-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    hiber_fixture(&root);
    let pose: Vec<f64> = vec![0.0; 2 * 14 * 3];
    write_npy(
        &root.join("WALK/ANNOTATIONS/3DPOSE/01_02.npy"),
        &[2, 1, 14, 3],
        &pose,
    );
    let source = Source::open(&root, None).unwrap();
    let samples = source.samples();
    let err = source
        .load(&samples[2], &hiber_config(), &calibration())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("3DPOSE") && err.contains("no label for heatmap file 0002"),
        "{err}"
    );
}

#[test]
fn empty_segments_and_sequences_are_errors_not_panics() {
    let empty = MmvrSegment {
        dir: sample(),
        frames: vec![],
    };
    assert!(empty
        .stack(0, 4)
        .unwrap_err()
        .to_string()
        .contains("no frame at position 0"));
    assert!(empty.heatmaps(0, 4).is_err());
    let seq = raptr::data::HiberSequence {
        dir: sample(),
        name: "00_00".into(),
        files: vec![],
    };
    let err = seq.heatmaps(0, 4).unwrap_err().to_string();
    assert!(err.contains("no heatmap file at position 0"), "{err}");
}

/// Box lists of different lengths were zipped, silently dropping people.
#[test]
fn mmvr_box_lists_of_unequal_length_are_an_error_naming_the_file() {
    let dir = std::env::temp_dir().join(format!("raptr-mmvr-boxes-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    for kind in ["radar", "pose"] {
        let name = format!("00383_{kind}.npz");
        std::fs::copy(sample().join(&name), dir.join(&name)).unwrap();
    }
    let file = std::fs::File::create(dir.join("00383_bbox.npz")).unwrap();
    let mut zip = zip::ZipWriter::new(file);
    for (key, boxes) in [("bbox_hori", 2u64), ("bbox_vert", 1u64)] {
        zip.start_file(format!("{key}.npy"), zip::write::FileOptions::default())
            .unwrap();
        let mut w = npyz::WriteOptions::<f32>::new()
            .default_dtype()
            .shape(&[boxes, 4])
            .writer(&mut zip)
            .begin_nd()
            .unwrap();
        w.extend(vec![1.0f32; 4 * boxes as usize]).unwrap();
        w.finish().unwrap();
    }
    zip.finish().unwrap();
    let err = read_frame(&dir, 383).unwrap_err().to_string();
    assert!(
        err.contains("00383_bbox.npz") && err.contains("`bbox_hori` has 2 boxes, `bbox_vert` 1"),
        "{err}"
    );
}

/// HIBER predictions saved by name (relative to the dataset) are scored against HIBER's labels
/// with the config in their header: the labels fed back give zero error.
#[test]
fn saved_predictions_score_a_hiber_dataset() {
    use raptr::dataset::Source;
    let root = std::env::temp_dir().join(format!("raptr-hiber-preds-{}", std::process::id()));
    hiber_fixture(&root);
    let cfg = hiber_config();
    let source = Source::open(&root, None).unwrap();
    let mut lines = vec![serde_json::json!({"header": {"config": cfg}}).to_string()];
    for s in source.samples() {
        let (_, labels) = source.load(&s, &cfg, &calibration()).unwrap();
        let poses: Vec<serde_json::Value> = labels
            .joints
            .iter()
            .map(|p| {
                let joints: Vec<_> = p
                    .iter()
                    .map(|j| serde_json::json!({"name": "j", "radar": j}))
                    .collect();
                serde_json::json!({"query": 0, "score": 1.0, "joints": joints})
            })
            .collect();
        let file = Path::new(&s.name)
            .strip_prefix(&root)
            .unwrap()
            .display()
            .to_string();
        lines.push(serde_json::json!({"file": file, "index": 0, "poses": poses}).to_string());
    }
    let saved = root.join("predictions.jsonl");
    std::fs::write(&saved, lines.join("\n") + "\n").unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_raptr-infer"))
        .args(["eval", root.to_str().unwrap(), "-q", "--predictions"])
        .arg(&saved)
        .output()
        .unwrap();
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        table.contains("| 3 | 3 | 0 | 0 | 0.0 |"),
        "3 frames, 3 people, all matched, no error: {table}"
    );
    std::fs::remove_dir_all(&root).ok();
}
