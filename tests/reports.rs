//! The report formats: every writer's output validates against its schema (`schema/`) and
//! reads back through the library's types unchanged; f32 values print shortest; the library's
//! evaluation gives the CLI's report, shards merge to the whole, a callback cancels.

mod common;

use std::ops::ControlFlow;
use std::path::Path;
use std::sync::Arc;

use common::{run, run_ok as ok, scratch};
use raptr::eval::{
    evaluate, EvalDataset, EvalOptions, EvalReport, PredictionsHeader, Predictor, Shard,
};
use raptr::report::{read_report, ReportHeader, StreamLine, WeightsInfo};
use raptr::{Estimator, InferOptions, LoadOptions, Pose, PoseStream};
use serde_json::Value;

/// The schemas by `$id`, each registered so that they refer to one another.
fn validator(name: &str) -> jsonschema::Validator {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("schema");
    let load = |f: &str| -> Value {
        serde_json::from_str(&std::fs::read_to_string(dir.join(f)).unwrap()).unwrap()
    };
    let mut options = jsonschema::options();
    for f in [
        "poses.schema.json",
        "eval-report.schema.json",
        "predictions.schema.json",
        "stream-line.schema.json",
    ] {
        let schema = load(f);
        let id = schema["$id"].as_str().unwrap().to_string();
        options = options.with_resource(id, jsonschema::Resource::from_contents(schema).unwrap());
    }
    options.build(&load(name)).expect("a valid schema")
}

/// Fails with every violation of `value` against `validator`.
fn assert_valid(validator: &jsonschema::Validator, value: &Value, what: &str) {
    let errors: Vec<String> = validator
        .iter_errors(value)
        .map(|e| format!("{} at {}", e, e.instance_path))
        .collect();
    assert!(errors.is_empty(), "{what}: {errors:?}");
}

/// A serialisable value as its JSON text reads back (a `Value` built directly would widen
/// an f32 to f64).
fn json(v: &impl serde::Serialize) -> Value {
    serde_json::from_str(&serde_json::to_string(v).unwrap()).unwrap()
}

/// Every number that follows `"score":` in `text` is the shortest text of its f32: what a
/// widening to f64 (`0.7300000190734863` for 0.73) would break.
fn assert_scores_shortest(text: &str) {
    let mut checked = 0;
    for part in text.split("\"score\":").skip(1) {
        let number: String = part
            .trim_start()
            .chars()
            .take_while(|c| c.is_ascii_digit() || matches!(c, '.' | 'e' | 'E' | '-' | '+'))
            .collect();
        let value: f32 = number.parse().unwrap();
        assert_eq!(
            number,
            value.to_string(),
            "a score printed wider than its f32"
        );
        checked += 1;
    }
    assert!(checked > 0, "no scores in {text}");
}

