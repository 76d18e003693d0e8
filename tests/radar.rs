//! The radar front end: point targets land where they are, resolutions are c/2B and the
//! array's aperture, captures decode in both lane layouts, lost UDP packets are reported, and
//! the chain and simulator equal the NumPy reference (`weights/radar_ref.py`).

#![cfg(feature = "radar")]

use std::path::{Path, PathBuf};

use raptr::coords::AxisRange;
use raptr::radar::capture::{decode_frame, encode_frame};
use raptr::radar::description::SPEED_OF_LIGHT;
use raptr::radar::udp::{REORDER_WINDOW, UDP_HEADER_BYTES};
use raptr::radar::Complex32;
use raptr::radar::{
    simulate_frame, Dca1000Reader, Grid, HeatmapChain, LaneLayout, PacketGap, RadarDescription,
    RawFrame, Reflector, UdpFrame, UdpReader, View, Window,
};
use raptr::synth::Rng;
use raptr::{Isa, KernelPath};

mod common;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("weights/fixtures/radar")
        .join(name)
}

/// The IWR1843-like description of `weights/radar/iwr1843.json`.
fn iwr1843() -> RadarDescription {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/radar/iwr1843.json");
    RadarDescription::load(&path).unwrap()
}

fn moving(position: [f64; 3], amplitude: f64) -> Reflector {
    Reflector {
        position,
        velocity: [0.0, 0.0, -0.6],
        amplitude,
    }
}

/// The heatmap's brightest cell.
fn peak(map: &[f32], columns: usize) -> (usize, usize) {
    let k = map
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .unwrap()
        .0;
    (k / columns, k % columns)
}

#[test]
fn point_targets_land_in_their_cell_in_both_views() {
    let radar = iwr1843();
    let range_cell = radar.range_resolution_m();
    let angle_cell = radar.angle_resolution().unwrap();
    let mut rng = Rng::new(1);
    for view in [View::Horizontal, View::Vertical] {
        let grid = Grid::preset("mmvr", view).unwrap();
        let chain = HeatmapChain::new(&radar, &grid).unwrap();
        for position in [
            [0.0, 0.0, 2.0],
            [1.2, 0.4, 3.5],
            [-0.6, 1.5, 5.0],
            [2.5, -1.0, 6.5],
            [0.5, 0.8, 1.2],
        ] {
            let frame =
                simulate_frame(&radar, view, &[moving(position, 500.0)], 0.0, 5.0, &mut rng);
            let map = chain.heatmap(&frame).unwrap();
            let (row, column) = peak(&map, grid.columns);
            // Where the target is in this view's plane: its along-array coordinate, and its
            // distance from the array's axis as depth; a resolution cell is c/2B in range by
            // the aperture's 2/N in sin θ.
            let [along, across, depth] = view.array_axes(position);
            let want = polar_of(depth.hypot(across), along);
            let got = polar_of(grid.row_depth(row), grid.column_lateral(column));
            let cell_diagonal =
                grid_cell(grid.depth, grid.rows).hypot(grid_cell(grid.lateral, grid.columns));
            assert!(
                (got.0 - want.0).abs() <= range_cell + cell_diagonal,
                "{view} {position:?}: range {:.3} vs {:.3}",
                got.0,
                want.0
            );
            assert!(
                (got.1 - want.1).abs() <= angle_cell / 2.0,
                "{view} {position:?}: sin θ {:.3} vs {:.3}",
                got.1,
                want.1
            );
        }
    }
}

#[test]
fn every_kernel_path_gives_the_same_maps_bit_for_bit() {
    let radar = iwr1843();
    let mut rng = Rng::new(3);
    let targets = [
        moving([0.4, 0.2, 3.1], 500.0),
        moving([-1.1, 0.6, 5.3], 300.0),
    ];
    for (preset, view) in [("mmvr", View::Horizontal), ("hiber", View::Vertical)] {
        let chain = HeatmapChain::new(&radar, &Grid::preset(preset, view).unwrap()).unwrap();
        let frame = simulate_frame(&radar, view, &targets, 0.0, 5.0, &mut rng);
        let portable = chain
            .clone()
            .with_kernels(KernelPath::new(Isa::Portable).unwrap())
            .heatmap(&frame)
            .unwrap();
        assert!(portable.iter().any(|&v| v > 0.0));
        for path in KernelPath::available() {
            let map = chain.clone().with_kernels(path).heatmap(&frame).unwrap();
            let differ = map
                .iter()
                .zip(&portable)
                .filter(|(a, b)| a.to_bits() != b.to_bits());
            assert_eq!(differ.count(), 0, "{preset} on {path} against portable");
        }
    }
}

