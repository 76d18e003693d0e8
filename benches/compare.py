"""raptr against PyTorch eager, ONNX Runtime and OpenVINO on the same weights and input.

    pip install torch torchvision safetensors onnx onnxruntime openvino threadpoolctl
    python benches/compare.py [--preset hiber] [--threads 2] [--iterations 20] [--rounds 3] [--kernels PATH]

`--kernels avx512|avx2|neon|portable` picks raptr's kernel path (default: the fastest this CPU
runs). With `--kernels avx2` the peers are capped to AVX2 where they allow it (PyTorch through
ATEN_CPU_CAPABILITY, MKL_ENABLE_INSTRUCTIONS and ONEDNN_MAX_CPU_ISA, numpy's OpenBLAS through
OPENBLAS_CORETYPE=Haswell); the table says which peers could not be capped.

Exports one random-init model (seed 0) to safetensors and ONNX, builds raptr's timing example
(release), runs every runtime in its own process on the same input with the same thread count,
checks that all agree with PyTorch (metric radar joints within 1e-3 m), and prints a table:
median latency at batch 1, throughput at batch 8, weight load time, peak RSS, and raptr's ratio to
each peer, with the machine's cores and ISA, the measured sgemm rate and the model's FLOP count.
Every runtime runs once a round, the rounds (`--rounds`, 3) one after another, and each figure
is its median over the rounds (the sgemm rate: the best), so that a slow phase of a noisy machine
falls on all runtimes alike; raptr's ratio to the fastest peer is also printed round by round.
Nothing is hard-coded: every figure comes from this run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "weights"))

BATCH = 8
AXES = [(-1.0, 4.0), (-2.0, 3.0), (8.0, 0.0)]  # the bundled calibration's axis ranges
AGREE_M = 1e-3
# Issue 11's target: raptr's batch-1 latency at most this share of the fastest peer's.
TARGET_FASTEST_PEER = 0.9
# The earlier per-peer aims on AVX-512 (issue 6): raptr's batch-1 latency over each peer's.
AIM_RATIOS_AVX512 = {"pytorch": 0.5, "onnxruntime": 0.7, "openvino": 0.9}
# Issue 34's aims: batch-8 throughput over batch 1's (here this build's own), and streaming
# frames/s by kernel path (with a p99 bound on AVX2).
TARGET_BATCH_GAIN = 1.3
AIM_STREAM_FPS = {"avx2": 20.0, "avx512": 30.0}
AIM_STREAM_P99_MS_AVX2 = 60.0
# Environment that caps a peer to AVX2, for the peers (and the sgemm reference) that have such
# switches.
AVX2_CAPS = {
    "pytorch": {"ATEN_CPU_CAPABILITY": "avx2", "MKL_ENABLE_INSTRUCTIONS": "AVX2",
                "ONEDNN_MAX_CPU_ISA": "AVX2"},
    "sgemm": {"ATEN_CPU_CAPABILITY": "avx2", "MKL_ENABLE_INSTRUCTIONS": "AVX2",
              "ONEDNN_MAX_CPU_ISA": "AVX2", "OPENBLAS_CORETYPE": "Haswell"},
}
# The peers that cannot be capped, and why.
UNCAPPED = {
    "onnxruntime": "its MLAS kernels pick the ISA by CPUID, with no switch",
    "openvino": "ONEDNN_MAX_CPU_ISA=AVX2 makes OpenVINO 2026.4 crash (SIGSEGV)",
}


def peak_rss_mib() -> float:
    """This process's peak resident memory (VmHWM; ru_maxrss would carry the parent's over exec)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def timed(fn, iterations: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(iterations):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


# ---------------------------------------------------------------------------------------------
# One runtime per process: `compare.py --run NAME WORKDIR THREADS ITERATIONS` prints JSON.


def run_torch(work: Path, threads: int, iterations: int) -> dict:
    import numpy as np
    import torch
    from safetensors.torch import load_file
    from raptr_ref import Raptr, RaptrConfig

    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    cfg = RaptrConfig.from_json_dict(json.loads((work / "config.json").read_text()))
    model = Raptr(cfg).eval()
    result = model.load_state_dict(load_file(str(work / "model.safetensors")), strict=False)
    assert all(k.endswith("num_batches_tracked") for k in result.missing_keys), result
    load_ms = (time.perf_counter() - t0) * 1e3
    data = np.load(work / "input.npz")
    hor, ver = torch.from_numpy(data["hor"]), torch.from_numpy(data["ver"])
    with torch.inference_mode():
        b1 = timed(lambda: model(hor[:1], ver[:1]), iterations)
        bn = timed(lambda: model(hor, ver), max(3, iterations // 4))
        joints = model(hor, ver)[0].numpy()
    np.save(work / "joints-pytorch.npy", joints)
    return {"load_ms": load_ms, "latency_ms_b1": b1, "latency_ms_batch": bn, "peak_rss_mib": peak_rss_mib()}


def run_onnxruntime(work: Path, threads: int, iterations: int) -> dict:
    import numpy as np
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    t0 = time.perf_counter()
    sess = ort.InferenceSession(str(work / "model.onnx"), opts, providers=["CPUExecutionProvider"])
    load_ms = (time.perf_counter() - t0) * 1e3
    data = np.load(work / "input.npz")
    hor, ver = data["hor"], data["ver"]
    run = lambda h, v: sess.run(["joints"], {"hor": h, "ver": v})  # noqa: E731
    b1 = timed(lambda: run(hor[:1], ver[:1]), iterations)
    bn = timed(lambda: run(hor, ver), max(3, iterations // 4))
    np.save(work / "joints-onnxruntime.npy", run(hor, ver)[0])
    return {"load_ms": load_ms, "latency_ms_b1": b1, "latency_ms_batch": bn, "peak_rss_mib": peak_rss_mib()}


def run_openvino(work: Path, threads: int, iterations: int) -> dict:
    import numpy as np
    import openvino as ov

    t0 = time.perf_counter()
    core = ov.Core()
    model = core.read_model(str(work / "model.onnx"))
    compiled = core.compile_model(model, "CPU", {"INFERENCE_NUM_THREADS": threads,
                                                 "INFERENCE_PRECISION_HINT": "f32"})
    load_ms = (time.perf_counter() - t0) * 1e3
    data = np.load(work / "input.npz")
    hor, ver = data["hor"], data["ver"]
    request = compiled.create_infer_request()
    run = lambda h, v: request.infer({"hor": h, "ver": v})  # noqa: E731
    b1 = timed(lambda: run(hor[:1], ver[:1]), iterations)
    bn = timed(lambda: run(hor, ver), max(3, iterations // 4))
    joints = run(hor, ver)[compiled.output("joints")]
    np.save(work / "joints-openvino.npy", np.asarray(joints))
    return {"load_ms": load_ms, "latency_ms_b1": b1, "latency_ms_batch": bn, "peak_rss_mib": peak_rss_mib()}


def run_sgemm(work: Path, threads: int, iterations: int) -> dict:
    gflops, source = sgemm_gflops(threads)
    return {"gflops": gflops, "source": source}


RUNNERS = {"pytorch": run_torch, "onnxruntime": run_onnxruntime, "openvino": run_openvino}


# ---------------------------------------------------------------------------------------------
# The driver.


def machine() -> str:
    flags = set()
    model = "unknown CPU"
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("flags") and not flags:
            flags = set(line.split(":", 1)[1].split())
        if line.startswith("model name"):
            model = line.split(":", 1)[1].strip()
    isa = [f for f in ("avx2", "fma", "avx512f", "avx512_bf16", "amx_tile") if f in flags]
    return f"{model}, {os.cpu_count()} cores, ISA: {' '.join(isa)}"


def sgemm_gflops(threads: int) -> tuple[float, str]:
    """Best of numpy and torch on 1024^3 (and 2048^3) f32 products with `threads` threads, in
    this process's environment (see `sgemm_in`)."""
    import numpy as np
    import torch
    from threadpoolctl import threadpool_limits

    best, who = 0.0, ""
    for n in (1024, 2048):
        a = np.random.default_rng(0).standard_normal((n, n), dtype=np.float32)
        with threadpool_limits(threads):
            t = timed(lambda: a @ a, 5)
        if 2 * n**3 / t / 1e6 > best:
            best, who = 2 * n**3 / t / 1e6, f"numpy {n}^3"
        torch.set_num_threads(threads)
        ta = torch.from_numpy(a)
        t = timed(lambda: ta @ ta, 5)
        if 2 * n**3 / t / 1e6 > best:
            best, who = 2 * n**3 / t / 1e6, f"torch {n}^3"
    return best, who


def flops(model, hor, ver) -> tuple[float, float]:
    """(total, backbone) FLOPs of one batch-1 forward pass, by torch's FLOP counter."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        model(hor[:1], ver[:1])
    total = counter.get_total_flops()
    counter = FlopCounterMode(display=False)
    with counter:
        model.backbone(hor[:1])
        model.backbone(ver[:1])
    return total, counter.get_total_flops()


def median_of(runs: list[dict]) -> dict:
    """Each numeric figure's median over `runs` (the rounds); any other value from the first."""
    def median(k, v):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return v
        values = [r[k] for r in runs]
        return statistics.median_low(values) if isinstance(v, int) else statistics.median(values)
    return {k: median(k, v) for k, v in runs[0].items()}


def metric(joints):
    import numpy as np

    lo = np.array([a for a, _ in AXES])
    hi = np.array([b for _, b in AXES])
    return lo + (hi - lo) * joints


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--preset", default="hiber")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--iterations", type=int, default=20)
    p.add_argument("--rounds", type=int, default=3,
                   help="rounds of every runtime, one after another (each figure is the median "
                        "over the rounds, so that no runtime alone draws a slow phase)")
    p.add_argument("--kernels", default=None,
                   help="raptr's kernel path (avx512, avx2, neon, portable); default: the best")
    p.add_argument("--run", nargs=4, metavar=("RUNTIME", "WORKDIR", "THREADS", "ITERATIONS"),
                   help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.rounds < 1:
        p.error("--rounds must be at least 1")
    if args.run:
        name, work, threads, iterations = args.run
        runner = run_sgemm if name == "sgemm" else RUNNERS[name]
        print(json.dumps(runner(Path(work), int(threads), int(iterations))))
        return

    import numpy as np
    import torch
    from export import random_init, save_onnx, save_safetensors
    from raptr_ref import Raptr, preset

    work = Path(tempfile.mkdtemp(prefix="raptr-compare-"))
    cfg = preset(args.preset)
    model = Raptr(cfg).eval()
    random_init(model, 0)
    save_safetensors(model, work / "model.safetensors")
    # Batch 8 as well as 1: the TorchScript export has a dynamic batch axis.
    save_onnx(model, work / "model.onnx", style="torchscript")
    (work / "config.json").write_text(json.dumps(cfg.to_json_dict()))
    rng = np.random.default_rng(0)
    hor = rng.standard_normal((BATCH, cfg.num_frames, *cfg.hor_shape), dtype=np.float32)
    ver = rng.standard_normal((BATCH, cfg.num_frames, *cfg.ver_shape), dtype=np.float32)
    np.savez(work / "input.npz", hor=hor, ver=ver)
    total_flops, backbone_flops = flops(model, torch.from_numpy(hor), torch.from_numpy(ver))
    del model
    # The files just written reach the disk before any runtime loads them: raptr, timed first,
    # would otherwise load while the kernel writes back the freshly exported files.
    os.sync()

    env = dict(os.environ, RAYON_NUM_THREADS=str(args.threads), OMP_NUM_THREADS=str(args.threads))
    env.pop("RAPTR_KERNELS", None)
    # The peers (and the sgemm reference) run without the OpenBLAS settings these machines
    # carry (they slow a current numpy), capped to AVX2 when raptr runs its AVX2 path.
    peer_env = {k: v for k, v in env.items() if k not in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE")}
    capped = args.kernels == "avx2" and "avx512f" in machine()
    raptr_env = dict(env, RAPTR_KERNELS=args.kernels) if args.kernels else env
    subprocess.run(["cargo", "build", "--release", "--quiet", "--example", "timing"], cwd=ROOT,
                   check=True)
    # Every runtime once a round, the rounds one after another: a slow phase of the machine
    # then falls on all of them alike, and each figure is the median over the rounds.
    rounds = []
    sgemm, sgemm_src = float("nan"), "not measured"
    for round_no in range(1, args.rounds + 1):
        this_round = {}
        raptr_out = subprocess.run(
            [str(ROOT / "target/release/examples/timing"), str(work / "model.safetensors"),
             str(work / "input.npz"), str(args.iterations), str(work / "joints-raptr.npy")],
            env=raptr_env, capture_output=True, text=True)
        if raptr_out.returncode != 0:
            sys.exit(f"raptr failed: {raptr_out.stderr.strip()}")
        this_round["raptr"] = json.loads(raptr_out.stdout.strip().splitlines()[-1])
        for name in [*RUNNERS, "sgemm"]:
            try:
                out = subprocess.run([sys.executable, __file__, "--run", name, str(work),
                                      str(args.threads), str(args.iterations)],
                                     env=dict(peer_env, **AVX2_CAPS.get(name, {})) if capped else peer_env,
                                     check=True, capture_output=True, text=True)
                r = json.loads(out.stdout.strip().splitlines()[-1])
                if name == "sgemm":
                    if math.isnan(sgemm) or r["gflops"] > sgemm:
                        sgemm, sgemm_src = r["gflops"], r["source"]
                else:
                    this_round[name] = r
            except (subprocess.CalledProcessError, ValueError) as e:
                err = getattr(e, "stderr", "") or str(e)
                print(f"{name}: failed in round {round_no}: "
                      f"{err.strip().splitlines()[-1] if err.strip() else e}")
        rounds.append(this_round)
    results = {name: median_of([r[name] for r in rounds if name in r])
               for name in ["raptr", *RUNNERS] if any(name in r for r in rounds)}

    want = metric(np.load(work / "joints-pytorch.npy"))
    for name in results:
        got = metric(np.load(work / f"joints-{name}.npy"))
        results[name]["max_joint_diff_m"] = float(np.abs(got - want).max())

    kernels = results["raptr"]["kernels"]
    print(f"\nmachine: {machine()}; threads: {args.threads}; raptr kernel path: {kernels}")
    if capped:
        for name, caps in AVX2_CAPS.items():
            print(f"capped to AVX2: {name} ({', '.join(f'{k}={v}' for k, v in caps.items())})")
        for name, why in UNCAPPED.items():
            print(f"NOT capped (runs AVX-512): {name}: {why}")
    print(f"preset {args.preset}: {total_flops / 1e9:.2f} GFLOP per sample "
          f"(backbone, both views: {backbone_flops / 1e9:.2f}); best sgemm here: {sgemm:.0f} GFLOP/s "
          f"({sgemm_src})\n")
    per_round = [r["raptr"]["latency_ms_b1"] / min(r[n]["latency_ms_b1"] for n in RUNNERS if n in r)
                 for r in rounds if any(n in r for n in RUNNERS)]
    print(f"{args.rounds} rounds, each figure its median over the rounds it ran in (a failed "
          f"round is named above); raptr over that round's fastest peer, round by round: "
          f"{', '.join(f'{x:.3f}' for x in per_round)}\n")
    print("| runtime | latency b1 (ms) | throughput b8 (/s) | load (ms) | peak RSS (MiB) | "
          "max joint diff vs PyTorch (m) | raptr latency ratio |")
    print("|---|---|---|---|---|---|---|")
    ours = results["raptr"]["latency_ms_b1"]
    for name, r in results.items():
        thr = BATCH / (r["latency_ms_batch"] / 1e3)
        ratio = "-" if name == "raptr" else f"{ours / r['latency_ms_b1']:.3f}x"
        rss = r.get("peak_rss_mib")
        label = f"raptr ({kernels})" if name == "raptr" else name
        print(f"| {label} | {r['latency_ms_b1']:.1f} | {thr:.1f} | {r['load_ms']:.0f} | "
              f"{rss:.0f} | {r['max_joint_diff_m']:.1e} | {ratio} |")
    gflops = total_flops / 1e9 / (ours / 1e3)
    backbone_ms = results["raptr"]["backbone_ms_b1"]
    backbone_gflops = backbone_flops / 1e9 / (backbone_ms / 1e3)
    print(f"\nraptr at batch 1: {gflops:.0f} GFLOP/s overall, {gflops / sgemm:.0%} of the sgemm rate; "
          f"backbone {backbone_ms:.1f} ms, {backbone_gflops:.0f} GFLOP/s, "
          f"{backbone_gflops / sgemm:.0%} of the sgemm rate")
    r = results["raptr"]
    print(f"raptr streaming (PoseStream::push, one window a frame, {r['stream_frames']} frames): "
          f"{r['stream_fps']:.1f} frames/s, p50 {r['stream_p50_ms']:.1f} ms, "
          f"p99 {r['stream_p99_ms']:.1f} ms")
    throughput = BATCH / (r["latency_ms_batch"] / 1e3)
    batch_gain = throughput * ours / 1e3
    batch_gflops = throughput * total_flops / 1e9
    print(f"raptr at batch {BATCH}: {throughput:.1f} samples/s, {batch_gflops:.0f} GFLOP/s in the "
          f"direct method's FLOPs ({batch_gflops / sgemm:.0%} of the sgemm rate), "
          f"{batch_gain:.2f}x its batch-1 throughput")
    print(f"raptr at batch 1 by stage: backbone {r['backbone_ms_b1']:.1f} ms, encoder "
          f"{r['encoder_ms_b1']:.1f} ms, pose decoder {r['pose_decoder_ms_b1']:.1f} ms, joint "
          f"decoder {r['joint_decoder_ms_b1']:.1f} ms (of {r['latency_ms_b1']:.1f} ms)")
    peers = [n for n in RUNNERS if n in results]
    print(f"\ntargets (issues 11 and 34), from this run ({kernels}):")
    checks = []
    if peers:
        fastest = min(peers, key=lambda n: results[n]["latency_ms_b1"])
        checks.append((f"latency <= {TARGET_FASTEST_PEER}x the fastest peer ({fastest})",
                       ours / results[fastest]["latency_ms_b1"], TARGET_FASTEST_PEER))
    if kernels == "avx512":
        checks += [(f"aim: latency <= {limit}x {peer}", ours / results[peer]["latency_ms_b1"], limit)
                   for peer, limit in AIM_RATIOS_AVX512.items() if peer in results]
    checks += [("backbone >= 60% of sgemm", backbone_gflops / sgemm, 0.6),
               ("load <= 100 ms", r["load_ms"], 100.0),
               ("peak RSS <= 400 MB", r["peak_rss_mib"] * 1.048576, 400.0),
               (f"batch {BATCH} >= {TARGET_BATCH_GAIN}x this build's batch-1 throughput",
                batch_gain, TARGET_BATCH_GAIN)]
    if kernels in AIM_STREAM_FPS:
        checks.append((f"aim: streaming >= {AIM_STREAM_FPS[kernels]:.0f} frames/s",
                       r["stream_fps"], AIM_STREAM_FPS[kernels]))
    if kernels == "avx2":
        checks.append((f"aim: streaming p99 <= {AIM_STREAM_P99_MS_AVX2:.0f} ms",
                       r["stream_p99_ms"], AIM_STREAM_P99_MS_AVX2))
    at_least = ("backbone", "batch", "aim: streaming >=")
    for what, value, limit in checks:
        met = value >= limit if what.startswith(at_least) else value <= limit
        print(f"- {what}: {value:.3g} ({'met' if met else 'NOT met'})")
    agree = all(r["max_joint_diff_m"] <= AGREE_M for r in results.values())
    print(f"all runtimes agree within {AGREE_M} m: {'yes' if agree else 'NO'}")
    if not agree:
        sys.exit(1)


if __name__ == "__main__":
    main()
