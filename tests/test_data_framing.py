"""Image framing: VITRA's (the whole frame squashed to the square, the whole frame's FoV) and the centre crop, through
the FoV formula, the resize, the converter, the manifest and the loader's check."""
import dataclasses
import json
import os

import cv2
import numpy as np
import pytest

from wh0_jax import configs, framing
from wh0_jax.configs import registry
from wh0_jax.data import episode as ep_lib
from wh0_jax.data import make_loader, read_manifest
from wh0_jax.data.convert import convert, iter_samples, preprocess_frame

FRAMES = {"4:3": (48, 64), "16:9": (36, 64)}


def _k(hw, f=(50.0, 52.0), c=None):
    h, w = hw
    cx, cy = c or (w / 2, h / 2)
    return np.array([[f[0], 0, cx], [0, f[1], cy], [0, 0, 1]])


def _vitra_fov_reference(k, hw):
    """VITRA's human_dataset: compute_new_intrinsics_resize(K, (H, W)), then calculate_fov(2 cy', 2 cx', K')."""
    h, w = hw
    sx, sy = w / (2 * k[0][2]), h / (2 * k[1][2])
    new = np.array([[k[0][0] * sx, 0, k[0][2] * sx], [0, k[1][1] * sy, k[1][2] * sy], [0, 0, 1]])
    hh, ww = 2 * new[1][2], 2 * new[0][2]
    return np.array([2 * np.arctan(ww / (2 * new[0][0])), 2 * np.arctan(hh / (2 * new[1][1]))], np.float32)


def _pil_bicubic_reference(img, size):
    """PIL's 8-bit BICUBIC resize written out per output sample (Resample.c): antialiased Keys a = -0.5 kernel,
    fixed-point coefficients with 22 fractional bits, the horizontal pass first, each pass rounded to 8 bits."""
    def one_axis(x, n_out, axis):
        n_in = x.shape[axis]
        scale = n_in / n_out
        fs = max(scale, 1.0)
        out = np.zeros(x.shape[:axis] + (n_out,) + x.shape[axis + 1:])
        for i in range(n_out):
            centre = (i + 0.5) * scale
            lo, hi = max(int(centre - 2 * fs + 0.5), 0), min(int(centre + 2 * fs + 0.5), n_in)
            ws = []
            for j in range(lo, hi):
                d = abs((j - centre + 0.5) / fs)
                ws.append(1.5 * d ** 3 - 2.5 * d ** 2 + 1 if d < 1 else (-0.5 * d ** 3 + 2.5 * d ** 2 - 4 * d + 2
                                                                        if d < 2 else 0.0))
            ws = np.array(ws) / sum(ws)
            ints = np.where(ws < 0, np.trunc(ws * 2 ** 22 - 0.5), np.trunc(ws * 2 ** 22 + 0.5))
            acc = np.tensordot(np.take(x, np.arange(lo, hi), axis=axis), ints, axes=([axis], [0]))
            idx = [slice(None)] * x.ndim
            idx[axis] = i
            out[tuple(idx)] = np.clip(np.floor((acc + 2 ** 21) / 2 ** 22), 0, 255)
        return out

    x = img.astype(np.float64)
    if x.shape[1] != size:
        x = one_axis(x, size, 1)
    if x.shape[0] != size:
        x = one_axis(x, size, 0)
    return x.astype(np.uint8)


@pytest.mark.parametrize("aspect", sorted(FRAMES))
def test_vitra_fov_and_pixels_are_the_whole_frame(aspect):
    hw = FRAMES[aspect]
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (*hw, 3), dtype=np.uint8)
    for k in (_k(hw), _k(hw, c=(hw[1] / 2 + 3, hw[0] / 2 - 2))):     # centred and off-centre principal point
        fov = ep_lib.fov_of(k, hw, "vitra")
        np.testing.assert_allclose(fov, _vitra_fov_reference(k, hw), rtol=1e-6)
        np.testing.assert_allclose(fov, [2 * np.arctan(k[0, 2] / k[0, 0]), 2 * np.arctan(k[1, 2] / k[1, 1])],
                                   rtol=1e-6)
    k = _k(hw)
    # Centred: the whole frame's FoV (VITRA's inference: fov_y = 2 atan(H / 2f)); the crop's is narrower in x.
    np.testing.assert_allclose(ep_lib.fov_of(k, hw, "vitra"), [2 * np.arctan(hw[1] / 100), 2 * np.arctan(hw[0] / 104)],
                               rtol=1e-6)
    assert ep_lib.fov_of(k, hw, "center_crop")[0] < ep_lib.fov_of(k, hw, "vitra")[0] - 0.1
    img = preprocess_frame(frame, k, 28, "vitra")
    np.testing.assert_array_equal(img, _pil_bicubic_reference(frame, 28))
    assert np.abs(img.astype(int) - preprocess_frame(frame, k, 28, "center_crop").astype(int)).mean() > 10
    # A smooth frame keeps its aspect information: the squashed image spans the whole width.
    ramp = np.broadcast_to(np.linspace(0, 255, hw[1])[None, :, None], (*hw, 3)).astype(np.uint8)
    sq = preprocess_frame(ramp, k, 28, "vitra")
    assert sq[:, 0].max() < 8 and sq[:, -1].min() > 247


