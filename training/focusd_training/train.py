"""`python -m focusd_training train | evaluate | export`.

* `train --data DIR --model paper|paper-single|focus-volume --out RUN`: trains on the training
  captures of a `focus-dataset` directory, scoring the test captures after every epoch;
  checkpoints `RUN/checkpoint.pt` after every epoch (`--resume` goes on from it) and writes
  `RUN/history.json`. Every command runs on a GPU when one is there (`--device auto`).
* `evaluate --data DIR RUN...`: the report's Table I (MSE, MAE) plus AbsRel, RMSE, δ<1.25 and
  coverage for each run on the test captures, and for the classical depth from focus on the
  same stacks (`focus-dff offline`, when the dataset kept its source stacks), at the output grid
  and at full resolution; `--out` writes it as JSON and Markdown with learning curves and
  sample predictions as PNG.
* `export RUN --out model.onnx`: ONNX (opset 17) with the metadata a consumer needs, and a
  parity check of onnxruntime against torch on real test samples.

Optimisers: `paper` and `paper-single` as the report trained them (masked MSE, SGD with
momentum 0.9, mini-batch 32); `focus-volume` with masked smooth L1 and Adam; every step's
gradient norm clipped at 5.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time

import numpy as np
import torch
from torch.utils.data import DataLoader

from . import models
from .augment import Augment
from .metrics import Accumulator
from .shards import Dataset as Shards
from .torch_data import FocusDataset

#: The ONNX opset the export writes (onnxruntime 1.31 runs it).
OPSET = 17

#: Gradient norm clip of every optimiser step.
CLIP_NORM = 5.0


def device_of(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def progress(prefix: str, done: int, total: int, started: float, extra: str = "") -> None:
    """One self-overwriting progress line on stderr."""
    elapsed = time.monotonic() - started
    rate = done / elapsed if elapsed > 0 else 0.0
    eta = (total - done) / rate if rate > 0 else 0.0
    width = 24
    filled = int(width * done / max(total, 1))
    bar = "#" * filled + "." * (width - filled)
    end = "\n" if done >= total else ""
    sys.stderr.write(f"\r{prefix} [{bar}] {done}/{total} {extra} {rate:.1f}/s eta {eta:.0f}s   {end}")
    sys.stderr.flush()


def batch_inputs(batch: dict, dev: torch.device):
    stack = batch["stack"].to(dev, non_blocking=True).float().div_(255.0)
    return stack, batch["focus_distances_m"].to(dev), batch["depth"].to(dev), batch["mask"].to(dev)


def masked_loss(kind: str, pred: torch.Tensor, depth: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    m = mask & torch.isfinite(depth) & (depth > 0)
    if not bool(m.any()):
        return pred.sum() * 0.0
    if kind == "mse":
        return ((pred - depth)[m] ** 2).mean()
    return torch.nn.functional.smooth_l1_loss(pred[m], depth[m], beta=0.1)


def slice_subset(stack: torch.Tensor, dist: torch.Tensor, min_slices: int, rng: np.random.Generator):
    """A batch's stacks cut to one random subset of their slices, in sweep order: between
    `min_slices` and all of them, every subset size equally likely. A network that reads each
    slice's in-focus distance learns so to take stacks of other lengths and focus distances."""
    n = stack.shape[1]
    k = int(rng.integers(min(min_slices, n), n + 1))
    keep = torch.from_numpy(np.sort(rng.choice(n, size=k, replace=False))).to(stack.device)
    return stack.index_select(1, keep), dist.index_select(1, keep)


