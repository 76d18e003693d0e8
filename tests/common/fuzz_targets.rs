//! What each fuzz target does with its input: every parser of untrusted files, which must
//! return an error, never panic, on any bytes. Shared by the cargo-fuzz targets in `fuzz/`
//! (nightly) and by `tests/fuzz_regressions.rs` (stable), which replays every committed
//! crasher in `tests/fuzz_regressions/<target>/`.

use std::path::{Path, PathBuf};

use raptr::config::ViewPreprocess;
use raptr::{Calibration, Config};

/// The fuzz targets, by name.
pub const TARGETS: [&str; 7] = [
    "npz_input",
    "safetensors",
    "raptr_config",
    "onnx",
    "json_files",
    "datasets",
    "radar",
];

/// The tiny preset: small maps, so that valid inputs stay small.
const TINY_CONFIG: &str = include_str!("../../weights/presets/tiny.json");
/// A real MMVR radar frame, beside which the fuzzed box and pose files are read.
const MMVR_RADAR: &[u8] = include_bytes!("../../weights/fixtures/mmvr-sample/00383_radar.npz");

/// A scratch folder of this process.
fn scratch(what: &str) -> PathBuf {
    let dir = std::env::temp_dir()
        .join(format!("raptr-fuzz-{}", std::process::id()))
        .join(what);
    std::fs::create_dir_all(&dir).expect("a scratch folder");
    dir
}

fn write(path: &Path, data: &[u8]) {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).expect("a scratch folder");
    }
    std::fs::write(path, data).expect("a scratch file");
}

/// Feeds `data` to the parser that `target` names; only a panic (or a hang) is a failure.
pub fn run(target: &str, data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    match target {
        "npz_input" => {
            let cfg = Config::from_json(TINY_CONFIG).expect("the tiny preset");
            let path = scratch("npz").join("input.npz");
            write(&path, data);
            if let Ok(mut reader) = raptr::input::HeatmapReader::open(&path, &cfg) {
                while let Ok(Some(_)) = reader.next_batch(4) {}
            }
        }
        "safetensors" => {
            let _ = raptr::weights::WeightFile::from_bytes(data, Path::new("fuzz.safetensors"));
        }
        "raptr_config" => {
            let _ = Config::from_json(&text);
        }
        "onnx" => {
            #[cfg(feature = "onnx")]
            {
                let path = scratch("onnx").join("model.onnx");
                write(&path, data);
                let _ = raptr::onnx::read_onnx(&path, None);
            }
        }
        "json_files" => {
            // The bytes as a calibration file and as a `--preprocess` file.
            let _ = Calibration::from_json(&text);
            if let Ok(p) = serde_json::from_str::<ViewPreprocess>(&text) {
                let _ = p.check();
            }
        }
        "datasets" => {
            // The bytes as a radar file, then as the box and pose files of a real frame.
            let dir = scratch("mmvr");
            write(&dir.join("00001_radar.npz"), data);
            let _ = raptr::data::read_frame(&dir, 1);
            let radar = dir.join("00002_radar.npz");
            if !radar.is_file() {
                write(&radar, MMVR_RADAR);
            }
            write(&dir.join("00002_bbox.npz"), data);
            write(&dir.join("00002_pose.npz"), data);
            let _ = raptr::data::read_frame(&dir, 2);
            // The bytes as both views' HIBER heatmap file and as the 3D pose annotation.
            let root = scratch("hiber").join("WALK");
            for view in ["HORIZONTAL", "VERTICAL"] {
                write(&root.join(format!("{view}_HEATMAPS/01_02/0000.npy")), data);
            }
            write(&root.join("ANNOTATIONS/3DPOSE/01_02.npy"), data);
            if let Ok(seq) = raptr::data::HiberSequence::open(&root, "01_02") {
                let _ = seq.heatmaps(0, 4);
                let _ = seq.annotation("3DPOSE");
            }
        }
        "radar" => {
            #[cfg(feature = "radar")]
            radar(&text, data);
        }
        other => panic!("no fuzz target {other}"),
    }
}

/// The radar front end: the bytes as a radar description (planned and run on a small grid when
/// valid and small), then as a DCA1000 capture and a UDP packet dump of the fixture radar.
#[cfg(feature = "radar")]
fn radar(text: &str, data: &[u8]) {
    use raptr::coords::AxisRange;
    use raptr::radar::{Dca1000Reader, Grid, HeatmapChain, RadarDescription, RawFrame, UdpReader};
    let grid = Grid {
        depth: AxisRange(4.0, 0.0),
        lateral: AxisRange(-2.0, 2.0),
        rows: 8,
        columns: 8,
    };
    if let Ok(radar) = RadarDescription::from_json(text) {
        if radar.samples_per_frame() <= 1 << 16 {
            if let Ok(chain) = HeatmapChain::new(&radar, &grid) {
                let samples = vec![Default::default(); radar.samples_per_frame()];
                let _ = chain.heatmap(&RawFrame { samples });
            }
        }
    }
    let spec: serde_json::Value =
        serde_json::from_str(include_str!("../../weights/fixtures/radar/two-lane.json"))
            .expect("the radar fixture");
    let radar = RadarDescription::from_json(&spec["radar"].to_string()).expect("its radar");
    let mut capture = Dca1000Reader::new(data, "fuzz.bin", &radar);
    while let Ok(Some(_)) = capture.next_frame() {}
    if let Ok(mut dump) = UdpReader::new(data, "fuzz.udp", &radar, 64) {
        while let Ok(Some(_)) = dump.next_frame() {}
    }
}
