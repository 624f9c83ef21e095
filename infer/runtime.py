"""Loading and calling an exported policy: jax + numpy (+ the `tokenizers` library); no flax, optax, orbax, grain.

    policy = load("policy.wh0")
    actions = policy(image, "pick up the cup", fov, state, hand="right")   # [16, 102] physical units

Preprocessing is the training pipeline's, step for step, in the framing the run trained on (manifest "framing",
wh0_jax/framing.py; artifacts without it hold the centre crop): "vitra", the whole image resized to the training
size with PIL's bicubic (`wh0_jax.framing.squash`, as PaliGemma's processor in VITRA) and the whole image's FoV;
"center_crop", the centre square of its short side resized (area filter when shrinking, bilinear when growing)
and the FoV of the crop; both as `data.convert.preprocess_frame` and `data.episode.fov_of`. The prompt is
tokenised with the training tokenizer to the training length, the state is normalised with the run's stats as
the loader does, and the sampled chunk is un-normalised (`data.episode.denormalize_actions`). Then the grasp prior
(prior.py) runs, if enabled.
"""
from __future__ import annotations

import functools
import json
import logging
import os
import re
import time

import jax
import jax.numpy as jnp
import numpy as np

from wh0_jax import framing as framing_lib
from wh0_jax import types
from wh0_jax.errors import Wh0Error
from wh0_jax.infer import artifact as art
from wh0_jax.infer.prior import GraspPrior
from wh0_jax.tokenizer import tokenize

log = logging.getLogger(__name__)
NORM_EPS = 1e-7           # VITRA's GaussianNormalizer epsilon (data.episode.NORM_EPS)
OBS_ORDER = ("image", "tokens", "token_mask", "fov", "state", "state_mask", "action_mask")


class InputError(Wh0Error, ValueError):
    """A policy input of the wrong type, shape, dtype or value; the message names the argument."""


# --------------------------------------------------------------------------------------------------------------
# Preprocessing (NumPy)
# --------------------------------------------------------------------------------------------------------------

def crop_box(hw) -> tuple[int, int, int]:
    """(y0, x0, side) of the centre square crop of an image of height, width hw (data.episode's crop)."""
    h, w = int(hw[0]), int(hw[1])
    side = min(h, w)
    return (h - side) // 2, (w - side) // 2, side


def _resize_matrix(n_in: int, n_out: int) -> np.ndarray:
    """[n_out, n_in] weights of OpenCV's INTER_AREA (shrinking) or INTER_LINEAR (growing / same size)."""
    w = np.zeros((n_out, n_in), np.float64)
    s = n_in / n_out
    if n_in > n_out:
        for i in range(n_out):
            a, b = i * s, (i + 1) * s
            for j in range(int(np.floor(a)), min(int(np.ceil(b)), n_in)):
                w[i, j] = (min(b, j + 1) - max(a, j)) / s
    else:
        for i in range(n_out):
            x = max((i + 0.5) * s - 0.5, 0.0)
            j = min(int(np.floor(x)), n_in - 1)
            f = x - j
            w[i, j] += 1.0 - f
            w[i, min(j + 1, n_in - 1)] += f
    return w


def resize_square(img: np.ndarray, size: int, use_cv2: bool = True) -> np.ndarray:
    """Square uint8 image [s, s, c] -> [size, size, c] with the training resize (OpenCV when installed)."""
    side = img.shape[0]
    if use_cv2:
        try:
            import cv2
        except ImportError:
            cv2 = None
        if cv2 is not None:
            interp = cv2.INTER_AREA if side > size else cv2.INTER_LINEAR
            return cv2.resize(img, (size, size), interpolation=interp)
    m = _resize_cached(side, size)
    out = np.einsum("ij,jkc,lk->ilc", m, img.astype(np.float64), m, optimize=True)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


@functools.lru_cache(maxsize=16)
def _resize_cached(n_in: int, n_out: int) -> np.ndarray:
    return _resize_matrix(n_in, n_out)


def resize_square_device(crops: jax.Array, size: int) -> jax.Array:
    """`resize_square` on the device: uint8 [b, s, s, 3] -> uint8 [b, size, size, 3].

    The NumPy path's weights ([size, s], `_resize_matrix`) applied to rows, then columns, as two float32 matmuls
    at full float32 precision (no TF32 / bf16 passes: the grey levels must round as on the host). Equal to the
    NumPy path but for rare ties after float32 rounding (one grey level; `tests/test_infer.py`). About 0.5 GFLOP
    for a 480-pixel crop to 224: microseconds on a GPU, milliseconds on a CPU (where OpenCV is the better choice).
    """
    return _resize_jit(crops, _resize_on_device(int(crops.shape[1]), int(size)))


@functools.lru_cache(maxsize=16)
def _resize_on_device(n_in: int, n_out: int) -> jax.Array:
    """The float32 weights of `_resize_matrix`, put on the device once per size (not with every call)."""
    return jax.device_put(_resize_cached(n_in, n_out).astype(np.float32))


@jax.jit
def _resize_jit(crops, m):
    hi = jax.lax.Precision.HIGHEST
    x = jnp.einsum("ij,bjkc->bikc", m, crops.astype(jnp.float32), precision=hi)
    x = jnp.einsum("lk,bikc->bilc", m, x, precision=hi)
    return jnp.clip(jnp.rint(x), 0, 255).astype(jnp.uint8)


