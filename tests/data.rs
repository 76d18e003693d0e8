//! The MMVR reader on the real frame in `../shared/data/mmvr-sample/`.

use std::path::{Path, PathBuf};

use raptr::data::{box_3d, read_frame, recording_day, MmvrSegment};
use raptr::Calibration;

fn sample() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/mmvr-sample")
}

fn calibration() -> Calibration {
    Calibration::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/fixtures/calib.json"))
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
    assert_eq!(seg.stack(0, 4), vec![383; 4]);
    let (hor, ver) = seg.heatmaps(0, 4).unwrap();
    assert_eq!(hor.shape(), &[1, 4, 256, 128]);
    assert_eq!(ver.shape(), &[1, 4, 256, 128]);
    let synthetic = MmvrSegment {
        dir: sample(),
        frames: vec![0, 1, 2, 3, 4],
    };
    assert_eq!(synthetic.stack(1, 4), vec![1, 1, 0, 1]);
    assert_eq!(synthetic.stack(0, 4), vec![0, 0, 0, 0]);
    assert_eq!(synthetic.stack(4, 4), vec![1, 2, 3, 4]);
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