#[test]
fn a_lone_point_target_is_brightest_in_the_cell_that_holds_it() {
    // Noise-free, barely moving (clutter removal keeps it; TDM-MIMO's motion bias stays below a
    // millimetre), at ranges between range bins and angles across both grids, above and in
    // the radar's plane. Its place in a view: along the array as lateral, its distance from the
    // array's axis as depth. The brightest cell holds it, up to half a zero-padded range bin
    // (the range lobe's sampling) and the 3.4 mm · |sin θ| by which the array's middle, not its
    // first antenna, sees the range. Beyond |sin θ| = 2 / stretch - 1 (72.7° here) a target's
    // array phases are those of a mirror target towards the other end-fire (the antennas are
    // half a wavelength of the sweep's start apart, more than half of its middle's): no chain
    // tells them apart, so those angles are left out.
    let radar = iwr1843();
    let unambiguous = 2.0 / radar.angle_stretch() - 1.0;
    let mut checked = 0;
    for name in ["mmvr", "hiber"] {
        for view in [View::Horizontal, View::Vertical] {
            let grid = Grid::preset(name, view).unwrap();
            let chain = HeatmapChain::new(&radar, &grid).unwrap();
            let [l0, l1] = [grid.lateral.0, grid.lateral.1];
            for (k, depth) in [0.83, 2.47, 4.61, 7.38].into_iter().enumerate() {
                for f in [0.11, 0.47, 0.86] {
                    let lateral = l0 + (l1 - l0) * f;
                    let across: f64 = if k % 2 == 0 { 0.0 } else { 0.35 };
                    let seen = (depth * depth - across * across).sqrt();
                    let position = match view {
                        View::Horizontal => [lateral, across, seen],
                        View::Vertical => [across, lateral, seen],
                    };
                    let target = Reflector {
                        position,
                        velocity: [0.0, 0.0, -0.005],
                        amplitude: 500.0,
                    };
                    let sin = lateral / depth.hypot(lateral);
                    if sin.abs() > unambiguous {
                        continue;
                    }
                    let frame = simulate_frame(&radar, view, &[target], 0.0, 0.0, &mut Rng::new(0));
                    let map = chain.heatmap(&frame).unwrap();
                    let (row, column) = peak(&map, grid.columns);
                    let ([z0, z1], [x0, x1]) = grid.cell_bounds(row, column);
                    checked += 1;
                    let slack = radar.range_bin_m() / 2.0 + 3.4e-3 * sin.abs() + 1e-4;
                    assert!(
                        (z0 - slack..=z1 + slack).contains(&depth)
                            && (x0 - slack..=x1 + slack).contains(&lateral),
                        "{name} {view}: a target at depth {depth}, lateral {lateral:.3} is \
                         brightest in the cell of depths {z0:.3}..{z1:.3}, lateral \
                         {x0:.3}..{x1:.3}"
                    );
                }
            }
        }
    }
    assert!(checked >= 40, "{checked} targets checked");
}

/// `(range, sin θ)` of a `(depth, lateral)` point.
fn polar_of(depth: f64, lateral: f64) -> (f64, f64) {
    let range = depth.hypot(lateral);
    (range, lateral / range)
}

fn grid_cell(range: AxisRange, n: usize) -> f64 {
    (range.1 - range.0).abs() / n as f64
}

/// A description with rectangular windows and no clutter removal: the bare transforms.
fn bare(mut radar: RadarDescription) -> RadarDescription {
    radar.processing.range_window = Window::None;
    radar.processing.angle_window = Window::None;
    radar.processing.clutter_removal = false;
    radar
}

#[test]
fn range_and_angle_resolutions_are_c_over_2b_and_the_aperture() {
    let radar = bare(iwr1843());
    let bandwidth = radar.chirp_slope_hz_per_s * radar.adc_samples as f64 / radar.sample_rate_hz;
    assert!((radar.range_resolution_m() - SPEED_OF_LIGHT / (2.0 * bandwidth)).abs() < 1e-12);
    assert_eq!(
        radar.angle_resolution().unwrap(),
        2.0 / 8.0,
        "8 azimuth antennas"
    );
    let grid = Grid::preset("mmvr", View::Horizontal).unwrap();
    let chain = HeatmapChain::new(&radar, &grid).unwrap();
    // A static target at 60 range resolutions at broadside: its first nulls lie one
    // resolution (c / 2B: `pad` zero-padded range bins) away, and 2 / 8 in sin θ (64 / 8 = 8
    // angle columns) away.
    let pad = radar.range_bins() / radar.adc_samples;
    let bin = 60 * pad;
    let target = Reflector {
        position: [0.0, 0.0, bin as f64 * radar.range_bin_m()],
        velocity: [0.0; 3],
        amplitude: 1000.0,
    };
    let frame = simulate_frame(
        &radar,
        View::Horizontal,
        &[target],
        0.0,
        0.0,
        &mut Rng::new(0),
    );
    let polar = chain.polar(&frame).unwrap();
    let centre = polar.angles / 2;
    assert_eq!(polar.sin_theta(centre), 0.0);
    let top = polar.at(bin, centre);
    let mut best = (0, 0);
    for m in 0..polar.ranges {
        for j in 0..polar.angles {
            if polar.at(m, j) > polar.at(best.0, best.1) {
                best = (m, j);
            }
        }
    }
    assert_eq!(best, (bin, centre), "the peak is the target's bin");
    for (m, j) in [
        (bin - pad, centre),
        (bin + pad, centre),
        (bin, centre - 8),
        (bin, centre + 8),
    ] {
        let ratio = polar.at(m, j) / top;
        assert!(
            ratio < 1e-5,
            "({m}, {j}) holds {ratio:e} of the peak: not a null"
        );
    }
    // Halfway to the nulls the main lobe is still there.
    assert!(polar.at(bin, centre + 4) / top > 0.1);
}

/// The local maxima of `values` above `fraction` of the largest.
fn peaks(values: &[f32], fraction: f32) -> Vec<usize> {
    let top = values.iter().cloned().fold(0.0, f32::max);
    (1..values.len() - 1)
        .filter(|&i| {
            values[i] > values[i - 1] && values[i] >= values[i + 1] && values[i] > fraction * top
        })
        .collect()
}

