//! `raptr-infer live`: a paced replay, and a loopback sender injecting reordering, duplicates
//! and loss, give the offline path's poses (`heatmaps`, then inference) for every frame pair
//! that arrived whole, gaps where frames were lost, and a hostile sender neither crashes the
//! process nor makes its memory grow.

#![cfg(feature = "radar")]

mod common;

use std::net::UdpSocket;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use raptr::radar::capture::encode_frame;
use raptr::radar::{simulate_frame, Packetizer, RadarDescription, Reflector, View};
use raptr::synth::Rng;
use serde_json::Value;

const RADAR: &str = "weights/radar/iwr1843.json";
const PACKET_BYTES: usize = 1466;
/// An unoptimised build takes about 0.7 s a frame pair (chain and model): its senders go
/// slower, so that the model keeps up and the receivers' bounded queues never fill.
const SLOW: bool = cfg!(debug_assertions);

fn radar_path() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join(RADAR)
        .display()
        .to_string()
}

fn iwr1843() -> RadarDescription {
    RadarDescription::load(radar_path()).unwrap()
}

/// `frames` frames of two moving reflectors per view, as the DCA1000 stores them.
fn captures(frames: usize) -> [Vec<Vec<u8>>; 2] {
    let radar = iwr1843();
    let reflectors = [
        Reflector {
            position: [0.2, 0.1, 3.0],
            velocity: [0.0, 0.0, -0.6],
            amplitude: 300.0,
        },
        Reflector {
            position: [-0.1, 0.6, 3.1],
            velocity: [0.0, 0.0, -0.6],
            amplitude: 200.0,
        },
    ];
    [View::Horizontal, View::Vertical].map(|view| {
        (0..frames)
            .map(|k| {
                let mut rng = Rng::new(k as u64 * 2 + view as u64);
                let frame =
                    simulate_frame(&radar, view, &reflectors, k as f64 / 20.0, 2.0, &mut rng);
                encode_frame(&frame, &radar)
            })
            .collect()
    })
}

/// The offline path on frames `range` of the captures as one recording: `heatmaps` then
/// inference at threshold 0; each sample's poses as `(score, world joints)`, and the two
/// capture files it wrote for those frames.
fn offline(
    dir: &Path,
    caps: &[Vec<Vec<u8>>; 2],
    range: std::ops::Range<usize>,
) -> (Vec<Vec<Value>>, [String; 2]) {
    let tag = format!("{}-{}", range.start, range.end);
    let [h, v] = ["h", "v"].map(|n| dir.join(format!("{n}{tag}.bin")).display().to_string());
    for (path, frames) in [(&h, &caps[0]), (&v, &caps[1])] {
        std::fs::write(path, frames[range.clone()].concat()).unwrap();
    }
    let maps = dir.join(format!("maps{tag}.npz")).display().to_string();
    let radar = radar_path();
    common::run_ok(&[
        "heatmaps", "--hor", &h, "--ver", &v, "--radar", &radar, "--grid", "mmvr", "-o", &maps,
    ]);
    let report: Value =
        serde_json::from_str(&common::run_ok(&[&maps, "--threshold", "0", "-o", "-"])).unwrap();
    let poses = report["samples"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            s["poses"]
                .as_array()
                .unwrap()
                .iter()
                .map(score_and_joints)
                .collect()
        })
        .collect();
    (poses, [h, v])
}

fn score_and_joints(pose: &Value) -> Value {
    let joints: Vec<&Value> = pose["joints"]
        .as_array()
        .unwrap()
        .iter()
        .map(|j| &j["world"])
        .collect();
    serde_json::json!([pose["score"], joints])
}

