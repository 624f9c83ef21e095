"""Backbone pretraining on the demo's referring task: at which slot stands the object the instruction names.

The paper's backbone comes pretrained (PaliGemma learns referring expressions and detection before VITRA and Wh0
fine-tune it); the demo's backbone starts from random weights, and through the diffusion loss alone it does not
learn in CPU minutes to bind the colour word to the object of that colour (docs/demo.md). This stage plays the
pretraining's part: the policy's backbone (with its FoV and cognition tokens) and a linear read-out of the
cognition feature are trained with cross-entropy to classify the named object's slot, on the training split's
frames. The read-out is then dropped and the policy params are written as a params export
(`config.json` + `params/STEP`, what `wh0 train --init-run` reads); the DiT keeps its random init.

The label of a frame is the slot nearest the target's x in the camera frame (the demo camera has no yaw, so its x
is the table's); the slots come from the dataset manifest's demo layout, the target from each record's
`meta.target_xyz`. `pretrain.steps` in a config runs the stage first in `wh0 train` (train/cli.py). Deterministic
given the config: batch i is a pure function of (seed, i).
"""
from __future__ import annotations

import dataclasses
import functools
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from wh0_jax import configs, policy
from wh0_jax.train import checkpoint as ckpt
from wh0_jax.train.step import _decay_mask, lr_schedule

REPORT = "referring.json"


def slots_of(data_dir: str, manifest: dict | None = None) -> np.ndarray:
    """The demo layout's slot x positions (metres) from the dataset manifest (read unless given)."""
    from wh0_jax.data import records

    m = records.read_manifest(data_dir) if manifest is None else manifest
    try:
        return np.asarray(m["demo"]["layout"]["slots_x"], np.float64)
    except (KeyError, TypeError) as e:
        raise ValueError(f"{os.path.join(data_dir, records.MANIFEST)}: no demo layout ('demo.layout.slots_x'); "
                         f"the referring pretraining needs the demo dataset") from e


def referring_examples(data_dir: str, split: str, image_size: int, prompt_len: int,
                       tokenizer_dir: str | None = None) -> dict[str, np.ndarray]:
    """Every record of a demo split as arrays: image uint8 [n,H,W,3], tokens, token_mask, fov, label int32 [n].

    A record without `meta.target_xyz`, or whose target is farther than 5 cm from every slot, is an error naming
    it.
    """
    from wh0_jax.data import records
    from wh0_jax.data.loader import decode_frame_bgr
    from wh0_jax.tokenizer import load_tokenizer, tokenize

    m = records.read_manifest(data_dir)
    slots = slots_of(data_dir, m)
    if split not in m["splits"]:
        raise KeyError(f"{data_dir}: no split {split!r}; has {sorted(m['splits'])}")
    tok = load_tokenizer(tokenizer_dir or os.path.join(data_dir, m.get("tokenizer") or "tokenizer"))
    images, texts, fovs, labels = [], [], [], []
    for sh in m["splits"][split]:
        path = os.path.join(data_dir, sh["path"])
        raws = records.open_reader(path).read(list(range(sh["count"])))
        for i, raw in enumerate(raws):
            where = f"{path}: record {i}"
            header, payload = records.parse_record(raw, where)
            xyz = (header.get("meta") or {}).get("target_xyz")
            if xyz is None:
                raise records.BadRecordError(f"{where}: no field 'meta.target_xyz' (not a demo record)")
            gap = np.abs(slots - float(xyz[0]))
            if gap.min() > 0.05:
                raise records.BadRecordError(f"{where}: target x {xyz[0]:.3f} m is at no slot of {slots.tolist()}")
            images.append(decode_frame_bgr(header, payload, image_size, where)[..., ::-1])
            texts.append(header["instruction"])
            fovs.append(header["fov"])
            labels.append(int(gap.argmin()))
    if not images:
        raise ValueError(f"{data_dir}: split {split!r} has no records")
    uniq = sorted(set(texts))
    ids, mask = tokenize(tok, uniq, prompt_len)
    row = {t: i for i, t in enumerate(uniq)}
    sel = np.array([row[t] for t in texts])
    return {"image": np.stack(images), "tokens": ids[sel], "token_mask": mask[sel],
            "fov": np.asarray(fovs, np.float32), "label": np.asarray(labels, np.int32)}


def _batch(ex: dict, seed: int, step: int, batch: int) -> dict:
    """Batch `step`: a slice of a seeded permutation of the examples, fresh every epoch."""
    n = len(ex["label"])
    epoch, start = divmod(step * batch, n)
    idx = []
    while len(idx) < batch:
        perm = np.random.default_rng([seed, epoch]).permutation(n)
        take = perm[start:start + batch - len(idx)]
        idx.extend(take.tolist())
        epoch, start = epoch + 1, 0
    idx = np.asarray(idx)
    return {k: v[idx] for k, v in ex.items()}


def _subset(ex: dict, n: int, seed: int) -> dict:
    if len(ex["label"]) <= n:
        return ex
    idx = np.sort(np.random.default_rng([seed, 1]).choice(len(ex["label"]), n, replace=False))
    return {k: v[idx] for k, v in ex.items()}


def _logits(p, pcfg, obs):
    cog = policy.encode(p["policy"], pcfg, obs)
    return cog @ p["readout"]["w"] + p["readout"]["b"]


@functools.partial(jax.jit, static_argnums=1)
def _predict(p, pcfg, obs):
    return jnp.argmax(_logits(p, pcfg, obs), -1)