def manifest_sha256(directory: str) -> str:
    with open(os.path.join(directory, "manifest.json"), "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def evaluate_net(net, model: str, loader, dev, limit: int | None = None) -> dict:
    net.eval()
    acc = Accumulator()
    seen = 0
    with torch.no_grad():
        for batch in loader:
            stack, dist, depth, mask = batch_inputs(batch, dev)
            pred, _ = models.predict(net, model, stack, dist)
            acc.add(pred.cpu().numpy(), depth.cpu().numpy(), mask.cpu().numpy())
            seen += stack.shape[0]
            if limit is not None and seen >= limit:
                break
    net.train()
    return acc.result()


def save_atomic(obj, path: str) -> None:
    tmp = path + ".tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def train(args) -> int:
    dev = device_of(args.device)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    os.makedirs(args.out, mode=0o700, exist_ok=True)
    ckpt_path = os.path.join(args.out, "checkpoint.pt")
    augment = Augment(k=args.augment, seed=args.seed) if args.augment > 0 else None
    train_set = FocusDataset(args.data, split="train", augment=augment)
    test_set = FocusDataset(args.data, split="test")
    if len(train_set) == 0:
        raise SystemExit(f"{args.data} has no training samples (manifest.json split.train is empty)")
    first = train_set.shards.load(train_set.index[0])
    n, h, w, _ = first.stack.shape
    out = first.depth.shape
    state = None
    if os.path.exists(ckpt_path):
        if not args.resume:
            raise SystemExit(f"{ckpt_path} exists: add --resume to go on from it, or choose a new --out")
        state = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        if state["model"] != args.model:
            raise SystemExit(f"{ckpt_path} is a {state['model']} run; this is --model {args.model}")
        cfg = state["config"]
    else:
        firsts = [train_set.shards.load(e) for e in train_set.index[:16]]
        d = np.concatenate([s.depth[s.mask > 0] for s in firsts])
        cfg = {
            "model": args.model, "slices": int(n), "size": [int(h), int(w)], "out": [int(out[0]), int(out[1])],
            "mean_depth_m": float(d.mean()) if d.size else 2.0, "lr": args.lr, "batch": args.batch,
            "epochs": args.epochs, "augment": args.augment, "seed": args.seed,
            "slice_subsets": args.slice_subsets, "lr_decay": args.lr_decay,
            "data": os.path.abspath(args.data), "manifest_sha256": manifest_sha256(args.data),
            "focus_distances_m": [None if not math.isfinite(x) else float(x) for x in first.focus_distances_m],
            "calibration": train_set.shards.manifest.get("calibration"),
            "train_samples": len(train_set), "test_samples": len(test_set),
        }
    net = models.build(args.model, cfg["slices"], tuple(cfg["size"]), tuple(cfg["out"]), cfg["mean_depth_m"]).to(dev)
    if args.model == "focus-volume":
        opt = torch.optim.Adam(net.parameters(), lr=cfg["lr"])
        loss_kind = "smooth-l1"
    else:
        opt = torch.optim.SGD(net.parameters(), lr=cfg["lr"], momentum=0.9)
        loss_kind = "mse"
    history, start_epoch = [], 0
    if state is not None:
        net.load_state_dict(state["state"])
        opt.load_state_dict(state["optim"])
        history, start_epoch = state["history"], state["epoch"] + 1
        torch.set_rng_state(state["rng"])
        print(f"resuming {ckpt_path} after epoch {start_epoch}", file=sys.stderr)
    gen = torch.Generator().manual_seed(args.seed + start_epoch)
    loader = DataLoader(train_set, batch_size=cfg["batch"], shuffle=True, generator=gen, num_workers=args.workers)
    # Cosine decay to zero over the run's steps: the last epochs settle instead of ending
    # wherever the last few steps of a constant rate left the weights.
    sched = None
    if cfg.get("lr_decay") == "cosine":
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, cfg["epochs"] * len(loader)))
        if state is not None and state.get("sched") is not None:
            sched.load_state_dict(state["sched"])
    test_loader = DataLoader(test_set, batch_size=cfg["batch"], num_workers=args.workers)
    steps_left = args.max_steps
    subsets = cfg.get("slice_subsets")
    for epoch in range(start_epoch, args.epochs):
        started = time.monotonic()
        total, losses = len(loader), []
        # Drawn from (seed, epoch): a run's subsets do not depend on where it was resumed.
        pick = np.random.default_rng([args.seed, epoch])
        for i, batch in enumerate(loader):
            stack, dist, depth, mask = batch_inputs(batch, dev)
            if subsets:
                stack, dist = slice_subset(stack, dist, subsets, pick)
            pred, _ = models.predict(net, args.model, stack, dist)
            loss = masked_loss(loss_kind, pred, depth, mask)
            opt.zero_grad()
            loss.backward()
            # Clipped: MSE on depths up to several metres gives the first steps large gradients.
            torch.nn.utils.clip_grad_norm_(net.parameters(), CLIP_NORM)
            opt.step()
            if sched is not None:
                sched.step()
            losses.append(loss.item())
            progress(f"{args.model} epoch {epoch + 1}/{args.epochs}", i + 1, total, started, f"loss {np.mean(losses[-20:]):.4f}")
            if steps_left is not None:
                steps_left -= 1
                if steps_left <= 0:
                    break
        test = evaluate_net(net, args.model, test_loader, dev) if len(test_set) else {}
        history.append({"epoch": epoch, "train_loss": float(np.mean(losses)), "step_losses": losses, "test": test, "seconds": time.monotonic() - started})
        print(f"epoch {epoch + 1}: train {loss_kind} {np.mean(losses):.4f}, test MAE {test.get('mae_m', float('nan')):.3f} m, AbsRel {test.get('abs_rel', float('nan')):.3f}", file=sys.stderr)
        save_atomic({"model": args.model, "config": cfg, "state": net.state_dict(), "optim": opt.state_dict(),
                     "sched": sched.state_dict() if sched is not None else None, "epoch": epoch,
                     "history": history, "rng": torch.get_rng_state()}, ckpt_path)
        with open(os.path.join(args.out, "history.json"), "w") as f:
            json.dump({"config": cfg, "history": history}, f, indent=1)
        if steps_left is not None and steps_left <= 0:
            break
    return 0


