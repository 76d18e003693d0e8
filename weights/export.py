"""Export a RAPTR model to raptr's weight files: `model.safetensors` and `model.onnx`.

    python weights/export.py --preset mmvr --checkpoint ckpt.pth -o out/          # your model
    python weights/export.py --preset hiber --random-init --seed 0 -o out/         # random weights
    python weights/export.py --config my.json --checkpoint ckpt.pth --rename module.= -o out/

The safetensors file holds every tensor of the reference `state_dict` (minus BatchNorm's
`num_batches_tracked`) and the config JSON in the header metadata under `raptr_config`. The ONNX
file is the whole forward pass (inputs `hor`, `ver`: preprocessed heatmaps; outputs `joints`:
normalised `[B, N, K, 3]`, `scores`: `[B, N]`), with the config in `metadata_props`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
from pathlib import Path

import torch
from safetensors.torch import save_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
from raptr_ref import Raptr, RaptrConfig, mmvr_preprocess_days, preset  # noqa: E402

DTYPES = {"f32": torch.float32, "f16": torch.float16, "bf16": torch.bfloat16}


def random_init(model: Raptr, seed: int) -> None:
    """Seeded weights that exercise every path of the model.

    No layer is left at zero: sampling offsets reach several pixels (many points fall outside the
    maps), attention logits are spread, BatchNorm has random running statistics, and the view-mask
    logits take both signs so that every mask pattern occurs.
    """
    g = torch.Generator().manual_seed(seed)

    def normal(t, std, mean=0.0):
        t.copy_(torch.randn(t.shape, generator=g, dtype=torch.float64) * std + mean)

    def uniform(t, lo, hi):
        t.copy_(torch.rand(t.shape, generator=g, dtype=torch.float64) * (hi - lo) + lo)

    with torch.no_grad():
        for name, module in model.named_modules():
            if isinstance(module, (torch.nn.Conv2d, torch.nn.Linear)):
                fan_in = module.weight[0].numel()
                gain = 2.0 if isinstance(module, torch.nn.Conv2d) else 1.0
                normal(module.weight, math.sqrt(gain / fan_in))
                if module.bias is not None:
                    normal(module.bias, 0.1)
            elif isinstance(module, (torch.nn.BatchNorm2d, torch.nn.GroupNorm, torch.nn.LayerNorm)):
                uniform(module.weight, 0.5, 1.5)
                normal(module.bias, 0.1)
                if isinstance(module, torch.nn.BatchNorm2d):
                    normal(module.running_mean, 0.1)
                    uniform(module.running_var, 0.5, 1.5)
            elif isinstance(module, torch.nn.MultiheadAttention):
                normal(module.in_proj_weight, math.sqrt(1.0 / module.embed_dim))
                normal(module.in_proj_bias, 0.1)
            elif isinstance(module, torch.nn.Embedding):
                normal(module.weight, 1.0)
        normal(model.level_embed, 0.5)
        for name, module in model.named_modules():
            if hasattr(module, "sampling_offsets"):
                d = module.sampling_offsets.in_features
                normal(module.sampling_offsets.weight, 1.5 / math.sqrt(d))
                normal(module.sampling_offsets.bias, 1.5)
                normal(module.attention_weights.bias, 1.0)
            if getattr(module, "view_mask", None) is not None:
                normal(module.view_mask.layers[1].bias, 1.0)


def rename_state_dict(sd: dict, rules: list[tuple[str, str]]) -> dict:
    """Apply prefix rewrites `old=new` in order (the first matching rule wins)."""
    out = {}
    for k, v in sd.items():
        for old, new in rules:
            if k.startswith(old):
                k = new + k[len(old):]
                break
        out[k] = v
    return out


def load_checkpoint(model: Raptr, path: str, rules: list[tuple[str, str]],
                    mapping: dict | None) -> None:
    """Load a user's checkpoint into the reference, listing every unmatched or missing name."""
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    for key in ("state_dict", "model"):
        if isinstance(ckpt, dict) and key in ckpt and isinstance(ckpt[key], dict):
            ckpt = ckpt[key]
    if mapping:
        ckpt = {mapping.get(k, k): v for k, v in ckpt.items()}
    ckpt = rename_state_dict(ckpt, rules)
    ckpt = {k: v for k, v in ckpt.items() if not k.endswith("num_batches_tracked")}
    own = {k: v for k, v in model.state_dict().items() if not k.endswith("num_batches_tracked")}
    missing = sorted(set(own) - set(ckpt))
    unexpected = sorted(set(ckpt) - set(own))
    misshaped = sorted(f"{k}: checkpoint {tuple(ckpt[k].shape)}, model {tuple(own[k].shape)}"
                       for k in set(own) & set(ckpt) if ckpt[k].shape != own[k].shape)
    if missing or unexpected or misshaped:
        lines = [f"checkpoint {path} does not match the config:"]
        lines += [f"  missing: {k}" for k in missing]
        lines += [f"  unexpected: {k}" for k in unexpected]
        lines += [f"  wrong shape: {k}" for k in misshaped]
        raise SystemExit("\n".join(lines))
    model.load_state_dict(ckpt, strict=False)


