"""The co-training loader: per-batch source mixing over shards, decode, tokenise, normalise, batch (Grain).

Batch `i` is a pure function of (seed, i): its global composition is fixed first (how many samples each source
gives, by the mixture weights with carried rounding, so the running proportions are exact to within one sample;
which sample, from a per-source stream that walks a fresh seeded permutation every epoch; slot order shuffled),
then process p decodes only slots [p*b, (p+1)*b) of it. Hence: every process reads only its own part, the
processes' batches concatenate to the one-process global batch, and the iterator state is just the step, so a
restored loader continues with exactly the batches of an uninterrupted run. Grain runs the batch function in
worker processes (`cfg.data.num_workers`) with prefetch.

Batches are numpy dicts: image uint8 [b,H,W,3] RGB, tokens int32 [b,l], token_mask bool [b,l], fov float32 [b,2],
state float32 [b,212], state_mask float32 [b,212], actions float32 [b,chunk,192] (normalised),
action_mask float32 [b,chunk,192], source int32 [b] (index into wh0_jax.types.SOURCES).
"""
from __future__ import annotations

import atexit
import json
import logging
import os
import threading
import weakref

import cv2
import numpy as np

from wh0_jax import framing as framing_lib
from wh0_jax.data import records
from wh0_jax.data.episode import normalize
from wh0_jax.data.stats import read_stats
from wh0_jax.types import ACTION_DIM, SOURCES, STATE_DIM

log = logging.getLogger(__name__)
BATCH_KEYS = ("image", "tokens", "token_mask", "fov", "state", "state_mask", "actions", "action_mask", "source")
_MAX_STEP = 2 ** 62


def _data_dir(cfg) -> str:
    if not cfg.data.data_dir:
        raise ValueError("cfg.data.data_dir is not set")
    return cfg.data.data_dir


def stats_path_for(cfg) -> str:
    """The statistics JSON the loader normalises with: cfg.data.stats, else the dataset's (manifest 'stats')."""
    if cfg.data.stats:
        return cfg.data.stats
    d = _data_dir(cfg)
    m = records.read_manifest(d)
    if not m.get("stats"):
        raise KeyError(f"{os.path.join(d, records.MANIFEST)}: no 'stats' entry and cfg.data.stats is not set")
    return os.path.join(d, m["stats"])


def load_stats_for(cfg) -> dict:
    """The normalisation stats the loader applies (save them with checkpoints via wh0_jax.data.write_stats).

    -> {"state_mean" [212], "state_std" [212], "action_mean" [192], "action_std" [192]} float64.
    """
    return read_stats(stats_path_for(cfg))


def tokenizer_dir_for(cfg) -> str:
    """The tokenizer directory: cfg.data.tokenizer, else the dataset's `tokenizer/`."""
    if cfg.data.tokenizer:
        return cfg.data.tokenizer
    d = _data_dir(cfg)
    m = records.read_manifest(d)
    return os.path.join(d, m.get("tokenizer") or "tokenizer")


def mixture_for(cfg, split: str, manifest: dict) -> list[tuple[str, float]]:
    """(source, weight) pairs, weights summing to 1. Train: every weighted source must have data; other splits
    use the weighted sources they have (renormalised)."""
    present = {s["source"] for s in manifest["splits"].get(split, [])}
    mix = []
    for name, w in cfg.data.mixture:
        if name not in SOURCES:
            raise ValueError(f"cfg.data.mixture: unknown source {name!r}; expected one of {SOURCES}")
        if w <= 0:
            continue
        if name not in present:
            if split == "train":
                raise ValueError(f"{cfg.data.data_dir}: split {split!r} has no {name!r} shards but the mixture "
                                 f"weights it {w}; present: {sorted(present)}")
            continue
        mix.append((name, float(w)))
    if not mix:
        raise ValueError(f"{cfg.data.data_dir}: split {split!r} has none of the mixture's sources "
                         f"{[n for n, _ in cfg.data.mixture]}; present: {sorted(present)}")
    total = sum(w for _, w in mix)
    return [(n, w / total) for n, w in mix]