def load_run(run: str, dev):
    state = torch.load(os.path.join(run, "checkpoint.pt"), map_location="cpu", weights_only=False)
    cfg = state["config"]
    net = models.build(state["model"], cfg["slices"], tuple(cfg["size"]), tuple(cfg["out"]), cfg["mean_depth_m"])
    net.load_state_dict(state["state"])
    return net.to(dev).eval(), state


def predict_all(net, model: str, loader, dev) -> dict:
    """Per sample key: (depth_m, confidence or None) at the output grid."""
    out = {}
    with torch.no_grad():
        for batch in loader:
            stack, dist, _, _ = batch_inputs(batch, dev)
            pred, conf = models.predict(net, model, stack, dist)
            pred = pred.cpu().numpy()
            conf = conf.cpu().numpy() if conf is not None else None
            for i, key in enumerate(batch["key"]):
                out[key] = (pred[i], None if conf is None else conf[i])
    return out


def table_row(name: str, run: str, r: dict, extra: str = "") -> str:
    return (f"| {name} | {run} | {r['mse_m2']:.4f} | {r['mae_m']:.3f} | {r['abs_rel']:.3f} | {r['rmse_m']:.3f} "
            f"| {r['delta_1_25']:.3f} | {r['coverage'] * 100:.0f}% | {extra} |")


def evaluate(args) -> int:
    dff_holder: list = []
    try:
        return _evaluate(args, dff_holder)
    finally:
        for d in dff_holder:
            d.cleanup()


