//! The kernels alone: the backbone's convolutions at hiber resolution (both views, batch 1) with
//! their GFLOP/s, and the two deformable samplings at hiber sizes.
//!
//! `cargo bench -p raptr-kernels` (threads: `RAYON_NUM_THREADS`; kernel path: `RAPTR_KERNELS`,
//! named in every group).

use std::time::Duration;

use candle_core::{Device, Tensor};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use raptr_kernels::conv::{ConvGeometry, ConvMethod, FeatureMap, MapBuffers, PackedConv};
use raptr_kernels::{DeformSampling, KernelPath, ViewLayout};

/// The kernel path of `RAPTR_KERNELS` (the best one when unset).
fn path() -> KernelPath {
    KernelPath::from_env().unwrap_or_else(|e| panic!("{e}"))
}

fn values(n: usize, seed: u32) -> Vec<f32> {
    (0..n)
        .map(|i| {
            ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 8) as f32
                / (1u32 << 24) as f32
                - 0.5
        })
        .collect()
}

fn convolutions(c: &mut Criterion) {
    let mut group = c.benchmark_group(format!("conv {}", path()));
    group.measurement_time(Duration::from_secs(3));
    // (name, cin, cout, kernel, stride, rows, cols): ResNet-18 at 160 x 200, two views.
    let shapes = [
        ("stem 7x7 4->64 /2", 4, 64, 7, 2, 160, 200),
        ("3x3 64->64 40x50", 64, 64, 3, 1, 40, 50),
        ("3x3 64->128 /2", 64, 128, 3, 2, 40, 50),
        ("3x3 128->128 20x25", 128, 128, 3, 1, 20, 25),
        ("3x3 256->256 10x13", 256, 256, 3, 1, 10, 13),
        ("3x3 512->512 5x7", 512, 512, 3, 1, 5, 7),
        // The encoder's linears: 665 tokens of each view as a row of a 1x1 convolution.
        ("linear 128->1024 1330 tokens", 128, 1024, 1, 1, 1, 665),
        ("linear 1024->128 1330 tokens", 1024, 128, 1, 1, 1, 665),
        ("linear 128->128 1330 tokens", 128, 128, 1, 1, 1, 665),
    ];
    for (name, cin, cout, kernel, stride, rows, cols) in shapes {
        let g = ConvGeometry {
            cin,
            cout,
            kernel,
            stride,
            padding: kernel / 2,
        };
        let data = values(2 * cin * rows * cols, 3);
        let x = FeatureMap::from_nchw(&data, [2, cin, rows, cols], kernel / 2).unwrap();
        let (r, cc) = g.output(rows, cols).unwrap();
        // Throughput in the direct method's multiply-adds, whatever the method.
        let flops = 2 * 2 * cout * r * cc * cin * kernel * kernel;
        group.throughput(Throughput::Elements(flops as u64));
        let mut methods = vec![ConvMethod::Direct];
        if ConvMethod::winograd_fits(g) {
            methods.push(ConvMethod::Winograd);
        }
        for method in methods {
            let weight = values(cout * cin * kernel * kernel, 1);
            let conv = PackedConv::with_method(g, &weight, None, &values(cout, 2), path(), method)
                .unwrap();
            let chosen = if ConvMethod::fastest(g) == method {
                ", the model's"
            } else {
                ""
            };
            group.bench_function(format!("{name} ({method:?}{chosen})"), |b| {
                let mut buffers = MapBuffers::default();
                b.iter(|| {
                    let y = conv
                        .forward_with(&x, None, true, kernel / 2, &mut buffers)
                        .unwrap();
                    buffers.recycle(y);
                })
            });
        }
    }
    group.finish();
}

fn samplings(c: &mut Criterion) {
    let dev = Device::Cpu;
    let mut group = c.benchmark_group(format!("deform sampling {}", path()));
    let hor = vec![(20, 25), (10, 13), (5, 7)];
    // Encoder: 665 queries of one view sampling the other, 8 heads, 3 levels, 4 points.
    let enc = DeformSampling::new(
        vec![ViewLayout {
            levels: hor.clone(),
            col_axis: 0,
            row_axis: 1,
        }],
        2,
        path(),
    )
    .unwrap();
    // As the model runs them: straight from the query projection (offsets, logits and, for
    // the decoder, the view-mask logits), softmax and locations in the kernel.
    let n = enc.tokens();
    let value = Tensor::from_vec(values(2 * n * 128, 4), (2, n, 8, 16), &dev).unwrap();
    let projected = Tensor::from_vec(
        values(2 * n * 8 * 3 * 4 * 3, 5),
        (2, n, 8 * 3 * 4 * 3),
        &dev,
    )
    .unwrap();
    let reference = Tensor::from_vec(values(n * 2, 6), (1, n, 1, 2), &dev).unwrap();
    let reference = (reference + 0.5).unwrap();
    group.bench_function("encoder (2 x 665 queries)", |b| {
        b.iter(|| {
            enc.forward_projected(&value, &projected, &reference)
                .unwrap()
        })
    });
    // Joint decoder: 10 poses x 14 joints, two views, 3-D locations, the view mask.
    let views = vec![
        ViewLayout {
            levels: hor.clone(),
            col_axis: 0,
            row_axis: 2,
        },
        ViewLayout {
            levels: hor,
            col_axis: 1,
            row_axis: 2,
        },
    ];
    let dec = DeformSampling::new(views, 3, path()).unwrap();
    let n = dec.tokens();
    let value = Tensor::from_vec(values(n * 128, 7), (1, n, 8, 16), &dev).unwrap();
    let q = 140;
    let features = 8 * 3 * 4 * 5 + 4 * 2;
    let projected = Tensor::from_vec(values(q * features, 8), (10, 14, features), &dev).unwrap();
    let reference = Tensor::from_vec(values(q * 3, 9), (10, 14, 1, 3), &dev).unwrap();
    let reference = (reference + 0.5).unwrap();
    group.bench_function(
        format!("joint decoder ({q} queries, 2 views, masked)"),
        |b| {
            b.iter(|| {
                dec.forward_projected_masked(&value, &projected, &reference)
                    .unwrap()
            })
        },
    );
    group.finish();
}

criterion_group!(benches, convolutions, samplings);
criterion_main!(benches);
