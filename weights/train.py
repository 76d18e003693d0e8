"""Train a RAPTR model of the PyTorch reference on labelled scenes of `raptr-infer synth`.

This makes the bundled demo model (`weights/bundled/model.safetensors`); it is not part of the
engine, its tests or CI. The demo was trained with (README, "The bundled demo model"):

    raptr-infer synth -n 3000 --seed 1 -o train-1
    raptr-infer synth -n 3000 --seed 2 -o train-2
    raptr-infer synth -n 128 --seed 5 -o val
    python weights/train.py --data train-1 train-2 --val val --steps 4000 \
        --out weights/bundled/model.safetensors --curve weights/bundled/training.csv

Needs torch, torchvision, numpy and scipy (`pip install torch torchvision numpy scipy`).

Losses (the paper's, `RAPTR-TRAINING` in weights/README.md), summed over every decoder layer:
- matching: Hungarian (scipy's `linear_sum_assignment`), as in DETR, of the pose decoder's last
  poses against the labelled people, cost `5 * mean joint distance (m) - 2 * score`; the matched
  queries keep their person through every pose and joint decoder layer;
- `--supervision joints` (default, the labels have 3D joints): `5 * mean joint distance` in metres
  of the matched poses, at every pose and joint decoder layer;
- `--supervision weak` (RAPTR's weak labels: 3D box + 2D keypoints): the template loss at the pose
  decoder (distance to the standing template moved to the box centre), and at the joint decoder the
  gravity loss (mean joint to box centre), `5 *` the 2D keypoint error (pixels / image width) and
  `-log(OKS)` (COCO's sigmas) of the joints projected through the calibration's camera;
- classification: sigmoid focal loss (gamma 2, alpha 0.5, so that the engine's threshold 0.5 reads
  the score as a probability) over all queries of every pose decoder layer, per labelled person.
The backbone sees both views in one batch while training (`JointViews`: BatchNorm's
statistics). AdamW (lr 5e-4, weight decay 1e-4), 100 warm-up steps then cosine decay, gradient norm clipped at
0.1, batch 16. The last weights are written (and, every --val-every steps, the latest), after
`calibrate_scores` has shifted the class head's bias on the validation scenes so that the
engine's threshold 0.5 reports as many people as are labelled (focal loss keeps scores low; the
shift changes no joint).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from export import save_safetensors  # noqa: E402
from raptr_ref import Raptr, RaptrConfig, preset, preprocess  # noqa: E402

# COCO's per-keypoint OKS constants.
COCO_SIGMAS = [0.026, 0.025, 0.025, 0.035, 0.035, 0.079, 0.079, 0.072, 0.072, 0.062, 0.062,
               0.107, 0.107, 0.087, 0.087, 0.089, 0.089]

# The template pose of the weak supervision: `raptr-infer synth`'s standing COCO-17 skeleton
# (lateral, height) in metres, centred on its box, depth 0.
STANDING = [(0.0, 1.62), (0.03, 1.66), (-0.03, 1.66), (0.07, 1.64), (-0.07, 1.64), (0.19, 1.42),
            (-0.19, 1.42), (0.24, 1.12), (-0.24, 1.12), (0.26, 0.85), (-0.26, 0.85), (0.11, 0.92),
            (-0.11, 0.92), (0.12, 0.50), (-0.12, 0.50), (0.12, 0.08), (-0.12, 0.08)]


def template_pose() -> torch.Tensor:
    """`[17, 3]` radar-frame offsets (x lateral, y up, z depth) from the box centre."""
    t = torch.tensor([[x, y, 0.0] for x, y in STANDING])
    lo, hi = t.min(0).values, t.max(0).values
    return t - (lo + hi) / 2


class Dataset:
    """Preprocessed maps (float16, in memory) and labels of one or more synth folders."""

    def __init__(self, folders: list[str], cfg: RaptrConfig):
        self.hor, self.ver, self.people = [], [], []
        self.calibration = None
        for folder in map(Path, folders):
            info = json.loads((folder / "dataset.json").read_text())
            for key in ("hor_shape", "ver_shape", "num_frames"):
                if info[key] != getattr(cfg, key):
                    raise SystemExit(f"{folder}: {key} {info[key]} but the model has {getattr(cfg, key)}")
            if self.calibration is None:
                self.calibration = info["calibration"]
            elif info["calibration"] != self.calibration:
                raise SystemExit(f"{folder}: another calibration than {folders[0]}")
            for i in range(info["samples"]):
                z = np.load(folder / f"{i:05}.npz")
                for view, store in (("hor", self.hor), ("ver", self.ver)):
                    x = preprocess(torch.from_numpy(z[view]), cfg.preprocess[view])
                    store.append(x.to(torch.float16))
                self.people.append({
                    "joints": torch.from_numpy(z["joints"]).double(),
                    "boxes": torch.from_numpy(z["boxes"]).double(),
                    "keypoints": torch.from_numpy(z["keypoints"]).double()
                    if "keypoints" in z else None,
                })
        axes = self.calibration["axes"]
        self.lo = torch.tensor([axes[a][0] for a in "xyz"], dtype=torch.float64)
        self.span = torch.tensor([axes[a][1] - axes[a][0] for a in "xyz"], dtype=torch.float64)

    def __len__(self):
        return len(self.people)

    def batch(self, idx: list[int]):
        hor = torch.stack([self.hor[i] for i in idx]).float()
        ver = torch.stack([self.ver[i] for i in idx]).float()
        return hor, ver, [self.people[i] for i in idx]


class Camera:
    """The calibration's radar-to-image projection, differentiable (Brown-Conrady distortion)."""

    def __init__(self, calibration: dict):
        rc, cam = calibration["radar_to_camera"], calibration["camera"]
        self.R = torch.tensor(rc["R"], dtype=torch.float64)
        self.t = torch.tensor(rc["t"], dtype=torch.float64)
        self.f = torch.tensor([cam["fx"], cam["fy"]], dtype=torch.float64)
        self.c = torch.tensor([cam["cx"], cam["cy"]], dtype=torch.float64)
        self.k1, self.k2, self.p1, self.p2, self.k3 = cam["distortion"]
        self.width = float(cam["width"])

    def project(self, radar: torch.Tensor) -> torch.Tensor:
        """`[..., 3]` metric radar points -> `[..., 2]` pixels."""
        p = radar @ self.R.T + self.t
        xy = p[..., :2] / p[..., 2:].clamp(min=1e-3)
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1 + self.k1 * r2 + self.k2 * r2 * r2 + self.k3 * r2 * r2 * r2
        xd = x * radial + 2 * self.p1 * x * y + self.p2 * (r2 + 2 * x * x)
        yd = y * radial + self.p1 * (r2 + 2 * y * y) + 2 * self.p2 * x * y
        return torch.stack([xd, yd], -1) * self.f + self.c


def focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha=0.5, gamma=2.0) -> torch.Tensor:
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    a_t = alpha * target + (1 - alpha) * (1 - target)
    return (a_t * (1 - p_t) ** gamma * ce).sum()


class Criterion:
    def __init__(self, data: Dataset, supervision: str):
        self.lo, self.span = data.lo, data.span
        self.supervision = supervision
        self.template = template_pose()
        self.camera = Camera(data.calibration) if supervision == "weak" else None
        if supervision == "weak" and data.calibration.get("camera") is None:
            raise SystemExit("--supervision weak needs a calibration with a camera")
        self.sigmas = torch.tensor(COCO_SIGMAS, dtype=torch.float64)

    def metric(self, u: torch.Tensor) -> torch.Tensor:
        return self.lo + self.span * u.double()

    def match(self, poses_m: torch.Tensor, logits: torch.Tensor, person: dict):
        """Query index per labelled person of one sample."""
        if self.supervision == "joints":
            target = person["joints"]
            dist = (poses_m[:, None] - target[None]).norm(dim=-1).mean(-1)
        else:
            centre = person["boxes"][:, :3]
            dist = (poses_m.mean(1)[:, None] - centre[None]).norm(dim=-1)
        cost = 5 * dist - 2 * torch.sigmoid(logits.double())[:, None]
        rows, cols = linear_sum_assignment(cost.detach().numpy())
        return torch.as_tensor(rows)[np.argsort(cols)]

    def pose_term(self, poses_m, person, final: bool):
        """The matched poses' pose loss `[people]` (joints: MPJPE; weak: template or 2D terms)."""
        if self.supervision == "joints":
            return 5 * (poses_m - person["joints"]).norm(dim=-1).mean(-1)
        centre = person["boxes"][:, :3]
        if not final:
            return (poses_m - (self.template + centre[:, None])).norm(dim=-1).mean(-1)
        gravity = (poses_m.mean(1) - centre).norm(dim=-1)
        kp = person["keypoints"]
        pixels = self.camera.project(poses_m)
        visible = kp[..., 2] > 0
        d = (pixels - kp[..., :2]).norm(dim=-1)
        n = visible.sum(-1).clamp(min=1)
        kpt = (d * visible).sum(-1) / n / self.camera.width
        lo = torch.where(visible[..., None], kp[..., :2], torch.inf).amin(1)
        hi = torch.where(visible[..., None], kp[..., :2], -torch.inf).amax(1)
        scale2 = ((hi - lo).clamp(min=1).prod(-1))
        oks = (torch.exp(-d ** 2 / (2 * scale2[:, None] * (2 * self.sigmas) ** 2)) * visible).sum(-1) / n
        return gravity + 5 * kpt - torch.log(oks.clamp(min=1e-6))

    def __call__(self, st: dict, people: list[dict], cfg: RaptrConfig):
        last = f"pose.{cfg.pose_layers - 1}"
        total_people = max(1, sum(len(p["boxes"]) for p in people))
        loss_pose = loss_cls = torch.zeros((), dtype=torch.float64)
        for b, person in enumerate(people):
            g = len(person["boxes"])
            q = self.match(self.metric(st[f"{last}.ref"][b]), st[f"{last}.score"][b], person) \
                if g else torch.zeros(0, dtype=torch.long)
            target = torch.zeros(cfg.num_queries)
            target[q] = 1.0
            for l in range(cfg.pose_layers):
                loss_cls = loss_cls + focal_loss(st[f"pose.{l}.score"][b], target)
                if g:
                    poses = self.metric(st[f"pose.{l}.ref"][b][q])
                    loss_pose = loss_pose + self.pose_term(poses, person, final=False).sum()
            for l in range(cfg.joint_layers):
                if g:
                    poses = self.metric(st[f"joint.{l}.joints"][b][q])
                    loss_pose = loss_pose + self.pose_term(poses, person, final=True).sum()
        return loss_pose / total_people, loss_cls / total_people