#[test]
fn two_targets_farther_apart_than_the_resolution_give_two_peaks() {
    let radar = iwr1843();
    let grid = Grid::preset("mmvr", View::Horizontal).unwrap();
    let chain = HeatmapChain::new(&radar, &grid).unwrap();
    let dr = radar.range_resolution_m();
    let mut rng = Rng::new(2);
    // In range: 3 resolutions apart (the Hann window doubles the main lobe) at broadside.
    let frame = simulate_frame(
        &radar,
        View::Horizontal,
        &[
            moving([0.0, 0.0, 3.0], 500.0),
            moving([0.0, 0.0, 3.0 + 3.0 * dr], 500.0),
        ],
        0.0,
        1.0,
        &mut rng,
    );
    let polar = chain.polar(&frame).unwrap();
    let centre = polar.angles / 2;
    let profile: Vec<f32> = (0..polar.ranges).map(|m| polar.at(m, centre)).collect();
    assert_eq!(peaks(&profile, 0.3).len(), 2, "range profile {profile:?}");
    // One target alone gives one.
    let alone = simulate_frame(
        &radar,
        View::Horizontal,
        &[moving([0.0, 0.0, 3.0], 500.0)],
        0.0,
        1.0,
        &mut rng,
    );
    let polar = chain.polar(&alone).unwrap();
    let profile: Vec<f32> = (0..polar.ranges).map(|m| polar.at(m, centre)).collect();
    assert_eq!(peaks(&profile, 0.3).len(), 1);
    // In angle: sin θ 0.6 apart, more than 2 / 8, at the same range.
    let r = 4.0;
    let at = |s: f64| moving([r * s, 0.0, r * (1.0 - s * s).sqrt()], 500.0);
    let frame = simulate_frame(
        &radar,
        View::Horizontal,
        &[at(-0.3), at(0.3)],
        0.0,
        1.0,
        &mut rng,
    );
    let polar = chain.polar(&frame).unwrap();
    let bin = (r / radar.range_bin_m()).round() as usize;
    let cut: Vec<f32> = (0..polar.angles).map(|j| polar.at(bin, j)).collect();
    let found = peaks(&cut, 0.3);
    assert_eq!(found.len(), 2, "angle cut {cut:?}");
    for (j, want) in found.iter().zip([-0.3, 0.3]) {
        assert!((polar.sin_theta(*j) - want).abs() <= 2.0 / polar.angles as f64 * 1.5);
    }
}

#[test]
fn clutter_removal_and_the_zero_doppler_bin_drop_static_reflectors() {
    let grid = Grid::preset("mmvr", View::Horizontal).unwrap();
    let still = Reflector {
        position: [0.5, 0.0, 2.5],
        velocity: [0.0; 3],
        amplitude: 800.0,
    };
    let walking = moving([-0.5, 0.0, 4.5], 800.0);
    let frame = simulate_frame(
        &iwr1843(),
        View::Horizontal,
        &[still.clone(), walking.clone()],
        0.0,
        0.0,
        &mut Rng::new(3),
    );
    let cell_power = |radar: &RadarDescription, r: &Reflector| {
        let chain = HeatmapChain::new(radar, &grid).unwrap();
        let map = chain.heatmap(&frame).unwrap();
        let (i, j) = grid
            .cell_of(r.position[2].hypot(r.position[1]), r.position[0])
            .unwrap();
        // The brightest of the 5 x 5 cells around the target.
        let mut best = 0.0f32;
        for a in i.saturating_sub(2)..(i + 3).min(grid.rows) {
            for b in j.saturating_sub(2)..(j + 3).min(grid.columns) {
                best = best.max(map[a * grid.columns + b]);
            }
        }
        best
    };
    let mut kept = iwr1843();
    kept.processing.clutter_removal = false;
    let (still_kept, walking_kept) = (cell_power(&kept, &still), cell_power(&kept, &walking));
    let removed = iwr1843();
    assert!(removed.processing.clutter_removal);
    assert!(cell_power(&removed, &still) < 1e-4 * still_kept);
    assert!(cell_power(&removed, &walking) > 0.5 * walking_kept);
    // Without clutter removal, a Doppler FFT that leaves out the zero bin does the same.
    let mut doppler = kept.clone();
    doppler.processing.doppler = Some(raptr::radar::description::DopplerProcessing {
        window: Window::None,
        exclude_bins: 1,
    });
    assert!(cell_power(&doppler, &still) < 1e-4 * still_kept);
    assert!(cell_power(&doppler, &walking) > 0.5 * walking_kept);
}

#[test]
fn keeping_every_doppler_bin_is_the_power_summed_over_chirps() {
    let radar = iwr1843();
    let grid = Grid::preset("mmvr", View::Vertical).unwrap();
    let frame = simulate_frame(
        &radar,
        View::Vertical,
        &[
            moving([0.3, 0.2, 3.0], 600.0),
            moving([-0.4, -0.5, 5.0], 300.0),
        ],
        0.0,
        20.0,
        &mut Rng::new(4),
    );
    let summed = HeatmapChain::new(&radar, &grid)
        .unwrap()
        .polar(&frame)
        .unwrap();
    let mut with_doppler = radar.clone();
    with_doppler.processing.doppler = Some(raptr::radar::description::DopplerProcessing {
        window: Window::None,
        exclude_bins: 0,
    });
    let fft = HeatmapChain::new(&with_doppler, &grid)
        .unwrap()
        .polar(&frame)
        .unwrap();
    let top = summed.power.iter().cloned().fold(0.0, f32::max);
    let worst = summed
        .power
        .iter()
        .zip(&fft.power)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(worst <= 1e-4 * top, "Parseval: {worst:e} of {top:e}");
}