# The tensors that set where the model samples and puts joints: bf16's 8-bit mantissa there moves
# joints most (README.md, "Half precision"), so bf16 files keep them in f32 by default.
LOCATION_TENSORS = "sampling_offsets|ref_pose_head|pose_head|joint_head|query_embed"


def save_safetensors(model: Raptr, path: Path, dtype: str = "f32", keep_f32: str | None = None) -> None:
    """Every tensor in `dtype`, except those whose name matches the regex `keep_f32` (kept f32)."""
    keep = re.compile(keep_f32) if keep_f32 else None
    tensors = {k: v.detach().to(torch.float32 if keep and keep.search(k) else DTYPES[dtype]).contiguous()
               for k, v in model.state_dict().items() if not k.endswith("num_batches_tracked")}
    meta = {"raptr_config": json.dumps(model.cfg.to_json_dict()), "format": "raptr"}
    save_file(tensors, str(path), metadata=meta)
    os.chmod(path, 0o644)  # an ordinary file, whatever the umask


# The ways torch exports a model to ONNX that raptr reads (README, "ONNX"). `dynamo` is what
# `torch.onnx.export(model, args, path)` does by default since torch 2.9.
ONNX_STYLES = {
    "dynamo": "torch's default: the dynamo exporter, opset 18, optimize=True",
    "dynamo-unoptimized": "the dynamo exporter with optimize=False",
    "torchscript": "dynamo=False, no constant folding: parameter names preserved",
    "torchscript-folded": "dynamo=False, do_constant_folding=True, eval mode: BatchNorm folded, "
                          "initializers renamed onnx::*",
    "torchscript-preserve": "dynamo=False, training=PRESERVE (the model in eval mode)",
}


def save_onnx(model: Raptr, path: Path, batch: int = 1, style: str = "dynamo",
              external_data: bool | None = None, half: bool = False, verify: bool = True) -> None:
    """The whole forward pass as ONNX in one of `ONNX_STYLES`, the config (`raptr_config`) and the
    torch version (`torch_version`) in `metadata_props`.

    `external_data=True` writes the weights to `<path>.data` beside the model, `False` inside it;
    `None` does what torch does by default (the dynamo exporter: external, TorchScript: inside).
    raptr reads both. `half=True` exports `model.half()` (f16 weights and inputs). `verify` runs
    the file through ONNX Runtime against the model (`verify_onnx`).
    """
    import onnx

    if style not in ONNX_STYLES:
        raise ValueError(f"unknown ONNX style {style!r}; one of {sorted(ONNX_STYLES)}")
    if external_data is None:
        external_data = style.startswith("dynamo")
    cfg = model.cfg
    dtype = torch.float16 if half else torch.float32
    model = model.to(dtype).eval()
    hor = torch.zeros(batch, cfg.num_frames, *cfg.hor_shape, dtype=dtype)
    ver = torch.zeros(batch, cfg.num_frames, *cfg.ver_shape, dtype=dtype)
    names = dict(input_names=["hor", "ver"], output_names=["joints", "scores"])
    if style.startswith("dynamo"):
        torch.onnx.export(model, (hor, ver), str(path), dynamo=True,
                          optimize=style == "dynamo", external_data=external_data, **names)
    else:
        torch.onnx.export(model, (hor, ver), str(path), opset_version=17, dynamo=False,
                          dynamic_axes={"hor": {0: "batch"}, "ver": {0: "batch"},
                                        "joints": {0: "batch"}, "scores": {0: "batch"}},
                          do_constant_folding=style == "torchscript-folded",
                          training=(torch.onnx.TrainingMode.PRESERVE
                                    if style == "torchscript-preserve"
                                    else torch.onnx.TrainingMode.EVAL),
                          keep_initializers_as_inputs=False, **names)
    proto = onnx.load(str(path))
    entry = proto.metadata_props.add()
    entry.key, entry.value = "raptr_config", json.dumps(cfg.to_json_dict())
    # The torch that exported it: raptr names it when a file does not map.
    entry = proto.metadata_props.add()
    entry.key, entry.value = "torch_version", torch.__version__
    data = Path(str(path) + ".data")
    if data.exists():
        data.unlink()
    if external_data:
        # Small tensors (shapes, indices) stay inline, as torch writes them: ONNX Runtime's shape
        # inference reads them from the model itself. The model's `location` names the file.
        onnx.save(proto, str(path), save_as_external_data=True, all_tensors_to_one_file=True,
                  location=data.name, size_threshold=1024)
        os.chmod(data, 0o644)
    else:
        onnx.save(proto, str(path))
    os.chmod(path, 0o644)
    if verify:
        verify_onnx(model, path, batch)
    model.float()