class JointViews:
    """Makes the shared backbone see both views in one batch while training, so that
    BatchNorm's batch statistics are those of both views together: what its running statistics
    average, and what the engine (which folds them into the convolutions) normalises with.
    Trained per view, the two views' statistics differ and the running ones fit neither (on
    the validation scenes at step 750: 67 cm with the running statistics, 18 cm with the batch
    ones). The forward pass is the reference's: `Raptr.stages` still calls the backbone once
    per view; the first call computes both, the second returns the stored half."""

    def __init__(self, backbone: torch.nn.Module):
        self.run = backbone.forward
        self.pending = self.stored = None
        backbone.forward = self  # an instance attribute: state_dict names are unchanged

    def __call__(self, x):
        if self.stored is not None:
            out, self.stored = self.stored, None
            return out
        if self.pending is None or self.pending.shape[1:] != x.shape[1:]:
            self.pending = None
            return self.run(x)
        b = x.shape[0]
        both = self.run(torch.cat([x, self.pending]))
        self.pending = None
        self.stored = [level[b:] for level in both]
        return [level[:b] for level in both]


def training_init(model: Raptr, seed: int) -> None:
    """PyTorch's default initialisation, then Deformable DETR's for the deformable attentions:
    zero offset weights with biases spreading each head's points along its own direction, zero
    attention weights, and view masks that start open."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in model.modules():
            if not hasattr(module, "sampling_offsets"):
                continue
            lin = module.sampling_offsets
            dims = 3 if hasattr(module, "views") else 2
            M, S, P = module.heads, module.levels, module.points
            directions = F.normalize(torch.randn(M, 1, 1, dims, generator=g), dim=-1)
            steps = torch.arange(1, P + 1, dtype=torch.float32)[None, None, :, None]
            lin.weight.zero_()
            lin.bias.copy_((directions * steps).expand(M, S, P, dims).reshape(-1))
            module.attention_weights.weight.zero_()
            module.attention_weights.bias.zero_()
            if getattr(module, "view_mask", None) is not None:
                module.view_mask.layers[-1].bias.fill_(2.0)


@torch.no_grad()
def predict(model: Raptr, data: Dataset, batch=16):
    """Per validation sample: (joints `[N, K, 3]` metric, score logits `[N]`)."""
    model.eval()
    out = []
    for start in range(0, len(data), batch):
        hor, ver, _ = data.batch(list(range(start, min(start + batch, len(data)))))
        st = model.stages(hor, ver)
        logits = st[f"pose.{model.cfg.pose_layers - 1}.score"]
        out += [(data.lo + data.span * j.double(), l) for j, l in zip(st["joints"], logits)]
    model.train()
    return out


def validate(preds, data: Dataset, shift: float = 0.0, threshold=0.5) -> dict:
    """MPJPE (cm) of the Hungarian-matched queries over all queries (`oracle_cm`, as training
    matches) and over the reported ones (`mpjpe_cm`, as `raptr-infer eval` scores), and the
    missed and spurious people, with the score logits shifted by `shift`."""
    sums = {"oracle": [0.0, 0], "reported": [0.0, 0]}
    labelled = predicted = matched = 0
    for (joints, logits), person in zip(preds, data.people):
        target = person["joints"]
        keep = torch.sigmoid(logits + shift) >= threshold
        labelled += len(target)
        predicted += int(keep.sum())
        for name, poses in (("oracle", joints), ("reported", joints[keep])):
            if len(poses) and len(target):
                cost = (poses[:, None] - target[None]).norm(dim=-1).mean(-1)
                rows, cols = linear_sum_assignment(cost.numpy())
                sums[name][0] += cost[rows, cols].sum().item()
                sums[name][1] += len(rows)
                if name == "reported":
                    matched += len(rows)
    cm = lambda k: 100 * sums[k][0] / max(sums[k][1], 1)
    return {"oracle_cm": cm("oracle"), "mpjpe_cm": cm("reported"), "missed": labelled - matched,
            "spurious": predicted - matched, "labelled": labelled}


def calibrate_scores(model: Raptr, data: Dataset) -> float:
    """Shifts the class head's bias so that the engine's threshold 0.5 reports, on the
    validation scenes, as many people per sample as are labelled (the least summed count
    error; the smallest shift among ties). Focal loss keeps scores low, and the shift only moves
    where the threshold cuts: joints are unchanged. Returns the shift."""
    preds = predict(model, data)
    def count_error(shift):
        return sum(abs(int((torch.sigmoid(l + shift) >= 0.5).sum()) - len(p["joints"]))
                   for (_, l), p in zip(preds, data.people))
    shifts = sorted((x / 20 for x in range(-100, 101)), key=abs)
    best = min(shifts, key=count_error)
    with torch.no_grad():
        model.pose_decoder.class_head.bias += best
    return best


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", nargs="+", required=True, help="synth folders to train on")
    p.add_argument("--val", required=True, help="a synth folder of another seed, for validation")
    p.add_argument("--preset", default="mmvr-demo")
    p.add_argument("--supervision", choices=["joints", "weak"], default="joints")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--val-every", type=int, default=250)
    p.add_argument("--out", required=True, help="the trained weights, as safetensors")
    p.add_argument("--curve", help="CSV of the training curve")
    return p.parse_args(argv)


def main(argv=None) -> None:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = random.Random(args.seed)
    cfg = preset(args.preset)
    model = Raptr(cfg)
    training_init(model, args.seed)
    t0 = time.time()
    train, val = Dataset(args.data, cfg), Dataset([args.val], cfg)
    print(f"loaded {len(train)} training and {len(val)} validation samples in {time.time() - t0:.0f} s")
    crit = Criterion(train, args.supervision)
    joint_views = JointViews(model.backbone)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    warmup = 100
    schedule = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * min(s, args.steps) / args.steps)))
    curve = []
    order: list[int] = []
    t0 = time.time()
    running = [0.0, 0.0]
    model.train()
    for step in range(1, args.steps + 1):
        if len(order) < args.batch:
            order += rng.sample(range(len(train)), len(train))
        idx, order = order[:args.batch], order[args.batch:]
        hor, ver, people = train.batch(idx)
        joint_views.pending = ver
        st = model.stages(hor, ver)
        loss_pose, loss_cls = crit(st, people, cfg)
        loss = loss_pose + loss_cls
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.1)
        opt.step()
        schedule.step()
        running[0] += loss_pose.item()
        running[1] += loss_cls.item()
        if step % args.val_every == 0 or step == args.steps:
            n = args.val_every if step % args.val_every == 0 else step % args.val_every
            v = validate(predict(model, val), val)
            row = {"step": step, "seconds": round(time.time() - t0), "loss_pose": running[0] / n,
                   "loss_cls": running[1] / n, **v}
            running = [0.0, 0.0]
            curve.append(row)
            print(json.dumps(row), flush=True)
            if args.curve:
                with open(args.curve, "w", newline="") as f:
                    w = csv.DictWriter(f, fieldnames=list(row))
                    w.writeheader()
                    w.writerows(curve)
            model.eval()
            save_safetensors(model, Path(args.out))  # the latest, in case the run is cut short
            model.train()
    shift = calibrate_scores(model, val)
    v = validate(predict(model, val), val)
    print(json.dumps({"score_shift": shift, **v}), flush=True)
    model.eval()
    save_safetensors(model, Path(args.out))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
