//! Streaming: frames pushed one at a time give exactly the poses of the same frames stacked by
//! the readers' rule; ids, gaps, bad frames and threads.

use std::path::Path;
use std::sync::Arc;

use ndarray::{s, Array2, Array4};
use raptr::window::stacked_positions;
use raptr::{Estimator, InferOptions, PoseStream, SampleErrorKind};

fn estimator() -> Arc<Estimator> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    Arc::new(
        Estimator::load(
            root.join("weights/fixtures/tiny/model.safetensors"),
            root.join("weights/fixtures/calib.json"),
        )
        .unwrap(),
    )
}

/// Frame `i` of a recording: positive, varied raw maps `[32, 48]` and `[32, 40]`.
fn frame(i: usize) -> (Array2<f32>, Array2<f32>) {
    let value = |(d, l): (usize, usize)| 1.0 + ((i * 11 + d * 3 + l * 7) % 17) as f32 / 8.0;
    (
        Array2::from_shape_fn((32, 48), value),
        Array2::from_shape_fn((32, 40), value),
    )
}

fn every_query() -> InferOptions {
    InferOptions {
        threshold: 0.0,
        ..Default::default()
    }
}

/// The poses of frame `i` of frames `first..` as a file would give them: stacked by the
/// readers' rule, one sample.
fn from_file(est: &Estimator, first: usize, i: usize) -> raptr::SampleOutcome {
    let (mut hor, mut ver) = (Array4::zeros((1, 4, 32, 48)), Array4::zeros((1, 4, 32, 40)));
    for (k, p) in stacked_positions(i - first, 4).into_iter().enumerate() {
        let (h, v) = frame(first + p);
        hor.slice_mut(s![0, k, .., ..]).assign(&h);
        ver.slice_mut(s![0, k, .., ..]).assign(&v);
    }
    est.infer(&hor, &ver, &every_query()).unwrap().remove(0)
}

#[test]
fn a_stream_gives_what_the_stacked_file_gives() {
    let est = estimator();
    let mut stream = PoseStream::new(est.clone(), every_query()).unwrap();
    for i in 0..7 {
        let (h, v) = frame(i);
        let got = stream.push(i as u64, h.view(), v.view()).unwrap();
        assert_eq!(got.frame_id, i as u64);
        assert!(got.outcome.is_ok());
        assert_eq!(untracked(got.outcome), from_file(&est, 0, i), "frame {i}");
    }
}

/// The poses without their track ids (which only a stream gives).
fn untracked(outcome: raptr::SampleOutcome) -> raptr::SampleOutcome {
    outcome.map(|poses| {
        poses
            .into_iter()
            .map(|p| raptr::Pose { track: None, ..p })
            .collect()
    })
}

#[test]
fn tracks_follow_people_across_frames_and_restart_with_a_recording() {
    let mut stream = PoseStream::new(estimator(), every_query()).unwrap();
    let (h, v) = frame(0);
    let mut push = |id: u64| -> Vec<u64> {
        let poses = stream
            .push(id, h.view(), v.view())
            .unwrap()
            .outcome
            .unwrap();
        poses
            .iter()
            .map(|p| p.track.expect("a stream tracks"))
            .collect()
    };
    let first = push(0);
    let n = first.len() as u64;
    assert_eq!(
        first,
        (1..=n).collect::<Vec<_>>(),
        "a first window's people are new tracks"
    );
    // The same maps again: the same people keep their tracks.
    assert_eq!(push(1), first);
    // A gap starts a new recording: new tracks.
    assert!(push(5).iter().all(|&id| id > n));
    stream.reset();
    let (h, v) = frame(0);
    let after_reset: Vec<u64> = stream
        .push(6, h.view(), v.view())
        .unwrap()
        .outcome
        .unwrap()
        .iter()
        .map(|p| p.track.unwrap())
        .collect();
    assert!(after_reset.iter().all(|&id| id > 2 * n), "{after_reset:?}");
}