/// A description for the layout tests: 4 samples, 2 chirps, 4 receivers.
fn small(lanes: LaneLayout) -> RadarDescription {
    let mut r = iwr1843();
    r.adc_samples = 4;
    r.chirps_per_frame = 3;
    r.lanes = lanes;
    r.processing.doppler = None;
    r
}

#[test]
fn captures_decode_in_both_lane_layouts() {
    // Two-lane: per chirp and receiver, [I0, I1, Q0, Q1] groups.
    let radar = small(LaneLayout::TwoLane);
    let values: Vec<i16> = (0..radar.frame_bytes() as i16 / 2).collect();
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let frame = decode_frame(&bytes, &radar).unwrap();
    assert_eq!(frame.samples[0], Complex32::new(0.0, 2.0));
    assert_eq!(frame.samples[1], Complex32::new(1.0, 3.0));
    assert_eq!(frame.samples[2], Complex32::new(4.0, 6.0));
    // Sample 0 of RX1 of chirp 0 starts after RX0's 4 samples (8 values).
    assert_eq!(frame.samples[4], Complex32::new(8.0, 10.0));
    assert_eq!(encode_frame(&frame, &radar), bytes);
    // Four-lane: per chirp and sample, [I_rx0..I_rx3, Q_rx0..Q_rx3].
    let radar = small(LaneLayout::FourLane);
    let frame = decode_frame(&bytes, &radar).unwrap();
    let at = |rx: usize, s: usize| frame.samples[rx * radar.adc_samples + s];
    assert_eq!(at(0, 0), Complex32::new(0.0, 4.0));
    assert_eq!(at(3, 0), Complex32::new(3.0, 7.0));
    assert_eq!(at(1, 1), Complex32::new(9.0, 13.0));
    assert_eq!(encode_frame(&frame, &radar), bytes);
}

#[test]
fn a_truncated_last_frame_is_reported_not_guessed() {
    let radar = small(LaneLayout::TwoLane);
    let mut bytes = vec![0u8; 2 * radar.frame_bytes() + 10];
    bytes[0] = 1;
    let mut reader = Dca1000Reader::new(bytes.as_slice(), "cut.bin", &radar);
    assert_eq!(reader.next_frame().unwrap().unwrap().samples[0].re, 1.0);
    assert!(reader.next_frame().unwrap().is_some());
    let e = reader.next_frame().unwrap_err().to_string();
    assert!(
        e.contains("cut.bin") && e.contains("frame 2") && e.contains("10 of"),
        "{e}"
    );
    let mut empty = Dca1000Reader::new(&[][..], "empty.bin", &radar);
    assert!(empty.next_frame().unwrap().is_none());
}

/// A capture's bytes as UDP packets of `data` bytes each: (sequence from 1, byte count).
fn packets(stream: &[u8], data: usize) -> Vec<Vec<u8>> {
    raptr::radar::Packetizer::new(UDP_HEADER_BYTES + data)
        .unwrap()
        .packets(stream)
}

#[test]
fn lost_udp_packets_are_reported_and_spoil_only_their_frames() {
    let radar = small(LaneLayout::TwoLane);
    let frame_bytes = radar.frame_bytes();
    let stream: Vec<u8> = (0..4 * frame_bytes).map(|i| (i * 7 % 251) as u8).collect();
    let data = 40;
    let mut all = packets(&stream, data);
    let read = |packets: &[Vec<u8>]| {
        let (frames, gaps, _) = read_dump(packets, &radar, data);
        (frames, gaps)
    };
    let whole = |i: usize| {
        UdpFrame::Complete(
            decode_frame(&stream[i * frame_bytes..(i + 1) * frame_bytes], &radar).unwrap(),
        )
    };
    let (frames, gaps) = read(&all);
    assert!(gaps.is_empty());
    assert_eq!(frames, (0..4).map(whole).collect::<Vec<_>>());
    // Lose the packet holding bytes 200..240: inside frame 1.
    let lost = 200 / data;
    all.remove(lost);
    let (frames, gaps) = read(&all);
    assert_eq!(
        gaps,
        vec![PacketGap {
            after_sequence: lost as u32,
            missing_packets: 1,
            missing_bytes: data as u64
        }]
    );
    assert_eq!(frames.len(), 4);
    let spoiled: Vec<usize> = (0..4)
        .filter(|&i| matches!(frames[i], UdpFrame::Incomplete { .. }))
        .collect();
    let first = lost * data / frame_bytes;
    let last = ((lost + 1) * data - 1) / frame_bytes;
    assert_eq!(spoiled, (first..=last).collect::<Vec<_>>());
    for i in (0..4).filter(|i| !spoiled.contains(i)) {
        assert_eq!(frames[i], whole(i));
    }
    // Losing whole frames gives one entry for them, between the partly lost ones.
    let mut many = packets(&stream, data);
    assert_eq!(frame_bytes, 192);
    many.drain(1..11); // bytes 40..440: frames 0 to 2, frame 1 whole
    let (frames, gaps) = read(&many);
    assert_eq!(gaps.len(), 1);
    assert_eq!((gaps[0].missing_packets, gaps[0].missing_bytes), (10, 400));
    let covered: Vec<(usize, usize)> = frames
        .iter()
        .map(|f| match f {
            UdpFrame::Incomplete { index, frames, .. } => (*index, *frames),
            UdpFrame::Complete(_) => (usize::MAX, 1),
        })
        .collect();
    assert_eq!(covered, [(0, 1), (1, 1), (2, 1), (usize::MAX, 1)]);
    // A byte count that jumps further than its missing packets can hold is an error.
    let mut jump = packets(&stream, data);
    jump.remove(2);
    jump[2][4..10].copy_from_slice(&(10_000u64).to_le_bytes()[..6]);
    let err = first_error(&jump.concat(), &radar, data);
    assert!(
        err.contains("more than its 1 missing packets can hold"),
        "{err}"
    );
}