def source_counts(weights: list[float], batch: int, step: int) -> tuple[np.ndarray, np.ndarray]:
    """Samples per source in batch `step` and how many each source gave before it ([S] int each).

    Every source but the heaviest takes floor(w * batch * step) samples cumulatively, the heaviest the rest, so
    counts are exact to within one sample at any step and computable in O(1) for any step.
    """
    w = np.asarray(weights, np.float64)
    heavy = int(np.argmax(w))

    def cum(i):
        c = np.floor(w * batch * i + 1e-9).astype(np.int64)
        c[heavy] = batch * i - (c.sum() - c[heavy])
        return c

    before = cum(step)
    n = cum(step + 1) - before
    if np.any(n < 0):
        raise ValueError(f"mixture weights {weights} cannot be met with batch {batch}")
    return n, before


class _Source:
    """One source's shards of a split: global index -> (shard, record); readers opened lazily per process."""

    def __init__(self, data_dir: str, name: str, shards: list[dict]):
        self.name = name
        self.paths = [os.path.join(data_dir, s["path"]) for s in shards]
        self.counts = np.array([int(s["count"]) for s in shards], np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.counts)])
        self.size = int(self.offsets[-1])
        self._readers = None

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_readers"] = None  # readers are per process
        return d

    def locate(self, index: int) -> tuple[int, int]:
        shard = int(np.searchsorted(self.offsets, index, side="right") - 1)
        return shard, int(index - self.offsets[shard])

    def reader(self, shard: int):
        if self._readers is None:
            self._readers = {}
        r = self._readers.get(shard)
        if r is None:
            r = self._readers[shard] = records.open_reader(self.paths[shard])
        return r

    def read(self, shard: int, local: list[int]) -> list[bytes]:
        try:
            return self.reader(shard).read(local)
        except (RuntimeError, OSError, IndexError) as e:
            if len(local) == 1:
                raise records.BadRecordError(f"{self.paths[shard]}: record {local[0]}: cannot read: {e}") from e
            out = []
            for j in local:  # find the one that fails, so the error can name it
                out.extend(self.read(shard, [j]))
            return out


def framing_for(cfg) -> str:
    """The framing a run's model sees (cfg.data.framing; None: the centre crop, as before the option existed)."""
    return framing_lib.check(cfg.data.framing, "cfg.data.framing")


def check_framing(cfg, manifest: dict, data_dir: str) -> str:
    """The run's framing, or a ValueError when the dataset's images are framed otherwise (manifest 'framing')."""
    want, have = framing_for(cfg), records.framing_of(manifest)
    if want != have:
        raise ValueError(f"{os.path.join(data_dir, records.MANIFEST)}: the shards hold framing {have!r} but the run "
                         f"({cfg.name}) is configured for {want!r}: convert the data with `--framing {want}`, or "
                         f"train with `--set data.framing={have}` (wh0_jax/framing.py: what each framing is)")
    return want


