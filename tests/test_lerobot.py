"""LeRobot datasets -> episodes -> shards: a v3.0 dataset written by LeRobot itself (tests/fixtures/lerobot_v3,
made by tests/fixtures/make_lerobot_v3.py), its failure modes, the wrist hook; `wh0 data inspect` on constant
columns."""
import importlib.util
import json
import os
import shutil

import cv2
import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
import pyarrow.parquet as pq  # noqa: E402

from wh0_jax.data.convert import convert, iter_samples  # noqa: E402
from wh0_jax.data.episode import make_sample  # noqa: E402
from wh0_jax.data.geometry import matrix_from_axis_angle  # noqa: E402
from wh0_jax.data.readers import LeRobotColumnsError, read_lerobot_episodes  # noqa: E402

FIXTURES = os.path.join(os.path.dirname(__file__), "fixtures")
ROOT = os.path.join(FIXTURES, "lerobot_v3")
_spec = importlib.util.spec_from_file_location("make_lerobot_v3", os.path.join(FIXTURES, "make_lerobot_v3.py"))
fx = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fx)

K = [[40.0, 0, 32], [0, 40.0, 24], [0, 0, 1]]
COLUMNS = {"right_transl": "observation.right_wrist.transl", "right_rot": "observation.right_wrist.rotvec",
           "right_inspire_q": "observation.state"}
META = {"intrinsics": K}
VIDEO = os.path.join("videos", fx.CAMERA, "chunk-000", "file-000.mp4")
EPISODES = os.path.join("meta", "episodes", "chunk-000", "file-000.parquet")


def _fk_hook(columns, context):
    """The wrist pose from the arm joints, as the fixture computed the columns it stores."""
    pos, rot = fx.arm_fk(columns["observation.arm_joints"])
    _fk_hook.seen[context["episode_index"]] = {k: v.copy() for k, v in columns.items()}
    return {"right_transl": pos, "right_rot": rot, "right_inspire_q": columns["observation.state"]}


_fk_hook.seen = {}


def _copy(tmp_path):
    root = str(tmp_path / "lerobot_v3")
    shutil.copytree(ROOT, root)
    return root


def test_fixture_is_lerobot_v3_written_by_lerobot():
    info = json.load(open(os.path.join(ROOT, "meta", "info.json")))
    assert info["codebase_version"] == "v3.0" and info["data_path"].endswith("file-{file_index:03d}.parquet")
    assert info["features"][fx.CAMERA]["info"]["video.codec"] == "av1"
    eps = pq.read_table(os.path.join(ROOT, EPISODES)).to_pylist()
    assert [e["length"] for e in eps] == list(fx.LENGTHS) and eps[1]["dataset_from_index"] == fx.LENGTHS[0]
    assert eps[2][f"videos/{fx.CAMERA}/from_timestamp"] > 0          # one mp4 holds all three episodes
    total = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(ROOT) for f in fs)
    assert total < 200_000


def test_v3_episodes_rows_frames_and_tasks():
    got = list(read_lerobot_episodes(ROOT, columns=COLUMNS, meta=META))
    assert [ep["meta"]["lerobot_episode"] for ep, _ in got] == [0, 1, 2]
    for e, (ep, frames) in enumerate(got):
        n = fx.LENGTHS[e]
        want = fx.rows(e)
        assert ep["instruction"] == fx.TASKS[e] and ep["right_transl"].shape == (n, 3)
        np.testing.assert_allclose(ep["right_transl"], want["observation.right_wrist.transl"], atol=1e-7)
        np.testing.assert_allclose(ep["right_rot"], matrix_from_axis_angle(
            want["observation.right_wrist.rotvec"].astype(np.float64)), atol=1e-6)
        frames = list(frames)
        assert {img.shape for _, img in frames} == {(fx.H, fx.W, 3)}
        shown = [(t, fx.decode_frame(img[..., ::-1])) for t, img in frames]
        assert shown == [(t, (e, t)) for t in range(n)]   # every row's own frame: none shifted, none missing


def test_v3_fingers_and_lerobot_columns_reach_the_hook():
    from wh0_jax.retarget import inspire_to_mano

    _fk_hook.seen.clear()
    eps = [ep for ep, _ in read_lerobot_episodes(ROOT, wrist_hook=_fk_hook, meta=META)]
    for e, ep in enumerate(eps):
        want = fx.rows(e)
        for k in ("observation.state", "action", "observation.arm_joints"):
            np.testing.assert_array_equal(_fk_hook.seen[e][k], want[k])      # the episode's own rows
        np.testing.assert_array_equal(_fk_hook.seen[e]["frame_index"], np.arange(fx.LENGTHS[e]))
        q = want["observation.state"]
        mano = np.asarray(inspire_to_mano(q, hand="right"))[:, 3:].reshape(-1, 15, 3)
        np.testing.assert_allclose(ep["right_pose"], matrix_from_axis_angle(mano.astype(np.float64)), atol=1e-5)
    # The hook computes from the arm joints what the mapping reads from the stored wrist columns.
    mapped = [ep for ep, _ in read_lerobot_episodes(ROOT, columns=COLUMNS, meta=META)]
    for a, b in zip(eps, mapped):
        np.testing.assert_allclose(a["right_transl"], b["right_transl"], atol=1e-6)
        np.testing.assert_allclose(a["right_rot"], b["right_rot"], atol=1e-5)
        np.testing.assert_allclose(make_sample(a, 3)["actions"], make_sample(b, 3)["actions"], atol=1e-4)