def squash_device(frames: jax.Array, size: int) -> jax.Array:
    """`wh0_jax.framing.squash` on the device: uint8 [b, h, w, 3] -> uint8 [b, size, size, 3].

    PIL's bicubic coefficients (`framing.bicubic_weights`) as float32 matmuls at full precision, the columns
    first, rounded to 8 bits, then the rows, as PIL. Equal to the host path but for rare float32 ties (one grey
    level; `tests/test_infer.py`).
    """
    h, w = int(frames.shape[1]), int(frames.shape[2])
    return _squash_jit(frames, _bicubic_on_device(h, int(size)), _bicubic_on_device(w, int(size)))


@functools.lru_cache(maxsize=16)
def _bicubic_on_device(n_in: int, n_out: int) -> jax.Array:
    return jax.device_put((framing_lib.bicubic_weights(n_in, n_out) / float(1 << 22)).astype(np.float32))


@jax.jit
def _squash_jit(frames, rows, cols):
    hi = jax.lax.Precision.HIGHEST
    x = jnp.einsum("bhwc,sw->bhsc", frames.astype(jnp.float32), cols, precision=hi)
    x = jnp.clip(jnp.floor(x + 0.5), 0, 255)
    x = jnp.einsum("th,bhsc->btsc", rows, x, precision=hi)
    return jnp.clip(jnp.floor(x + 0.5), 0, 255).astype(jnp.uint8)


def crop_fov(fov, hw) -> np.ndarray:
    """FoV [2] (rad) of a full h x w image (principal point at the centre) -> FoV [2] of its centre square crop."""
    h, w = int(hw[0]), int(hw[1])
    y0, x0, _ = crop_box(hw)
    fov = np.asarray(fov, np.float64)
    cx, cy = w / 2.0, h / 2.0
    fx, fy = cx / np.tan(fov[0] / 2), cy / np.tan(fov[1] / 2)
    return np.array([2 * np.arctan((cx - x0) / fx), 2 * np.arctan((cy - y0) / fy)], np.float32)


def intrinsics_fov(k, hw, framing: str = framing_lib.LEGACY) -> np.ndarray:
    """Pinhole intrinsics [3, 3] of an h x w image -> the model's FoV [2]: of its centre square crop
    ("center_crop") or of the whole image as VITRA computes it ("vitra"); `wh0_jax.framing.fov_of`."""
    return framing_lib.fov_of(k, hw, framing)


def hands_of(hand) -> tuple[str, ...]:
    if hand == "both":
        return types.HANDS
    if hand in types.HANDS:
        return (hand,)
    raise InputError(f"hand: unknown hand {hand!r}; expected 'left', 'right' or 'both'")


def _finite(name: str, x: np.ndarray) -> None:
    if not np.all(np.isfinite(x)):
        bad = np.argwhere(~np.isfinite(x))[0].tolist()
        raise InputError(f"{name}: NaN or inf (first at index {bad}); inputs must be finite")


