"""Guide rectangles, prompt templates, EA frame selection and the job manifest."""
import json

import cv2
import numpy as np
import pytest

from wh0_jax.data import wmh_ea, wmh_editing, wmh_manifest, wmh_prompts


@pytest.mark.parametrize("hw,n,seed", [((480, 640), 3, 0), ((224, 224), 2, 1), ((720, 1280), 4, 2)])
def test_guide_rects_fixed_area_inside_region_and_disjoint(hw, n, seed):
    cfg = wmh_editing.GuideConfig(area_fraction=0.03, aspect=1.3, region=(0.2, 0.3, 0.8, 0.9), gap=2)
    for trial in range(25):
        rects = wmh_editing.sample_guide_rects(hw, n, np.random.default_rng([seed, trial]), cfg)
        assert rects.shape == (n, 4) and rects.dtype == np.int64
        w, h = rects[:, 2] - rects[:, 0], rects[:, 3] - rects[:, 1]
        assert np.all(w == w[0]) and np.all(h == h[0])
        assert abs(w[0] * h[0] / (hw[0] * hw[1]) - 0.03) < 0.03 * 0.1  # the fixed proportion, up to rounding
        assert np.all(rects[:, :2] >= 0) and np.all(rects[:, 2] <= hw[1]) and np.all(rects[:, 3] <= hw[0])
        cx, cy = (rects[:, 0] + rects[:, 2]) / 2, (rects[:, 1] + rects[:, 3]) / 2
        assert np.all(cx >= 0.2 * hw[1] - 1) and np.all(cx <= 0.8 * hw[1] + 1)
        assert np.all(cy >= 0.3 * hw[0] - 1) and np.all(cy <= 0.9 * hw[0] + 1)
        for i in range(n):
            for j in range(i + 1, n):
                a, b = rects[i], rects[j]
                ix = min(a[2], b[2]) - max(a[0], b[0])
                iy = min(a[3], b[3]) - max(a[1], b[1])
                assert ix <= -2 or iy <= -2, (a, b)  # disjoint with the gap kept


def test_guide_rects_raise_when_they_cannot_fit():
    cfg = wmh_editing.GuideConfig(area_fraction=0.2, region=(0.4, 0.4, 0.6, 0.6), max_tries=50)
    with pytest.raises(ValueError, match="without overlap"):
        wmh_editing.sample_guide_rects((100, 100), 3, np.random.default_rng(0), cfg)
    with pytest.raises(ValueError, match="does not fit"):
        wmh_editing.sample_guide_rects((100, 100), 1, np.random.default_rng(0),
                                       wmh_editing.GuideConfig(area_fraction=0.5, aspect=4.0))


def test_draw_guides_outlines_only_the_rectangle():
    img = np.full((120, 160, 3), 50, np.uint8)
    out = wmh_editing.draw_guides(img, np.array([[40, 30, 90, 80]]), wmh_editing.GuideConfig(thickness=2))
    assert np.all(img == 50)  # input untouched
    assert tuple(out[30, 60]) == (0, 0, 255) and tuple(out[79, 60]) == (0, 0, 255)   # top and bottom edges
    assert tuple(out[55, 40]) == (0, 0, 255) and tuple(out[55, 89]) == (0, 0, 255)   # left and right edges
    assert np.all(out[35:75, 45:85] == 50) and np.all(out[:25] == 50)                # inside and outside kept


def test_plan_scene_edits_fills_the_paper_prompt():
    steps = wmh_editing.plan_scene_edits((480, 640), ["a red mug", "an orange cup"], np.random.default_rng(0))
    assert [s.object for s in steps] == ["a red mug", "an orange cup"]
    assert steps[0].prompt.startswith("Add a red mug inside the rectangle drawn on the image. The rectangle is only "
                                      "a guide. The final image must not show the rectangle.")
    assert wmh_editing.object_phrase("orange", "cup") == "an orange cup"


def test_prompts_are_the_paper_text_and_fill_hands():
    v = wmh_prompts.vlm_dynamics_prompt("pick the red mug", "left")
    assert "a person's LEFT hand will perform the following action in the frame: pick the red mug." in v
    assert v.endswith("do not add any other content. Be specific.") and "{" not in v
    i = wmh_prompts.i2v_prompt("pick the red mug", "right", "The right hand lifts the mug.")
    assert i.startswith("4k high definition, fixed camera, first-person top-down view, showing a human right hand")
    assert "Only the right hand is used to complete this task. The right hand lifts the mug. After the action is " \
           "completed, the hand stops, with no extra movements." in i
    assert "task.  After" not in wmh_prompts.i2v_prompt("pick the red mug", "right")
    pos, neg = wmh_prompts.ea_edit_prompts()
    assert "white back shell, black palm, black fingertips, and a silver robotic forearm" in pos
    assert neg.startswith("cartoon, anime, comic") and neg.endswith("blurry, low quality")
    with pytest.raises(ValueError, match="unknown hand"):
        wmh_prompts.i2v_prompt("x", "both")