def test_convert_v3_then_inspect(tmp_path):
    from wh0_jax.data import cli
    from wh0_jax.data.stats import identity_stats, write_stats

    stats = str(tmp_path / "stats.json")
    write_stats(stats, identity_stats())
    out = str(tmp_path / "ds")
    hook = tmp_path / "g1_hook.py"
    hook.write_text(f"import importlib.util\nspec = importlib.util.spec_from_file_location('fx', "
                    f"{os.path.join(FIXTURES, 'make_lerobot_v3.py')!r})\nfx = importlib.util.module_from_spec(spec)\n"
                    "spec.loader.exec_module(fx)\n\n\ndef wrist(columns, context):\n"
                    "    pos, rot = fx.arm_fk(columns['observation.arm_joints'])\n"
                    "    q = columns['observation.state']\n"
                    "    return {'right_transl': pos, 'right_rot': rot, 'right_inspire_q': q}\n")
    assert cli.main(["convert-teleop", ROOT, "--format", "lerobot", "--out", out, "--image-size", "48",
                     "--stats", stats, "--wrist-hook", f"{hook}:wrist", "--meta", json.dumps(META)]) == 0
    samples = [s for _, s in iter_samples(out)]
    assert len(samples) == sum(fx.LENGTHS)
    eps = {ep["episode_id"]: ep for ep, _ in read_lerobot_episodes(ROOT, columns=COLUMNS, meta=META)}
    for s in samples:
        hd = s["header"]
        e = int(hd["episode_id"][-6:])
        img = cv2.imdecode(np.frombuffer(s["image_jpeg"], np.uint8), cv2.IMREAD_COLOR)   # centre 48 x 48 crop
        assert fx.decode_frame(img, x0=0) == (e, hd["t"]) and hd["instruction"] == fx.TASKS[e]
        np.testing.assert_allclose(s["state"], make_sample(eps[hd["episode_id"]], hd["t"])["state"], atol=1e-4)
    # The pinky's Inspire angle moves by float32 ulps only: its MANO action columns are constant up to rounding
    # (np.histogram refuses them), and inspect draws and lists them.
    assert cli.main(["inspect", out, "--out", str(tmp_path / "insp"), "--num", "4"]) == 0
    assert cv2.imread(str(tmp_path / "insp" / "histograms.png")) is not None
    report = json.load(open(tmp_path / "insp" / "report.json"))
    from wh0_jax.data.inspect_data import _dim_names

    names = _dim_names("left") + _dim_names("right")
    first = np.array([s["actions"][0, :102] for s in samples if s["action_mask"][0, 51] > 0], np.float32)
    refused = []
    for j in range(51, 102):
        try:
            np.histogram(first[:, j], bins=30)
        except ValueError:
            refused.append(names[j])
    assert refused and set(refused) <= set(report["constant_action_dims"])


def test_missing_wrist_pose_says_what_and_how(tmp_path):
    with pytest.raises(LeRobotColumnsError) as err:
        next(read_lerobot_episodes(ROOT, meta=META))
    msg = str(err.value)
    for part in ("episode 0", "file-000.parquet", "missing", "'right_transl'", "'right_rot'",
                 "observation.right_wrist.transl [3]", "observation.arm_joints [3]", "shoulder_yaw", "--columns",
                 "--wrist-hook", "data/README.md"):
        assert part in msg, part
    assert "\n" not in msg
    out = str(tmp_path / "new_ds")
    with pytest.raises(LeRobotColumnsError):
        convert([ROOT], out, source="teleop", fmt="lerobot", image_size=48, lerobot={"meta": META})
    assert not os.path.exists(out)
    # Half a wrist pose names the other half.
    with pytest.raises(LeRobotColumnsError, match="missing 'right_rot'"):
        next(read_lerobot_episodes(ROOT, columns={"right_transl": COLUMNS["right_transl"]}, meta=META))
    with pytest.raises(ValueError, match="wrist hook .*returned 'right_transl' of shape \\(3,\\)"):
        next(read_lerobot_episodes(ROOT, wrist_hook=lambda c, x: {"right_transl": np.zeros(3)}, meta=META))
    with pytest.raises(KeyError, match="does not hold the camera intrinsics; pass meta="):
        next(read_lerobot_episodes(ROOT, columns=COLUMNS))
    with pytest.raises(ValueError, match="has no function 'nope'"):
        read_lerobot_episodes(ROOT, wrist_hook="json:nope", meta=META).__next__()