#[test]
fn ids_gaps_and_bad_frames_leave_the_stream_usable() {
    let est = estimator();
    let mut stream = PoseStream::new(est.clone(), every_query()).unwrap();
    for i in 0..3 {
        let (h, v) = frame(i);
        stream.push(i as u64, h.view(), v.view()).unwrap();
    }
    // A repeated id, an older one and a wrong shape are errors that change nothing.
    let (h, v) = frame(3);
    let err = stream.push(2, h.view(), v.view()).unwrap_err().to_string();
    assert!(err.contains("frame ids must increase"), "{err}");
    assert!(stream.push(1, h.view(), v.view()).is_err());
    let wide = Array2::<f32>::ones((32, 50));
    let err = stream
        .push(3, wide.view(), v.view())
        .unwrap_err()
        .to_string();
    assert!(err.contains("horizontal view is (32, 50)"), "{err}");
    let got = stream.push(3, h.view(), v.view()).unwrap();
    assert_eq!(untracked(got.outcome), from_file(&est, 0, 3));
    // A gap starts a new window: frame 10 stacked as the first of a recording.
    let (h, v) = frame(10);
    let got = stream.push(10, h.view(), v.view()).unwrap();
    assert_eq!(untracked(got.outcome), from_file(&est, 10, 10));
    let (h, v) = frame(11);
    assert_eq!(
        untracked(stream.push(11, h.view(), v.view()).unwrap().outcome),
        from_file(&est, 10, 11)
    );
    // reset() does the same.
    stream.reset();
    let (h, v) = frame(12);
    assert_eq!(
        untracked(stream.push(12, h.view(), v.view()).unwrap().outcome),
        from_file(&est, 12, 12)
    );
}

#[test]
fn a_non_finite_window_fails_alone() {
    let mut stream = PoseStream::new(estimator(), every_query()).unwrap();
    let (mut h, v) = frame(0);
    h.fill(f32::NAN);
    // The first frame fills the whole window: 100% NaN.
    let got = stream.push(0, h.view(), v.view()).unwrap();
    let kind = got.outcome.as_ref().err().map(|e| e.kind);
    assert_eq!(kind, Some(SampleErrorKind::NonFiniteInput));
    // Stacked [1, 1, 0, 1], a quarter of the window is NaN: within the 50% a window may have,
    // but one of its frames is unusable (a NaN frame gave poses at 0.733 in the three windows
    // holding it): every window holding frame 0 fails naming it, the first without it works.
    for i in 1..4 {
        let (h, v) = frame(i);
        let got = stream.push(i as u64, h.view(), v.view()).unwrap();
        let e = got.outcome.unwrap_err();
        assert_eq!(e.kind, SampleErrorKind::BadFrame, "window {i}: {e}");
        assert!(
            e.message
                .contains("frame id 0 of the horizontal view has 100.0%"),
            "{e}"
        );
    }
    let (h, v) = frame(4);
    assert!(stream.push(4, h.view(), v.view()).unwrap().outcome.is_ok());
}

#[test]
fn many_streams_share_one_estimator_across_threads() {
    let est = estimator();
    let expected: Vec<_> = (0..6).map(|i| from_file(&est, 0, i)).collect();
    std::thread::scope(|scope| {
        for _ in 0..4 {
            let (est, expected) = (est.clone(), &expected);
            scope.spawn(move || {
                let mut stream = PoseStream::new(est, every_query()).unwrap();
                for (i, want) in expected.iter().enumerate() {
                    let (h, v) = frame(i);
                    let got = stream.push(i as u64, h.view(), v.view()).unwrap();
                    assert_eq!(&untracked(got.outcome), want);
                }
            });
        }
    });
}

/// `v` as a line of JSON reads back: through its text, where an f32 prints shortest (a
/// `serde_json::Value` built directly would widen it to f64).
fn as_written(v: &impl serde::Serialize) -> serde_json::Value {
    serde_json::from_str(&serde_json::to_string(v).unwrap()).unwrap()
}

/// Frames `ids` in `raptr-infer stream`'s framing.
fn framed(ids: &[usize], hor_shape: [u32; 2]) -> Vec<u8> {
    let mut bytes = Vec::new();
    for &i in ids {
        let (h, v) = frame(i);
        bytes.extend(b"RPF1");
        bytes.extend((i as u64).to_le_bytes());
        bytes.extend((1_000_000 * i as u64).to_le_bytes());
        for d in [hor_shape[0], hor_shape[1], 32, 40] {
            bytes.extend(d.to_le_bytes());
        }
        for x in h.iter().chain(v.iter()) {
            bytes.extend(x.to_le_bytes());
        }
    }
    bytes
}

