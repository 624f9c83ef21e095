"""The run config (policy + data + optimiser + mesh + run length) and its (de)serialisation."""
from __future__ import annotations

import ast
import dataclasses
import json
import os
import tempfile
import types
import typing
from typing import Any

from wh0_jax.policy_config import PolicyConfig

# Paper appendix, Table "data mixture": Wh0 draws robot 0.28 : WM-H-EA 0.04 : WM-H 0.68 per batch.
WH0_MIXTURE = (("teleop", 0.28), ("wmh_ea", 0.04), ("wmh", 0.68))


@dataclasses.dataclass(frozen=True)
class DataConfig:
    data_dir: str | None = None
    mixture: tuple[tuple[str, float], ...] = WH0_MIXTURE
    batch_size: int = 64            # global batch (appendix: 64 per GPU)
    prompt_len: int = 32            # prompt tokens after the image tokens
    tokenizer: str | None = None    # a directory AutoTokenizer can read; None: the dataset's own tokenizer
    num_workers: int = 0            # Grain worker processes (0: in-process)
    prefetch: int = 2
    seed: int = 0
    skip_bad_records: bool = False  # True: skip and count corrupt records instead of raising
    split: str = "train"
    stats: str | None = None        # statistics JSON (ours or VITRA's); None: the dataset's own stats file
    read_threads: int = 2           # decode threads per loader process / worker
    blank_instruction: bool = False  # ablation: every prompt is empty (the grounding test of the evaluation)
    # How frames become the model's image and FoV (wh0_jax/framing.py): "vitra" (the whole frame squashed to the
    # square, its whole FoV: what VITRA's weights were trained on; the paper configs) or "center_crop". None: "vitra"
    # for a VITRA-initialised run (`--init-vitra`), else "center_crop" (the only framing before this field).
    # The loader refuses shards of another framing (manifest "framing"); the export carries it to the runtime.
    framing: str | None = None


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    lr: float = 1e-5                # section 4 / appendix: 1e-5 for backbone and action decoder
    weight_decay: float = 0.1       # appendix
    b1: float = 0.9                 # appendix: betas (0.9, 0.95)
    b2: float = 0.95
    eps: float = 1e-8
    grad_clip: float = 1.0          # appendix
    warmup_steps: int = 0
    schedule: str = "constant"      # "constant" or "cosine" (after warmup)
    llm_freeze_steps: int = 0       # VITRA's llm_freeze_step: train only the head for this many steps
    ema_decay: float | None = None
    master_dtype: str = "float32"   # params and optimiser state
    # AdamW's first moment in this dtype instead of the master dtype (None): "bfloat16" halves its bytes (5 GiB for
    # the 3B policy), as big_vision's mu_dtype; the second moment stays in the master dtype.
    mu_dtype: str | None = None
    # Cast kernels / embeddings to the compute dtype once per step, not at every use inside the layer stack.
    # Same numbers (a test); off: it gave no speed (bench/RESULTS.md, "Step options").
    cast_weights_once: bool = False


@dataclasses.dataclass(frozen=True)
class MeshConfig:
    data: int = 1                   # devices on the `data` axis
    fsdp: int = -1                  # -1: all remaining devices


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    steps: int = 40000              # appendix: at most 40k steps
    seed: int = 0
    log_every: int = 10
    ckpt_every: int = 1000
    keep: int = 3
    ckpt_prewarm: bool = True       # grow the pinned host memory of checkpoint copies while the step compiles (GPU)
    init: str | None = None         # "hf:DIR", "vitra:DIR", "run:DIR" or None (random)


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    """Backbone pretraining on the demo's referring task before the policy (train/referring.py); 0 steps: none."""
    steps: int = 0
    lr: float = 2e-3
    warmup_steps: int = 100         # then cosine to a tenth of lr (the policy's schedule)
    weight_decay: float = 0.01
    batch_size: int = 32
    log_every: int = 250            # loss and held-out accuracy