def _evaluate(args, dff_holder: list) -> int:
    from . import classical

    dev = device_of(args.device)
    split = None if args.split == "all" else args.split
    test_set = FocusDataset(args.data, split=split)
    if len(test_set) == 0:
        raise SystemExit(f"{args.data} has no {args.split} samples")
    loader = DataLoader(test_set, batch_size=16, num_workers=args.workers)
    samples = {e.key: e for e in test_set.index}
    truth = {}
    for key, e in samples.items():
        s = test_set.shards.load(e)
        truth[key] = (s.depth, s.mask)
    n = test_set.shards.load(test_set.index[0]).stack.shape[0]

    # The classical baseline: focus-dff's own code on the same stacks.
    dff, dff_note = None, None
    raw_reader = Shards(args.data, split=split)
    if args.classical == "off":
        dff_note = "classical depth from focus: left out (--classical off)"
    elif not classical.has_raw_stacks(raw_reader):
        dff_note = (f"classical depth from focus: {args.data} was written without [dataset] raw-stacks, "
                    "so its source stacks are not there to run it on")
        if args.classical == "on":
            raise SystemExit(dff_note)
    else:
        try:
            dff = classical.run(args.data, args.split, classical.find_focus_dff(args.focus_dff), args.dff_config)
            dff_holder.append(dff)
        except classical.ClassicalError as e:
            raise SystemExit(f"classical depth from focus: {e} (or pass --classical off)")
    dff_valid = {k: (v > 0) & np.isfinite(v) for k, v in dff.out.items()} if dff else {}

    rows, preds = [], {}
    for run in args.runs:
        net, state = load_run(run, dev)
        trained = state["config"]["slices"]
        if state["model"] == "paper" and n != trained:
            raise SystemExit(
                f"{run} is a paper model trained on {trained} slices; {args.data} has {n}: "
                "paper models take the sweep they were trained on (focus-volume takes any)"
            )
        started = time.monotonic()
        p = predict_all(net, state["model"], loader, dev)
        seconds = time.monotonic() - started
        preds[run] = (state["model"], p)
        acc, on_dff = Accumulator(), Accumulator()
        for key, (d, _) in p.items():
            t, m = truth[key]
            acc.add(d, t, m)
            if key in dff_valid:
                on_dff.add(d, t, m, pred_valid=dff_valid[key])
        r = {"run": run, "model": state["model"], "epochs": state["epoch"] + 1, "grid": "output",
             "seconds_per_sample": seconds / max(len(p), 1), **acc.result()}
        if dff:
            r["on_classical_cells"] = on_dff.result()
        rows.append(r)
    if dff:
        acc = Accumulator()
        full = Accumulator()
        for key, d in dff.out.items():
            t, m = truth[key]
            acc.add(d, t, m)
        for key in dff.out:
            s = raw_reader.load(samples[key])
            gt = s.raw.get("ground_truth")
            if gt is None:
                continue
            x0, y0, w, h = s.meta["crop"]
            depth_full, _ = dff.full(key)
            full.add(depth_full[y0:y0 + h, x0:x0 + w], gt[y0:y0 + h, x0:x0 + w], np.ones((h, w), bool))
        ms = dff.mean_compute_millis()
        rows.append({"run": "focus-dff offline", "model": "classical", "grid": "output", "seconds_per_sample": ms / 1e3,
                     "on_classical_cells": acc.result(), **acc.result()})
        if full.n:
            rows.append({"run": "focus-dff offline", "model": "classical", "grid": "full", "seconds_per_sample": ms / 1e3,
                         **full.result()})
    out_h, out_w = next(iter(truth.values()))[0].shape
    md = [f"{args.split} captures of {args.data} ({len(test_set)} samples, {n} slices); depth at the "
          f"models' output grid ({out_w}×{out_h}) against the registered depth, except the row marked "
          "full: classical at full resolution against the simulator's exact depth over the same crop.", "",
          "| model | run | MSE (m²) | MAE (m) | AbsRel | RMSE (m) | δ<1.25 | coverage | AbsRel on classical's cells |",
          "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        name = r["model"] + (" (full)" if r["grid"] == "full" else "")
        extra = f"{r['on_classical_cells']['abs_rel']:.3f}" if "on_classical_cells" in r else "–"
        md.append(table_row(name, r["run"], r, extra))
    if dff_note:
        md += ["", dff_note]
    text = "\n".join(md)
    print(text)
    if args.out:
        from . import pictures

        os.makedirs(args.out, mode=0o700, exist_ok=True)
        with open(os.path.join(args.out, "evaluation.json"), "w") as f:
            json.dump({"data": args.data, "split": args.split, "samples": len(test_set), "slices": n,
                       "classical_note": dff_note, "rows": rows}, f, indent=1)
        with open(os.path.join(args.out, "evaluation.md"), "w") as f:
            f.write(text + "\n")
        histories = []
        for run in args.runs:
            with open(os.path.join(run, "history.json")) as f:
                histories.append({"label": f"{preds[run][0]} ({os.path.basename(os.path.normpath(run))})",
                                  "history": json.load(f)["history"]})
        pictures.learning_curves(histories, os.path.join(args.out, "curves.png"))
        keys = list(samples)[:: max(1, len(samples) // args.pictures)][: args.pictures]
        pic_rows = []
        for key in keys:
            s = test_set.shards.load(samples[key])
            panels = []
            if dff:
                got = dff.out.get(key)
                panels.append(("classical" if got is not None else "classical: stack not kept",
                               got if got is not None else np.zeros_like(s.depth), "depth"))
            for run in args.runs:
                model, p = preds[run]
                panels.append((model, p[key][0], "depth"))
            for run in args.runs:
                model, p = preds[run]
                if p[key][1] is not None:
                    panels.append((f"{model} confidence", p[key][1], "confidence"))
            pic_rows.append({"title": key, "slices": s.stack, "depth": s.depth * (s.mask > 0), "panels": panels})
        pictures.predictions(pic_rows, os.path.join(args.out, "predictions.png"))
        print(f"wrote {args.out}/evaluation.json, evaluation.md, curves.png, predictions.png", file=sys.stderr)
    return 0


def export(args) -> int:
    import onnx

    net, state = load_run(args.run, torch.device("cpu"))
    cfg, model = state["config"], state["model"]
    n = 1 if model == "paper-single" else cfg["slices"]
    h, w = cfg["size"]
    stack = torch.rand(1, n, 3, h, w)
    dist = torch.tensor([[d if d is not None else float("inf") for d in cfg["focus_distances_m"]]], dtype=torch.float32)
    if model == "paper-single":
        dist = dist[:, -1:]
    outputs = ["depth_m", "confidence"] if model == "focus-volume" else ["depth_m"]
    dynamic = {"stack": {0: "batch"}, "focus_distances_m": {0: "batch"}}
    if model == "focus-volume":
        dynamic = {"stack": {0: "batch", 1: "slices"}, "focus_distances_m": {0: "batch", 1: "slices"}}
    for o in outputs:
        dynamic[o] = {0: "batch"}
    import warnings

    with warnings.catch_warnings():
        # The TorchScript exporter (the new one needs onnxscript, which is not pinned here).
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(net, (stack, dist), args.out, dynamo=False, opset_version=OPSET,
                          input_names=["stack", "focus_distances_m"], output_names=outputs, dynamic_axes=dynamic)
    finite = [d for d in cfg["focus_distances_m"] if d is not None]
    meta = {
        "focusd.model_id": f"{model}-{cfg['manifest_sha256'][:12]}",
        "focusd.model": model,
        "focusd.slices": "any" if model == "focus-volume" else str(n),
        "focusd.slice_selection": "last" if model == "paper-single" else "all",
        "focusd.focus_input": "focus_distances_m: float32 [batch, slices], in-focus distance of each slice in metres (inf at infinity)"
        + ("" if model == "focus-volume" else "; ignored by this model, which expects the trained sweep"),
        "focusd.trained_focus_distances_m": json.dumps(cfg["focus_distances_m"]),
        "focusd.trained_focus_range_m": json.dumps([min(finite), max(finite)] if finite else None),
        "focusd.input_layout": "stack: float32 [batch, slices, 3, height, width], RGB, slices in sweep order",
        "focusd.input_normalisation": "uint8 / 255 (no mean or scale beyond that)",
        "focusd.input_size": f"{w}x{h}",
        "focusd.outputs": ",".join(outputs),
        "focusd.output_units": "m" + ("; confidence in [0, 1]" if model == "focus-volume" else ""),
        "focusd.output_size": f"{cfg['out'][1]}x{cfg['out'][0]}",
        "focusd.calibration": json.dumps(cfg.get("calibration")),
        "focusd.trained_on": json.dumps({"manifest_sha256": cfg["manifest_sha256"], "train_samples": cfg["train_samples"], "epochs": state["epoch"] + 1}),
    }
    m = onnx.load(args.out)
    # The paper networks do not read the distances, and the exporter drops unread inputs.
    meta["focusd.inputs"] = ",".join(i.name for i in m.graph.input)
    for k, v in meta.items():
        p = m.metadata_props.add()
        p.key, p.value = k, v
    onnx.checker.check_model(m)
    onnx.save(m, args.out)
    diff = parity(net, model, args.out, args.data, cfg)
    print(f"exported {args.out} ({os.path.getsize(args.out) / 1e6:.1f} MB, opset {OPSET}); onnxruntime vs torch max |diff| {diff:.2e}")
    if diff > 1e-4:
        print(f"parity check failed: {diff:.2e} > 1e-4", file=sys.stderr)
        return 1
    return 0


def parity(net, model: str, path: str, data: str | None, cfg) -> float:
    """Largest absolute difference between onnxruntime and torch on real samples (test
    split of `data` when given) or on random ones."""
    import onnxruntime as ort

    sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    if data:
        ds = FocusDataset(data, split=None)
        batch = next(iter(DataLoader(ds, batch_size=min(4, len(ds)))))
        stack, dist = batch["stack"].float() / 255.0, batch["focus_distances_m"]
    else:
        stack = torch.rand(2, cfg["slices"], 3, *cfg["size"])
        dist = torch.tensor([[d if d is not None else float("inf") for d in cfg["focus_distances_m"]]] * 2)
    stack, dist = models.select(model, stack, dist)
    with torch.no_grad():
        want = net(stack, dist)
    want = want if isinstance(want, tuple) else (want,)
    feeds = {"stack": stack.numpy(), "focus_distances_m": dist.numpy()}
    got = sess.run(None, {i.name: feeds[i.name] for i in sess.get_inputs()})
    return max(float(np.abs(g - t.numpy()).max()) for g, t in zip(got, want))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m focusd_training", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train a model on a focus-dataset directory")
    t.add_argument("--data", required=True)
    t.add_argument("--model", choices=models.MODELS, required=True)
    t.add_argument("--out", required=True, help="run directory (checkpoint.pt, history.json)")
    t.add_argument("--epochs", type=int, default=10)
    t.add_argument("--batch", type=int, default=32)
    t.add_argument("--lr", type=float, default=None, help="default: 1e-3 (Adam, focus-volume), 1e-2 (SGD, paper)")
    t.add_argument("--augment", type=int, default=0, help="K perspective perturbations per capture (the report: 10)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--slice-subsets", type=int, default=0, metavar="MIN",
                   help="train each batch on a random subset of MIN or more of its slices (focus-volume only; 0: all)")
    t.add_argument("--lr-decay", choices=["none", "cosine"], default="none",
                   help="learning rate over the run: constant, or cosine decay to zero over the --epochs the run was started with")
    t.add_argument("--max-steps", type=int, default=None, help="stop after this many steps (smoke tests)")
    t.add_argument("--resume", action="store_true")
    e = sub.add_parser("evaluate", help="Table I-style metrics of runs on the test captures")
    e.add_argument("--data", required=True)
    e.add_argument("runs", nargs="+")
    e.add_argument("--split", default="test", choices=["test", "train", "all"], help="which captures (all: a dataset kept for evaluation)")
    e.add_argument("--out", default=None, help="directory for evaluation.json, evaluation.md, curves.png, predictions.png")
    e.add_argument("--classical", default="auto", choices=["auto", "on", "off"],
                   help="the classical baseline (focus-dff offline on the source stacks): auto = when the dataset kept them")
    e.add_argument("--focus-dff", default=None, help="the focus-dff binary (default: $FOCUSD_DFF, PATH, target/release)")
    e.add_argument("--dff-config", default=None, help="focusd config whose [dff] the classical baseline uses")
    e.add_argument("--pictures", type=int, default=4, help="test samples in predictions.png")
    x = sub.add_parser("export", help="export a run to ONNX with metadata, and check parity")
    x.add_argument("run")
    x.add_argument("--out", required=True)
    x.add_argument("--data", default=None, help="dataset whose samples the parity check uses")
    for q in (t, e):
        q.add_argument("--device", default="auto", help="auto (a GPU when there is one), cpu, cuda, …")
        q.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    args = p.parse_args(argv)
    if args.command == "train":
        if args.slice_subsets and args.model != "focus-volume":
            p.error(f"--slice-subsets needs a network that takes any number of slices (focus-volume), not {args.model}")
        if args.slice_subsets < 0:
            p.error("--slice-subsets takes a number of slices ≥ 1 (or 0 for all of them)")
        if args.lr is None:
            args.lr = 1e-3 if args.model == "focus-volume" else 1e-2
        return train(args)
    if args.command == "evaluate":
        return evaluate(args)
    return export(args)
