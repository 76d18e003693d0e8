//! The `raptr-infer` binary: the bundled sample, every bad input, formats and the schema.

mod common;

use std::path::{Path, PathBuf};
use std::process::Output;

use common::run;
use npyz::WriterBuilder;

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

fn tiny_weights() -> String {
    repo("weights/fixtures/tiny/model.safetensors")
        .display()
        .to_string()
}

fn scratch(test: &str) -> PathBuf {
    common::scratch("cli", test)
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Array contents of a test input.
enum Data {
    F32(Vec<f32>),
    F64(Vec<f64>),
    F16(Vec<half::f16>),
    I32(Vec<i32>),
}

fn write_npz(path: &Path, arrays: &[(&str, &[u64], Data)], compressed: bool) {
    let method = if compressed {
        zip::CompressionMethod::Deflated
    } else {
        zip::CompressionMethod::Stored
    };
    let mut npz = npyz::npz::NpzWriter::create(path).unwrap();
    for (name, shape, data) in arrays {
        match data {
            Data::F32(v) => put(&mut npz, name, shape, v, method),
            Data::F64(v) => put(&mut npz, name, shape, v, method),
            Data::F16(v) => put(&mut npz, name, shape, v, method),
            Data::I32(v) => put(&mut npz, name, shape, v, method),
        }
    }
}

fn put<T: npyz::AutoSerialize + Copy>(
    npz: &mut npyz::npz::NpzWriter<std::io::BufWriter<std::fs::File>>,
    name: &str,
    shape: &[u64],
    data: &[T],
    method: zip::CompressionMethod,
) {
    let opts = zip::write::FileOptions::default().compression_method(method);
    let mut w = npz
        .array::<T>(name, opts)
        .unwrap()
        .default_dtype()
        .shape(shape)
        .begin_nd()
        .unwrap();
    w.extend(data.iter().copied()).unwrap();
    w.finish().unwrap();
}

/// Deterministic values in [-2, 2) for `n` elements.
fn values(n: usize, seed: u32) -> Vec<f32> {
    (0..n)
        .map(|i| {
            (((i as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 8) % 4000) as f32 / 1000.0
                - 2.0
        })
        .collect()
}

/// A valid input for the tiny model: `batch` samples ([T, D, L] when `batch` is None).
fn tiny_input(path: &Path, batch: Option<u64>) {
    let (hor, ver): (Vec<u64>, Vec<u64>) = match batch {
        Some(b) => (vec![b, 4, 32, 48], vec![b, 4, 32, 40]),
        None => (vec![4, 32, 48], vec![4, 32, 40]),
    };
    let n = |s: &[u64]| s.iter().product::<u64>() as usize;
    write_npz(
        path,
        &[
            ("hor", &hor, Data::F32(values(n(&hor), 1))),
            ("ver", &ver, Data::F32(values(n(&ver), 2))),
        ],
        true,
    );
}

/// Runs the tiny model on `input` at threshold 0, with `extra` flags, and returns the JSON
/// report it prints.
fn every_query_to_stdout(input: &Path, extra: &[&str]) -> String {
    let w = tiny_weights();
    let args = [
        input.to_str().unwrap(),
        "--weights",
        &w,
        "--threshold",
        "0",
        "-o",
        "-",
    ];
    let o = run(&[&args[..], extra].concat());
    assert!(o.status.success(), "{extra:?}: {}", stderr(&o));
    String::from_utf8(o.stdout).unwrap()
}

fn validate_schema(json: &serde_json::Value) {
    let schema: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(repo("schema/poses.schema.json")).unwrap())
            .unwrap();
    let validator = jsonschema::validator_for(&schema).expect("a valid schema");
    let errors: Vec<String> = validator
        .iter_errors(json)
        .map(|e| format!("{e} at {}", e.instance_path))
        .collect();
    assert!(errors.is_empty(), "schema violations: {errors:?}");
}

fn assert_no_files(dir: &Path) {
    let left: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert!(
        left.iter().all(|n| n.to_string_lossy().ends_with(".npz")),
        "left behind: {left:?}"
    );
}

#[test]
fn bundled_sample_runs_with_defaults() {
    let dir = scratch("bundled");
    let out = dir.join("poses.json");
    let o = run(&[
        repo("weights/bundled/sample-mmvr-00383.npz")
            .to_str()
            .unwrap(),
        "-o",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    validate_schema(&json);
    assert_eq!(json["weights"]["path"], "<bundled demo model>");
    let samples = json["samples"].as_array().unwrap();
    assert_eq!(samples.len(), 1);
    // The real MMVR frame holds NaN; none reaches the output.
    assert!(!std::fs::read_to_string(&out).unwrap().contains("NaN"));
    for pose in samples[0]["poses"].as_array().unwrap() {
        assert!(pose["score"].as_f64().unwrap() >= 0.5);
        assert_eq!(pose["joints"].as_array().unwrap().len(), 17);
        assert_eq!(pose["joints"][0]["name"], "nose");
    }
}

#[test]
fn dtypes_layouts_and_batches_agree() {
    let dir = scratch("dtypes");
    let shapes: [&[u64]; 2] = [&[2, 4, 32, 48], &[2, 4, 32, 40]];
    let hor = values(2 * 4 * 32 * 48, 1);
    let ver = values(2 * 4 * 32 * 40, 2);
    let cases = [
        (
            "f32-deflate.npz",
            Data::F32(hor.clone()),
            Data::F32(ver.clone()),
            true,
        ),
        (
            "f64-stored.npz",
            Data::F64(hor.iter().map(|&x| x as f64).collect()),
            Data::F64(ver.iter().map(|&x| x as f64).collect()),
            false,
        ),
    ];
    let mut outputs = Vec::new();
    for (name, h, v, compressed) in cases {
        let input = dir.join(name);
        write_npz(
            &input,
            &[("hor", shapes[0], h), ("ver", shapes[1], v)],
            compressed,
        );
        let out = dir.join(format!("{name}.json"));
        let o = run(&[
            input.to_str().unwrap(),
            "--weights",
            &tiny_weights(),
            "--threshold",
            "0",
            "-o",
            out.to_str().unwrap(),
            "--batch-size",
            "1",
        ]);
        assert!(o.status.success(), "{name}: {}", stderr(&o));
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        validate_schema(&json);
        outputs.push(
            json["samples"]
                .as_array()
                .unwrap()
                .iter()
                .map(|s| s["poses"].clone())
                .collect::<Vec<_>>(),
        );
    }
    assert_eq!(
        outputs[0], outputs[1],
        "f32 and f64 inputs of the same values differ"
    );
    assert_eq!(outputs[0].len(), 2);
    // f16 input: a rounded copy; it runs and gives every query at threshold 0.
    let input = dir.join("f16.npz");
    let h16: Vec<half::f16> = hor.iter().map(|&x| half::f16::from_f32(x)).collect();
    let v16: Vec<half::f16> = ver.iter().map(|&x| half::f16::from_f32(x)).collect();
    write_npz(
        &input,
        &[
            ("hm_hori", shapes[0], Data::F16(h16)),
            ("hm_vert", shapes[1], Data::F16(v16)),
        ],
        true,
    );
    let json: serde_json::Value =
        serde_json::from_str(&every_query_to_stdout(&input, &[])).unwrap();
    assert_eq!(json["samples"][1]["poses"].as_array().unwrap().len(), 4);
}

#[test]
fn several_files_formats_and_limits() {
    let dir = scratch("formats");
    let a = dir.join("a.npz");
    let b = dir.join("b.npz");
    tiny_input(&a, None);
    tiny_input(&b, Some(3));
    let common = [
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        "--weights",
        &tiny_weights(),
        "--threshold",
        "0",
    ];
    let o = run(&[
        &common[..],
        &[
            "--max-people",
            "2",
            "--initial-poses",
            "--threads",
            "1",
            "-o",
            "-",
        ],
    ]
    .concat());
    assert!(o.status.success(), "{}", stderr(&o));
    let json: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    validate_schema(&json);
    let samples = json["samples"].as_array().unwrap();
    assert_eq!(samples.len(), 4, "1 sample in a.npz, 3 in b.npz");
    for s in samples {
        let poses = s["poses"].as_array().unwrap();
        assert_eq!(poses.len(), 2);
        assert!(
            poses[0]["score"].as_f64() >= poses[1]["score"].as_f64(),
            "sorted by score"
        );
        assert!(poses[0]["initial_joints"].is_array());
    }
    let o = run(&[&common[..], &["--format", "jsonl", "-o", "-"]].concat());
    let text = String::from_utf8(o.stdout).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 6, "a header line, 4 samples and the summary");
    // The header's numbers print as in the JSON report (f32 0.1 stays 0.1).
    let w = tiny_weights();
    let args = [
        common[0],
        "--weights",
        &w,
        "--threshold",
        "0.1",
        "--format",
        "jsonl",
        "-o",
        "-",
    ];
    let header = String::from_utf8(run(&args).stdout).unwrap();
    let header = header.lines().next().unwrap();
    assert!(header.contains("\"threshold\":0.1,"), "{header}");
    assert!(!header.contains("0.10000000149"), "{header}");
    assert_eq!(
        serde_json::from_str::<serde_json::Value>(lines[5]).unwrap(),
        serde_json::json!({"summary": {"samples": 4, "failed": 0}})
    );
    assert!(
        serde_json::from_str::<serde_json::Value>(lines[0]).unwrap()["header"]["weights"]
            .is_object()
    );
    let o = run(&[&common[..], &["--format", "csv", "-o", "-"]].concat());
    let text = String::from_utf8(o.stdout).unwrap();
    assert!(text.starts_with("file,index,pose,query,score,stage,joint,world_x"));
    assert_eq!(
        text.lines().count(),
        1 + 4 * 4 * 5,
        "header + samples x queries x joints"
    );
}

/// An input of two samples for the tiny model whose second one has a horizontal view of NaN.
fn input_with_a_nan_sample(path: &Path) {
    let (hor_size, ver_size) = (4 * 32 * 48, 4 * 32 * 40);
    let mut hor = values(2 * hor_size, 1);
    hor[hor_size..].fill(f32::NAN);
    write_npz(
        path,
        &[
            ("hor", &[2, 4, 32, 48], Data::F32(hor)),
            ("ver", &[2, 4, 32, 40], Data::F32(values(2 * ver_size, 2))),
        ],
        true,
    );
}

#[test]
fn a_failed_sample_stops_the_run_or_with_skip_bad_is_an_entry_with_its_error() {
    let dir = scratch("failed-sample");
    let input = dir.join("two.npz");
    input_with_a_nan_sample(&input);
    assert_bad(
        &dir,
        &input,
        2,
        &["two.npz sample 1", "horizontal view", "100.0%"],
    );
    let i = input.to_str().unwrap();
    let skip = |extra: &[&str]| {
        let w = tiny_weights();
        let args = [
            i,
            "--weights",
            &w,
            "--threshold",
            "0",
            "--skip-bad",
            "-o",
            "-",
        ];
        let o = run(&[&args[..], extra].concat());
        assert!(o.status.success(), "{extra:?}: {}", stderr(&o));
        assert!(stderr(&o).contains("1 sample failed;"), "{}", stderr(&o));
        String::from_utf8(o.stdout).unwrap()
    };
    let json: serde_json::Value = serde_json::from_str(&skip(&[])).unwrap();
    validate_schema(&json);
    let samples = json["samples"].as_array().unwrap();
    assert_eq!(samples[0]["poses"].as_array().unwrap().len(), 4);
    assert!(samples[0].get("error").is_none());
    assert!(
        samples[1].get("poses").is_none(),
        "an error, not an empty list"
    );
    assert_eq!(samples[1]["index"], 1);
    assert_eq!(samples[1]["error"]["kind"], "non_finite_input");
    let message = samples[1]["error"]["message"].as_str().unwrap();
    assert!(message.contains("horizontal view"), "{message}");
    assert_eq!(
        json["summary"],
        serde_json::json!({"samples": 2, "failed": 1})
    );

    let jsonl = skip(&["--format", "jsonl"]);
    let lines: Vec<serde_json::Value> = jsonl
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 4, "header, 2 samples, summary");
    assert_eq!(lines[2]["error"]["kind"], "non_finite_input");
    assert_eq!(lines[3]["summary"]["failed"], 1);

    let csv = skip(&["--format", "csv", "--initial-poses"]);
    let rows: Vec<Vec<&str>> = csv.lines().map(|l| l.split(',').collect()).collect();
    let columns = rows[0].len();
    assert_eq!(columns, 20, "{:?}", rows[0]);
    assert!(
        rows.iter().all(|r| r.len() == columns),
        "every row has every column"
    );
    let (good, failed): (Vec<_>, Vec<_>) = rows[1..].iter().partition(|r| r[1] == "0");
    assert_eq!(
        good.len(),
        4 * 5 * 2,
        "queries x joints x (refined, initial)"
    );
    let stage = rows[0].iter().position(|c| *c == "stage").unwrap();
    assert_eq!(good.iter().filter(|r| r[stage] == "initial").count(), 4 * 5);
    let query = rows[0].iter().position(|c| *c == "query").unwrap();
    assert!(good.iter().all(|r| r[query].parse::<usize>().unwrap() < 4));
    let norm = rows[0].iter().position(|c| *c == "normalized_x").unwrap();
    assert!(good.iter().all(|r| r[norm].parse::<f64>().is_ok()));
    assert_eq!(failed.len(), 1);
    assert_eq!(failed[0][columns - 2], "non_finite_input");
    assert!(failed[0][columns - 1].contains("horizontal view"));

    // With every value allowed to be non-finite, the NaN view becomes the fill and runs.
    let json: serde_json::Value =
        serde_json::from_str(&every_query_to_stdout(&input, &["--max-non-finite", "1"])).unwrap();
    assert_eq!(json["summary"]["failed"], 0);
}

/// Runs a bad input and checks the exit code, the message, and that no output is left.
fn assert_bad(dir: &Path, input: &Path, code: i32, wants: &[&str]) {
    let out = dir.join("poses.json");
    let o = run(&[
        input.to_str().unwrap(),
        "--weights",
        &tiny_weights(),
        "-o",
        out.to_str().unwrap(),
    ]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(code), "{err}");
    for w in wants {
        assert!(err.contains(w), "expected {w:?} in: {err}");
    }
    assert!(!err.contains("panicked"), "{err}");
    assert!(!out.exists(), "a failed run left {}", out.display());
    assert_no_files(dir);
}

#[test]
fn bad_inputs_name_the_file_the_key_and_the_expectation() {
    let dir = scratch("bad");
    let missing_key = dir.join("missing-key.npz");
    write_npz(
        &missing_key,
        &[("hor", &[4, 32, 48], Data::F32(values(4 * 32 * 48, 1)))],
        true,
    );
    assert_bad(
        &dir,
        &missing_key,
        2,
        &[
            "missing-key.npz",
            "expected `hor` and `ver`",
            "found [\"hor\"]",
        ],
    );

    let wrong_shape = dir.join("wrong-shape.npz");
    write_npz(
        &wrong_shape,
        &[
            ("hor", &[4, 32, 47], Data::F32(values(4 * 32 * 47, 1))),
            ("ver", &[4, 32, 40], Data::F32(values(4 * 32 * 40, 2))),
        ],
        true,
    );
    assert_bad(
        &dir,
        &wrong_shape,
        2,
        &[
            "wrong-shape.npz",
            "key `hor` has shape [4, 32, 47]",
            "expected [4, 32, 48] or [B, 4, 32, 48]",
        ],
    );

    let wrong_dtype = dir.join("wrong-dtype.npz");
    write_npz(
        &wrong_dtype,
        &[
            ("hor", &[4, 32, 48], Data::I32(vec![1; 4 * 32 * 48])),
            ("ver", &[4, 32, 40], Data::F32(values(4 * 32 * 40, 2))),
        ],
        true,
    );
    assert_bad(
        &dir,
        &wrong_dtype,
        2,
        &[
            "wrong-dtype.npz",
            "key `hor` has dtype",
            "expected f32, f64 or f16",
        ],
    );

    let good = dir.join("good.npz");
    tiny_input(&good, None);
    let bytes = std::fs::read(&good).unwrap();
    let truncated = dir.join("truncated.npz");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    assert_bad(&dir, &truncated, 2, &["truncated.npz"]);
    std::fs::remove_file(&good).unwrap();

    let not_zip = dir.join("not-zip.npz");
    std::fs::write(&not_zip, b"hello, this is text").unwrap();
    assert_bad(&dir, &not_zip, 2, &["not-zip.npz", "not a readable .npz"]);

    let absent = dir.join("absent.npz");
    assert_bad(&dir, &absent, 2, &["absent.npz", "No such file"]);
}

/// An .npz whose `hor` header claims `shape` but holds 16 bytes of data.
fn hostile_npz(path: &Path, shape: &str) {
    use std::io::Write;
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut npy = b"\x93NUMPY\x01\x00".to_vec();
    npy.extend((header.len() as u16).to_le_bytes());
    npy.extend(header.as_bytes());
    npy.extend([0u8; 16]);
    let mut zip = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    for name in ["hor.npy", "ver.npy"] {
        zip.start_file(name, zip::write::FileOptions::default())
            .unwrap();
        zip.write_all(&npy).unwrap();
    }
    zip.finish().unwrap();
}

#[test]
fn hostile_headers_are_refused_without_allocating() {
    let dir = scratch("hostile");
    let huge = dir.join("huge.npz");
    hostile_npz(&huge, "(1000000000, 4, 32, 48)");
    assert_bad(
        &dir,
        &huge,
        2,
        &["huge.npz", "key `hor` claims", "the archive holds"],
    );
    let overflow = dir.join("overflow.npz");
    hostile_npz(&overflow, "(18446744073709551615, 4, 32, 48)");
    assert_bad(&dir, &overflow, 2, &["overflow.npz"]);
}

#[test]
fn a_bad_file_among_good_ones_leaves_no_output() {
    let dir = scratch("partial");
    let good = dir.join("good.npz");
    tiny_input(&good, Some(2));
    let bad = dir.join("bad.npz");
    std::fs::write(&bad, b"PK\x03\x04garbage").unwrap();
    let out = dir.join("poses.json");
    let o = run(&[
        good.to_str().unwrap(),
        bad.to_str().unwrap(),
        "--weights",
        &tiny_weights(),
        "-o",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("bad.npz"));
    assert!(!out.exists());
    assert_no_files(&dir);
}

#[test]
fn nan_and_inf_never_reach_the_output() {
    let dir = scratch("nan");
    let input = dir.join("nan.npz");
    let mut hor = values(4 * 32 * 48, 1);
    let mut ver = values(4 * 32 * 40, 2);
    hor.iter_mut().step_by(3).for_each(|x| *x = f32::NAN);
    ver.iter_mut().step_by(5).for_each(|x| *x = f32::INFINITY);
    ver[7] = f32::NEG_INFINITY;
    write_npz(
        &input,
        &[
            ("hor", &[4, 32, 48], Data::F32(hor)),
            ("ver", &[4, 32, 40], Data::F32(ver)),
        ],
        true,
    );
    let text = every_query_to_stdout(&input, &[]);
    let json: serde_json::Value = serde_json::from_str(&text).expect("valid JSON has no NaN");
    let poses = json["samples"][0]["poses"].as_array().unwrap();
    assert_eq!(poses.len(), 4);
    for joint in poses.iter().flat_map(|p| p["joints"].as_array().unwrap()) {
        assert!(
            joint["world"]
                .as_array()
                .unwrap()
                .iter()
                .all(|v| v.as_f64().is_some_and(f64::is_finite)),
            "{joint}"
        );
    }
}

#[test]
fn huge_values_are_an_error_not_nan_in_the_output() {
    let dir = scratch("huge");
    let input = dir.join("huge.npz");
    // Varied (a constant frame is a dropped one, refused before the model runs).
    let hor: Vec<f32> = (0..4 * 32 * 48)
        .map(|n| 3.0e38 - 1.0e36 * (n % 7) as f32)
        .collect();
    let ver = values(4 * 32 * 40, 2);
    write_npz(
        &input,
        &[
            ("hor", &[4, 32, 48], Data::F32(hor)),
            ("ver", &[4, 32, 40], Data::F32(ver)),
        ],
        true,
    );
    assert_bad(
        &dir,
        &input,
        2,
        &["huge.npz sample 0", "output is not finite"],
    );
}

#[test]
fn bad_usage_and_bad_model_files_exit_2() {
    let dir = scratch("usage");
    let input = dir.join("in.npz");
    tiny_input(&input, None);
    let out = dir.join("o.json");
    let i = input.to_str().unwrap();
    let o = out.to_str().unwrap();
    let w = tiny_weights();
    let zero_std = dir.join("zero-std.json").display().to_string();
    std::fs::write(
        &zero_std,
        r#"{"hor": {"log": false, "nan_fill": 0, "mean": 0, "std": 0},
            "ver": {"log": false, "nan_fill": 0, "mean": 0, "std": 1}}"#,
    )
    .unwrap();
    let zero_std_message = format!("--preprocess {zero_std}: config: `preprocess.hor`");
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec![i, "-o", o, "--weights", &w, "--threshold", "1.5"],
            "--threshold 1.5",
        ),
        (
            vec![i, "-o", o, "--weights", &w, "--threshold", "-0.1"],
            "--threshold -0.1 must be within [0, 1]",
        ),
        (
            vec![i, "-o", o, "--weights", &w, "--max-non-finite", "-0.1"],
            "--max-non-finite -0.1 must be within [0, 1]",
        ),
        (
            vec![i, "-o", o, "--weights", &w, "--max-non-finite", "NaN"],
            "--max-non-finite NaN must be within [0, 1]",
        ),
        (
            vec![i, "-o", o, "--weights", &w, "--preprocess", &zero_std],
            &zero_std_message,
        ),
        (
            vec![i, "-o", o, "--weights", &w, "--batch-size", "0"],
            "--batch-size",
        ),
        (vec![i, "-o", o, "--no-such-flag"], "--no-such-flag"),
        (vec![i, "--weights", &w], "--output"),
        (
            vec![i, "-o", o, "--weights", "/nonexistent/model.safetensors"],
            "/nonexistent/model.safetensors",
        ),
        (vec![i, "-o", o, "--weights", i], "not a safetensors file"),
        (
            vec![i, "-o", o, "--weights", &w, "--calib", i],
            "calibration",
        ),
        // The bundled model expects 256 x 128 maps: the tiny input does not fit it.
        (vec![i, "-o", o], "expected [4, 256, 128]"),
        (
            vec![i, "-o", "/nonexistent-dir/o.json", "--weights", &w],
            "/nonexistent-dir",
        ),
    ];
    for (args, want) in cases {
        let r = run(&args);
        let err = stderr(&r);
        assert_eq!(r.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: expected {want:?} in {err}");
        assert!(!out.exists());
    }
    assert!(run(&["--help"]).status.success());
    rough_messages(&dir, i, o, &w);
    // Each cause once: the message of an I/O error already quotes what the system said.
    for args in [
        vec!["/nonexistent/in.npz", "-o", o],
        vec!["eval", "/nonexistent/dataset"],
        vec!["eval-merge", "/nonexistent/report.json"],
    ] {
        let err = stderr(&run(&args));
        assert_eq!(err.matches("No such file or directory").count(), 1, "{err}");
    }
}