@dataclasses.dataclass(frozen=True)
class Config:
    name: str
    policy: PolicyConfig = PolicyConfig()
    data: DataConfig = DataConfig()
    optim: OptimConfig = OptimConfig()
    mesh: MeshConfig = MeshConfig()
    train: TrainConfig = TrainConfig()
    pretrain: PretrainConfig = PretrainConfig()

    def to_dict(self) -> dict:
        return to_dict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    def __str__(self) -> str:
        return self.to_json()


def to_dict(cfg) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg)))  # tuples -> lists, plain JSON types


def _convert(tp, value, where: str):
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ValueError(f"config field {where}: expected a mapping for {tp.__name__}, got {value!r}")
        return from_dict(tp, value, where)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(a, value, where)
            except (TypeError, ValueError):
                continue
        raise ValueError(f"config field {where}: {value!r} does not fit {tp}")
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"config field {where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ValueError(f"config field {where}: expected {len(args)} items, got {value!r}")
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise ValueError(f"config field {where}: {value!r} not one of {typing.get_args(tp)}")
        return value
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if tp in (int, float, str, bool):
        if not isinstance(value, tp) or (tp is int and isinstance(value, bool)):
            raise ValueError(f"config field {where}: expected {tp.__name__}, got {value!r}")
        return value
    return value


def from_dict(cls, d: dict, where: str = ""):
    """Rebuilds a (nested) config dataclass from `to_dict` output; unknown keys are an error naming them."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"config {where or cls.__name__}: unknown field(s) {unknown}")
    kw = {k: _convert(hints[k], v, f"{where}.{k}" if where else k) for k, v in d.items()}
    return cls(**kw)


def override(cfg, updates: dict[str, Any]):
    """Returns `cfg` with dotted-key updates applied ("policy.dit.depth": 2); values are parsed as in the CLI."""
    d = to_dict(cfg)
    for key, value in updates.items():
        node = d
        parts = key.split(".")
        for p in parts[:-1]:
            if not isinstance(node, dict) or p not in node:
                raise ValueError(f"--set {key}: no config field {p!r}")
            node = node[p]
        if not isinstance(node, dict) or parts[-1] not in node:
            raise ValueError(f"--set {key}: no config field {parts[-1]!r}")
        if isinstance(value, str):
            value = value if value in _literal_options(type(cfg), parts) else parse_value(value)
        node[parts[-1]] = value
    return from_dict(type(cfg), d)


def _literal_options(cls, parts: list[str]) -> tuple:
    """The string options of a Literal field (so `--set key=none` keeps the option "none", not None)."""
    tp = cls
    for p in parts:
        if not dataclasses.is_dataclass(tp):
            return ()
        tp = typing.get_type_hints(tp)[p]
    options = []
    for t in (typing.get_args(tp) if typing.get_origin(tp) in (typing.Union, types.UnionType) else (tp,)):
        if typing.get_origin(t) is typing.Literal:
            options += [o for o in typing.get_args(t) if isinstance(o, str)]
    return tuple(options)


def parse_value(text: str):
    """CLI value: a Python/JSON literal when it parses as one (1, 1e-5, true, None, [..]), else the string."""
    low = {"true": True, "false": False, "null": None, "none": None}
    if text.lower() in low:
        return low[text.lower()]
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def save(cfg: Config, path: str) -> None:
    """Writes the config as JSON atomically (temp file + rename)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(path)), suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(cfg.to_json())
    os.replace(tmp, path)


def load(path: str) -> Config:
    try:
        with open(path) as f:
            d = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: cannot read config: {e}") from e
    dit = d.get("policy", {}).get("dit") if isinstance(d, dict) and isinstance(d.get("policy"), dict) else None
    if isinstance(dit, dict) and "qk_norm" not in dit:
        dit["qk_norm"] = "rms"  # saved before `DiTConfig.qk_norm` existed: those models computed a true RMS
    try:
        return from_dict(Config, d)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from e
