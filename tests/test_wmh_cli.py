"""`wh0 wmh` commands end to end on a temp folder (offline vocabulary, synthetic scene images)."""
import json

import cv2
import numpy as np

from wh0_jax import cli
from wh0_jax.data import wmh_manifest


def test_instructions_stats_plan_dynamics(tmp_path, capsys):
    db = str(tmp_path / "w.db")
    assert cli.main(["wmh", "instructions", "--n", "300", "--db", db, "--out", str(tmp_path / "ins.txt")]) == 0
    assert cli.main(["wmh", "instructions", "--n", "200", "--db", db]) == 0  # resumes the same database
    lines = (tmp_path / "ins.txt").read_text().splitlines()
    assert len(lines) == 300 == len(set(lines))
    assert cli.main(["wmh", "stats", "--db", db, "--text", str(tmp_path / "ins.txt"),
                     "--json", str(tmp_path / "s.json")]) == 0
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["db"]["samples"] == 500 and s["text"]["samples"] == 300
    assert s["db"]["noun_usage_max"] - s["db"]["noun_usage_min"] <= 2
    assert s["db"]["noun_h_index"] >= 3 and s["db"]["adjective_h_index"] >= 3
    assert "noun h-index" in capsys.readouterr().out

    scenes = tmp_path / "scenes"
    scenes.mkdir()
    for i in range(2):
        cv2.imwrite(str(scenes / f"desk{i}.png"), np.full((240, 320, 3), 100 + 40 * i, np.uint8))
    out = tmp_path / "plan"
    assert cli.main(["wmh", "plan", "--db", db, "--scenes", str(scenes), "--out", str(out), "--n", "6",
                     "--distractors", "2", "--guides", "--seed", "5"]) == 0
    entries = wmh_manifest.read_manifest(out / "manifest.jsonl")
    assert [e["episode_id"] for e in entries] == [f"wmh_{i:06d}" for i in range(6)]
    assert all(len(e["edits"]) == 3 and e["instruction"] in lines for e in entries)
    guide = cv2.imread(str(out / "guides" / "wmh_000000_0.png"))
    x0, y0, x1, y1 = entries[0]["edits"][0]["rect"]
    assert tuple(guide[y0, (x0 + x1) // 2]) == (0, 0, 255)

    (tmp_path / "answers.json").write_text(json.dumps({"wmh_000002": "The right hand lifts it."}))
    assert cli.main(["wmh", "dynamics", "--manifest", str(out / "manifest.jsonl"),
                     "--answers", str(tmp_path / "answers.json")]) == 0
    after = wmh_manifest.read_manifest(out / "manifest.jsonl")
    assert after[2]["dynamics"] == "The right hand lifts it." and "lifts it. After the action" in after[2]["i2v_prompt"]
    assert after[0] == entries[0]


def test_prompts_guides_and_ea_frames(tmp_path, capsys):
    assert cli.main(["wmh", "prompts", "--instruction", "pick the red mug", "--hand", "left",
                     "--object", "a red mug"]) == 0
    p = json.loads(capsys.readouterr().out)
    assert "LEFT hand" in p["vlm_dynamics"] and p["scene_edit"][0].startswith("Add a red mug inside the rectangle")
    img = tmp_path / "desk.png"
    cv2.imwrite(str(img), np.full((240, 320, 3), 90, np.uint8))
    assert cli.main(["wmh", "guides", "--image", str(img), "--object", "a red mug", "--object", "a cup",
                     "--out", str(tmp_path / "g"), "--area-fraction", "0.05", "--region", "0.1,0.2,0.9,0.9"]) == 0
    edits = json.loads((tmp_path / "g" / "edits.json").read_text())["edits"]
    assert len(edits) == 2 and all((tmp_path / "g" / e["guide"]).exists() for e in edits)
    capsys.readouterr()
    assert cli.main(["wmh", "ea-frames", "--num-frames", "30", "--interval", "10", "--offset", "3"]) == 0
    assert json.loads(capsys.readouterr().out) == [3, 13, 23]