/// Every joint of every query (threshold 0) of one run, in world metres.
fn world_joints(report: &serde_json::Value) -> Vec<f64> {
    report["samples"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|s| s["poses"].as_array().unwrap())
        .flat_map(|p| p["joints"].as_array().unwrap())
        .flat_map(|j| {
            j["world"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
        })
        .collect()
}

#[cfg(feature = "onnx")]
#[test]
fn onnx_weights_agree_with_safetensors() {
    let dir = scratch("onnx");
    let input = dir.join("micro.npz");
    let (hor, ver) = (vec![2, 2, 32, 40], vec![2, 2, 32, 36]);
    let n = |s: &[u64]| s.iter().product::<u64>() as usize;
    write_npz(
        &input,
        &[
            ("hor", &hor, Data::F32(values(n(&hor), 1))),
            ("ver", &ver, Data::F32(values(n(&ver), 2))),
        ],
        true,
    );
    let run_with = |weights: &Path| -> serde_json::Value {
        let out = dir.join("a.json");
        let o = run(&[
            input.to_str().unwrap(),
            "--weights",
            weights.to_str().unwrap(),
            "--threshold",
            "0",
            "-o",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}: {}", weights.display(), stderr(&o));
        let json = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        std::fs::remove_file(&out).unwrap();
        json
    };
    let want = world_joints(&run_with(
        &common::fixture_dir("onnx").join("model.safetensors"),
    ));
    assert_eq!(want.len(), 2 * 3 * 5 * 3);
    // torch's default export (dynamo, external data) and TorchScript's folded one.
    for name in ["ref-dynamo", "ref-torchscript-folded"] {
        let report = run_with(&common::onnx_export(name, &dir));
        assert_eq!(report["weights"]["dtypes"], serde_json::json!(["f32"]));
        let got = world_joints(&report);
        assert_eq!(got.len(), want.len());
        let err = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(err <= 1e-5, "{name}: world joints differ by {err:.2e} m");
    }
}

/// `--kernels` and `RAPTR_KERNELS` pick the path the header names; every path this CPU runs
/// gives the same poses within 1e-5 m; an unknown path, or one this CPU lacks, is refused.
#[test]
fn kernel_paths_are_chosen_named_and_refused() {
    let dir = scratch("kernels");
    let input = dir.join("tiny.npz");
    tiny_input(&input, Some(2));
    let w = tiny_weights();
    let report = |extra: &[&str]| -> serde_json::Value {
        serde_json::from_str(&every_query_to_stdout(&input, extra)).unwrap()
    };
    let best = report(&[]);
    assert_eq!(best["kernels"], raptr::KernelPath::best().to_string());
    for path in raptr::KernelPath::available() {
        let r = report(&["--kernels", &path.to_string()]);
        assert_eq!(r["kernels"], path.to_string());
        let (a, b) = (world_joints(&best), world_joints(&r));
        assert_eq!(a.len(), b.len());
        let diff = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max);
        assert!(diff <= 1e-5, "{path}: world joints differ by {diff} m");
    }
    let refused = |args: &[&str], env: Option<&str>, wants: &[&str]| {
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_raptr-infer"));
        cmd.args([input.to_str().unwrap(), "--weights", &w, "-o", "-"])
            .args(args);
        if let Some(name) = env {
            cmd.env(raptr::KERNELS_VAR, name);
        }
        let o = cmd.output().unwrap();
        assert_eq!(o.status.code(), Some(2), "{args:?} {env:?}: {}", stderr(&o));
        for want in wants {
            assert!(
                stderr(&o).contains(want),
                "{args:?}: {} lacks {want}",
                stderr(&o)
            );
        }
    };
    refused(
        &["--kernels", "sse9"],
        None,
        &["--kernels", "unknown kernel path `sse9`", "avx2"],
    );
    refused(
        &[],
        Some("sse9"),
        &["RAPTR_KERNELS", "unknown kernel path `sse9`"],
    );
    let lacking = raptr::Isa::ALL.into_iter().find(|isa| !isa.runs_here());
    if let Some(isa) = lacking {
        refused(
            &["--kernels", isa.name()],
            None,
            &[&format!("the {isa} kernels need"), "it runs:"],
        );
    }
}

/// Inputs are streamed batch by batch from the archive (stored or deflate): every batch size
/// gives the samples of a whole-file read, a corrupted byte fails the CRC check, and a run in
/// small batches reports what one big batch reports.
#[test]
fn inputs_stream_batch_by_batch() {
    use raptr::input::{read_npz, HeatmapReader};
    let dir = scratch("stream");
    let cfg = raptr::Model::load(Path::new(&tiny_weights()))
        .unwrap()
        .config()
        .clone();
    for compressed in [false, true] {
        let input = dir.join(format!("ten-{compressed}.npz"));
        let n = |s: &[u64]| s.iter().product::<u64>() as usize;
        let (hor, ver) = ([10, 4, 32, 48], [10, 4, 32, 40]);
        write_npz(
            &input,
            &[
                (
                    "hor",
                    &hor,
                    Data::F64(values(n(&hor), 1).into_iter().map(f64::from).collect()),
                ),
                (
                    "ver",
                    &ver,
                    Data::F16(
                        values(n(&ver), 2)
                            .into_iter()
                            .map(half::f16::from_f32)
                            .collect(),
                    ),
                ),
            ],
            compressed,
        );
        let whole = read_npz(&input, &cfg).unwrap();
        assert_eq!(whole.len(), 10);
        for batch in [1, 3, 10, 64] {
            let mut reader = HeatmapReader::open(&input, &cfg).unwrap();
            assert_eq!(reader.len(), 10);
            let (mut sizes, mut start) = (Vec::new(), 0);
            while let Some(b) = reader.next_batch(batch).unwrap() {
                let end = start + b.len();
                assert_eq!(b.hor, whole.hor.slice(ndarray::s![start..end, .., .., ..]));
                assert_eq!(b.ver, whole.ver.slice(ndarray::s![start..end, .., .., ..]));
                sizes.push(b.len());
                start = end;
            }
            assert_eq!(sizes.iter().sum::<usize>(), 10, "batch {batch}: {sizes:?}");
            assert!(sizes.iter().all(|&s| s <= batch));
        }
        let one = every_query_to_stdout(&input, &["--batch-size", "1"]);
        let all = every_query_to_stdout(&input, &["--batch-size", "64"]);
        assert_eq!(one, all, "batch sizes change the report");
    }
    // A flipped byte in a stored entry's data: the CRC-32 check refuses it.
    let input = dir.join("ten-false.npz");
    let mut bytes = std::fs::read(&input).unwrap();
    let at = bytes.len() / 3;
    bytes[at] ^= 0x40;
    let corrupt = dir.join("corrupt.npz");
    std::fs::write(&corrupt, bytes).unwrap();
    let mut reader = HeatmapReader::open(&corrupt, &cfg).unwrap();
    let err = loop {
        match reader.next_batch(4) {
            Ok(Some(_)) => continue,
            Ok(None) => panic!("the corrupted file was read without an error"),
            Err(e) => break e.to_string(),
        }
    };
    assert!(
        err.contains("corrupt.npz") && err.contains("CRC-32"),
        "{err}"
    );
}

/// `-o /dev/full` (as root) exited 0 and replaced the device node with a regular file: the
/// temporary file was renamed over it. Non-regular outputs are now written in place, symbolic
/// links are followed (the rename happens beside the target), directories are refused.
#[test]
fn outputs_that_are_not_regular_files_are_written_in_place() {
    use std::os::unix::fs::FileTypeExt;
    let dir = scratch("outputs");
    let input = dir.join("tiny.npz");
    tiny_input(&input, None);
    let w = tiny_weights();
    let infer = |out: &Path| {
        std::process::Command::new(env!("CARGO_BIN_EXE_raptr-infer"))
            .args([
                input.to_str().unwrap(),
                "--weights",
                &w,
                "-o",
                out.to_str().unwrap(),
            ])
            .output()
            .unwrap()
    };
    // A FIFO with a reader: the report arrives through it and the FIFO stays a FIFO.
    let fifo = dir.join("fifo");
    assert!(std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    let reader = {
        let fifo = fifo.clone();
        std::thread::spawn(move || std::fs::read_to_string(fifo).unwrap())
    };
    let o = infer(&fifo);
    assert!(o.status.success(), "{}", stderr(&o));
    let json: serde_json::Value = serde_json::from_str(&reader.join().unwrap()).unwrap();
    validate_schema(&json);
    assert!(std::fs::symlink_metadata(&fifo)
        .unwrap()
        .file_type()
        .is_fifo());
    // Device nodes (root only): a null device takes the report, a full one is an error that
    // says the output may be incomplete; both stay device nodes.
    let null = dir.join("null");
    let full = dir.join("full");
    let mknod = |path: &Path, minor: &str| {
        std::process::Command::new("mknod")
            .arg(path)
            .args(["c", "1", minor])
            .status()
            .is_ok_and(|s| s.success())
    };
    if mknod(&null, "3") && mknod(&full, "7") {
        let o = infer(&null);
        assert!(o.status.success(), "{}", stderr(&o));
        let o = infer(&full);
        assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
        assert!(
            stderr(&o).contains("full") && stderr(&o).contains("may be incomplete"),
            "{}",
            stderr(&o)
        );
        for node in [&null, &full] {
            assert!(std::fs::symlink_metadata(node)
                .unwrap()
                .file_type()
                .is_char_device());
        }
    } else {
        eprintln!("mknod needs root: device nodes not tested");
    }
    // A symbolic link into another folder: the link stays, its target gets the report, and no
    // temporary file is left beside either.
    let elsewhere = dir.join("elsewhere");
    std::fs::create_dir_all(&elsewhere).unwrap();
    let target = elsewhere.join("poses.json");
    std::fs::write(&target, "old").unwrap();
    let link = dir.join("link.json");
    std::os::unix::fs::symlink(&target, &link).unwrap();
    let o = infer(&link);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(std::fs::symlink_metadata(&link)
        .unwrap()
        .file_type()
        .is_symlink());
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&target).unwrap()).unwrap();
    validate_schema(&json);
    assert_eq!(std::fs::read_dir(&elsewhere).unwrap().count(), 1);
    // A directory is refused, and left as it was.
    let o = infer(&elsewhere);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("is a directory"), "{}", stderr(&o));
    assert_eq!(std::fs::read_dir(&elsewhere).unwrap().count(), 1);
}