def test_squash_is_pils_bicubic():
    """The PaliGemma processor's resize in VITRA (transformers' SiglipImageProcessor: PIL, BICUBIC), grey level
    for grey level, shrinking and growing."""
    Image = pytest.importorskip("PIL.Image")
    rng = np.random.default_rng(1)
    for h, w, s in ((48, 64, 28), (36, 64, 28), (480, 640, 224), (20, 30, 28), (224, 300, 224), (7, 300, 224)):
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        want = np.asarray(Image.fromarray(img).resize((s, s), Image.BICUBIC))
        np.testing.assert_array_equal(framing.squash(img, s), want, err_msg=f"{h}x{w} -> {s}")


def _vitra_dataset(tmp_path, hw=(48, 64), n=20):
    """A VITRA annotation + its video (a moving gradient): the converter's --format vitra input."""
    rng = np.random.default_rng(2)
    k = _k(hw)
    epi = {"extrinsics": np.broadcast_to(np.eye(4), (n, 4, 4)).copy(), "intrinsics": k, "anno_type": "right",
           "video_name": "clip", "video_decode_frame": list(range(n)),
           "text": {"right": [("pick up the cup", (0, n))], "left": [("hold the lid", (3, 9))]}}
    for h in ("left", "right"):
        epi[h] = {"global_orient_worldspace": np.broadcast_to(np.eye(3), (n, 3, 3)).copy(),
                  "transl_worldspace": np.cumsum(rng.normal(0, 0.01, (n, 3)), 0) + [0, 0, 0.5],
                  "hand_pose": np.broadcast_to(np.eye(3), (n, 15, 3, 3)).copy(),
                  "kept_frames": np.ones(n, np.int64), "beta": np.zeros(10)}
    ann = tmp_path / "ann"
    ann.mkdir()
    np.save(ann / "Ego4D_clip_ep_000000.npy", epi, allow_pickle=True)
    vid = tmp_path / "videos"
    vid.mkdir()
    writer = cv2.VideoWriter(str(vid / "clip.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30, (hw[1], hw[0]))
    yy, xx = np.mgrid[:hw[0], :hw[1]]
    for t in range(n):
        writer.write(np.stack([(xx * 4 + t) % 256, (yy * 5) % 256, (xx + yy) % 256], -1).astype(np.uint8))
    writer.release()
    return str(ann), str(vid), k


def _cfg(data_dir, **data):
    cfg = registry.get("tiny")
    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, data_dir=data_dir,
                                                             mixture=(("wmh", 1.0),), **data))