def accuracy(params: dict, cfg: configs.Config, ex: dict, batch: int = 256) -> float:
    """Share of examples whose slot the read-out of `params` ({"policy", "readout"}) gets right."""
    hits = 0
    for s in range(0, len(ex["label"]), batch):
        obs = {k: v[s:s + batch] for k, v in ex.items() if k != "label"}
        hits += int((np.asarray(_predict(params, cfg.policy, obs)) == ex["label"][s:s + batch]).sum())
    return hits / len(ex["label"])


def pretrain_backbone(cfg: configs.Config, out_dir: str, *, quiet: bool = False) -> dict:
    """Runs the referring stage of `cfg.pretrain` on cfg.data.data_dir's train split into `out_dir`.

    Returns the report (also `out_dir/referring.json`): steps, final loss, accuracy on the train split's examples
    and, when the dataset has one, on the held-out `eval` split (unseen colour-shape pairs), the curve of both,
    seconds, and the params export's path. The prompt is never blanked here (`data.blank_instruction` is the
    policy stage's ablation).
    """
    pc = cfg.pretrain
    if pc.steps <= 0:
        raise ValueError(f"pretrain.steps={pc.steps}: nothing to pretrain")
    data_dir = cfg.data.data_dir
    if not data_dir:
        raise ValueError("cfg.data.data_dir is not set")
    from wh0_jax.data import records

    t0 = time.time()
    size, plen = cfg.policy.backbone.image_size, cfg.data.prompt_len
    train_ex = referring_examples(data_dir, "train", size, plen, cfg.data.tokenizer)
    manifest = records.read_manifest(data_dir)
    has_eval = "eval" in manifest["splits"]
    eval_ex = referring_examples(data_dir, "eval", size, plen, cfg.data.tokenizer) if has_eval else None
    n_cls = len(slots_of(data_dir, manifest))
    rng = jax.random.PRNGKey(cfg.train.seed)
    pol = jax.device_get(policy.init(cfg.policy, rng))
    head = pol.pop("head")  # untouched here; written back with the rest
    params = {"policy": pol,
              "readout": {"w": np.zeros((cfg.policy.backbone.width, n_cls), np.float32),
                          "b": np.zeros((n_cls,), np.float32)}}
    # The policy's schedule (linear warm-up, cosine to a tenth) at the stage's lr and length.
    sched = lr_schedule(dataclasses.replace(
        cfg, optim=dataclasses.replace(cfg.optim, lr=pc.lr, warmup_steps=min(pc.warmup_steps, pc.steps - 1),
                                       schedule="cosine"),
        train=dataclasses.replace(cfg.train, steps=pc.steps)))
    mask = {"policy": policy.trainable_mask(pol, cfg.policy),
            "readout": jax.tree.map(lambda _: True, params["readout"])}
    tx = optax.chain(optax.clip_by_global_norm(cfg.optim.grad_clip),
                     optax.masked(optax.adamw(sched, b1=cfg.optim.b1, b2=cfg.optim.b2, eps=cfg.optim.eps,
                                              weight_decay=pc.weight_decay, mask=_decay_mask), mask),
                     optax.masked(optax.set_to_zero(), jax.tree.map(lambda m: not m, mask)))
    opt = tx.init(params)

    @jax.jit
    def step_fn(p, o, batch):
        def loss_fn(p):
            logits = _logits(p, cfg.policy, batch)
            ce = optax.softmax_cross_entropy_with_integer_labels(logits, batch["label"]).mean()
            return ce, jnp.mean(jnp.argmax(logits, -1) == batch["label"])
        (loss, acc), g = jax.value_and_grad(loss_fn, has_aux=True)(p)
        upd, o = tx.update(g, o, p)
        return optax.apply_updates(p, upd), o, loss, acc

    curve, loss = [], float("nan")
    every = max(pc.log_every, 1)
    for i in range(pc.steps):
        b = _batch(train_ex, cfg.train.seed, i, pc.batch_size)
        params, opt, loss_j, acc_j = step_fn(params, opt, b)
        if (i + 1) % every == 0 or i + 1 == pc.steps:
            loss = float(loss_j)
            if not np.isfinite(loss):
                raise RuntimeError(f"referring pretraining: loss is {loss} at step {i + 1}")
            point = {"step": i + 1, "loss": loss, "batch_accuracy": float(acc_j)}
            if eval_ex is not None:
                point["eval_accuracy"] = accuracy(params, cfg, eval_ex)
            curve.append(point)
            if not quiet:
                print("referring " + " ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}"
                                              for k, v in point.items()), flush=True)
    out = jax.device_get({**params["policy"], "head": head})
    os.makedirs(out_dir, exist_ok=True)
    configs.save(cfg, os.path.join(out_dir, "config.json"))
    path = ckpt.save_params(out_dir, pc.steps, out)
    report = {"steps": pc.steps, "loss": loss, "classes": n_cls, "examples": int(len(train_ex["label"])),
              "train_accuracy": accuracy(params, cfg, _subset(train_ex, 4096, cfg.train.seed)),
              "eval_accuracy": curve[-1].get("eval_accuracy"),   # the last point is the final params
              "curve": curve, "seconds": time.time() - t0, "params": path}
    ckpt.write_json(os.path.join(out_dir, REPORT), report)
    return report


def done(cfg: configs.Config, out_dir: str) -> bool:
    """Whether out_dir already holds this config's finished referring stage (its report and params)."""
    try:
        with open(os.path.join(out_dir, REPORT)) as f:
            rep = json.load(f)
        old = configs.load(os.path.join(out_dir, "config.json"))
        same = (old.pretrain, old.policy, old.data.data_dir) == (cfg.pretrain, cfg.policy, cfg.data.data_dir)
    except (OSError, ValueError):
        return False
    return same and rep.get("steps") == cfg.pretrain.steps and ckpt.latest_params_step(out_dir) == rep["steps"]