/// `raptr-infer eval DIR | true` panicked (`failed printing to stdout: Broken pipe`), and so
/// did a full disk on standard output; later `inspect ... | head -1` panicked (exit 101) and
/// `eval --save-predictions - | head -2` exited 2 with `Broken pipe`.
#[test]
fn every_subcommand_handles_a_closed_or_full_stdout() {
    let dir = scratch("stdout");
    let data = dir.join("synth");
    // synth draws COCO-17 people: the bundled model's joints.
    let o = run(&["synth", "-n", "2", "-o", data.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let input = dir.join("tiny.npz");
    tiny_input(&input, None);
    let w = tiny_weights();
    let bundled = repo("weights/bundled/model.safetensors");
    let commands: [Vec<&str>; 4] = [
        vec!["eval", data.to_str().unwrap(), "-q"],
        vec![input.to_str().unwrap(), "--weights", &w, "-o", "-"],
        vec!["inspect", bundled.to_str().unwrap()],
        vec![
            "eval",
            data.to_str().unwrap(),
            "--save-predictions",
            "-",
            "-q",
        ],
    ];
    for args in &commands {
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_raptr-infer"))
            .args(args)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        drop(child.stdout.take());
        let o = child.wait_with_output().unwrap();
        assert!(o.status.success(), "{args:?}: {}", stderr(&o));
        assert!(!stderr(&o).contains("panicked"), "{args:?}: {}", stderr(&o));
        let full = std::fs::OpenOptions::new()
            .write(true)
            .open("/dev/full")
            .unwrap();
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_raptr-infer"))
            .args(args)
            .stdout(full)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        assert!(
            stderr(&o).contains("writing standard output"),
            "{args:?}: {}",
            stderr(&o)
        );
        assert!(!stderr(&o).contains("panicked"), "{args:?}: {}", stderr(&o));
    }
}

#[test]
fn a_file_of_mixed_dtypes_loads_and_the_header_lists_them() {
    let dir = scratch("mixed-dtypes");
    let input = dir.join("in.npz");
    tiny_input(&input, None);
    let (tensors, config) = common::fixture_tensors("tiny");
    let weights = dir.join("mixed.safetensors");
    let dtype_of = |name: &str| {
        if name.contains("sampling_offsets") {
            candle_core::DType::F32
        } else {
            candle_core::DType::F16
        }
    };
    common::write_safetensors_with(&weights, &tensors, dtype_of, Some(&config.to_json()));
    let args = [
        input.to_str().unwrap(),
        "--weights",
        weights.to_str().unwrap(),
        "-o",
        "-",
    ];
    let o = run(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let json: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    validate_schema(&json);
    assert_eq!(json["weights"]["dtypes"], serde_json::json!(["f32", "f16"]));
}

/// `inspect` shows where each tensor of an ONNX export came from, and says why one that does
/// not load is refused.
#[cfg(feature = "onnx")]
#[test]
fn inspect_shows_the_onnx_mapping_and_the_refusals() {
    let dir = scratch("inspect");
    let folded = common::onnx_export("ref-torchscript-folded", &dir);
    let o = run(&["inspect", folded.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = String::from_utf8(o.stdout).unwrap();
    for want in [
        "stored dtypes: f32",
        "backbone.conv1.bias [2] <- onnx::",
        "BatchNorm folded in",
        "pose_decoder.layers.0.self_attn.in_proj_weight [96, 32] <- onnx::MatMul_",
        "told apart by their data flow",
        "loads: yes",
    ] {
        assert!(text.contains(want), "no {want:?} in\n{text}");
    }
    let safetensors = common::fixture_dir("onnx").join("model.safetensors");
    let o = run(&["inspect", safetensors.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("level_embed [3, 32]\n"));
    // An export missing a tensor: the mapping is shown, then the refusal, exit 2.
    let mut model = candle_onnx::read_file(&folded).unwrap();
    let graph = model.graph.as_mut().unwrap();
    graph
        .initializer
        .retain(|t| t.name != "encoder.layers.0.norm1.weight");
    let broken = dir.join("broken.onnx");
    std::fs::write(&broken, prost::Message::encode_to_vec(&model)).unwrap();
    let o = run(&["inspect", broken.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stdout).contains("tensors ("));
    assert!(
        stderr(&o).contains("missing tensor encoder.layers.0.norm1.weight [32]"),
        "{}",
        stderr(&o)
    );
}

/// Messages that were unclear or missing: a `.pth` given as weights said `header too large`,
/// `--onnx-config` beside safetensors weights was ignored, an empty batch did not say B = 0
/// was the problem, a missing calibration file was "calibration: ...: cannot read" and an
/// invalid one said "calibration" twice.
fn rough_messages(dir: &Path, i: &str, o: &str, w: &str) {
    // A PyTorch checkpoint is a zip archive.
    let pth = dir.join("model.pth");
    std::fs::write(&pth, b"PK\x03\x04\x14\x00\x00\x00\x08\x00 not safetensors").unwrap();
    let empty = dir.join("empty.npz");
    write_npz(
        &empty,
        &[
            ("hor", &[0, 4, 32, 48], Data::F32(vec![])),
            ("ver", &[0, 4, 32, 40], Data::F32(vec![])),
        ],
        false,
    );
    let bad_calib = dir.join("bad-calib.json");
    std::fs::write(&bad_calib, "{ not json").unwrap();
    let p = pth.display().to_string();
    let e = empty.display().to_string();
    let c = bad_calib.display().to_string();
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec![i, "-o", o, "--weights", &p],
            "it looks like a PyTorch checkpoint (.pth/.pt); convert it with `python weights/export.py",
        ),
        (
            vec![i, "-o", o, "--weights", w, "--onnx-config", i],
            "is for .onnx weights",
        ),
        (
            vec![&e, "-o", o, "--weights", w],
            "a batch of B = 0 samples (B must be at least 1)",
        ),
        (
            vec![i, "-o", o, "--weights", w, "--calib", "/nonexistent/calib.json"],
            "/nonexistent/calib.json: No such file or directory",
        ),
    ];
    for (args, want) in cases {
        let r = run(&args);
        let err = stderr(&r);
        assert_eq!(r.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: expected {want:?} in {err}");
    }
    let err = stderr(&run(&[i, "-o", o, "--weights", w, "--calib", &c]));
    assert_eq!(err.matches("calibration").count(), 1, "{err}");
    assert!(err.contains("bad-calib.json: invalid JSON"), "{err}");
    // A negative std was taken silently.
    let negative = dir.join("negative-std.json");
    std::fs::write(
        &negative,
        r#"{"hor": {"log": true, "nan_fill": 0, "mean": 0, "std": -1},
            "ver": {"log": true, "nan_fill": 0, "mean": 0, "std": 1}}"#,
    )
    .unwrap();
    let r = run(&[
        i,
        "-o",
        o,
        "--weights",
        w,
        "--preprocess",
        negative.to_str().unwrap(),
    ]);
    assert_eq!(r.status.code(), Some(2));
    assert!(
        stderr(&r).contains("`preprocess.hor` has std -1: a standard deviation is positive"),
        "{}",
        stderr(&r)
    );
}

/// `--threads 100000` started 5,000 threads and loaded the machine past 1,000; above
/// `raptr::MAX_THREADS` (1024) it is refused before anything is read.
#[test]
fn threads_beyond_the_ceiling_are_refused_at_once() {
    let dir = scratch("threads");
    let input = dir.join("in.npz");
    tiny_input(&input, None);
    let i = input.to_str().unwrap();
    let w = tiny_weights();
    let started = std::time::Instant::now();
    for (threads, want) in [
        ("100000", "--threads 100000 is more than the 1024"),
        ("1025", "--threads 1025 is more than the 1024"),
        ("0", "--threads must be at least 1"),
    ] {
        for args in [
            vec![i, "-o", "-", "--weights", &w, "--threads", threads],
            vec!["stream", "--weights", &w, "--threads", threads],
        ] {
            let o = run(&args);
            assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
            assert!(stderr(&o).contains(want), "{args:?}: {}", stderr(&o));
        }
    }
    assert!(started.elapsed().as_secs() < 30, "refused at once");
    assert_eq!(raptr::MAX_THREADS, 1024);
    let over = raptr::LoadOptions {
        threads: Some(raptr::MAX_THREADS + 1),
        ..Default::default()
    };
    let err = raptr::Model::load_with(&w, &over).unwrap_err();
    assert!(matches!(err, raptr::Error::Options(_)), "{err}");
    // At the ceiling a pool is made.
    let most = raptr::LoadOptions {
        threads: Some(2),
        ..Default::default()
    };
    assert_eq!(raptr::Model::load_with(&w, &most).unwrap().threads(), 2);
}

/// The bundled sample with frame 3 of its horizontal view all NaN (or all zero, as a dropped
/// frame arrives) exited 0 with one pose at score 0.733, where the intact sample gives none.
#[test]
fn a_dropped_frame_fails_its_sample() {
    let dir = scratch("dropped-frame");
    let bytes = std::fs::read(repo("weights/bundled/sample-mmvr-00383.f32")).unwrap();
    let floats: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    let (hor, ver) = floats.split_at(256 * 128);
    let stack = |frame: &[f32]| frame.repeat(4);
    for (name, dropped) in [("nan", f32::NAN), ("zero", 0.0)] {
        let mut h = stack(hor);
        h[3 * 256 * 128..].fill(dropped);
        let input = dir.join(format!("{name}.npz"));
        write_npz(
            &input,
            &[
                ("hor", &[1, 4, 256, 128], Data::F32(h)),
                ("ver", &[1, 4, 256, 128], Data::F32(stack(ver))),
            ],
            false,
        );
        let o = run(&[input.to_str().unwrap(), "-o", "-"]);
        assert_eq!(o.status.code(), Some(2), "{name}: {}", stderr(&o));
        assert!(
            stderr(&o).contains("sample 0: frame 3 of the horizontal view has 100.0% values"),
            "{name}: {}",
            stderr(&o)
        );
        let o = run(&[input.to_str().unwrap(), "-o", "-", "--skip-bad"]);
        assert!(o.status.success(), "{}", stderr(&o));
        let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(report["samples"][0]["error"]["kind"], "bad_frame");
        validate_schema(&report);
    }
}

/// `raptr-infer same.npz -o same.npz` exited 0 and left JSON where the heatmaps were: an output
/// that is one of the inputs (the same file, through links too) is refused by every command
/// that writes, and the input is left as it was.
#[test]
fn an_output_that_is_an_input_is_refused() {
    let dir = scratch("output-is-input");
    let input = dir.join("same.npz");
    tiny_input(&input, None);
    let before = std::fs::read(&input).unwrap();
    let link = dir.join("link.npz");
    std::os::unix::fs::symlink(&input, &link).unwrap();
    let data = dir.join("synth");
    assert!(run(&["synth", "-n", "1", "-o", data.to_str().unwrap()])
        .status
        .success());
    let sample = data.join("00000.npz");
    let sample_before = std::fs::read(&sample).unwrap();
    let (i, l, w) = (
        input.to_str().unwrap(),
        link.to_str().unwrap(),
        tiny_weights(),
    );
    let s = sample.to_str().unwrap();
    let d = data.to_str().unwrap();
    let radar = dir.join("radar.json");
    std::fs::copy(repo("weights/radar/iwr1843.json"), &radar).unwrap();
    let radar_before = std::fs::read(&radar).unwrap();
    let radar = radar.display().to_string();
    let cases: Vec<Vec<&str>> = vec![
        vec![i, "--weights", &w, "-o", i],
        vec![i, "--weights", &w, "-o", l],
        vec!["render", i, "--weights", &w, "-o", l],
        vec!["eval", d, "-o", s],
        vec!["eval", d, "--save-predictions", s],
        vec![
            "heatmaps", "--hor", i, "--ver", i, "--radar", &radar, "-o", &radar,
        ],
    ];
    for args in cases {
        let o = run(&args);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        assert!(
            stderr(&o).contains("writing it would destroy it"),
            "{}",
            stderr(&o)
        );
    }
    assert_eq!(std::fs::read(&input).unwrap(), before);
    assert_eq!(std::fs::read(&sample).unwrap(), sample_before);
    assert_eq!(std::fs::read(&radar).unwrap(), radar_before);
}

/// `raptr-infer ok.npz text.npz ok.npz --skip-bad -o -` exited 2 with nothing although
/// --skip-bad promises to skip unreadable inputs, as `eval --skip-bad` does: the unreadable
/// file gets an entry with its error and the others their poses.
#[test]
fn skip_bad_skips_an_unreadable_input() {
    let dir = scratch("skip-unreadable");
    let good = dir.join("ok.npz");
    tiny_input(&good, None);
    let text = dir.join("text.npz");
    std::fs::write(&text, "not an archive").unwrap();
    let (g, t, w) = (
        good.to_str().unwrap(),
        text.to_str().unwrap(),
        tiny_weights(),
    );
    let o = run(&[g, t, g, "--weights", &w, "-o", "-"]);
    assert_eq!(o.status.code(), Some(2), "without --skip-bad the run stops");
    assert!(o.stdout.is_empty());
    let o = run(&[
        g,
        t,
        g,
        "--weights",
        &w,
        "-o",
        "-",
        "--skip-bad",
        "--threshold",
        "0",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    validate_schema(&report);
    let samples = report["samples"].as_array().unwrap();
    assert_eq!(samples.len(), 3);
    assert!(samples[0]["poses"].is_array() && samples[2]["poses"].is_array());
    assert_eq!(samples[1]["file"], t);
    assert_eq!(samples[1]["error"]["kind"], "unreadable");
    assert_eq!(report["summary"]["failed"], 1);
    assert_eq!(samples[0]["poses"], samples[2]["poses"]);
}

/// An `.npz` with both `hor`/`ver` and `hm_hori`/`hm_vert` (different data) was read through
/// `hor`/`ver` without a word, and a CSV had no row for a sample without poses, so that
/// "processed, nobody found" looked like "not processed".
#[test]
fn ambiguous_keys_are_refused_and_every_sample_has_a_csv_row() {
    let dir = scratch("keys-and-rows");
    let both = dir.join("both.npz");
    let (h, v) = (4 * 32 * 48, 4 * 32 * 40);
    write_npz(
        &both,
        &[
            ("hor", &[4, 32, 48], Data::F32(values(h, 1))),
            ("ver", &[4, 32, 40], Data::F32(values(v, 2))),
            ("hm_hori", &[4, 32, 48], Data::F32(values(h, 3))),
            ("hm_vert", &[4, 32, 40], Data::F32(values(v, 4))),
        ],
        false,
    );
    let w = tiny_weights();
    let o = run(&[both.to_str().unwrap(), "--weights", &w, "-o", "-"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("which pair to read is ambiguous"),
        "{}",
        stderr(&o)
    );
    // The header says which keys were read.
    let input = dir.join("in.npz");
    tiny_input(&input, Some(3));
    let i = input.to_str().unwrap();
    let o = run(&[i, "--weights", &w, "-o", "-"]);
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(
        report["inputs"][0]["keys"],
        serde_json::json!(["hor", "ver"])
    );
    validate_schema(&report);
    // Threshold 1: nobody is found, and each of the 3 samples still has its row.
    let o = run(&[
        i,
        "--weights",
        &w,
        "-o",
        "-",
        "--format",
        "csv",
        "--threshold",
        "1",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = String::from_utf8(o.stdout).unwrap();
    let rows: Vec<Vec<&str>> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    assert_eq!(rows.len(), 3, "{text}");
    for (n, row) in rows.iter().enumerate() {
        assert_eq!(row.len(), 20, "{text}");
        assert_eq!((row[0], row[1]), (i, n.to_string().as_str()));
        assert!(row[2..].iter().all(|c| c.is_empty()), "{text}");
    }
}

/// SIGINT, SIGTERM or SIGHUP during a long run with `-o sig/out.json` left `sig/.tmpXXXX`
/// behind: the temporary file is removed, nothing is left, the exit is non-zero.
#[test]
fn a_signal_leaves_no_partial_output() {
    let dir = scratch("signals");
    let input = dir.join("in.npz");
    tiny_input(&input, Some(8));
    let w = tiny_weights();
    for signal in ["INT", "TERM", "HUP"] {
        let out_dir = dir.join(signal);
        std::fs::create_dir_all(&out_dir).unwrap();
        let out = out_dir.join("out.json");
        // Long enough to be interrupted: the same input many times, one thread.
        let mut args = vec![input.to_str().unwrap(); 400];
        args.extend([
            "--weights",
            &w,
            "--threads",
            "1",
            "-q",
            "-o",
            out.to_str().unwrap(),
        ]);
        let child = std::process::Command::new(env!("CARGO_BIN_EXE_raptr-infer"))
            .args(&args)
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        // Wait for the temporary file to appear (the header is written at once).
        let started = std::time::Instant::now();
        while std::fs::read_dir(&out_dir).unwrap().count() == 0 {
            assert!(
                started.elapsed().as_secs() < 60,
                "no temporary file appeared"
            );
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        let killed = std::process::Command::new("kill")
            .args([format!("-{signal}"), child.id().to_string()])
            .status()
            .unwrap();
        assert!(killed.success());
        let o = child.wait_with_output().unwrap();
        assert!(!o.status.success(), "SIG{signal}: the run must not succeed");
        let left: Vec<_> = std::fs::read_dir(&out_dir).unwrap().collect();
        assert!(left.is_empty(), "SIG{signal} left {left:?}: {}", stderr(&o));
    }
}