def test_vitra_conversion_and_the_runs_check(tmp_path):
    ann, vid, k = _vitra_dataset(tmp_path)
    out = str(tmp_path / "ds")
    convert([ann], out, source="wmh", fmt="vitra", video_root=vid, image_size=28)
    m = read_manifest(out)
    assert m["framing"] == "vitra"
    got = {s["header"]["t"]: s for _, s in iter_samples(out)}
    assert len(got) == 20
    np.testing.assert_allclose(got[0]["fov"], _vitra_fov_reference(k, (48, 64)), rtol=1e-6)
    assert got[4]["header"]["instruction"] == "Left hand: hold the lid. Right hand: pick up the cup."
    assert got[9]["header"]["instruction"] == "Left hand: None. Right hand: pick up the cup."
    assert got[4]["action_mask"][15, 51] == 1                       # exact end (4 + 15 = 19): VITRA's valid step
    np.testing.assert_array_equal(got[4]["action_mask"][:, 0] > 0, np.arange(16) < 4)   # left bounded by [3, 8]
    cap = cv2.VideoCapture(os.path.join(vid, "clip.mp4"))
    ok, first = cap.read()
    cap.release()
    stored = cv2.imdecode(np.frombuffer(got[0]["image_jpeg"], np.uint8), cv2.IMREAD_COLOR)
    assert ok and np.abs(stored.astype(int) - framing.squash(first, 28).astype(int)).mean() < 3   # JPEG only
    # A run on the centre crop is refused; on VITRA's framing it loads, with the shards' FoV.
    with pytest.raises(ValueError, match=r"shards hold framing 'vitra' but the run \(tiny\) is configured for "
                                         r"'center_crop'.*--set data.framing=vitra"):
        make_loader(_cfg(out))
    b = next(make_loader(_cfg(out, framing="vitra")))
    assert b["image"].shape == (4, 28, 28, 3)
    np.testing.assert_allclose(b["fov"], np.broadcast_to(_vitra_fov_reference(k, (48, 64)), (4, 2)), rtol=1e-6)
    # One framing per dataset.
    with pytest.raises(ValueError, match="dataset holds framing 'vitra'"):
        convert([ann], out, source="wmh", fmt="vitra", video_root=vid, image_size=28, framing="center_crop")
    # Shards written before the field hold the centre crop.
    del m["framing"]
    with open(os.path.join(out, "manifest.json"), "w") as f:
        json.dump(m, f)
    next(make_loader(_cfg(out)))
    with pytest.raises(ValueError, match="shards hold framing 'center_crop'"):
        make_loader(_cfg(out, framing="vitra"))


def test_which_runs_use_vitras_framing():
    from wh0_jax.train.loop import with_init_stats

    for name in ["paligemma2_3b_224", "wh0_50k"] + [n for n in configs.names() if n.startswith("wh0_")]:
        assert configs.get(name).data.framing == "vitra", name
    assert configs.get("demo").data.framing == configs.get("tiny").data.framing == "center_crop"
    unset = configs.override(configs.get("paligemma2_3b_224"), {"data.framing": None, "data.stats": "s.json"})
    assert with_init_stats(unset, "vitra:x").data.framing == "vitra"        # --init-vitra: VITRA's by default
    assert with_init_stats(unset, "hf:x").data.framing is None               # the loader reads None as the crop
    kept = configs.override(unset, {"data.framing": "center_crop"})
    assert with_init_stats(kept, "vitra:x").data.framing == "center_crop"    # an explicit choice stands
    with pytest.raises(ValueError, match="framing 'square' not one of"):
        framing.check("square")


def test_egoexo4d_episodes_get_vitras_crop_intrinsics(tmp_path):
    """VITRA's get_item_frame gives EgoExo4D episodes the intrinsics of the 256/448 centre crop of the 1408-pixel
    undistorted frame (compute_new_intrinsics_crop), so their FoV is the crop's."""
    from wh0_jax.data import read_vitra_episode

    n = 4
    k = np.array([[412.5, 0, 704.0], [0, 412.5, 704.0], [0, 0, 1]])
    epi = {"extrinsics": np.broadcast_to(np.eye(4), (n, 4, 4)).copy(), "intrinsics": k, "anno_type": "right",
           "text": {"right": [("cut the bread", (0, n))], "left": []}}
    for h in ("left", "right"):
        epi[h] = {"global_orient_worldspace": np.broadcast_to(np.eye(3), (n, 3, 3)).copy(),
                  "transl_worldspace": np.zeros((n, 3)) + [0, 0, 0.5],
                  "hand_pose": np.broadcast_to(np.eye(3), (n, 15, 3, 3)).copy(),
                  "kept_frames": np.ones(n, np.int64), "beta": np.zeros(10)}
    for name, want in (("EgoExo4D_take_ep_000000", 2 * np.arctan((704.0 - (1408 - 1408 * 256 / 448) / 2) / 412.5)),
                       ("Ego4D_take_ep_000000", 2 * np.arctan(704.0 / 412.5))):
        np.save(tmp_path / f"{name}.npy", epi, allow_pickle=True)
        ep = read_vitra_episode(str(tmp_path / f"{name}.npy"))
        np.testing.assert_allclose(ep_lib.make_sample(ep, 0)["fov"], [want, want], rtol=1e-6, err_msg=name)