def test_prompt_overrides_are_validated(tmp_path):
    good = tmp_path / "p.json"
    good.write_text(json.dumps({"scene_edit": "Put {object} in the box."}))
    p = wmh_prompts.load_prompts(good)
    assert wmh_prompts.scene_edit_prompt("a cup", p) == "Put a cup in the box." and p.i2v == wmh_prompts.I2V
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"scene_edit": "Put {thing} here."}))
    with pytest.raises(ValueError, match=r"bad.json: template 'scene_edit' uses unknown placeholders \['thing'\]"):
        wmh_prompts.load_prompts(bad)
    bad.write_text(json.dumps({"i2vv": "x"}))
    with pytest.raises(ValueError, match="unknown template 'i2vv'"):
        wmh_prompts.load_prompts(bad)
    with pytest.raises(KeyError, match="placeholder {object}"):
        wmh_prompts.fill("Add {object}.", "scene_edit")


def test_ea_frames_fixed_interval_and_offset():
    np.testing.assert_array_equal(wmh_ea.ea_frames(81, wmh_ea.EAConfig(interval=8, offset=4)),
                                  [4, 12, 20, 28, 36, 44, 52, 60, 68, 76])
    np.testing.assert_array_equal(wmh_ea.ea_frames(5, wmh_ea.EAConfig(interval=1, offset=0)), [0, 1, 2, 3, 4])
    assert wmh_ea.ea_frames(3, wmh_ea.EAConfig(interval=4, offset=3)).size == 0
    with pytest.raises(ValueError, match="interval"):
        wmh_ea.ea_frames(10, wmh_ea.EAConfig(interval=0))
    jobs = wmh_ea.ea_jobs(20, wmh_ea.EAConfig(interval=10, offset=2))
    assert [j["frame"] for j in jobs] == [2, 12] and jobs[0]["negative_prompt"] == wmh_prompts.EA_NEGATIVE


def test_export_ea_frames_writes_the_selected_frames(tmp_path):
    video = tmp_path / "v.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 16, (64, 48))
    for t in range(20):
        writer.write(np.full((48, 64, 3), t * 12, np.uint8))
    writer.release()
    jobs = wmh_ea.export_ea_frames(video, tmp_path / "ea", wmh_ea.EAConfig(interval=6, offset=1))
    assert [j["frame"] for j in jobs] == [1, 7, 13, 19]
    for j in jobs:
        img = cv2.imread(str(tmp_path / "ea" / j["file"]))
        assert abs(float(img.mean()) - j["frame"] * 12) < 6  # the right frame, up to compression
    assert sorted(p.name for p in (tmp_path / "ea").iterdir()) == [j["file"] for j in jobs]


def test_manifest_plan_is_deterministic_and_round_trips(tmp_path):
    ins = [{"id": i + 1, "text": f"pick the red thing{i}", "noun": f"thing{i}", "adjective": "red"} for i in range(5)]
    scenes = [("desk_a.png", (480, 640)), ("desk_b.png", (720, 1280))]
    kw = dict(seed=11, hand="random", distractors=["a blue cup", "a green ball", "a red thing0"],
              num_distractors=2)
    a = wmh_manifest.plan_episodes(ins, scenes, **kw)
    assert a == wmh_manifest.plan_episodes(ins, scenes, **kw)
    assert len({e["seed"] for e in a}) == 5 and {e["hand"] for e in a} <= {"left", "right"}
    assert "a red thing0" not in [ed["object"] for ed in a[0]["edits"][1:]]  # no distractor of the target kind
    assert a[0]["edits"][0]["object"] == "a red thing0" and len(a[0]["edits"]) == 3
    assert a[0]["models"]["i2v"] == "Wan-I2V-A14B" and a[0]["vlm_prompt"].count(a[0]["hand"].upper()) == 3
    e = wmh_manifest.record_dynamics(a[1], "The hand closes on the thing.")
    assert "task. The hand closes on the thing. After the action" in e["i2v_prompt"]
    path = tmp_path / "m" / "manifest.jsonl"
    wmh_manifest.write_manifest(path, a[:1] + [e] + a[2:])
    back = wmh_manifest.read_manifest(path)
    assert back[1] == e and back[0] == a[0]
    with pytest.raises(ValueError, match="duplicate episode ids"):
        wmh_manifest.write_manifest(path, [a[0], a[0]])
    path.write_text(path.read_text() + '{"episode_id": "wmh_x", "seed": 1}\n')
    with pytest.raises(ValueError, match=r"manifest.jsonl:6: episode 'wmh_x' lacks fields \['instruction'"):
        wmh_manifest.read_manifest(path)
