//! The radar commands: `heatmaps` (raw DCA1000 captures to the model's input) and
//! `simulate-raw` (simulated captures of moving point reflectors).

use std::path::Path;

use anyhow::Context;
use raptr::radar::capture::encode_frame;
use raptr::radar::{
    capture_heatmaps, simulate_frame, Grid, HeatmapChain, RadarDescription, Reflector, View,
};
use raptr::synth::{bone_middles, Rng, SceneSpec};
use raptr::window::stacked_positions;

use crate::args::{CaptureFormat, HeatmapsArgs, SimulateRawArgs};
use crate::failure::usage;
use crate::failure::Failure;
use crate::load::{load_calibration, load_weights};
use crate::output::{refuse_input_as_output, write_atomic, write_regular};

/// The two radars' descriptions: `radar`'s, and `ver`'s for the vertical one (default: the
/// same).
pub fn descriptions(radar: &Path, ver: Option<&Path>) -> Result<[RadarDescription; 2], Failure> {
    let hor = RadarDescription::load(radar)?;
    let ver = match ver {
        Some(path) => RadarDescription::load(path)?,
        None => hor.clone(),
    };
    Ok([hor, ver])
}

/// `heatmaps`: both captures through the chain, stacked T frames a sample by the readers'
/// rule (the first frames padded with the current one).
pub fn heatmaps(args: HeatmapsArgs) -> Result<(), Failure> {
    let inputs = [&args.hor, &args.ver, &args.radar].map(|p| Some(p.as_path()));
    let optional = [&args.ver_radar, &args.weights, &args.calib].map(|p| p.as_deref());
    refuse_input_as_output("-o", &args.output, &[&inputs[..], &optional[..]].concat())?;
    let [hor_radar, ver_radar] = descriptions(&args.radar, args.ver_radar.as_deref())?;
    let (weights, _) = load_weights(args.weights.as_deref(), None)?;
    let cfg = weights.config;
    let t = args.frames.unwrap_or(cfg.num_frames);
    if t == 0 {
        return Err(usage("--frames must be at least 1".into()));
    }
    let grids = match &args.grid {
        Some(name) => [
            Grid::preset(name, View::Horizontal)?,
            Grid::preset(name, View::Vertical)?,
        ],
        None => {
            let calib = load_calibration(args.calib.as_deref())?;
            [
                Grid::of_view(&calib.axes, View::Horizontal, cfg.hor_shape)?,
                Grid::of_view(&calib.axes, View::Vertical, cfg.ver_shape)?,
            ]
        }
    };
    let started = std::time::Instant::now();
    let mut views = Vec::new();
    for ((path, radar), grid) in [(&args.hor, &hor_radar), (&args.ver, &ver_radar)]
        .into_iter()
        .zip(&grids)
    {
        let chain = HeatmapChain::new(radar, grid)?;
        let format = match args.capture {
            CaptureFormat::Bin => raptr::radar::CaptureFormat::Bin,
            CaptureFormat::Udp => raptr::radar::CaptureFormat::Udp {
                packet_bytes: args.packet_bytes,
            },
        };
        views.push(capture_heatmaps(path, radar, &chain, format)?);
    }
    let (hor, ver) = (&views[0], &views[1]);
    if hor.len() != ver.len() || hor.is_empty() {
        return Err(usage(format!(
            "{} has {} frames and {} has {}: the captures must hold the same frames",
            args.hor.display(),
            hor.len(),
            args.ver.display(),
            ver.len()
        )));
    }
    let chained = started.elapsed();
    write_regular(&args.output, |file| {
        let file = std::io::BufWriter::new(file);
        let mut npz = if args.compress {
            raptr::npy::NpzWriter::new(file)
        } else {
            raptr::npy::NpzWriter::stored(file)
        };
        for (name, maps, grid) in [("hor", hor, &grids[0]), ("ver", ver, &grids[1])] {
            let shape = [maps.len(), t, grid.rows, grid.columns];
            let stacked = (0..maps.len())
                .flat_map(|b| stacked_positions(b, t))
                .flat_map(|f| maps[f].iter().copied());
            npz.put(name, &shape, stacked)?;
        }
        npz.finish()?;
        Ok(())
    })
    .map_err(Failure::bad_input)?;
    let total = started.elapsed();
    let per_pair = |d: std::time::Duration| d.as_secs_f64() * 1e3 / hor.len() as f64;
    eprintln!(
        "raptr-infer: {} frame pairs in {:.0} ms: {:.1} ms a pair ({:.1} ms reading and the chain, \
         {:.1} ms writing)",
        hor.len(),
        total.as_secs_f64() * 1e3,
        per_pair(total),
        per_pair(chained),
        per_pair(total - chained)
    );
    for (name, maps) in [("horizontal", hor), ("vertical", ver)] {
        let (sum, n) = maps
            .iter()
            .flatten()
            .filter(|&&v| v > 0.0)
            .fold((0.0f64, 0usize), |(s, n), &v| (s + (v as f64).ln(), n + 1));
        eprintln!(
            "raptr-infer: {name}: {} frames, mean log power {:.2} (MMVR's is about 17)",
            maps.len(),
            sum / n.max(1) as f64
        );
    }
    Ok(())
}