# Largest joint or score difference between ONNX Runtime running an export and PyTorch running
# the model it came from: f32 arithmetic in another order; f16 exports round every activation.
VERIFY_TOL = {torch.float32: 1e-4, torch.float16: 2e-2}


def verify_onnx(model: Raptr, path: Path, batch: int) -> None:
    """Runs the export through ONNX Runtime on one seeded input and compares its outputs with
    the model's; fails naming the difference."""
    try:
        import onnxruntime
    except ImportError:
        raise SystemExit("verifying the ONNX export needs onnxruntime (pip install onnxruntime), "
                         "or pass --no-verify")
    cfg = model.cfg
    dtype = next(model.parameters()).dtype
    g = torch.Generator().manual_seed(7)
    hor = torch.randn(batch, cfg.num_frames, *cfg.hor_shape, generator=g).to(dtype)
    ver = torch.randn(batch, cfg.num_frames, *cfg.ver_shape, generator=g).to(dtype)
    with torch.no_grad():
        want = [t.float().numpy() for t in model(hor, ver)]
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = session.run(["joints", "scores"], {"hor": hor.numpy(), "ver": ver.numpy()})
    gap = max(float(abs(o.astype("float32") - w).max()) for o, w in zip(got, want))
    if not gap <= VERIFY_TOL[dtype]:
        raise SystemExit(f"{path}: ONNX Runtime's outputs differ from PyTorch's by {gap:.2e} "
                         f"(tolerance {VERIFY_TOL[dtype]:.0e}); the export is not faithful")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="a PyTorch state_dict (or {'state_dict'|'model': ...})")
    src.add_argument("--random-init", action="store_true", help="seeded random weights")
    cfg = p.add_mutually_exclusive_group(required=True)
    cfg.add_argument("--preset", help="tiny, mmvr-small, mmvr or hiber")
    cfg.add_argument("--config", help="a config JSON file (contract section 1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rename", action="append", default=[], metavar="OLD=NEW",
                   help="prefix rewrite applied to checkpoint names (repeatable)")
    p.add_argument("--mapping", help="JSON file {checkpoint name: contract name}")
    p.add_argument("--dtype", choices=sorted(DTYPES), default="f32")
    p.add_argument("--keep-f32", metavar="REGEX",
                   help="with --dtype f16/bf16: keep the tensors whose name matches in f32; the "
                        "file then holds both dtypes. Default: for bf16, the tensors that set "
                        f"locations ({LOCATION_TENSORS!r}); for f16, none. '' keeps none")
    p.add_argument("--no-onnx", action="store_true", help="write only model.safetensors")
    p.add_argument("--onnx-style", choices=sorted(ONNX_STYLES), default="dynamo",
                   help="how torch exports model.onnx; " + "; ".join(
                       f"{k}: {v}" for k, v in ONNX_STYLES.items()))
    data = p.add_mutually_exclusive_group()
    data.add_argument("--onnx-external-data", dest="onnx_external", action="store_const",
                      const=True, help="weights in model.onnx.data beside model.onnx (the "
                                       "default of torch's dynamo exporter, so of --onnx-style "
                                       "dynamo*)")
    data.add_argument("--onnx-inline-data", dest="onnx_external", action="store_const",
                      const=False, help="weights inside model.onnx (TorchScript's default)")
    p.add_argument("--no-verify", action="store_true",
                   help="skip running model.onnx through ONNX Runtime against PyTorch")
    p.add_argument("--preprocess-days", metavar="mmvr|none|FILE",
                   help="per-recording-day preprocessing: `mmvr` (RETR's statistics of MMVR's days "
                        "1-9), `none`, or a JSON file {\"DAY\": {\"hor\": {...}, \"ver\": {...}}} "
                        "(default: the preset's or config's)")
    p.add_argument("-o", "--out", required=True, help="output folder")
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    cfg = preset(args.preset) if args.preset else RaptrConfig.from_json_dict(
        json.loads(Path(args.config).read_text()))
    if args.preprocess_days == "mmvr":
        cfg.preprocess_days = mmvr_preprocess_days()
    elif args.preprocess_days == "none":
        cfg.preprocess_days = {}
    elif args.preprocess_days:
        cfg.preprocess_days = json.loads(Path(args.preprocess_days).read_text())
    model = Raptr(cfg).eval()
    if args.random_init:
        random_init(model, args.seed)
    else:
        rules = [tuple(r.split("=", 1)) for r in args.rename]
        mapping = json.loads(Path(args.mapping).read_text()) if args.mapping else None
        load_checkpoint(model, args.checkpoint, rules, mapping)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    keep_f32 = args.keep_f32
    if keep_f32 is None and args.dtype == "bf16":
        keep_f32 = LOCATION_TENSORS
    save_safetensors(model, out / "model.safetensors", args.dtype, keep_f32 or None)
    if not args.no_onnx:
        save_onnx(model, out / "model.onnx", style=args.onnx_style,
                  external_data=args.onnx_external, half=args.dtype == "f16",
                  verify=not args.no_verify)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