def _edit_episodes(root, **changes):
    path = os.path.join(root, EPISODES)
    table = pq.read_table(path)
    for col, fn in changes.items():
        i = table.column_names.index(col)
        table = table.set_column(i, col, pa.array([fn(e, v) for e, v in enumerate(table.column(col).to_pylist())],
                                                  table.schema.field(col).type))
    pq.write_table(table, path)


def test_v3_bad_input_names_episode_and_file(tmp_path, monkeypatch):
    # Metadata points episode 1 at a data file that does not exist.
    root = _copy(tmp_path)
    _edit_episodes(root, **{"data/file_index": lambda e, v: 7 if e == 1 else v})
    with pytest.raises(FileNotFoundError, match="episode 1: .*data/chunk-000/file-007.parquet: missing"):
        next(read_lerobot_episodes(root, columns=COLUMNS, meta=META))
    # A video shorter than the episodes' spans: 38 of the 44 frames (episode 2 has 3 of its 9).
    root = str(tmp_path / "short")
    shutil.copytree(ROOT, root)
    w = cv2.VideoWriter(os.path.join(root, VIDEO), cv2.VideoWriter_fourcc(*"mp4v"), fx.FPS, (fx.W, fx.H))
    for t in range(38):
        w.write(fx.frame_image(0, t % 14)[..., ::-1])
    w.release()
    with pytest.raises(ValueError, match=f"episode 2: .*{VIDEO}: video lasts 1.2667 s, but the episode's span "
                                         "ends at 1.4667 s"):
        next(read_lerobot_episodes(root, columns=COLUMNS, meta=META))
    # Where the container reports no duration, decoding counts the frames of each span.
    import wh0_jax.data.readers as readers

    monkeypatch.setattr(readers, "_video_duration_s", lambda path, codec=None: None)
    eps = read_lerobot_episodes(root, columns=COLUMNS, meta=META)
    for _ in range(2):
        ep, frames = next(eps)
        assert len(list(frames)) == ep["extrinsics"].shape[0]
    ep, frames = next(eps)
    with pytest.raises(ValueError, match=f"episode 2: .*{VIDEO}: 3 frames decoded in \\[1.1667, 1.4667\\) s"):
        list(frames)
    # ... and a failed conversion leaves no shards and no manifest change in an existing dataset.
    out = str(tmp_path / "ds")
    convert([ROOT], out, source="teleop", fmt="lerobot", image_size=48, lerobot={"columns": COLUMNS, "meta": META})
    before = sorted(os.listdir(out)), open(os.path.join(out, "manifest.json")).read()
    with pytest.raises(ValueError, match="episode 2"):
        convert([root], out, source="teleop", fmt="lerobot", image_size=48, split="eval",
                lerobot={"columns": COLUMNS, "meta": META})
    assert (sorted(os.listdir(out)), open(os.path.join(out, "manifest.json")).read()) == before


def test_lerobot_versions(tmp_path):
    root = _copy(tmp_path)
    info_path = os.path.join(root, "meta", "info.json")
    info = json.load(open(info_path))
    info["codebase_version"] = "v4.0"
    json.dump(info, open(info_path, "w"))
    with pytest.raises(ValueError, match="codebase_version 'v4.0' is not supported .*v2.0, v2.1, v3.0"):
        next(read_lerobot_episodes(root, columns=COLUMNS, meta=META))
    del info["codebase_version"]
    json.dump(info, open(info_path, "w"))
    with pytest.raises(KeyError, match="missing field 'codebase_version'"):
        next(read_lerobot_episodes(root, columns=COLUMNS, meta=META))


def test_inspect_draws_constant_columns():
    from wh0_jax.data.inspect_data import BAR, histogram_counts, histograms

    rng = np.random.default_rng(0)
    x = np.float32(0.1)
    near = (x + rng.integers(0, 3, 200).astype(np.float32) * np.spacing(x)).astype(np.float32)  # float32 rounding
    with pytest.raises(ValueError, match="Too many bins"):
        np.histogram(near, bins=30)                                         # what inspect used to call
    vals = np.stack([rng.normal(size=200).astype(np.float32), np.full(200, 3.0, np.float32), near], 1)
    for j, const in ((0, False), (1, True), (2, True)):
        cnt, flag = histogram_counts(vals[:, j], 30)
        assert flag == const and cnt.sum() == 200
        assert (np.count_nonzero(cnt) == 1) == const
    wide = x + np.arange(200, dtype=np.float32) * np.spacing(x)       # 199 float32 steps: a real spread
    cnt, flag = histogram_counts(wide, 30)
    assert not flag and np.count_nonzero(cnt) == 30
    img = histograms(vals, ["n", "c", "near"], cols=3)
    bars = np.all(img[:70 - 12] == BAR, -1)                          # above the baseline every bin draws on
    lit = [np.count_nonzero(bars[:, 110 * j:110 * (j + 1)].any(0)) for j in range(3)]
    assert lit[0] > 20 and lit[1] == lit[2] == 2                         # one 2 px bar each
    assert np.count_nonzero(bars[:, 110:220].any(1)) == 70 - 24          # at full height