/// Two neighbouring packets swapped were refused ("packets out of order or repeated"): each
/// packet is placed by its byte count, reordering within the window is undone, identical
/// duplicates are dropped, and only conflicting data is an error.
#[test]
fn udp_packets_reordered_or_repeated_are_put_back_in_place() {
    let radar = small(LaneLayout::TwoLane);
    let frame_bytes = radar.frame_bytes();
    // Whole packets only (a dump's packets are all full but its last), and more of them than
    // the window holds.
    let stream: Vec<u8> = (0..20 * frame_bytes).map(|i| (i * 7 % 251) as u8).collect();
    let data = 48;
    assert!(stream.len().is_multiple_of(data) && stream.len() / data > REORDER_WINDOW + 1);
    let read = |packets: &[Vec<u8>]| read_dump(packets, &radar, data);
    let (whole, none, _) = read(&packets(&stream, data));
    assert!(none.is_empty());
    assert_eq!(whole.len(), 20);
    // Neighbours swapped, one packet moved back by the whole window less one, duplicates next
    // to their original and further away: the same frames, no gap.
    let mut mixed = packets(&stream, data);
    mixed.swap(2, 3);
    let moved = mixed.remove(1);
    mixed.insert(REORDER_WINDOW, moved);
    let copy = mixed[5].clone();
    mixed.insert(6, copy);
    let copy = mixed[0].clone();
    mixed.insert(9, copy);
    let (frames, gaps, counts) = read(&mixed);
    assert!(gaps.is_empty(), "{gaps:?}");
    assert_eq!(frames, whole);
    assert_eq!((counts.duplicates, counts.late), (2, 0));
    // A packet further back than the window: its bytes are declared lost when the window
    // fills, and it is dropped as late when it comes.
    let mut late = packets(&stream, data);
    let moved = late.remove(0);
    late.insert(REORDER_WINDOW + 1, moved);
    let (frames, gaps, counts) = read(&late);
    assert_eq!(gaps.len(), 1);
    assert_eq!(
        (gaps[0].missing_packets, gaps[0].missing_bytes),
        (1, data as u64)
    );
    assert!(matches!(frames[0], UdpFrame::Incomplete { index: 0, .. }));
    assert_eq!(&frames[1..], &whole[1..]);
    assert_eq!(counts.late, 1);
    // The same bytes with other data, or the same sequence number for other bytes, conflict.
    let mut conflicting = packets(&stream, data);
    let mut other = conflicting[2].clone();
    other[UDP_HEADER_BYTES] ^= 1;
    conflicting.insert(4, other);
    let err = first_error(&conflicting.concat(), &radar, data);
    assert!(
        err.contains("differs from the data already received"),
        "{err}"
    );
    let mut conflicting = packets(&stream, data);
    let mut other = conflicting[6].clone();
    other[..4].copy_from_slice(&conflicting[5][..4]);
    conflicting[6] = other;
    let err = first_error(&conflicting.concat(), &radar, data);
    assert!(err.contains("older than data already placed"), "{err}");
}

/// Every frame of a dump of `packets` of `data` bytes each, its gaps and its packet counts.
fn read_dump(
    packets: &[Vec<u8>],
    radar: &RadarDescription,
    data: usize,
) -> (Vec<UdpFrame>, Vec<PacketGap>, raptr::radar::PacketCounts) {
    let bytes = packets.concat();
    let mut reader =
        UdpReader::new(bytes.as_slice(), "dump", radar, UDP_HEADER_BYTES + data).unwrap();
    let mut frames = Vec::new();
    while let Some(f) = reader.next_frame().unwrap() {
        frames.push(f);
    }
    (frames, reader.gaps().to_vec(), reader.counts().clone())
}

/// The error that reading a UDP dump of `data`-byte packets ends with.
fn first_error(dump: &[u8], radar: &RadarDescription, data: usize) -> String {
    let mut reader = UdpReader::new(dump, "dump", radar, UDP_HEADER_BYTES + data).unwrap();
    loop {
        match reader.next_frame() {
            Ok(Some(_)) => continue,
            Ok(None) => panic!("the dump was read without an error"),
            Err(e) => return e.to_string(),
        }
    }
}

/// The `name` array of an `.npz` file, with its shape.
fn expected<T: npyz::Deserialize>(npz: &Path, name: &str) -> (Vec<u64>, Vec<T>) {
    let mut archive = npyz::npz::NpzArchive::open(npz).unwrap();
    let array = archive.by_name(name).unwrap().unwrap();
    (array.shape().to_vec(), array.into_vec().unwrap())
}

