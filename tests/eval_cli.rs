//! `raptr-infer synth`, `eval` and `eval-merge` end to end.

mod common;

use std::path::{Path, PathBuf};

use common::{run, run_ok as ok};

const SAMPLES: usize = 5;

fn scratch(test: &str) -> PathBuf {
    common::scratch("eval", test)
}

fn synth(dir: &Path, seed: &str) -> PathBuf {
    let n = std::fs::read_dir(dir).unwrap().count();
    let out = dir.join(format!("synth-{seed}-{n}"));
    ok(&[
        "synth",
        "-n",
        &SAMPLES.to_string(),
        "--seed",
        seed,
        "-o",
        out.to_str().unwrap(),
    ]);
    out
}

/// Every array of a sample file (zip timestamps aside).
fn arrays(path: &Path) -> Vec<Vec<f32>> {
    let mut npz = npyz::npz::NpzArchive::open(path).unwrap();
    ["hor", "ver", "joints", "keypoints", "boxes"]
        .iter()
        .map(|k| npz.by_name(k).unwrap().unwrap().into_vec().unwrap())
        .collect()
}

fn report(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn synth_is_seeded_and_eval_prints_the_table() {
    let dir = scratch("table");
    let a = synth(&dir, "3");
    let b = synth(&dir, "3");
    for i in 0..SAMPLES {
        let name = format!("{i:05}.npz");
        assert!(
            arrays(&a.join(&name)) == arrays(&b.join(&name)),
            "{name} differs between runs"
        );
    }
    let other = synth(&dir, "4");
    assert!(arrays(&a.join("00000.npz")) != arrays(&other.join("00000.npz")));
    let json = dir.join("report.json");
    let table = ok(&[
        "eval",
        a.to_str().unwrap(),
        "-q",
        "-o",
        json.to_str().unwrap(),
    ]);
    assert!(
        table.starts_with("| frames | people | missed | spurious | MPJPE |"),
        "{table}"
    );
    assert!(table.contains("| nose |"));
    let r = report(&json);
    assert_eq!(r["report"]["frames"], SAMPLES);
    assert!(r["report"]["labelled"].as_u64().unwrap() >= SAMPLES as u64);
    // Refuses to overwrite a dataset.
    let again = run(&["synth", "-n", "1", "-o", a.to_str().unwrap()]);
    assert_eq!(again.status.code(), Some(2));
}

/// A raptr-infer report whose poses are exactly the labels.
fn labels_as_predictions(dataset: &Path, out: &Path) {
    let mut samples = Vec::new();
    for i in 0..SAMPLES {
        let file = dataset.join(format!("{i:05}.npz"));
        let mut npz = npyz::npz::NpzArchive::open(&file).unwrap();
        let joints: Vec<f32> = npz.by_name("joints").unwrap().unwrap().into_vec().unwrap();
        let keypoints: Vec<f32> = npz
            .by_name("keypoints")
            .unwrap()
            .unwrap()
            .into_vec()
            .unwrap();
        let poses: Vec<serde_json::Value> = joints
            .chunks(17 * 3)
            .zip(keypoints.chunks(17 * 3))
            .map(|(p, k)| {
                let joints: Vec<serde_json::Value> = p
                    .chunks(3)
                    .zip(k.chunks(3))
                    .map(|(j, kp)| {
                        let f = |v: f32| v as f64; // exactly the value the reader sees
                        serde_json::json!({"radar": [f(j[0]), f(j[1]), f(j[2])], "pixel": [f(kp[0]), f(kp[1])]})
                    })
                    .collect();
                serde_json::json!({"joints": joints})
            })
            .collect();
        samples.push(
            serde_json::json!({"file": file.display().to_string(), "index": 0, "poses": poses}),
        );
    }
    std::fs::write(out, serde_json::json!({"samples": samples}).to_string()).unwrap();
}

/// A JSON report rewritten as raptr-infer's JSON lines (`--format jsonl`): the header line, a
/// line a sample, the summary line.
fn as_json_lines(report: &Path, out: &Path) {
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(report).unwrap()).unwrap();
    let samples = json["samples"].as_array().unwrap();
    let mut lines = vec![serde_json::json!({"header": {}}).to_string()];
    lines.extend(samples.iter().map(|s| s.to_string()));
    lines.push(serde_json::json!({"summary": {"samples": samples.len(), "failed": 0}}).to_string());
    std::fs::write(out, lines.join("\n") + "\n").unwrap();
}