/// `raptr-infer stream` listening with `extra` flags, its stderr past the line that says
/// where, and a connection to it.
fn listening(
    extra: &[&str],
) -> (
    std::process::Child,
    std::io::BufReader<std::process::ChildStderr>,
    std::net::TcpStream,
) {
    use std::io::BufRead;
    let mut child = stream_command(extra).spawn().unwrap();
    let mut stderr = std::io::BufReader::new(child.stderr.take().unwrap());
    let mut line = String::new();
    stderr.read_line(&mut line).unwrap();
    let addr = line.trim().rsplit(' ').next().unwrap().to_string();
    let socket = std::net::TcpStream::connect(&addr).unwrap();
    (child, stderr, socket)
}

fn stream_command(extra: &[&str]) -> std::process::Command {
    let weights =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/fixtures/tiny/model.safetensors");
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_raptr-infer"));
    c.args([
        "stream",
        "--weights",
        weights.to_str().unwrap(),
        "--threshold",
        "0",
    ])
    .args(extra)
    .stdin(std::process::Stdio::piped())
    .stdout(std::process::Stdio::piped())
    .stderr(std::process::Stdio::piped());
    c
}

#[test]
fn the_stream_command_prints_a_line_per_frame_and_skips_stale_windows() {
    use std::io::{BufRead, Write};
    let mut child = stream_command(&[]).spawn().unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(&framed(&[0, 1, 2, 3, 4, 5], [32, 48]))
        .unwrap();
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("6 frames") && err.contains("frames/s") && err.contains("p99"),
        "{err}"
    );
    let lines: Vec<serde_json::Value> = out
        .stdout
        .lines()
        .map(|l| serde_json::from_str(&l.unwrap()).unwrap())
        .collect();
    let ids: Vec<u64> = lines
        .iter()
        .map(|l| l["frame_id"].as_u64().unwrap())
        .collect();
    assert_eq!(ids, [0, 1, 2, 3, 4, 5], "a line per frame, in order");
    for l in &lines {
        assert!(l["skipped"] == true || l["poses"].is_array(), "{l}");
    }
    // The newest frame is always inferred, and as the library's stream infers it.
    let last = lines.last().unwrap();
    assert!(last["poses"].is_array() && last["latency_ms"].as_f64().unwrap() >= 0.0);
    let mut stream = PoseStream::new(estimator(), every_query()).unwrap();
    for i in 0..6 {
        let (h, v) = frame(i);
        stream.add(i as u64, h.view(), v.view()).unwrap();
    }
    let want = stream.poses().unwrap().unwrap().outcome.unwrap();
    // Track ids depend on which earlier windows were inferred (stale ones are skipped).
    let strip = |v: &serde_json::Value| -> serde_json::Value {
        let mut v = v.clone();
        for p in v.as_array_mut().unwrap() {
            p.as_object_mut().unwrap().remove("track");
        }
        v
    };
    assert_eq!(strip(&last["poses"]), strip(&as_written(&want)));

    // A frame of another shape ends the stream with an error naming it.
    let mut child = stream_command(&[]).spawn().unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(&framed(&[0], [32, 50]))
        .unwrap();
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("horizontal view is [32, 50]"), "{err}");

    // Over TCP, on loopback, the lines sent to standard output with `--output -`; other
    // addresses need --listen-any.
    // Its stderr stays open (a closed one would fail its messages).
    let (child, _stderr, mut socket) = listening(&["--listen", "127.0.0.1:0", "--output", "-"]);
    socket.write_all(&framed(&[0, 1], [32, 48])).unwrap();
    drop(socket);
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    assert_eq!(out.stdout.lines().count(), 2);
    let out = stream_command(&["--listen", "0.0.0.0:0"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--listen-any"));
}

/// Runs `raptr-infer stream` (tiny model, every query) with `extra` flags on `input`.
fn stream_on(input: &[u8], extra: &[&str]) -> std::process::Output {
    use std::io::Write;
    let mut child = stream_command(extra).spawn().unwrap();
    let mut stdin = child.stdin.take().unwrap();
    // The command may end before it read everything (an error): a closed pipe is fine here.
    let _ = stdin.write_all(input);
    drop(stdin);
    child.wait_with_output().unwrap()
}

/// One valid frame then garbage lost the valid frame's line in 7 of 20 runs (the error
/// overtook it): the frames read before an input error are always inferred and written.
#[test]
fn a_valid_frame_before_bad_input_always_gets_its_line() {
    let mut input = framed(&[0], [32, 48]);
    input.extend(b"XXXX");
    input.extend([0u8; 32]);
    for _ in 0..12 {
        let out = stream_on(&input, &["-q"]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{err}");
        let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(lines.len(), 1, "{err}");
        assert!(lines[0]["poses"].is_array(), "{}", lines[0]);
        assert!(
            err.contains("reading standard input: frame 1: starts with \"XXXX\", not \"RPF1\""),
            "{err}"
        );
        assert!(!err.contains("writing"), "{err}");
    }
}

/// A truncated frame was reported as "writing standard output: ...", a wrong magic as
/// `[82, 80, 70, 49]`, an empty input as "latency p50 NaN ms".
#[test]
fn input_errors_name_the_input_the_frame_and_what_was_expected() {
    let whole = framed(&[0, 1], [32, 48]);
    let out = stream_on(&whole[..whole.len() - 100], &[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains(
            "reading standard input: frame 1: the input ends inside frame id 1's vertical view"
        ),
        "{err}"
    );
    assert!(!err.contains("writing standard output"), "{err}");
    assert_eq!(String::from_utf8_lossy(&out.stdout).lines().count(), 1);
    let out = stream_on(&whole[..20], &[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("frame 0: the input ends inside the frame header (20 of its 36 bytes"),
        "{err}"
    );
    let out = stream_on(&[], &[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("0 frames received") && !err.contains("NaN"),
        "{err}"
    );
}

/// A recording replayed from a file inferred 2 of 20 frames and counted the skipped ones in
/// its frames/s; `--every-frame` infers every window, as the library's stream does.
#[test]
fn every_frame_infers_every_window_of_a_replay() {
    let ids: Vec<usize> = (0..10).collect();
    let out = stream_on(&framed(&ids, [32, 48]), &["--every-frame"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("10 frames received (10 inferred, 0 skipped as stale)")
            && err.contains("windows/s inferred"),
        "{err}"
    );
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let mut stream = PoseStream::new(estimator(), every_query()).unwrap();
    for (i, line) in lines.iter().enumerate() {
        let (h, v) = frame(i);
        let want = stream.push(i as u64, h.view(), v.view()).unwrap();
        assert_eq!(line["frame_id"], i as u64);
        assert_eq!(line["poses"], as_written(&want.outcome.unwrap()));
    }
    assert_eq!(lines.len(), 10);
    // Options of batch runs are not offered.
    for flag in ["--skip-bad", "--batch-size"] {
        let out = stream_on(&[], &[flag, "2"]);
        assert_eq!(out.status.code(), Some(2));
        assert!(String::from_utf8_lossy(&out.stderr).contains(flag));
    }
}

/// `--listen localhost:7000` was "invalid socket address syntax", the lines went to the
/// server's standard output, and an expired `--read-timeout` was a "writing" error.
#[test]
fn a_listening_stream_resolves_names_and_answers_on_the_connection() {
    use std::io::{Read, Write};
    let (child, mut stderr, mut socket) =
        listening(&["--listen", "localhost:0", "--read-timeout", "0.5"]);
    socket.write_all(&framed(&[0, 1], [32, 48])).unwrap();
    // Nothing more: the server's read times out after its lines went back.
    let mut answer = String::new();
    socket.read_to_string(&mut answer).unwrap();
    let mut err = String::new();
    stderr.read_to_string(&mut err).unwrap();
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(out.stdout.is_empty());
    let ids: Vec<u64> = answer
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["frame_id"]
                .as_u64()
                .unwrap()
        })
        .collect();
    assert_eq!(ids, [0, 1]);
    assert!(
        err.contains("reading the connection from ")
            && err.contains("frame 2: no byte arrived for 0.5 s (--read-timeout)"),
        "{err}"
    );
}