#[test]
fn the_chain_and_the_simulator_equal_the_numpy_reference() {
    for case in ["two-lane", "four-lane"] {
        let spec: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(fixture(&format!("{case}.json"))).unwrap(),
        )
        .unwrap();
        let radar = RadarDescription::from_json(&spec["radar"].to_string()).unwrap();
        let grid: Grid = serde_json::from_value(spec["grid"].clone()).unwrap();
        let view: View = serde_json::from_value(spec["view"].clone()).unwrap();
        let chain = HeatmapChain::new(&radar, &grid).unwrap();
        let capture = fixture(&format!("{case}.bin"));
        let mut reader = Dca1000Reader::open(&capture, &radar).unwrap();
        let npz = fixture(&format!("{case}-expected.npz"));
        let (polar_shape, want_polar) = expected::<f64>(&npz, "polar");
        let (_, want_map) = expected::<f64>(&npz, "heatmap");
        let frames = polar_shape[0] as usize;
        let polar_size = want_polar.len() / frames;
        let map_size = want_map.len() / frames;
        let reflectors: Vec<Reflector> =
            serde_json::from_value(spec["reflectors"].clone()).unwrap();
        let bytes = std::fs::read(&capture).unwrap();
        for f in 0..frames {
            let frame = reader.next_frame().unwrap().unwrap();
            let polar = chain.polar(&frame).unwrap();
            let map = chain.heatmap(&frame).unwrap();
            for (got, want, what) in [
                (
                    &polar.power,
                    &want_polar[f * polar_size..][..polar_size],
                    "polar",
                ),
                (&map, &want_map[f * map_size..][..map_size], "heatmap"),
            ] {
                let top = want.iter().cloned().fold(0.0, f64::max);
                let worst = got
                    .iter()
                    .zip(want)
                    .map(|(&g, &w)| (g as f64 - w).abs())
                    .fold(0.0, f64::max);
                // Relative to the map's peak (f32 FFTs against float64).
                assert!(
                    worst <= 1e-4 * top,
                    "{case} frame {f} {what}: {:e} of the peak",
                    worst / top
                );
            }
            // The simulator: the same reflectors, noise-free, within one LSB of NumPy's.
            let start = spec["frame_starts"][f].as_f64().unwrap();
            let simulated = simulate_frame(&radar, view, &reflectors, start, 0.0, &mut Rng::new(0));
            let reference = decode_frame(
                &bytes[f * radar.frame_bytes()..][..radar.frame_bytes()],
                &radar,
            )
            .unwrap();
            let worst = max_component_difference(&simulated, &reference);
            assert!(
                worst <= 1.0,
                "{case} frame {f}: simulation off by {worst} counts"
            );
        }
        assert!(reader.next_frame().unwrap().is_none());
    }
}

fn max_component_difference(a: &RawFrame, b: &RawFrame) -> f32 {
    a.samples
        .iter()
        .zip(&b.samples)
        .map(|(x, y)| (x.re.round() - y.re).abs().max((x.im.round() - y.im).abs()))
        .fold(0.0, f32::max)
}

#[test]
fn bad_descriptions_name_the_key() {
    let good = serde_json::to_value(iwr1843()).unwrap();
    let cases: Vec<(serde_json::Value, &str)> = vec![
        (serde_json::json!({"tx": 0}), "`tx` 0"),
        (serde_json::json!({"tdm_order": [0, 0, 1]}), "tdm_order"),
        (
            serde_json::json!({"chirps_per_frame": 100}),
            "multiple of `tx`",
        ),
        (
            serde_json::json!({"virtual_antennas": [[0, 0]]}),
            "virtual_antennas",
        ),
        (
            serde_json::json!({"sample_rate_hz": -1.0}),
            "sample_rate_hz",
        ),
        (serde_json::json!({"adc_samples": 100000}), "adc_samples"),
        (
            serde_json::json!({"chirp_period_s": 1e-6}),
            "chirp_period_s",
        ),
        (
            serde_json::json!({"lanes": "four_lane", "rx": 2, "virtual_antennas": [[0,0],[1,0],[2,0],[3,0],[4,0],[5,0]]}),
            "four-lane",
        ),
        (serde_json::json!({"colour": 1}), "colour"),
        (
            serde_json::json!({"processing": {"angle_bins": 4}}),
            "does not fit",
        ),
        (
            serde_json::json!({"processing": {"angle_bins": 64, "doppler": {"exclude_bins": 40}}}),
            "exclude_bins",
        ),
        (
            serde_json::json!({"processing": {"angle_bins": 64, "range_bins": 100}}),
            "`processing.range_bins` 100 must be even and at least `adc_samples` 256",
        ),
        (
            serde_json::json!({"processing": {"angle_bins": 64, "range_bins": 32768}}),
            "`processing.range_bins` 32768 must be within",
        ),
    ];
    for (patch, want) in cases {
        let mut json = good.clone();
        for (k, v) in patch.as_object().unwrap() {
            json[k] = v.clone();
        }
        let e = RadarDescription::from_json(&json.to_string())
            .unwrap_err()
            .to_string();
        assert!(e.contains(want), "{patch}: expected {want:?} in {e}");
    }
}

#[test]
fn a_chain_that_would_take_too_long_a_frame_is_refused_before_it_is_built() {
    // The most range bins and an antenna 1023 half wavelengths out: millions of pieces of arc of
    // 1024 lags a frame. Refused, naming why, without building them.
    let mut radar = iwr1843();
    radar.processing.range_bins = Some(16384);
    radar.processing.angle_bins = 1024;
    radar.virtual_antennas[11] = [1023.0, 0.0];
    radar.validate().unwrap();
    let grid = Grid::preset("mmvr", View::Horizontal).unwrap();
    let e = HeatmapChain::new(&radar, &grid).unwrap_err().to_string();
    assert!(e.contains("lag terms") && e.contains("1024 lags"), "{e}");
}