def decode_frame_bgr(header: dict, payload, image_size: int, where: str, framing: str = framing_lib.LEGACY
                     ) -> np.ndarray:
    """A record's JPEG frame as BGR uint8 [image_size, image_size, 3]; when stored at another size, resized as the
    framing resizes (center_crop: OpenCV's area filter; vitra: PIL's bicubic, wh0_jax.framing.squash)."""
    buf = np.frombuffer(records.image_bytes(header, payload), np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
    if img is None:
        raise records.BadRecordError(f"{where}: field 'image' is not a decodable JPEG")
    if img.shape[0] != image_size or img.shape[1] != image_size:
        if framing == "vitra":
            img = framing_lib.squash(img, image_size)
        else:
            img = cv2.resize(img, (image_size, image_size), interpolation=cv2.INTER_AREA)
    return img


class BatchFn:
    """Builds process-local batch `step` (picklable; Grain workers run it). Returns (batch, skipped count)."""

    def __init__(self, cfg, split: str, process_index: int, process_count: int, seed: int):
        data_dir = _data_dir(cfg)
        manifest = records.read_manifest(data_dir)
        self.framing = check_framing(cfg, manifest, data_dir)
        if cfg.data.batch_size % process_count:
            raise ValueError(f"cfg.data.batch_size {cfg.data.batch_size} is not divisible by {process_count} "
                             f"processes")
        if not 0 <= process_index < process_count:
            raise ValueError(f"process_index {process_index} not in [0, {process_count})")
        self.mixture = mixture_for(cfg, split, manifest)
        self.sources = []
        for name, _ in self.mixture:
            shards = [s for s in manifest["splits"][split] if s["source"] == name]
            src = _Source(data_dir, name, shards)
            if src.size == 0:
                raise ValueError(f"{data_dir}: source {name!r} of split {split!r} has no records")
            self.sources.append(src)
        self.source_ids = np.array([SOURCES.index(n) for n, _ in self.mixture], np.int32)
        self.global_batch = cfg.data.batch_size
        self.batch = cfg.data.batch_size // process_count
        self.process_index = process_index
        self.seed = int(seed)
        self.image_size = int(cfg.policy.backbone.image_size)
        self.prompt_len = int(cfg.data.prompt_len)
        self.chunk = int(cfg.policy.chunk)
        self.skip_bad = bool(cfg.data.skip_bad_records)
        self.blank = bool(cfg.data.blank_instruction)
        self.tokenizer_dir = tokenizer_dir_for(cfg)
        if not os.path.isdir(self.tokenizer_dir):
            raise FileNotFoundError(f"{self.tokenizer_dir}: tokenizer directory not found")
        self.stats = {k: np.asarray(v, np.float32) for k, v in load_stats_for(cfg).items()}
        self._tok = None
        self._tok_cache: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.pretokenized = self._pretokenize(data_dir, manifest, split)
        self._perms: dict[tuple[int, int], np.ndarray] = {}
        self._lock = threading.Lock()  # Grain's read threads share this object

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_tok"], d["_tok_cache"], d["_perms"], d["_lock"] = None, {}, {}, None
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)
        self._lock = threading.Lock()

    def _pretokenize(self, data_dir: str, manifest: dict, split: str) -> dict:
        """Tokens of every instruction the manifest lists for the split, so workers never load a tokenizer."""
        name = manifest.get("instructions")
        if not name:
            return {}
        path = os.path.join(data_dir, name)
        try:
            with open(path) as f:
                texts = json.load(f).get(split, [])
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{path}: cannot read instructions: {e}") from e
        if not texts:
            return {}
        from wh0_jax.tokenizer import load_tokenizer, tokenize

        ids, mask = tokenize(load_tokenizer(self.tokenizer_dir), texts, self.prompt_len)
        return {t: (ids[i], mask[i]) for i, t in enumerate(texts)}

    # -- which samples ------------------------------------------------------------------------------------
    def _perm(self, s: int, epoch: int) -> np.ndarray:
        key = (s, epoch)
        with self._lock:
            perm = self._perms.get(key)
            if perm is None:
                if len(self._perms) >= 2 * len(self.sources):
                    self._perms.pop(next(iter(self._perms)))
                rng = np.random.default_rng([self.seed, int(self.source_ids[s]), epoch])
                perm = self._perms[key] = rng.permutation(self.sources[s].size)
        return perm

    def plan(self, step: int) -> list[tuple[int, int]]:
        """(source position, sample index within the source) of this process's slots of batch `step`."""
        n, before = source_counts([w for _, w in self.mixture], self.global_batch, step)
        slots = [(s, int(before[s]) + j) for s in range(len(n)) for j in range(int(n[s]))]
        order = np.random.default_rng([self.seed, 2 ** 31, step]).permutation(self.global_batch)
        mine = order[self.process_index * self.batch:(self.process_index + 1) * self.batch]
        out = []
        for o in mine:
            s, k = slots[o]
            size = self.sources[s].size
            out.append((s, int(self._perm(s, k // size)[k % size])))
        return out

    # -- decoding -----------------------------------------------------------------------------------------
    def _tokens(self, text: str):
        hit = self.pretokenized.get(text) or self._tok_cache.get(text)
        if hit is None:
            from wh0_jax.tokenizer import load_tokenizer, tokenize

            with self._lock:
                if self._tok is None:
                    self._tok = load_tokenizer(self.tokenizer_dir)
                ids, mask = tokenize(self._tok, [text], self.prompt_len)
                hit = (ids[0], mask[0])
                if len(self._tok_cache) < 100_000:
                    self._tok_cache[text] = hit
        return hit

    def _decode_into(self, raw: bytes, where: str, i: int, out: dict) -> None:
        header, payload = records.parse_record(raw, where)
        arrays = records.record_arrays(header, payload, where)
        if header["chunk"] < self.chunk:
            raise records.BadRecordError(f"{where}: chunk {header['chunk']} < cfg.policy.chunk {self.chunk}")
        cv2.cvtColor(decode_frame_bgr(header, payload, self.image_size, where, self.framing), cv2.COLOR_BGR2RGB,
                     dst=out["image"][i])
        st, sm = out["state"][i], out["state_mask"][i]
        if header["chunk"] == self.chunk:
            records.expand_into(header, arrays, st, sm, out["actions"][i], out["action_mask"][i])
        else:
            act = np.zeros((header["chunk"], ACTION_DIM), np.float32)
            am = np.zeros_like(act)
            records.expand_into(header, arrays, st, sm, act, am)
            out["actions"][i], out["action_mask"][i] = act[:self.chunk], am[:self.chunk]
        out["fov"][i] = header["fov"]
        out["tokens"][i], out["token_mask"][i] = self._tokens("" if self.blank else header["instruction"])

    def __call__(self, step: int):
        b, size = self.batch, self.image_size
        out = {"image": np.zeros((b, size, size, 3), np.uint8),
               "tokens": np.zeros((b, self.prompt_len), np.int32),
               "token_mask": np.zeros((b, self.prompt_len), bool),
               "fov": np.zeros((b, 2), np.float32),
               "state": np.zeros((b, STATE_DIM), np.float32), "state_mask": np.zeros((b, STATE_DIM), np.float32),
               "actions": np.zeros((b, self.chunk, ACTION_DIM), np.float32),
               "action_mask": np.zeros((b, self.chunk, ACTION_DIM), np.float32),
               "source": np.zeros((b,), np.int32)}
        plan = self.plan(int(step))
        # Group reads by shard: one read call per shard touched.
        located = [(s, *self.sources[s].locate(idx)) for s, idx in plan]
        groups: dict[tuple[int, int], list[int]] = {}
        for i, (s, shard, _) in enumerate(located):
            groups.setdefault((s, shard), []).append(i)
        skipped = 0
        for (s, shard), slots in groups.items():
            src = self.sources[s]
            raws = src.read(shard, [located[i][2] for i in slots])
            for i, raw in zip(slots, raws):
                out["source"][i] = self.source_ids[s]
                idx = plan[i][1]
                for attempt in range(64):
                    sh, rec = src.locate(idx)
                    where = f"{src.paths[sh]}: record {rec}"
                    try:
                        if attempt:
                            raw = src.read(sh, [rec])[0]
                        self._decode_into(raw, where, i, out)
                        break
                    except records.BadRecordError as e:
                        if not self.skip_bad:
                            raise
                        skipped += 1
                        log.warning("skipping bad record (%s)", e)
                        for k in ("state", "state_mask", "actions", "action_mask"):
                            out[k][i] = 0
                        idx = (idx + 1) % src.size  # deterministic replacement: the next record of the source
                else:
                    raise records.BadRecordError(f"{src.paths[shard]}: 64 bad records in a row, giving up")
        out.update(normalize(out, self.stats))
        return out, skipped


class Loader:
    """Iterator over process-local batch dicts with a JSON-serialisable, exactly-resumable state."""

    def __init__(self, batch_fn: BatchFn, *, num_workers: int, prefetch: int, read_threads: int, split: str):
        self.batch_fn = batch_fn
        self.num_workers, self.prefetch, self.read_threads = int(num_workers), int(prefetch), int(read_threads)
        self.split = split
        self.step = 0
        self.skipped = 0
        self._it = None

    def _start(self):
        import grain

        ds = grain.MapDataset.range(self.step, _MAX_STEP).map(self.batch_fn)
        it = ds.to_iter_dataset(grain.ReadOptions(num_threads=max(1, self.read_threads),
                                                  prefetch_buffer_size=max(1, self.prefetch)))
        if self.num_workers > 0:
            from absl import flags

            if not flags.FLAGS.is_parsed():  # Grain's workers read absl flags; outside an absl app, use defaults
                flags.FLAGS.mark_as_parsed()
            it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=self.num_workers,
                                                             per_worker_buffer_size=max(1, self.prefetch)))
        self._it = iter(it)
        if self.num_workers > 0:
            ref = weakref.ref(self)
            atexit.register(lambda: ref() is not None and ref().close())

    def __iter__(self):
        return self

    @property
    def stats(self) -> dict:
        """The normalisation stats applied, as VITRA-format JSON (what `read_stats` reads back)."""
        from wh0_jax.data.stats import stats_to_json

        return stats_to_json({k: np.asarray(v, np.float64) for k, v in self.batch_fn.stats.items()})

    def __next__(self) -> dict:
        if self._it is None:
            self._start()
        batch, skipped = next(self._it)
        if self.num_workers > 0:
            # Plain arrays: worker outputs arrive in shared memory, which must not outlive this call.
            batch = {k: np.array(v) for k, v in batch.items()}
        self.step += 1
        if skipped:
            self.skipped += skipped
            log.warning("loader: %d bad record(s) skipped in batch %d, %d in total", skipped, self.step - 1,
                        self.skipped)
        return batch

    def get_state(self) -> dict:
        """{"step", "seed", "split", "process_index", "skipped"}: JSON-serialisable."""
        return {"step": self.step, "seed": self.batch_fn.seed, "split": self.split,
                "process_index": self.batch_fn.process_index, "skipped": self.skipped}

    def set_state(self, state) -> None:
        """Restores get_state() output (a dict, or its JSON as str/bytes); the next batch is batch state['step']."""
        if isinstance(state, (bytes, str)):
            state = json.loads(state)
        for k in ("seed", "split"):
            mine = self.get_state()[k]
            if k in state and state[k] != mine:
                raise ValueError(f"loader state: {k} {state[k]!r} does not match this loader's {mine!r}")
        self.close()
        self.step = int(state["step"])
        self.skipped = int(state.get("skipped", 0))

    def close(self) -> None:
        """Stops worker processes and frees prefetched batches (also done at interpreter exit)."""
        it, self._it = self._it, None
        if it is not None and hasattr(it, "close"):
            it.close()


def make_loader(cfg, *, split: str = "train", process_index: int = 0, process_count: int = 1,
                seed: int | None = None) -> Loader:
    """The training (or eval) loader of a run config: an iterator of process-local batch dicts (module doc).

    Per-process batch b = cfg.data.batch_size // process_count; H = W = cfg.policy.backbone.image_size;
    l = cfg.data.prompt_len; chunk = cfg.policy.chunk. `seed` defaults to cfg.data.seed.
    """
    fn = BatchFn(cfg, split, process_index, process_count, cfg.data.seed if seed is None else seed)
    return Loader(fn, num_workers=cfg.data.num_workers, prefetch=cfg.data.prefetch,
                  read_threads=cfg.data.read_threads, split=split)