/// A synthetic dataset of `n` scenes.
fn synth(dir: &Path, n: usize) -> String {
    let data = dir.join("synth");
    let o = run(&["synth", "-n", &n.to_string(), "-o", data.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    data.to_str().unwrap().to_string()
}

#[test]
fn every_writer_validates_against_its_schema_and_reads_back_equal() {
    let dir = scratch("reports", "writers");
    let data = synth(&dir, 5);
    let path = |f: &str| dir.join(f).to_str().unwrap().to_string();
    // The evaluation report and the saved predictions.
    let (report, saved) = (path("eval.json"), path("saved.jsonl"));
    ok(&[
        "eval",
        &data,
        "-q",
        "--threshold",
        "0.1",
        "-o",
        &report,
        "--save-predictions",
        &saved,
    ]);
    let value: Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_valid(&validator("eval-report.schema.json"), &value, "eval -o");
    let typed: EvalReport = serde_json::from_value(value.clone()).unwrap();
    assert_eq!(json(&typed), value, "the eval report reads back equal");
    // eval-merge -o writes the same format.
    let merged = path("merged.json");
    ok(&["eval-merge", &report, "-o", &merged]);
    let value: Value = serde_json::from_str(&std::fs::read_to_string(&merged).unwrap()).unwrap();
    assert_valid(
        &validator("eval-report.schema.json"),
        &value,
        "eval-merge -o",
    );
    let typed: EvalReport = serde_json::from_value(value.clone()).unwrap();
    assert_eq!(json(&typed), value, "the merged report reads back equal");
    let text = std::fs::read_to_string(&saved).unwrap();
    let lines = validator("predictions.schema.json");
    for (n, line) in text.lines().enumerate() {
        assert_valid(
            &lines,
            &serde_json::from_str(line).unwrap(),
            &format!("line {n}"),
        );
    }
    assert_scores_shortest(&text);
    let read = read_report::<PredictionsHeader, Pose>(&text).unwrap();
    let first: Value = serde_json::from_str(text.lines().next().unwrap()).unwrap();
    assert_eq!(json(&read.header), first["header"]);
    assert_eq!(read.samples.len(), 5);
    for (entry, line) in read.samples.iter().zip(text.lines().skip(1)) {
        assert_eq!(json(entry), serde_json::from_str::<Value>(line).unwrap());
    }
    // The inference report, as JSON and as JSON lines.
    let input = format!("{data}/00001.npz");
    let poses = validator("poses.schema.json");
    let doc = ok(&[&input, "-o", "-", "--threshold", "0.1", "-q"]);
    let value: Value = serde_json::from_str(&doc).unwrap();
    assert_valid(&poses, &value, "the JSON report");
    assert_scores_shortest(&doc);
    let read = read_report::<ReportHeader, Pose>(&doc).unwrap();
    let mut back = json(&read.header);
    back["samples"] = json(&read.samples);
    back["summary"] = json(&read.summary.unwrap());
    assert_eq!(back, value, "the JSON report reads back equal");
    let lines = ok(&[&input, "-o", "-", "--format", "jsonl", "--threshold", "0.1"]);
    let read_lines = read_report::<ReportHeader, Pose>(&lines).unwrap();
    assert_eq!(read_lines, read, "JSON lines read as the JSON document");
    // Stream lines, from the library (as the C ABI's result JSON) and from the binary.
    let stream_line = validator("stream-line.schema.json");
    let estimator = Arc::new(Estimator::bundled(&LoadOptions::default()).unwrap());
    let options = InferOptions::builder().threshold(0.1).build().unwrap();
    let mut stream = PoseStream::new(estimator, options).unwrap();
    let maps = raptr::input::read_npz(&input, stream.config()).unwrap();
    for k in 0..stream.config().num_frames {
        let (h, v) = (
            maps.hor.slice(ndarray::s![0, k, .., ..]),
            maps.ver.slice(ndarray::s![0, k, .., ..]),
        );
        let window = stream.push(k as u64, h, v).unwrap();
        let line = window.line();
        let text = line.to_json();
        assert_valid(
            &stream_line,
            &serde_json::from_str(&text).unwrap(),
            "a stream line",
        );
        assert_eq!(serde_json::from_str::<StreamLine>(&text).unwrap(), line);
    }
    let out = binary_stream(&maps);
    for text in out.lines() {
        let value: Value = serde_json::from_str(text).unwrap();
        assert_valid(&stream_line, &value, "raptr-infer stream");
        let line: StreamLine = serde_json::from_value(value.clone()).unwrap();
        assert_eq!(json(&line), value);
    }
    assert_scores_shortest(&out);
}

/// What `raptr-infer stream --every-frame` (bundled model) prints for the frames of `maps`.
fn binary_stream(maps: &raptr::input::Heatmaps) -> String {
    use std::io::Write;
    let mut bytes = Vec::new();
    let (_, t, d, w) = maps.hor.dim();
    let h = maps.ver.dim().3;
    for k in 0..t {
        bytes.extend(b"RPF1");
        bytes.extend((k as u64).to_le_bytes());
        bytes.extend((1000 * k as u64).to_le_bytes());
        for n in [d, w, d, h] {
            bytes.extend((n as u32).to_le_bytes());
        }
        let frames = [
            maps.hor.slice(ndarray::s![0, k, .., ..]),
            maps.ver.slice(ndarray::s![0, k, .., ..]),
        ];
        for x in frames.iter().flat_map(|f| f.iter()) {
            bytes.extend(x.to_le_bytes());
        }
    }
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_raptr-infer"))
        .args(["stream", "--every-frame", "--threshold", "0.1", "-q"])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    child.stdin.take().unwrap().write_all(&bytes).unwrap();
    let o = child.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout).unwrap()
}

/// The bundled model and its defaults, as `raptr-infer eval` runs them.
fn bundled() -> (Estimator, InferOptions) {
    let estimator = Estimator::bundled(&LoadOptions::default()).unwrap();
    (estimator, InferOptions::default())
}

/// `estimator` with `options` as an evaluation's predictor.
fn model<'a>(estimator: &'a Estimator, options: &'a InferOptions) -> Predictor<'a> {
    Predictor::Model {
        estimator,
        options,
        weights: WeightsInfo::bundled(),
    }
}

#[test]
fn the_library_gives_the_cli_report_and_its_shards_merge_to_the_whole() {
    let dir = scratch("reports", "library");
    let data = synth(&dir, 7);
    let report = dir.join("cli.json");
    ok(&["eval", &data, "-q", "-o", report.to_str().unwrap()]);
    let cli: EvalReport = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    let dataset = EvalDataset::open(Path::new(&data), None).unwrap();
    let (estimator, options) = bundled();
    let predictor = model(&estimator, &options);
    let whole = evaluate(&dataset, &predictor, &EvalOptions::default(), None, None).unwrap();
    // As written: the per-person matches kept for plots are not part of the report.
    assert_eq!(
        json(&whole),
        json(&cli),
        "the library's report is the CLI's"
    );
    // Three shards at another batch size, merged out of order.
    let shard = |i| {
        let options = EvalOptions {
            shard: Shard::new(i, 3).unwrap(),
            batch_size: 2,
            ..EvalOptions::default()
        };
        let report = evaluate(&dataset, &predictor, &options, None, None).unwrap();
        (format!("shard {i}"), report)
    };
    let parts = vec![shard(2), shard(0), shard(1)];
    assert!(EvalReport::merge(parts[..2].to_vec(), false).is_err());
    let merged = EvalReport::merge(parts, false).unwrap();
    let (a, b) = (&merged.report, &whole.report);
    assert_eq!(
        (a.frames, a.labelled, a.predicted, a.matched, a.mpjpe.count),
        (b.frames, b.labelled, b.predicted, b.matched, b.mpjpe.count)
    );
    let close = |x: f64, y: f64| (x - y).abs() <= 1e-12 * y.abs().max(1e-300);
    assert!(
        close(a.mpjpe.sum, b.mpjpe.sum),
        "{} vs {}",
        a.mpjpe.sum,
        b.mpjpe.sum
    );
    for (x, y) in a.per_joint.iter().zip(&b.per_joint) {
        assert_eq!(x.count, y.count);
        assert!(close(x.sum, y.sum));
    }
    assert_eq!(merged.table().unwrap(), whole.table().unwrap());
    // A shard of another threshold does not merge.
    let other = InferOptions::builder().threshold(0.1).build().unwrap();
    let predictor = model(&estimator, &other);
    let options = EvalOptions {
        shard: Shard::new(1, 3).unwrap(),
        ..EvalOptions::default()
    };
    let odd = evaluate(&dataset, &predictor, &options, None, None).unwrap();
    let err = EvalReport::merge(vec![shard(0), ("odd".into(), odd), shard(2)], false)
        .unwrap_err()
        .to_string();
    assert!(err.contains("threshold differs"), "{err}");
}

#[test]
fn a_progress_callback_sees_every_batch_and_can_cancel() {
    let dir = scratch("reports", "cancel");
    let data = synth(&dir, 5);
    let dataset = EvalDataset::open(Path::new(&data), None).unwrap();
    let (estimator, options) = bundled();
    let predictor = model(&estimator, &options);
    let batches = EvalOptions {
        batch_size: 2,
        ..EvalOptions::default()
    };
    let mut seen = Vec::new();
    let mut count = |p: raptr::eval::Progress| {
        seen.push((p.done, p.total));
        ControlFlow::Continue(())
    };
    evaluate(&dataset, &predictor, &batches, None, Some(&mut count)).unwrap();
    assert_eq!(seen, [(2, 5), (4, 5), (5, 5)]);
    let mut calls = 0;
    let mut stop = |_: raptr::eval::Progress| {
        calls += 1;
        ControlFlow::Break(())
    };
    let err = evaluate(&dataset, &predictor, &batches, None, Some(&mut stop)).unwrap_err();
    assert!(matches!(err, raptr::Error::Cancelled), "{err}");
    assert_eq!(calls, 1, "cancelled after the first batch");
}