def place_state(state, hands: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Physical state of the given hands -> (state [212], state_mask [212]) float32.

    state: None (unknown: masked), [51] (the one hand), [102] (left 0:51, right 51:102) or [212] (padded).
    """
    full = np.zeros((types.STATE_DIM,), np.float32)
    mask = np.zeros((types.STATE_DIM,), np.float32)
    if state is None:
        return full, mask
    s = np.asarray(state)
    if s.dtype.kind not in "fiu":
        raise InputError(f"state: expected a float array, got dtype {s.dtype}")
    s = s.astype(np.float32)
    _finite("state", s)
    if s.shape == (types.HAND_DIM,):
        if len(hands) != 1:
            raise InputError("state: shape (51,) is one hand's; hand='both' needs (102,) or (212,)")
        full[types.hand_slice(hands[0])] = s
    elif s.shape in ((types.ACTIVE_ACTION_DIM,), (types.STATE_DIM,)):
        full[: s.shape[0]] = s
        full[types.BETAS] = 0.0  # betas are unused by Wh0 (always masked in training)
    else:
        raise InputError(f"state: expected shape (51,), (102,) or (212,), got {s.shape}")
    for h in hands:
        mask[types.hand_slice(h)] = 1.0
    return full * mask, mask


def check_image(image, i=None) -> np.ndarray:
    name = "image" if i is None else f"image[{i}]"
    if not isinstance(image, np.ndarray):
        raise InputError(f"{name}: expected a numpy uint8 array [h, w, 3] (RGB), got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise InputError(f"{name}: expected dtype uint8 [h, w, 3] (RGB), got {image.dtype} {image.shape}")
    if image.ndim != 3 or image.shape[2] != 3 or min(image.shape[:2]) < 1:
        raise InputError(f"{name}: expected shape [h, w, 3] (RGB), got {image.shape}")
    return image


# --------------------------------------------------------------------------------------------------------------
# Tokenizer (the `tokenizers` library over the exported tokenizer.json)
# --------------------------------------------------------------------------------------------------------------

class FastTokenizer:
    """The training tokenizer's backend: `tok(text, add_special_tokens=True)["input_ids"]` and `pad_token_id`."""

    def __init__(self, tokenizer_json: str, pad_token_id: int):
        from tokenizers import Tokenizer

        self._tok = Tokenizer.from_str(tokenizer_json)
        self.pad_token_id = int(pad_token_id)

    def __call__(self, text: str, add_special_tokens: bool = True) -> dict:
        return {"input_ids": self._tok.encode(text, add_special_tokens=add_special_tokens).ids}


# --------------------------------------------------------------------------------------------------------------
# Inspire commands
# --------------------------------------------------------------------------------------------------------------

def _matrix_from_euler(e: np.ndarray) -> np.ndarray:
    """Extrinsic xyz Euler [..., 3] -> rotation [..., 3, 3] (data.geometry's convention)."""
    ca, sa, cb, sb, cc, sc = (f(e[..., i]) for i in range(3) for f in (np.cos, np.sin))
    r = np.stack([cc * cb, cc * sb * sa - sc * ca, cc * sb * ca + sc * sa,
                  sc * cb, sc * sb * sa + cc * ca, sc * sb * ca - cc * sa,
                  -sb, cb * sa, cb * ca], -1)
    return r.reshape(e.shape[:-1] + (3, 3))


def _axis_angle(r: np.ndarray) -> np.ndarray:
    """Rotation [..., 3, 3] -> axis-angle [..., 3] (MANO's pose parameters)."""
    cos = np.clip((np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    v = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    s = np.sin(theta)[..., None]
    small = s < 1e-6
    out = np.where(small, v / 2.0, v * theta[..., None] / (2.0 * np.where(small, 1.0, s)))
    near_pi = (theta > np.pi - 1e-3)[..., None]
    if np.any(near_pi):  # axis from the symmetric part where sin(theta) ~ 0 with theta ~ pi
        d = np.clip((np.diagonal(r, axis1=-2, axis2=-1) + 1.0) / 2.0, 0.0, None)
        axis = np.sqrt(d) * np.where(v >= 0, 1.0, -1.0)
        axis = axis / np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), 1e-12)
        out = np.where(near_pi, axis * theta[..., None], out)
    return out


def mano_pose(actions: np.ndarray, hand: str) -> np.ndarray:
    """Physical actions [t, 102] -> MANO axis-angle poses [t, 48] of `hand` (global orient zero)."""
    s = types.hand_slice(hand)
    theta = np.asarray(actions, np.float64)[:, s][:, 6:].reshape(-1, types.NUM_JOINTS, 3)
    aa = _axis_angle(_matrix_from_euler(theta)).reshape(-1, 3 * types.NUM_JOINTS)
    return np.concatenate([np.zeros((aa.shape[0], 3)), aa], -1)


# --------------------------------------------------------------------------------------------------------------
# The policy
# --------------------------------------------------------------------------------------------------------------

def platform_name() -> str:
    """jax's platform in export's spelling: 'cpu', 'cuda', 'rocm' or 'tpu'."""
    d = jax.devices()[0]
    if d.platform == "gpu":
        return "rocm" if "rocm" in getattr(d.client, "platform_version", "").lower() else "cuda"
    return d.platform


class Policy:
    """An exported Wh0 policy: `policy(image, instruction, fov, state, hand)` -> physical actions [16, 102].

    One compiled function per batch size (the batch is symbolic in the artifact); params live on the device.
    `prior` is the grasp prior applied to single calls (`policy.prior.enabled = False` switches it off).
    """

    def __init__(self, exported, params: list, manifest: dict, stats: dict, tokenizer, source: str = "",
                 seed: int = 0, compiler_options: dict | None = None, pack_inputs: bool = False,
                 fused=None, fused_required: bool = False, fused_static: dict | None = None):
        self.manifest = manifest
        self.source = source
        self.image_size = int(manifest["image_size"])
        self.prompt_len = int(manifest["prompt_len"])
        self.chunk = int(manifest["chunk"])
        self.action_dim = int(manifest["action_dim"])
        self.framing = framing_lib.check(manifest.get("framing"), f"{source or 'artifact'}: manifest 'framing'")
        # Every call hands the executable the obs' small arrays and the key as one int32 array (float32 fields
        # bit-cast, the mask as 0 / 1), split back inside the compiled program (`_compiled`): one host-to-device copy
        # where there were seven, for the same function bit for bit.
        # pack_inputs: the small param leaves (norm scales, biases: 445 of the 3B export's 712) live on the device
        # as one buffer per dtype, sliced back inside the same program: ~270 arrays a call instead of ~720.
        self.pack_inputs = bool(pack_inputs)
        self._plan, bufs = pack_leaves(params) if self.pack_inputs else (None, params)
        self._params = [jax.device_put(p) for p in bufs]
        self._stats32 = {k: np.asarray(v, np.float32) for k, v in stats.items()}
        self._stats64 = {k: np.asarray(v, np.float64) for k, v in stats.items()}
        self._tok = tokenizer
        self._tokens = functools.lru_cache(maxsize=1024)(self._tokenize)
        self.compiler_options = dict(compiler_options or {})
        # The obs arrays packed after the key, in this order: (name, per-row shape, how they are stored).
        self._obs_fields = (("tokens", (self.prompt_len,), "int32"), ("token_mask", (self.prompt_len,), "bool"),
                            ("fov", (types.FOV_DIM,), "float32"), ("state", (types.STATE_DIM,), "float32"),
                            ("state_mask", (types.STATE_DIM,), "float32"),
                            ("action_mask", (self.chunk, self.action_dim), "float32"))
        self._fn = self._compiled(exported)
        # fused: the artifact's fused CUDA function (`fused_choice`), run for calls of at most its max_batch
        # observations; the portable function (`exported`) takes every other call. fused_required (`load(...,
        # fused=True)`): a failure of the fused function raises instead of falling back to the portable one.
        self._fn_fused = self._compiled(fused) if fused is not None else None
        self.fused_required = bool(fused_required)
        self.fused_max_batch = int(manifest["fused"]["max_batch"] or 0) if fused is not None else 0
        # fused_static: {batch: the fused function with that batch fixed} (manifest "fused" "static"), run for
        # calls of exactly that many observations before the fused one.
        self._fn_static = {int(n): self._compiled(e) for n, e in (fused_static or {}).items()}
        # The crop's resize to the model's size on the accelerator (a few microseconds there, about a
        # millisecond per frame of OpenCV on the host); on a CPU-only machine OpenCV stays faster.
        self.resize_on_device = platform_name() != "cpu"
        self.seed = int(seed)
        self.calls = 0
        self.prior = GraspPrior(**manifest.get("prior", {}))
        self._q_prev = {}
        self.last_info: dict = {}

    # -- the packed call ---------------------------------------------------------------------------------------
    def _pack_obs(self, obs: dict, key) -> tuple:
        """obs + key data -> (image, int32 [2 + b x F]): the key, then each small field's [b, ...] rows raveled."""
        b = len(obs["tokens"])
        parts = [np.asarray(key, np.uint32).reshape(2).view(np.int32)]
        for k, shape, kind in self._obs_fields:
            x = np.asarray(obs[k])
            if x.shape != (b, *shape):
                raise InputError(f"obs[{k!r}]: expected shape {(b, *shape)}, got {x.shape}")
            x = np.ascontiguousarray(x, np.float32).view(np.int32) if kind == "float32" else x.astype(np.int32)
            parts.append(x.reshape(-1))
        return obs["image"], np.concatenate(parts)

    def _unpack_obs(self, image, small) -> tuple[dict, jax.Array]:
        """The inverse of `_pack_obs` on jax arrays (inside the program) -> (obs in OBS_ORDER, key data)."""
        b, at = image.shape[0], 2
        key = jax.lax.bitcast_convert_type(small[:2], jnp.uint32)
        obs = {"image": image}
        for k, shape, kind in self._obs_fields:
            n = b * int(np.prod(shape))
            x = small[at:at + n].reshape((b, *shape))
            at += n
            obs[k] = (jax.lax.bitcast_convert_type(x, jnp.float32) if kind == "float32"
                      else x != 0 if kind == "bool" else x)
        return {k: obs[k] for k in OBS_ORDER}, key

    def _compiled(self, exported):
        """An exported function on `_pack_obs`'s arrays (and packed params), jitted: traced once per batch size."""
        def program(bufs, image, small):
            leaves = bufs if self._plan is None else unpack_leaves(self._plan, bufs)
            return exported.call(leaves, *self._unpack_obs(image, small))

        return jax.jit(program, compiler_options=self.compiler_options or None)

    def fn_for(self, b: int):
        """The jitted function a call of b observations runs: the fused one of that fixed batch where the artifact
        has it, else the fused one for up to `fused_max_batch`, else the portable one."""
        if b in self._fn_static:
            return self._fn_static[b]
        return self._fn_fused if self._fn_fused is not None and b <= self.fused_max_batch else self._fn

    def function_for(self, b: int) -> str:
        """The name of `fn_for(b)`: "fused_static", "fused" or "portable"."""
        fn = self.fn_for(b)
        return "portable" if fn is self._fn else "fused" if fn is self._fn_fused else "fused_static"

    @property
    def function(self) -> str:
        """"fused" when calls of up to `fused_max_batch` observations (or of a fixed batch of the artifact's) run
        a fused CUDA function, else "portable" (the main function, which every call runs when there is no fused
        one)."""
        return "fused" if self._fn_fused is not None or self._fn_static else "portable"

    def _drop(self, fn) -> None:
        """A fused function that failed: later calls take the next choice of `fn_for`."""
        self._fn_static = {n: f for n, f in self._fn_static.items() if f is not fn}
        if fn is self._fn_fused:
            self._fn_fused = None

    # -- inputs ---------------------------------------------------------------------------------------------
    def _tokenize(self, text: str):
        ids, mask = tokenize(self._tok, [text], self.prompt_len)
        return ids[0], mask[0]

    def preprocess(self, images, instructions, fov=None, state=None, hand="right", intrinsics=None, *,
                   resize_on_device: bool | None = None) -> dict:
        """Raw batched inputs -> the exported function's obs dict, as the training loader builds it (numpy arrays;
        "image" a jax array when resized on the device).

        images: [b] uint8 [h, w, 3] RGB (a list, or an array [b, h, w, 3]); instructions: [b] str;
        fov: [b, 2] rad of the full images, or intrinsics [b, 3, 3]; state: None or [b, 51 | 102 | 212] physical;
        hand: 'left' | 'right' | 'both', or one per example.
        resize_on_device (default: the policy's `resize_on_device`, on unless jax runs on the CPU): when the crops
        (framing "center_crop") or the images ("vitra") of the batch are of one size, "image" is resized on the
        device (`resize_square_device` / `squash_device`; a jax array).
        """
        on_dev = self.resize_on_device if resize_on_device is None else bool(resize_on_device)
        b = len(images)
        if b == 0:
            raise InputError("images: empty batch")
        if isinstance(instructions, str) or len(instructions) != b:
            raise InputError(f"instructions: expected a list of {b} strings, got {instructions!r:.80}")
        hands = [hand] * b if isinstance(hand, str) else list(hand)
        if len(hands) != b:
            raise InputError(f"hand: expected one hand or a list of {b}, got {hand!r}")
        if (fov is None) == (intrinsics is None):
            raise InputError("fov / intrinsics: pass exactly one (fov [2] rad of the full image, or intrinsics [3, 3])")
        s = self.image_size
        out = {"image": np.empty((b, s, s, 3), np.uint8),
               "tokens": np.empty((b, self.prompt_len), np.int32),
               "token_mask": np.empty((b, self.prompt_len), bool),
               "fov": np.empty((b, types.FOV_DIM), np.float32),
               "state": np.empty((b, types.STATE_DIM), np.float32),
               "state_mask": np.empty((b, types.STATE_DIM), np.float32),
               "action_mask": np.empty((b, self.chunk, self.action_dim), np.float32)}
        imgs = [check_image(images[i], i if b > 1 else None) for i in range(b)]
        whole = self.framing == "vitra"
        # What is resized: the whole image (vitra) or its centre square (center_crop).
        shapes = {im.shape[:2] if whole else (crop_box(im.shape[:2])[2],) * 2 for im in imgs}
        on_dev = on_dev and len(shapes) == 1 and shapes != {(s, s)}  # one size, and not already the model's
        crops = None
        if on_dev:
            crops = np.empty((b, *shapes.pop(), 3), np.uint8)
        for i in range(b):
            img = imgs[i]
            hw = img.shape[:2]
            y0, x0, side = crop_box(hw)
            part = img if whole else img[y0:y0 + side, x0:x0 + side]
            if on_dev:
                crops[i] = part
            elif whole:
                out["image"][i] = framing_lib.squash(img, s)
            else:
                out["image"][i] = resize_square(np.ascontiguousarray(part), s)
            text = instructions[i]
            if not isinstance(text, str):
                raise InputError(f"instructions[{i}]: expected str, got {type(text).__name__}")
            out["tokens"][i], out["token_mask"][i] = self._tokens(text)
            if intrinsics is not None:
                k = np.asarray(intrinsics[i] if np.ndim(intrinsics) == 3 else intrinsics, np.float64)
                if k.shape != (3, 3):
                    raise InputError(f"intrinsics: expected [3, 3] (or [b, 3, 3]), got {np.shape(intrinsics)}")
                _finite("intrinsics", k)
                f = intrinsics_fov(k, hw, self.framing)
            else:
                f = np.asarray(fov[i] if np.ndim(fov) == 2 else fov, np.float64)
                if f.shape != (types.FOV_DIM,):
                    raise InputError(f"fov: expected [2] radians (horizontal, vertical) or [b, 2], got "
                                     f"{np.shape(fov)}")
                _finite("fov", f)
                if np.any(f <= 0) or np.any(f >= np.pi):
                    raise InputError(f"fov: {f.tolist()} rad is outside (0, pi); the FoV is in radians")
                f = f.astype(np.float32) if whole else crop_fov(f, hw)
            out["fov"][i] = f
            hs = hands_of(hands[i])
            st = None if state is None else (state[i] if np.ndim(state) == 2 else state)
            out["state"][i], out["state_mask"][i] = place_state(st, hs)
            out["action_mask"][i] = types.hand_action_mask(hs, self.chunk)[:, : self.action_dim]
        if on_dev:
            out["image"] = squash_device(crops, s) if whole else resize_square_device(crops, s)
        # The loader's normalisation: float32 stats, (x - mean) / (std + eps) * mask.
        out["state"] = ((out["state"] - self._stats32["state_mean"]) / (self._stats32["state_std"] + NORM_EPS)
                        * out["state_mask"]).astype(np.float32)
        return out

    def _key(self, rng) -> np.ndarray:
        if rng is None:
            key = np.random.SeedSequence((self.seed, self.calls)).generate_state(2, np.uint32)
        elif np.isscalar(rng):
            key = np.random.SeedSequence(int(rng)).generate_state(2, np.uint32)
        else:
            key = np.asarray(rng, np.uint32)
            if key.shape != (2,):
                raise InputError(f"rng: expected an int seed or uint32 key data [2], got shape {key.shape}")
        self.calls += 1
        return key

    # -- calls ----------------------------------------------------------------------------------------------
    def sample_normalized(self, obs: dict, key) -> np.ndarray:
        """The exported sample on a preprocessed obs dict -> normalised actions [b, 16, 192] (float32).

        An artifact that serves at most `max_batch` observations a call (manifest "max_batch") takes a larger
        batch in chunks of that size; chunk j > 0 draws its noise from key data mixed with j.
        """
        b, mb = len(obs["tokens"]), self.manifest.get("max_batch")
        self.last_info["function"] = self.function_for(b)
        if mb and b > mb:
            parts, bad = [], []
            for j, lo in enumerate(range(0, b, mb)):
                k = key if j == 0 else np.random.SeedSequence([*np.asarray(key, np.uint32).tolist(), j]
                                                              ).generate_state(2, np.uint32)
                parts.append(self.sample_normalized({n: v[lo:lo + mb] for n, v in obs.items()}, k))
                bad += self.last_info["nonfinite"]
            self.last_info["nonfinite"] = bad
            return np.concatenate(parts, axis=0)
        args = (self._params, *self._pack_obs(obs, key))
        while True:
            fn = self.fn_for(b)
            try:
                out = fn(*args)
                break
            except Exception as e:  # a fused function's Triton kernels failed on this GPU: the next choice
                if fn is self._fn or self.fused_required:
                    raise
                name = self.function_for(b)
                self._drop(fn)
                log.warning("%s: the %s function failed (%s: %.300s); running the %s one from now on",
                            self.source or "policy", name, type(e).__name__, e, self.function_for(b))
                self.last_info["function"] = self.function_for(b)
        actions, bad = (np.asarray(x) for x in jax.device_get(out))  # both outputs in one transfer wait
        if bad.any():
            log.warning("policy produced %s non-finite action values (set to 0) in rows %s", bad.sum().tolist(),
                        np.nonzero(bad)[0].tolist())
        self.last_info["nonfinite"] = bad.tolist()
        return actions

    def batch(self, images, instructions, fov=None, state=None, hand="right", *, intrinsics=None, rng=None,
              priors=None) -> np.ndarray:
        """Batched call -> physical actions [b, 16, 102] (zero on the hands not generated).

        Inputs as `preprocess`; rng: int seed or uint32 [2] key data (None: the policy's own sequence);
        priors: None or one GraspPrior per example (the server keeps one per robot).
        """
        t0 = time.perf_counter()
        obs = self.preprocess(images, instructions, fov, state, hand, intrinsics)
        norm = self.sample_normalized(obs, self._key(rng))
        # The inverse of the loader's normalisation, in float64 as data.episode.denormalize_actions.
        phys = norm.astype(np.float64) * (self._stats64["action_std"] + NORM_EPS) + self._stats64["action_mean"]
        n = types.ACTIVE_ACTION_DIM
        out = (phys[..., :n] * obs["action_mask"][..., :n]).astype(np.float32)
        if priors is not None:
            if len(priors) != len(out):
                raise InputError(f"priors: expected {len(out)} GraspPrior objects, got {len(priors)}")
            hands = [hand] * len(out) if isinstance(hand, str) else list(hand)
            for i, p in enumerate(priors):
                if p is not None:
                    st = None if state is None else (state[i] if np.ndim(state) == 2 else state)
                    full = None if st is None else place_state(st, hands_of(hands[i]))[0][:n]
                    out[i] = p(out[i], hands_of(hands[i]), full)
        self.last_info["latency_ms"] = 1000 * (time.perf_counter() - t0)
        return out

    def __call__(self, image, instruction: str, fov=None, state=None, hand: str = "right", *, intrinsics=None,
                 rng=None) -> np.ndarray:
        """One observation -> physical actions [16, 102] (the grasp prior applied when enabled).

        image uint8 [h, w, 3] RGB; fov [2] rad of the full image (or intrinsics [3, 3]); state None or
        [51 | 102 | 212] physical (the hand's [t_cam 3, euler 3, joints 45]); hand 'left' | 'right' | 'both'.
        """
        return self.batch([image], [instruction], None if fov is None else np.asarray(fov)[None],
                          None if state is None else np.asarray(state)[None], hand,
                          intrinsics=None if intrinsics is None else np.asarray(intrinsics)[None], rng=rng,
                          priors=[self.prior])[0]

    def reset(self) -> None:
        """New episode: the grasp prior returns to pre-contact and Inspire warm starts are forgotten."""
        self.prior.reset()
        self._q_prev = {}

    def inspire(self, actions: np.ndarray, hand: str = "right", variant: str = "dexurdf",
                warm: dict | None = None) -> np.ndarray:
        """MANO joint actions [16, 102] -> Inspire joint commands [16, 6] (ACTUATED order), clamped to limits.

        Uses wh0_jax.retarget, warm-started from the previous call's last command (kept in `warm`, default the
        policy's own); the retargeting solver is imported only when called.
        """
        warm = self._q_prev if warm is None else warm
        from wh0_jax import retarget

        if hand not in types.HANDS:
            raise InputError(f"hand: Inspire commands are per hand ('left' or 'right'), got {hand!r}")
        a = np.asarray(actions)
        if a.ndim != 2 or a.shape[1] != types.ACTIVE_ACTION_DIM:
            raise InputError(f"actions: expected [chunk, {types.ACTIVE_ACTION_DIM}], got {a.shape}")
        pose = mano_pose(a, hand)
        q = np.asarray(retarget.mano_to_inspire_sequence(pose, hand, warm.get((hand, variant)), variant))
        lo, hi = (np.asarray(x, np.float64) for x in retarget.limits(variant))
        # float32 limits inside the float64 ones (float32(1.308) > 1.308), so a command at a limit stays within it.
        lo32, hi32 = lo.astype(np.float32), hi.astype(np.float32)
        lo32 = np.where(lo32 < lo, np.nextafter(lo32, np.float32(np.inf)), lo32)
        hi32 = np.where(hi32 > hi, np.nextafter(hi32, np.float32(-np.inf)), hi32)
        q = np.clip(q.astype(np.float32), lo32, hi32)
        warm[(hand, variant)] = q[-1]
        return q

    def warmup(self, batch_sizes=(1,)) -> None:
        """Compiles the function for the given batch sizes (otherwise the first call of each size compiles)."""
        for b in batch_sizes:
            img = np.zeros((self.image_size, self.image_size, 3), np.uint8)
            self.batch([img] * b, [""] * b, np.full((b, 2), 1.0), rng=0)
        self.calls = 0


# Param leaves of at most this many elements are packed by `pack_leaves`.
SMALL_LEAF = 1 << 20


def pack_leaves(leaves: list, small: int | None = None) -> tuple[dict, list]:
    """Param leaves -> (plan, buffers): the leaves of more than `small` (default `SMALL_LEAF`) elements as they
    are, then the small ones of each dtype raveled into one 1-D buffer (dtypes in order of first appearance).
    `unpack_leaves(plan, buffers)` gives the leaves back, in order."""
    small = SMALL_LEAF if small is None else small
    big, groups, ends, where = [], {}, {}, []
    for x in leaves:
        n, dt = int(np.prod(np.shape(x))), np.dtype(x.dtype)
        if n > small:
            where.append(("big", len(big), None, tuple(np.shape(x))))
            big.append(x)
        else:
            where.append(("small", dt, ends.get(dt, 0), tuple(np.shape(x))))
            groups.setdefault(dt, []).append(x)
            ends[dt] = ends.get(dt, 0) + n
    order = list(groups)
    bufs = big + [np.concatenate([np.asarray(y).reshape(-1) for y in groups[d]]) for d in order]
    plan = {"n_big": len(big), "dtypes": order,
            "leaves": [(kind, i if kind == "big" else order.index(i), at, shape) for kind, i, at, shape in where]}
    return plan, bufs


def unpack_leaves(plan: dict, bufs) -> list:
    """The inverse of `pack_leaves` (NumPy or traced jax arrays): slices of the dtype buffers, reshaped."""
    out = []
    for kind, i, at, shape in plan["leaves"]:
        if kind == "big":
            out.append(bufs[i])
        else:
            n = int(np.prod(shape))
            out.append(bufs[plan["n_big"] + i][at:at + n].reshape(shape))
    return out


def _check_platform(path: str, manifest: dict) -> None:
    plat = platform_name()
    if plat not in manifest.get("platforms", []):
        raise art.ArtifactError(f"{path}: exported for platforms {manifest.get('platforms')}, but this machine's "
                                f"jax runs on {plat!r}; re-export with `wh0 export ... --platforms {plat}`")
    made_by = manifest.get("versions", {}).get("jax")
    if plat == "cuda" and "triton" in manifest.get("kernels", []) and made_by != jax.__version__:
        raise art.ArtifactError(f"{path}: holds a Triton kernel (the DiT's fused attention) exported with jax "
                                f"{made_by}; Triton's IR is only read back by the jax that wrote it, and this is "
                                f"jax {jax.__version__}: re-export here, or with `--dit-attention reduce`")


def use_compile_cache(path: str) -> None:
    """jax's persistent compilation cache in `path` for this process, every compile kept (from the next one on)."""
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def fused_choice(manifest: dict, platform: str | None = None) -> tuple[bool, str]:
    """Whether this machine can run an artifact's fused function (manifest "fused") -> (yes, why not).

    It needs one of its platforms (CUDA) and the jax that exported it: its Triton kernels are serialised as
    Triton's IR, which only the jax that wrote it reads back.
    """
    f = manifest.get("fused")
    if not f:
        return False, "the artifact holds no fused function"
    plat = platform or platform_name()
    if plat not in f.get("platforms", []):
        return False, f"its fused function is for {f.get('platforms')}, and this machine's jax runs on {plat!r}"
    made_by = manifest.get("versions", {}).get("jax")
    if made_by != jax.__version__:
        return False, (f"its fused function's Triton kernels were exported with jax {made_by}, and this is jax "
                       f"{jax.__version__} (re-export here to run them)")
    return True, ""


def load(path: str, *, verify: bool = True, seed: int = 0, compile_cache: str | None = None,
         compiler_options: dict | None = None, pack_inputs: bool = False, fused: bool | None = None,
         fused_static: bool = True) -> Policy:
    """Loads a `.wh0` artifact -> Policy (params put on jax's default device; nothing is compiled yet).

    verify: recompute the sha256 of every member against the manifest (seconds for a 3B model).
    compile_cache: a directory for jax's persistent compilation cache. The exported function is unrolled, so its
    first compile per batch size is long (about a minute for the 3B policy on an H100); with a cache, only the
    first process on a machine pays it.
    compiler_options: XLA options for compiling the function on this machine, e.g.
    `{"xla_gpu_graph_min_graph_size": 1}` (`parse_compiler_options` reads them from "KEY=VALUE" strings);
    an unknown option raises at the first call.
    pack_inputs: the small param leaves passed to the function packed, one buffer per dtype (`Policy`; the obs
    always travel as one array); the same actions.
    fused: run the artifact's fused CUDA function (manifest "fused", `export.FUSED_ATTN`) for calls it serves:
    None (default) where this machine can (`fused_choice`), True or an ArtifactError saying why not, False never
    (the portable function only). `Policy.function` says which was taken. With None, a fused function that fails
    to compile or run on this GPU is logged and replaced by the portable one; with True the error is raised.
    fused_static: with a fused function, also run the artifact's fixed-batch ones (manifest "fused" "static") for
    calls of exactly their batch (False: the fused function of the symbolic batch only).
    """
    from jax import export

    if compile_cache:
        use_compile_cache(compile_cache)

    r = art.Reader(path)
    try:
        m = r.manifest
        _check_platform(path, m)
        if verify:
            r.verify()
        try:
            exported = export.deserialize(bytearray(r.read(art.FUNCTION)))
        except Exception as e:  # jax raises several types for foreign or newer serializations
            raise art.ArtifactError(f"{path}: {art.FUNCTION} cannot be deserialized by jax {jax.__version__} "
                                    f"(exported with jax {m.get('versions', {}).get('jax')}): "
                                    f"{type(e).__name__}: {e}") from e
        params = r.params()
        want = exported.in_avals[: len(params)]
        if len(exported.in_avals) != len(params) + len(OBS_ORDER) + 1:
            raise art.ArtifactError(f"{path}: {art.PARAMS} has {len(params)} leaves but {art.FUNCTION} takes "
                                    f"{len(exported.in_avals) - len(OBS_ORDER) - 1}")
        for i, (p, a) in enumerate(zip(params, want)):
            if tuple(p.shape) != tuple(a.shape) or p.dtype != a.dtype:
                raise art.ArtifactError(f"{path}: params leaf {i} is {p.dtype}{list(p.shape)}, the function "
                                        f"expects {a.dtype}{list(a.shape)}")
        stats = _read_stats(path, r.read(art.STATS))
        tok = FastTokenizer(r.read(art.TOKENIZER + m["tokenizer"]["runtime"]).decode(), m["tokenizer"]["pad_id"])
        can, why = fused_choice(m)
        if fused and not can:
            raise art.ArtifactError(f"{path}: fused=True, but {why}")
        fused_exp, static = None, {}

        def read_fn(member):
            try:
                e = export.deserialize(bytearray(r.read(member)))
            except Exception as err:  # as for the main function
                raise art.ArtifactError(f"{path}: {member} cannot be deserialized by jax {jax.__version__}: "
                                        f"{type(err).__name__}: {err}") from err
            if list(e.in_avals[: len(params)]) != list(want):
                raise art.ArtifactError(f"{path}: {member} takes other params than {art.FUNCTION}")
            return e

        if can and fused is not False:
            fused_exp = read_fn(m["fused"]["member"])
            if fused_static:
                static = {int(x["batch"]): read_fn(x["member"]) for x in m["fused"].get("static", [])}
        return Policy(exported, params, m, stats, tok, source=path, seed=seed, compiler_options=compiler_options,
                      pack_inputs=pack_inputs, fused=fused_exp, fused_required=bool(fused), fused_static=static)
    finally:
        r.close()


def parse_compiler_options(items) -> dict:
    """["KEY=VALUE", ...] -> {KEY: VALUE} with true/false as bools and integers as ints (as XLA's options want)."""
    out = {}
    for item in items:
        key, sep, value = str(item).partition("=")
        if not sep or not key.strip():
            raise ValueError(f"compiler option {item!r}: expected KEY=VALUE")
        v = value.strip()
        if v.lower() in ("true", "false"):
            out[key.strip()] = v.lower() == "true"
        elif re.fullmatch(r"-?\d+", v):
            out[key.strip()] = int(v)
        else:
            out[key.strip()] = v
    return out


def _read_stats(path: str, raw: bytes) -> dict:
    """VITRA-format stats JSON -> {"state_mean" [212], ...} float64 (the reading of data.stats.read_stats)."""
    try:
        d = json.loads(raw)
    except json.JSONDecodeError as e:
        raise art.ArtifactError(f"{path}: {art.STATS} is not JSON: {e}") from e
    out = {"state_mean": np.zeros(types.STATE_DIM), "state_std": np.ones(types.STATE_DIM),
           "action_mean": np.zeros(types.ACTION_DIM), "action_std": np.ones(types.ACTION_DIM)}
    for h in types.HANDS:
        s = types.hand_slice(h)
        for kind in ("state", "action"):
            key = f"{kind}_{h}"
            try:
                mean = np.asarray(d[key]["mean"], np.float64)[: types.HAND_DIM]
                std = np.asarray(d[key]["std"], np.float64)[: types.HAND_DIM]
            except (KeyError, TypeError) as e:
                raise art.ArtifactError(f"{path}: {art.STATS} field {key!r} needs 'mean' and 'std'") from e
            if mean.shape != (types.HAND_DIM,) or std.shape != (types.HAND_DIM,):
                raise art.ArtifactError(f"{path}: {art.STATS} field {key!r} has {mean.shape[0]} values, expected "
                                        f">= {types.HAND_DIM}")
            out[f"{kind}_mean"][s], out[f"{kind}_std"][s] = mean, std
    return out