#[test]
fn simulated_captures_become_the_main_commands_input() {
    let dir = common::scratch("radar", "cli");
    let path = |n: &str| dir.join(n).to_str().unwrap().to_string();
    let radar = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/radar/iwr1843.json");
    let radar = radar.to_str().unwrap();
    let target: [f64; 3] = [0.8, 0.3, 3.0];
    std::fs::write(
        path("targets.json"),
        serde_json::json!([{"position": target, "velocity": [0.0, 0.0, -0.5], "amplitude": 400.0}])
            .to_string(),
    )
    .unwrap();
    let ok = |args: &[&str]| {
        let o = common::run(args);
        assert!(
            o.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        o
    };
    let (h, v) = (path("h.bin"), path("v.bin"));
    let simulate = [
        "simulate-raw",
        "--radar",
        radar,
        "--frames",
        "3",
        "--hor",
        &h,
        "--ver",
        &v,
    ];
    ok(&[&simulate[..], &["--targets", &path("targets.json")]].concat());
    assert_eq!(
        std::fs::metadata(&h).unwrap().len(),
        3 * iwr1843().frame_bytes() as u64
    );
    let maps = path("maps.npz");
    let o = ok(&[
        "heatmaps", "--hor", &h, "--ver", &v, "--radar", radar, "-o", &maps,
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("mean log power"), "{stderr}");
    assert!(
        stderr.contains("3 frame pairs in ") && stderr.contains("ms a pair"),
        "{stderr}"
    );
    // Stored as it is by default: the file holds every value's 4 bytes; `--compress` deflates
    // to the same arrays.
    let raw = 2 * 3 * 4 * 256 * 128 * 4;
    let stored = std::fs::metadata(&maps).unwrap().len();
    assert!(stored >= raw && stored < raw + 4096, "{stored} bytes");
    let deflated = path("deflated.npz");
    ok(&[
        "heatmaps",
        "--hor",
        &h,
        "--ver",
        &v,
        "--radar",
        radar,
        "-o",
        &deflated,
        "--compress",
    ]);
    assert!(std::fs::metadata(&deflated).unwrap().len() < stored);
    for key in ["hor", "ver"] {
        assert_eq!(
            expected::<f32>(Path::new(&deflated), key),
            expected::<f32>(Path::new(&maps), key)
        );
    }
    let (shape, hor) = expected::<f32>(Path::new(&maps), "hor");
    assert_eq!(
        shape,
        [3, 4, 256, 128],
        "a sample a frame, T = 4 of the bundled model"
    );
    let frame = 256 * 128;
    let map = |sample: usize, t: usize| &hor[(sample * 4 + t) * frame..][..frame];
    // Sample 1 stacks frames [1, 1, 0, 1].
    assert_eq!(map(1, 0), map(1, 3));
    assert_eq!(map(1, 2), map(0, 3));
    assert_ne!(map(1, 3), map(0, 3));
    let peak_at = peak(map(2, 3), 128);
    let grid = Grid::preset("mmvr", View::Horizontal).unwrap();
    let (got_depth, got_lateral) = (grid.row_depth(peak_at.0), grid.column_lateral(peak_at.1));
    assert!(
        (got_depth - target[2].hypot(target[1])).abs() < 0.15,
        "depth {got_depth}"
    );
    assert!(
        (got_lateral - target[0]).abs() < 0.3,
        "lateral {got_lateral}"
    );
    let o = ok(&[&maps, "-o", "-", "--threshold", "0"]);
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["summary"]["samples"], 3);
    // A synthetic person works as targets too.
    let (ph, pv) = (path("person-h.bin"), path("person-v.bin"));
    let person = [
        "simulate-raw",
        "--radar",
        radar,
        "--person",
        "3",
        "--hor",
        &ph,
        "--ver",
        &pv,
    ];
    ok(&person);
    assert_eq!(
        std::fs::metadata(&pv).unwrap().len(),
        8 * iwr1843().frame_bytes() as u64
    );

    // A capture cut inside its last frame is refused, naming the frame.
    let bytes = std::fs::read(&v).unwrap();
    std::fs::write(&v, &bytes[..bytes.len() - 100]).unwrap();
    let o = common::run(&[
        "heatmaps", "--hor", &h, "--ver", &v, "--radar", radar, "-o", &maps,
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("v.bin") && err.contains("frame 2 is truncated"),
        "{err}"
    );
    // Captures of different lengths are refused.
    std::fs::write(&v, &bytes[..2 * iwr1843().frame_bytes()]).unwrap();
    let o = common::run(&[
        "heatmaps", "--hor", &h, "--ver", &v, "--radar", radar, "-o", &maps,
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("same frames"));

    // As UDP packets: the same heatmaps; a lost packet is an error naming it.
    let packets_of = |bytes: &[u8]| packets(bytes, 1456);
    let hor_bytes = std::fs::read(&h).unwrap();
    std::fs::write(path("h.udp"), packets_of(&hor_bytes).concat()).unwrap();
    std::fs::write(path("v.udp"), packets_of(&hor_bytes).concat()).unwrap();
    let udp = [
        "heatmaps",
        "--capture",
        "udp",
        "--hor",
        &path("h.udp"),
        "--radar",
        radar,
    ];
    ok(&[&udp[..], &["--ver", &path("v.udp"), "-o", &path("udp.npz")]].concat());
    let (_, from_udp) = expected::<f32>(Path::new(&path("udp.npz")), "hor");
    assert_eq!(from_udp, hor);
    let mut lossy = packets_of(&hor_bytes);
    lossy.remove(10);
    std::fs::write(path("v.udp"), lossy.concat()).unwrap();
    let o = common::run(&[&udp[..], &["--ver", &path("v.udp"), "-o", &path("udp.npz")]].concat());
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("frame 0 lost 1456 bytes") && err.contains("after sequence 10"),
        "{err}"
    );
}

/// Raw frames through `RadarPoseStream` give the poses of the offline path (each frame's chain,
/// the windows stacked as `heatmaps` stacks them, `Estimator::infer`) bit for bit; a lost frame
/// restarts the window, and its windows are those of a new recording.
#[test]
fn a_radar_stream_gives_the_offline_paths_poses_and_restarts_at_a_gap() {
    use raptr::radar::{decode_adc, RadarPoseStream};
    use raptr::window::stacked_positions;
    use raptr::{Estimator, InferOptions, LoadOptions};
    use std::sync::Arc;

    let radar = iwr1843();
    let estimator = Arc::new(Estimator::bundled(&LoadOptions::default()).unwrap());
    let t = estimator.model().config().num_frames;
    let views = [View::Horizontal, View::Vertical];
    let grids = views.map(|v| Grid::preset("mmvr", v).unwrap());
    let reflectors = [
        moving([0.2, 0.1, 3.0], 300.0),
        moving([-0.1, 0.6, 3.1], 200.0),
    ];
    // Frames 0-3, then 5-6: frame 4 was lost.
    let ids = [0u64, 1, 2, 3, 5, 6];
    let frames: Vec<[RawFrame; 2]> = ids
        .iter()
        .map(|&id| {
            views.map(|view| {
                let mut rng = Rng::new(id * 2 + view as u64);
                let frame =
                    simulate_frame(&radar, view, &reflectors, id as f64 / 20.0, 2.0, &mut rng);
                // As a DCA1000 sends it: int16 values.
                decode_frame(&encode_frame(&frame, &radar), &radar).unwrap()
            })
        })
        .collect();
    let options = InferOptions {
        threshold: 0.0,
        ..InferOptions::default()
    };
    let mut stream = RadarPoseStream::new(
        Arc::clone(&estimator),
        [radar.clone(), radar.clone()],
        grids.clone(),
        options.clone(),
    )
    .unwrap();
    let online: Vec<_> = ids
        .iter()
        .zip(&frames)
        .map(|(&id, [h, v])| stream.push(id, h, v).unwrap())
        .collect();
    let restarted: Vec<bool> = online.iter().map(|w| w.restarted).collect();
    assert_eq!(restarted, [true, false, false, false, true, false]);

    // Offline: each recording's maps, stacked a sample a frame.
    let chains = [0, 1].map(|v| HeatmapChain::new(&radar, &grids[v]).unwrap());
    let maps: Vec<[Vec<f32>; 2]> = frames
        .iter()
        .map(|pair| [0, 1].map(|v| chains[v].heatmap(&pair[v]).unwrap()))
        .collect();
    let mut offline = Vec::new();
    for recording in [0..4, 4..6] {
        let n = recording.len();
        let stack = |v: usize| {
            let grid = &grids[v];
            let values: Vec<f32> = (0..n)
                .flat_map(|b| stacked_positions(b, t))
                .flat_map(|f| maps[recording.start + f][v].iter().copied())
                .collect();
            ndarray::Array4::from_shape_vec((n, t, grid.rows, grid.columns), values).unwrap()
        };
        let (hor, ver) = (stack(0), stack(1));
        offline.extend(estimator.infer(&hor, &ver, &options).unwrap());
    }
    for ((window, want), id) in online.iter().zip(&offline).zip(ids) {
        assert_eq!(window.poses.frame_id, id);
        let got = window.poses.outcome.as_ref().unwrap();
        let want = want.as_ref().unwrap();
        assert!(!want.is_empty(), "threshold 0 reports every query");
        assert_eq!(got.len(), want.len(), "frame {id}");
        for (g, w) in got.iter().zip(want) {
            assert_eq!(
                (g.score, &g.joints),
                (w.score, &w.joints),
                "frame {id}: not bit-identical"
            );
        }
    }

    // ADC values as the DCA1000 sends them give the same window; a frame of the wrong length
    // is an error naming the frame and radar, and leaves the stream as it was.
    let adc = |frame: &RawFrame| -> Vec<i16> {
        encode_frame(frame, &radar)
            .chunks_exact(2)
            .map(|b| i16::from_le_bytes([b[0], b[1]]))
            .collect()
    };
    let (hor, ver) = (adc(&frames[5][0]), adc(&frames[5][1]));
    assert_eq!(decode_adc(&hor, &radar).unwrap(), frames[5][0]);
    let e = stream.push_adc(7, &hor[1..], &ver).unwrap_err().to_string();
    assert!(
        e.contains("frame 7, horizontal radar") && e.contains("int16 values"),
        "{e}"
    );
    stream.reset();
    let again = stream
        .push_adc(0, &adc(&frames[0][0]), &adc(&frames[0][1]))
        .unwrap();
    assert!(again.restarted);
    let scores_and_joints = |w: &raptr::radar::RadarWindow| -> Vec<_> {
        let poses = w.poses.outcome.as_ref().unwrap();
        poses.iter().map(|p| (p.score, p.joints.clone())).collect()
    };
    assert_eq!(scores_and_joints(&again), scores_and_joints(&online[0]));
}