#[test]
fn labels_fed_back_as_predictions_give_zero_error() {
    let dir = scratch("zero");
    let data = synth(&dir, "5");
    let preds = dir.join("preds.json");
    labels_as_predictions(&data, &preds);
    let json = dir.join("r.json");
    ok(&[
        "eval",
        data.to_str().unwrap(),
        "--predictions",
        preds.to_str().unwrap(),
        "-o",
        json.to_str().unwrap(),
    ]);
    let r = &report(&json)["report"];
    assert_eq!(r["matched"], r["labelled"]);
    assert_eq!(r["predicted"], r["labelled"]);
    assert_eq!(r["mpjpe"]["sum"], 0.0);
    assert!(r["mpjpe"]["count"].as_u64().unwrap() > 0);
    assert_eq!(r["box_centre"]["sum"], 0.0);
    assert_eq!(r["pixel_error"]["sum"], 0.0);
    let oks = r["oks"]["sum"].as_f64().unwrap() / r["oks"]["count"].as_f64().unwrap();
    assert!((oks - 1.0).abs() < 1e-12, "OKS {oks}");

    // The same predictions as JSON lines give the same report.
    let lines = dir.join("preds.jsonl");
    as_json_lines(&preds, &lines);
    let from_lines = dir.join("r-lines.json");
    let eval = |preds: &Path, out: &Path, extra: &[&str]| {
        let args = [
            "eval",
            data.to_str().unwrap(),
            "-q",
            "--predictions",
            preds.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ];
        run(&[&args[..], extra].concat())
    };
    assert!(eval(&lines, &from_lines, &[]).status.success());
    assert_eq!(report(&from_lines)["report"], report(&json)["report"]);

    // A sample that failed at inference fails the evaluation, or is left out with --skip-bad.
    let mut failed: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&preds).unwrap()).unwrap();
    let entry = &mut failed["samples"][1];
    entry.as_object_mut().unwrap().remove("poses");
    entry["error"] = serde_json::json!({"kind": "non_finite_input", "message": "the horizontal view has 100.0% ..."});
    std::fs::write(&preds, failed.to_string()).unwrap();
    let o = eval(&preds, &dir.join("r-failed.json"), &[]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("00001.npz"));
    let o = eval(&preds, &dir.join("r-failed.json"), &["--skip-bad"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = report(&dir.join("r-failed.json"));
    assert_eq!(r["report"]["frames"], SAMPLES - 1);
    assert_eq!(r["failed"][0]["error"]["kind"], "non_finite_input");
}

#[test]
fn merged_shards_equal_the_whole() {
    let dir = scratch("shards");
    let data = synth(&dir, "6");
    let d = data.to_str().unwrap();
    let path = |n: &str| dir.join(n).to_str().unwrap().to_string();
    ok(&["eval", d, "-q", "-o", &path("whole.json")]);
    ok(&["eval", d, "-q", "--shard", "0/2", "-o", &path("a.json")]);
    ok(&["eval", d, "-q", "--shard", "1/2", "-o", &path("b.json")]);
    let merged_table = ok(&[
        "eval-merge",
        &path("a.json"),
        &path("b.json"),
        "-o",
        &path("merged.json"),
    ]);
    let whole_table = ok(&["eval", d, "-q"]);
    assert_eq!(merged_table, whole_table);
    let (whole, merged) = (
        report(&dir.join("whole.json")),
        report(&dir.join("merged.json")),
    );
    let (w, m) = (&whole["report"], &merged["report"]);
    for key in ["frames", "labelled", "predicted", "matched"] {
        assert_eq!(w[key], m[key], "{key}");
    }
    // Sums agree up to the order of floating-point additions.
    let close = |a: &serde_json::Value, b: &serde_json::Value| {
        assert_eq!(a["count"], b["count"]);
        let (x, y) = (a["sum"].as_f64().unwrap(), b["sum"].as_f64().unwrap());
        assert!((x - y).abs() <= 1e-9 * x.abs().max(1.0), "{x} vs {y}");
    };
    close(&w["mpjpe"], &m["mpjpe"]);
    close(&w["box_centre"], &m["box_centre"]);
    for k in 0..17 {
        close(&w["per_joint"][k], &m["per_joint"][k]);
    }
    assert_eq!(merged["shards"], serde_json::json!(["0/2", "1/2"]));
    // The same shard twice is refused.
    let twice = run(&["eval-merge", &path("a.json"), &path("a.json")]);
    assert_eq!(twice.status.code(), Some(2));
    let refused = |args: &[&str], want: &str| {
        let o = run(args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: expected {want:?} in {err}");
    };
    // A whole report with one of its shards, and an incomplete set without --partial.
    refused(
        &["eval-merge", &path("whole.json"), &path("a.json")],
        "shards of 1 and of 2 parts",
    );
    refused(
        &["eval-merge", &path("b.json")],
        "1 of 2 shards given (1/2)",
    );
    let partial = ok(&["eval-merge", &path("b.json"), "--partial"]);
    assert!(partial.contains("partial: 1 of 2 shards"), "{partial}");
    // Shards of another dataset (here: another sample count).
    let other = dir.join("other");
    ok(&[
        "synth",
        "-n",
        "3",
        "--seed",
        "6",
        "-o",
        other.to_str().unwrap(),
    ]);
    ok(&[
        "eval",
        other.to_str().unwrap(),
        "-q",
        "--shard",
        "1/2",
        "-o",
        &path("c.json"),
    ]);
    refused(
        &["eval-merge", &path("a.json"), &path("c.json")],
        "another dataset (3 samples",
    );
    assert_eq!(whole["identity"]["layout"], "raptr");
    assert_eq!(whole["identity"]["samples"], SAMPLES);
    assert_eq!(whole["identity"], merged["identity"]);
    assert!(run(&["eval", d, "--shard", "2/2"]).status.code() == Some(2));
}

#[test]
fn malformed_samples_are_reported_by_path() {
    let dir = scratch("malformed");
    let data = synth(&dir, "7");
    std::fs::write(data.join("00002.npz"), b"truncated").unwrap();
    let d = data.to_str().unwrap();
    let o = run(&["eval", d, "-q"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("00002.npz"));
    let json = dir.join("r.json");
    let o = run(&["eval", d, "-q", "--skip-bad", "-o", json.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("skipping"));
    let r = report(&json);
    assert_eq!(r["report"]["frames"], SAMPLES - 1);
    assert!(r["failed"][0]["sample"]
        .as_str()
        .unwrap()
        .contains("00002.npz"));
    assert_eq!(r["failed"][0]["error"]["kind"], "unreadable");
}

/// An MMVR-layout dataset holding the real frame, as `P1/d5s2/000/00383_*.npz`.
fn mmvr_dataset(dir: &Path) -> PathBuf {
    let sample = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/fixtures/mmvr-sample");
    let segment = dir.join("mmvr/P1/d5s2/000");
    std::fs::create_dir_all(&segment).unwrap();
    for kind in ["radar", "pose", "bbox", "meta"] {
        let name = format!("00383_{kind}.npz");
        std::fs::copy(sample.join(&name), segment.join(&name)).unwrap();
    }
    dir.join("mmvr")
}

#[test]
fn eval_reads_mmvr_in_its_own_layout() {
    let dir = scratch("mmvr");
    let data = mmvr_dataset(&dir);
    let json = dir.join("r.json");
    let d = data.to_str().unwrap();
    let table = ok(&[
        "eval",
        d,
        "-q",
        "--threshold",
        "0",
        "-o",
        json.to_str().unwrap(),
    ]);
    assert!(
        table.contains("| 1 | 1 | 0 | 9 |"),
        "one frame, one person, 10 queries: {table}"
    );
    let r = &report(&json)["report"];
    assert_eq!(r["matched"], 1);
    assert_eq!(r["mpjpe"]["count"], 0, "MMVR has no 3D joints");
    assert_eq!(r["box_centre"]["count"], 1);
    assert!(r["pixel_error"]["count"].as_u64().unwrap() > 0);
    // A split file that names no segment leaves nothing to evaluate.
    let split = dir.join("split.txt");
    std::fs::write(&split, "# test split\nP2/d1s1/000\n").unwrap();
    let o = run(&["eval", d, "-q", "--split", split.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("match no segment or sequence: P2/d1s1/000"),
        "{err}"
    );
    std::fs::write(&split, "P1/d5s2/000\n").unwrap();
    ok(&["eval", d, "-q", "--split", split.to_str().unwrap()]);
    // A day selects its segments; every unmatched entry is listed, even beside matched ones.
    std::fs::write(&split, "P1/d5s2\n").unwrap();
    let table = ok(&[
        "eval",
        d,
        "-q",
        "--threshold",
        "0",
        "--split",
        split.to_str().unwrap(),
    ]);
    assert!(table.contains("| 1 | 1 | 0 | 9 |"), "{table}");
    std::fs::write(&split, "P1/d5s2\nP1/d6s1/000\nP3\n").unwrap();
    let o = run(&["eval", d, "-q", "--split", split.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("P1/d6s1/000, P3"), "{err}");
    // raptr's layout has no segments: --split there is an error.
    let synthetic = synth(&dir, "3");
    let o = run(&[
        "eval",
        synthetic.to_str().unwrap(),
        "-q",
        "--split",
        split.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no segments to split"));
}

#[test]
fn a_recording_day_without_statistics_is_an_error_unless_preprocess_replaces_them() {
    let dir = scratch("mmvr-day");
    let data = mmvr_dataset(&dir);
    // The same frame filed under day 12, which MMVR (and the bundled model) has no statistics for.
    std::fs::rename(data.join("P1/d5s2"), data.join("P1/d12s2")).unwrap();
    let d = data.to_str().unwrap();
    let o = run(&["eval", d, "-q"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("recording day 12"), "{err}");
    let pre = dir.join("pre.json");
    std::fs::write(
        &pre,
        r#"{"hor": {"log": true, "nan_fill": 17.0, "mean": 17.0, "std": 0.7},
            "ver": {"log": true, "nan_fill": 16.0, "mean": 16.0, "std": 0.4}}"#,
    )
    .unwrap();
    ok(&["eval", d, "-q", "--preprocess", pre.to_str().unwrap()]);
}

#[test]
fn labels_are_never_guessed() {
    let dir = scratch("mmvr-labels");
    let data = mmvr_dataset(&dir);
    let d = data.to_str().unwrap();
    let frame = data.join("P1/d5s2/000");
    for kind in ["bbox", "pose"] {
        let file = frame.join(format!("00383_{kind}.npz"));
        let kept = std::fs::read(&file).unwrap();
        std::fs::remove_file(&file).unwrap();
        let o = run(&["eval", d, "-q"]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(err.contains(&format!("00383_{kind}.npz: missing")), "{err}");
        let json = dir.join("r.json");
        ok(&["eval", d, "-q", "--skip-bad", "-o", json.to_str().unwrap()]);
        let r = report(&json);
        assert_eq!(r["report"]["frames"], 0, "the frame is not scored as empty");
        assert_eq!(r["failed"][0]["error"]["kind"], "unreadable");
        std::fs::write(&file, kept).unwrap();
    }
    // The table says which labels a dataset lacks instead of leaving bare dashes.
    let table = ok(&["eval", d, "-q", "--threshold", "0"]);
    assert!(table.contains("No 3D joint labels"), "{table}");
    let mut calib: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/fixtures/calib.json"),
        )
        .unwrap(),
    )
    .unwrap();
    let fields = calib.as_object_mut().unwrap();
    fields.remove("camera");
    fields.remove("radar_to_camera");
    let no_camera = dir.join("no-camera.json");
    std::fs::write(&no_camera, calib.to_string()).unwrap();
    let synthetic = dir.join("synthetic");
    let c = no_camera.to_str().unwrap();
    ok(&[
        "synth",
        "-n",
        "2",
        "-o",
        synthetic.to_str().unwrap(),
        "--calib",
        c,
    ]);
    let table = ok(&[
        "eval",
        synthetic.to_str().unwrap(),
        "-q",
        "--threshold",
        "0",
        "--calib",
        c,
    ]);
    assert!(table.contains("No 2D labels to score"), "{table}");
}

#[test]
fn saved_predictions_score_mmvr_again_without_the_model() {
    let dir = scratch("mmvr-predictions");
    let data = mmvr_dataset(&dir);
    let d = data.to_str().unwrap();
    let saved = dir.join("predictions.jsonl");
    let (first, again) = (dir.join("first.json"), dir.join("again.json"));
    let table = ok(&[
        "eval",
        d,
        "-q",
        "--threshold",
        "0",
        "--save-predictions",
        saved.to_str().unwrap(),
        "-o",
        first.to_str().unwrap(),
    ]);
    let text = std::fs::read_to_string(&saved).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 2, "a header and the one frame");
    let entry: serde_json::Value = serde_json::from_str(lines[1]).unwrap();
    assert_eq!(
        entry["file"], "P1/d5s2/000/00383_radar.npz",
        "named relative to the dataset"
    );
    assert_eq!(
        entry["poses"].as_array().unwrap().len(),
        10,
        "threshold 0: every query"
    );
    let rescored = ok(&[
        "eval",
        d,
        "-q",
        "--predictions",
        saved.to_str().unwrap(),
        "-o",
        again.to_str().unwrap(),
    ]);
    assert_eq!(rescored, table, "the same table from the saved predictions");
    assert_eq!(report(&first)["report"], report(&again)["report"]);
    // Without the model's config, MMVR labels cannot be read: a raptr-infer report of other
    // inputs is refused with the reason.
    let other = dir.join("other.jsonl");
    let entry = r#"{"file": "P1/d5s2/000/00383_radar.npz", "index": 0, "poses": []}"#;
    std::fs::write(&other, format!("{{\"header\": {{}}}}\n{entry}\n")).unwrap();
    let o = run(&["eval", d, "-q", "--predictions", other.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("no model config"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// `eval -o -` printed the report and then the table on standard output (`json.load`: "Extra
/// data"), and `--save-predictions -` mixed JSON lines with the table: when a machine-readable
/// output goes to standard output, the table goes to standard error.
#[test]
fn machine_readable_stdout_holds_nothing_else() {
    let dir = scratch("stdout-json");
    let data = synth(&dir, "3");
    let d = data.to_str().unwrap();
    let o = run(&["eval", d, "-q", "-o", "-"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).expect("one JSON document");
    assert!(report["report"].is_object());
    assert!(String::from_utf8_lossy(&o.stderr).contains("MPJPE"));
    let o = run(&["eval", d, "-q", "--save-predictions", "-"]);
    assert!(o.status.success());
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.lines().count() > 1);
    for line in stdout.lines() {
        serde_json::from_str::<serde_json::Value>(line).expect("every line JSON");
    }
    assert!(String::from_utf8_lossy(&o.stderr).contains("MPJPE"));
    // Without a machine-readable stdout the table stays there.
    let o = run(&["eval", d, "-q"]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("MPJPE"));
}

/// A dataset's identity was a hash of its sample names alone, so that every `synth -n N`
/// output had the same one: seed 4's predictions scored against seed 3's labels (MPJPE 164.5 cm
/// where 12.4 is right) and shards of the two merged. Now dataset.json records each sample's
/// SHA-256, the identity covers them, predictions carry the digest of their inputs, and each is
/// checked.
#[test]
fn datasets_of_equal_names_and_other_content_are_told_apart() {
    let dir = scratch("identity");
    let (s3, s4) = (synth(&dir, "3"), synth(&dir, "4"));
    let (d3, d4) = (s3.to_str().unwrap(), s4.to_str().unwrap());
    let path = |n: &str| dir.join(n).to_str().unwrap().to_string();
    let refused = |args: &[&str], want: &str| {
        let o = run(args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: expected {want:?} in {err}");
    };
    // An inference report of seed 4's samples, scored against seed 3's labels.
    let inputs: Vec<String> = (0..SAMPLES)
        .map(|i| s4.join(format!("{i:05}.npz")).display().to_string())
        .collect();
    let mut args: Vec<&str> = inputs.iter().map(String::as_str).collect();
    let s4_report = path("s4.json");
    args.extend(["-q", "-o", &s4_report]);
    ok(&args);
    ok(&["eval", d4, "-q", "--predictions", &s4_report]);
    refused(
        &["eval", d3, "-q", "--predictions", &s4_report],
        "predictions of another dataset",
    );
    // Saved predictions, whose header names their dataset.
    let saved = path("s4.jsonl");
    ok(&["eval", d4, "-q", "--save-predictions", &saved]);
    ok(&["eval", d4, "-q", "--predictions", &saved]);
    refused(
        &["eval", d3, "-q", "--predictions", &saved],
        "its header names another dataset",
    );
    // Shards of the two do not merge.
    ok(&["eval", d3, "-q", "--shard", "0/2", "-o", &path("a.json")]);
    ok(&["eval", d4, "-q", "--shard", "1/2", "-o", &path("b.json")]);
    refused(
        &["eval-merge", &path("a.json"), &path("b.json")],
        "another dataset",
    );
    // A sample that changed since synth wrote it is refused.
    std::fs::copy(s4.join("00001.npz"), s3.join("00001.npz")).unwrap();
    refused(
        &["eval", d3, "-q"],
        "is not the one the dataset was written with",
    );
}

/// A shard at --threshold 0.1 merged with shards at 0.5 (spurious 40 instead of 8): a report
/// records the settings that change its numbers, and a merge refuses a mismatch, naming it.
#[test]
fn shards_of_other_settings_do_not_merge() {
    let dir = scratch("settings");
    let data = synth(&dir, "6");
    let d = data.to_str().unwrap();
    let path = |n: &str| dir.join(n).to_str().unwrap().to_string();
    ok(&[
        "eval",
        d,
        "-q",
        "--shard",
        "0/2",
        "--threshold",
        "0.1",
        "-o",
        &path("a.json"),
    ]);
    ok(&["eval", d, "-q", "--shard", "1/2", "-o", &path("b.json")]);
    let o = run(&["eval-merge", &path("a.json"), &path("b.json")]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("threshold differs: Some(0.5) here, Some(0.1)"),
        "{err}"
    );
    ok(&[
        "eval",
        d,
        "-q",
        "--shard",
        "0/2",
        "--max-people",
        "1",
        "-o",
        &path("c.json"),
    ]);
    let o = run(&["eval-merge", &path("c.json"), &path("b.json")]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("max_people differs"));
    // The kernel path and the batch size change nothing beyond rounding: those merge.
    ok(&[
        "eval",
        d,
        "-q",
        "--shard",
        "0/2",
        "--batch-size",
        "1",
        "-o",
        &path("d.json"),
    ]);
    ok(&["eval-merge", &path("d.json"), &path("b.json")]);
}