/// The lines `raptr-infer live` wrote.
fn lines(text: &str) -> Vec<Value> {
    text.lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn poses_of(line: &Value) -> Vec<Value> {
    line["poses"]
        .as_array()
        .unwrap_or_else(|| panic!("no poses: {line}"))
        .iter()
        .map(score_and_joints)
        .collect()
}

#[test]
fn a_paced_replay_gives_the_offline_poses_with_the_time_of_each_stage() {
    let dir = common::scratch("live", "replay");
    let caps = captures(6);
    let (want, [h, v]) = offline(&dir, &caps, 0..6);
    let radar = radar_path();
    let o = common::run(&[
        "live",
        "--radar",
        &radar,
        "--replay",
        &h,
        &v,
        "--fps",
        if SLOW { "1" } else { "20" },
        "--every-frame",
        "--threshold",
        "0",
        "--grid",
        "mmvr",
        "--hor-udp",
        "127.0.0.1:0",
        "--ver-udp",
        "127.0.0.1:0",
        "-o",
        "-",
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    let got = lines(&String::from_utf8(o.stdout).unwrap());
    assert_eq!(got.len(), 6, "{got:?}");
    for (k, line) in got.iter().enumerate() {
        assert_eq!(line["frame_id"], k, "{line}");
        assert_eq!(poses_of(line), want[k], "frame {k}: not the offline poses");
        for stage in ["reassembly", "chain", "model"] {
            assert!(line["stages_ms"][stage].as_f64().unwrap() >= 0.0, "{line}");
        }
        assert!(line["latency_ms"].as_f64().unwrap() > 0.0);
        assert_eq!(
            line["restarted"].as_bool().unwrap_or(false),
            k == 0,
            "{line}"
        );
    }
    assert!(
        stderr.contains("6 frame pairs in") && stderr.contains("p99"),
        "{stderr}"
    );
    assert!(stderr.contains("0 gaps (0 bytes lost)"), "{stderr}");
}

/// A free loopback UDP port (bound, read and let go).
fn free_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// `raptr-infer live` on two free ports, writing its lines to standard output.
struct Listening {
    child: Child,
    ports: [u16; 2],
    /// The rest of its standard error, read on a thread.
    stderr: std::thread::JoinHandle<String>,
}

/// Starts `raptr-infer live` and waits until it says it receives.
fn listening(extra: &[&str]) -> Listening {
    use std::io::BufRead;
    let ports = [free_port(), free_port()];
    let [h, v] = ports.map(|p| format!("127.0.0.1:{p}"));
    let mut child = Command::new(env!("CARGO_BIN_EXE_raptr-infer"))
        .args([
            "live",
            "--radar",
            &radar_path(),
            "--hor-udp",
            &h,
            "--ver-udp",
            &v,
        ])
        .args(["--grid", "mmvr", "--threshold", "0", "-o", "-"])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stderr = std::io::BufReader::new(child.stderr.take().unwrap());
    let mut first = String::new();
    stderr.read_line(&mut first).unwrap();
    assert!(first.contains("receiving the horizontal radar"), "{first}");
    let stderr = std::thread::spawn(move || {
        let mut rest = String::new();
        std::io::Read::read_to_string(&mut stderr, &mut rest).unwrap();
        rest
    });
    Listening {
        child,
        ports,
        stderr,
    }
}

impl Listening {
    /// Waits for the process: its exit code, standard output and (the rest of) standard error.
    fn finish(mut self) -> (Option<i32>, String, String) {
        let mut stdout = String::new();
        std::io::Read::read_to_string(self.child.stdout.as_mut().unwrap(), &mut stdout).unwrap();
        let status = self.child.wait().unwrap();
        (status.code(), stdout, self.stderr.join().unwrap())
    }
}

/// Sends both radars' packets of one frame as two DCA1000s would, at once: bursts of 16
/// packets a radar, in turn.
fn send(socket: &UdpSocket, ports: [u16; 2], packets: &[Vec<Vec<u8>>; 2]) {
    let bursts = packets
        .iter()
        .map(|p| p.len().div_ceil(16))
        .max()
        .unwrap_or(0);
    for b in 0..bursts {
        for (port, radar) in ports.iter().zip(packets) {
            for p in radar.iter().skip(16 * b).take(16) {
                socket.send_to(p, ("127.0.0.1", *port)).unwrap();
            }
        }
        std::thread::sleep(Duration::from_micros(if SLOW { 3000 } else { 300 }));
    }
}

#[test]
fn send_feeds_a_listening_gateway_and_refuses_other_hosts_unless_asked() {
    let dir = common::scratch("live", "send");
    let caps = captures(4);
    let (want, [h, v]) = offline(&dir, &caps, 0..4);
    let radar = radar_path();
    let live = listening(&["--every-frame", "--frames", "4", "--idle-timeout", "20"]);
    let [hor_to, ver_to] = live.ports.map(|p| format!("127.0.0.1:{p}"));
    let fps = if SLOW { "1" } else { "20" };
    let sent = common::run_ok(&[
        "send",
        &h,
        &v,
        "--radar",
        &radar,
        "--hor-udp",
        &hor_to,
        "--ver-udp",
        &ver_to,
        "--fps",
        fps,
    ]);
    assert!(
        sent.is_empty(),
        "the summary goes to standard error: {sent}"
    );
    let (code, stdout, stderr) = live.finish();
    assert_eq!(code, Some(0), "{stderr}");
    let got = lines(&stdout);
    assert_eq!(got.len(), 4, "{stdout}");
    for (k, line) in got.iter().enumerate() {
        assert_eq!(poses_of(line), want[k], "frame {k}: not the offline poses");
    }
    // A destination that is not loopback is a usage error naming the flag that allows it.
    let o = common::run(&[
        "send",
        &h,
        &v,
        "--radar",
        &radar,
        "--hor-udp",
        "192.0.2.1:4098",
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("192.0.2.1:4098") && stderr.contains("--remote"),
        "{stderr}"
    );
}

#[test]
fn reordered_and_duplicated_packets_change_nothing_and_a_lost_frame_is_a_gap() {
    let dir = common::scratch("live", "loss");
    let caps = captures(7);
    let (before, _) = offline(&dir, &caps, 0..3);
    let (after, _) = offline(&dir, &caps, 4..7);
    let live = listening(&["--every-frame", "--frames", "6", "--idle-timeout", "5"]);
    let ports = live.ports;
    let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut packetizers = [0, 1].map(|_| Packetizer::new(PACKET_BYTES).unwrap());
    let frames = caps[0].iter().zip(&caps[1]);
    for (k, (hor, ver)) in frames.enumerate() {
        let frame = [hor, ver];
        let packets = [0, 1].map(|v| {
            let mut packets = packetizers[v].packets(frame[v]);
            // Swapped neighbours and a duplicate in every frame; frame 3 of the vertical radar
            // loses three packets.
            packets.swap(10, 11);
            let copy = packets[20].clone();
            packets.insert(25, copy);
            if k == 3 && v == 1 {
                packets.drain(100..103);
            }
            packets
        });
        send(&socket, ports, &packets);
        std::thread::sleep(Duration::from_millis(if SLOW { 1000 } else { 30 }));
    }
    let (code, stdout, stderr) = live.finish();
    assert_eq!(code, Some(0), "{stderr}");
    let got = lines(&stdout);
    let ids: Vec<(u64, bool)> = got
        .iter()
        .map(|l| {
            (
                l["frame_id"].as_u64().unwrap(),
                l.get("lost_frames").is_some(),
            )
        })
        .collect();
    assert_eq!(
        ids,
        [
            (0, false),
            (1, false),
            (2, false),
            (3, true),
            (4, false),
            (5, false),
            (6, false)
        ],
        "{got:?}"
    );
    assert_eq!(got[3]["lost_frames"], 1);
    for (k, line) in got.iter().enumerate() {
        let want = match k {
            0..=2 => &before[k],
            3 => continue,
            _ => &after[k - 4],
        };
        assert_eq!(&poses_of(line), want, "frame {k}");
        let restarted = line["restarted"].as_bool().unwrap_or(false);
        assert_eq!(restarted, k == 0 || k == 4, "{line}");
    }
    assert!(
        stderr.contains("vertical radar: ") && stderr.contains("1 gaps (4368 bytes lost)"),
        "{stderr}"
    );
    assert!(stderr.contains("(7 duplicates"), "{stderr}");
}

/// The process's resident memory, KiB.
fn resident_kib(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap_or(0)
}

#[test]
fn a_hostile_sender_neither_crashes_it_nor_grows_its_memory() {
    let live = listening(&["--idle-timeout", "2"]);
    let (ports, pid) = (live.ports, live.child.id());
    let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
    let header = |sequence: u32, count: u64| {
        let mut p = sequence.to_le_bytes().to_vec();
        p.extend(&count.to_le_bytes()[..6]);
        p
    };
    let started = Instant::now();
    let mut peak = 0;
    let mut rng = Rng::new(9);
    for round in 0..40u32 {
        // Short packets, oversized ones, a byte count far past what the sequence numbers hold,
        // sequence numbers jumping with consistent counts (whole frames "lost"), random bytes.
        let jump = u64::from(round) * 1000 * 1456;
        let mut packets = vec![
            vec![1, 2, 3],
            vec![0u8; 9000],
            [header(round * 3 + 1, 1 << 46), vec![7; 1456]].concat(),
            [header(round * 1000 + 2, jump), vec![5; 1456]].concat(),
        ];
        for _ in 0..500 {
            let len = (rng.uniform() * 1466.0) as usize + 1;
            packets.push((0..len).map(|_| (rng.uniform() * 256.0) as u8).collect());
        }
        for port in ports {
            for p in &packets {
                let _ = socket.send_to(p, ("127.0.0.1", port));
            }
        }
        peak = peak.max(resident_kib(pid));
        std::thread::sleep(Duration::from_millis(5));
    }
    // A flood that goes on while the run ends (no pair within the idle timeout) must not keep
    // it running.
    let flooding = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(true));
    let flood = {
        let flooding = std::sync::Arc::clone(&flooding);
        std::thread::spawn(move || {
            let junk = vec![0xAB; 1466];
            while flooding.load(std::sync::atomic::Ordering::Relaxed) {
                for port in ports {
                    let _ = socket.send_to(&junk, ("127.0.0.1", port));
                }
            }
        })
    };
    let (code, _, stderr) = live.finish();
    flooding.store(false, std::sync::atomic::Ordering::Relaxed);
    flood.join().unwrap();
    // No pair ever formed: a clean refusal, not a crash.
    assert_eq!(code, Some(2), "{stderr}");
    assert!(stderr.contains("no frame pair arrived"), "{stderr}");
    assert!(stderr.contains("rejected"), "{stderr}");
    assert!(
        peak > 0 && peak < 400 * 1024,
        "resident memory peaked at {peak} KiB"
    );
    assert!(started.elapsed() < Duration::from_secs(60));
}

/// The pairing on its own: pairs in index order, a frame lost on one radar a gap, and radars
/// too far apart before their first pair an error.
#[test]
fn frames_pair_by_index_and_radars_out_of_step_are_refused() {
    use raptr::radar::{FramePairer, LiveEvent, ReceivedFrame};
    let now = Instant::now();
    let frame = |index: u64, whole: bool| ReceivedFrame {
        index,
        frame: whole.then(|| vec![index as u8; 4]),
        frames: 1,
        arrived: (now, now),
    };
    let mut pairer = FramePairer::new(Duration::from_millis(25));
    let mut events = Vec::new();
    for k in 0..4 {
        events.extend(pairer.push(0, frame(k, true)).unwrap());
        // The vertical radar loses frame 2.
        events.extend(pairer.push(1, frame(k, k != 2)).unwrap());
    }
    let summary: Vec<String> = events
        .iter()
        .map(|e| match e {
            LiveEvent::Pair(p) => {
                assert_eq!(p.frames, [vec![p.index as u8; 4], vec![p.index as u8; 4]]);
                format!("pair {}", p.index)
            }
            LiveEvent::Lost { first, count } => format!("lost {first}+{count}"),
        })
        .collect();
    assert_eq!(summary, ["pair 0", "pair 1", "lost 2+1", "pair 3"]);

    let mut pairer = FramePairer::new(Duration::from_millis(25));
    for k in 0..20 {
        pairer.push(0, frame(k, true)).unwrap();
    }
    let e = pairer.push(1, frame(0, true)).unwrap_err().to_string();
    assert!(e.contains("19 apart before their first pair"), "{e}");
}