/// The reflectors of one synthetic person: joints and bone middles walking towards the radar.
fn person(seed: u64) -> Result<Vec<Reflector>, Failure> {
    let calib = load_calibration(None)?;
    let spec = SceneSpec {
        frames: 1,
        hor_shape: [8, 8],
        ver_shape: [8, 8],
        max_people: 1,
        fps: 15.0,
    };
    let scene = spec.render(seed, 0, &calib);
    let joints = scene
        .joints
        .first()
        .expect("a scene holds at least one person");
    let points = joints.iter().copied().chain(bone_middles(joints));
    Ok(points
        .map(|position| Reflector {
            position,
            velocity: [0.0, 0.0, -0.5],
            amplitude: 300.0,
        })
        .collect())
}

/// `simulate-raw`: writes both radars' captures frame by frame.
pub fn simulate_raw(args: SimulateRawArgs) -> Result<(), Failure> {
    let inputs = [
        Some(args.radar.as_path()),
        args.ver_radar.as_deref(),
        args.targets.as_deref(),
    ];
    for (flag, output) in [("--hor", &args.hor), ("--ver", &args.ver)] {
        refuse_input_as_output(flag, output, &inputs)?;
    }
    let radars = descriptions(&args.radar, args.ver_radar.as_deref())?;
    let reflectors = match (&args.targets, args.person) {
        (Some(path), _) => {
            let text = std::fs::read_to_string(path).map_err(|source| raptr::Error::Io {
                path: path.clone(),
                source,
            })?;
            serde_json::from_str::<Vec<Reflector>>(&text)
                .map_err(|e| usage(format!("--targets {}: {e}", path.display())))?
        }
        (None, Some(seed)) => person(seed)?,
        (None, None) => unreachable!("clap requires --targets or --person"),
    };
    let fps_ok = args.fps.is_finite() && args.fps > 0.0;
    if !(fps_ok && args.noise.is_finite() && args.noise >= 0.0) {
        return Err(usage(
            "--fps must be positive and --noise non-negative".into(),
        ));
    }
    let values = reflectors
        .iter()
        .flat_map(|r| r.position.iter().chain(&r.velocity).chain([&r.amplitude]));
    if !values.clone().all(|v| v.is_finite()) {
        return Err(usage(
            "--targets: every position, velocity and amplitude must be finite".into(),
        ));
    }
    for (view, (path, radar)) in [View::Horizontal, View::Vertical]
        .into_iter()
        .zip([(&args.hor, &radars[0]), (&args.ver, &radars[1])])
    {
        let mut rng = Rng::new(args.seed ^ (view as u64 + 1));
        write_atomic(path, |out| {
            for f in 0..args.frames {
                let frame = simulate_frame(
                    radar,
                    view,
                    &reflectors,
                    f as f64 / args.fps,
                    args.noise,
                    &mut rng,
                );
                out.write_all(&encode_frame(&frame, radar))
                    .with_context(|| format!("writing frame {f}"))?;
            }
            Ok(())
        })
        .map_err(Failure::bad_input)?;
    }
    Ok(())
}
