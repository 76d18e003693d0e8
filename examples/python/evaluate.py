"""A worked evaluation in Python: load a model, evaluate it on synthetic scenes, print the
table, plot per-joint MPJPE, and compare raptr with the PyTorch reference on the same weights.

    pip install ./python matplotlib            # torch and safetensors for the comparison
    python examples/python/evaluate.py [--scenes 16] [--seed 7] [--weights FILE] [--plot FILE]

The table is the one `raptr-infer eval` prints for the same scenes:

    raptr-infer synth -n 16 --seed 7 -o scenes && raptr-infer eval scenes

Without matplotlib the plot is left out; without torch (and safetensors) the comparison is,
each with a line that says so.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from dataclasses import fields
from pathlib import Path

import numpy as np

import raptr

ROOT = Path(__file__).resolve().parents[2]
BUNDLED_WEIGHTS = ROOT / "weights/bundled/model.safetensors"


def per_joint_mpjpe_cm(report: raptr.EvalReport) -> dict[str, float]:
    """Each joint's MPJPE in cm, from the report's sums and counts."""
    metrics = report.metrics
    return {
        name: 100.0 * m["sum"] / m["count"] if m["count"] else float("nan")
        for name, m in zip(metrics["joint_names"], metrics["per_joint"])
    }


def plot(per_joint: dict[str, float], path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed: the per-joint plot is left out")
        return
    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.bar(list(per_joint), list(per_joint.values()), color="tab:blue")
    ax.set_ylabel("MPJPE (cm)")
    ax.set_title("Per-joint error")
    ax.tick_params(axis="x", labelrotation=60)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"per-joint MPJPE plotted to {path}")


def compare_with_pytorch(est: raptr.Estimator, weights: Path, sample: raptr.Sample) -> None:
    """The PyTorch reference (weights/raptr_ref.py) and raptr on one sample, same weights."""
    try:
        import torch
        from safetensors.torch import load_file
    except ImportError:
        print("torch or safetensors is not installed: the PyTorch comparison is left out")
        return
    sys.path.insert(0, str(ROOT / "weights"))
    from raptr_ref import Raptr, RaptrConfig, preprocess

    names = {f.name for f in fields(RaptrConfig)}
    cfg = RaptrConfig.from_json_dict({k: v for k, v in est.config.items() if k in names})
    model = Raptr(cfg).eval()
    model.load_state_dict(load_file(str(weights)), strict=False)
    hor = preprocess(torch.from_numpy(sample.hor[None]), cfg.preprocess["hor"])
    ver = preprocess(torch.from_numpy(sample.ver[None]), cfg.preprocess["ver"])
    with torch.inference_mode():
        joints, scores = model(hor, ver)
    result = est.infer(sample.hor, sample.ver, threshold=0.0)[0]
    gap = max(
        float(np.abs(joints[0, p.query].numpy() - p.normalized).max()) for p in result.poses
    )
    score_gap = max(abs(float(scores[0, p.query]) - p.score) for p in result.poses)
    print(
        f"PyTorch reference vs raptr on {sample.name}: joints differ by at most {gap:.2e} "
        f"(normalised units), scores by {score_gap:.2e}, over {len(result.poses)} queries"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=16, help="synthetic scenes to evaluate")
    parser.add_argument("--seed", type=int, default=7, help="their seed")
    parser.add_argument("--weights", type=Path, help="weight file (default: the bundled demo)")
    parser.add_argument("--dataset", type=Path, help="a dataset folder instead of new scenes")
    parser.add_argument("--plot", type=Path, default=Path("per-joint-mpjpe.png"))
    args = parser.parse_args()

    est = raptr.Estimator(args.weights)
    print(f"raptr {raptr.__version__}: {est!r}")
    with tempfile.TemporaryDirectory() as tmp:
        path = args.dataset
        if path is None:
            path = Path(tmp) / "scenes"
            raptr.synthesize(path, args.scenes, seed=args.seed, estimator=est)
        dataset = raptr.open_dataset(path, estimator=est)
        report = raptr.evaluate(dataset, est)
        print(report.table(), end="")
        plot(per_joint_mpjpe_cm(report), args.plot)
        compare_with_pytorch(est, args.weights or BUNDLED_WEIGHTS, dataset[0])


if __name__ == "__main__":
    main()
