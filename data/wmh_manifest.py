"""The WM-H job manifest: per episode, everything needed to regenerate or audit it.

One JSON object per line (`manifest.jsonl`): episode id, seed, instruction, acting hand, scene image, objects with
their guide rectangles and edit prompts, the VLM dynamics prompt, the image-to-video prompt (final once the VLM's
description is recorded), the EA frame selection and prompts, and the model names. Episode `i` of a plan with seed
`s` draws everything from `default_rng(seed_i)` where `seed_i` is derived from `(s, i)` and stored.
"""
from __future__ import annotations

import dataclasses
import json
import os
from collections import Counter
from pathlib import Path
from typing import Sequence

import numpy as np

from wh0_jax.data import wmh_ea, wmh_editing, wmh_prompts

MANIFEST_VERSION = 1


@dataclasses.dataclass(frozen=True)
class ModelNames:
    """The generators of each stage (section 3)."""

    scene_editor: str = "Qwen-Image-Edit"       # object insertion, Lightning LoRA
    i2v: str = "Wan-I2V-A14B"                   # image-to-video, LightX2V LoRA, 4 steps
    vlm: str = "Qwen3-VL"                       # dynamics description
    ea_editor: str = "Qwen-Image-Edit"          # robot-hand frames
    reconstruction: str = "HaWoR"               # per-frame MANO + wrist pose
    instruction_llm: str = "offline"            # vocabulary expansion


REQUIRED = ("episode_id", "seed", "instruction", "hand", "scene_image", "edits", "vlm_prompt", "i2v_prompt",
            "ea", "models")


def episode_seed(seed: int, index: int) -> int:
    """The 31-bit seed of episode `index` of a plan seeded with `seed` (also handed to the generators)."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0] & 0x7FFFFFFF)


def plan_episodes(instructions: Sequence[dict], scenes: Sequence[tuple[str, tuple[int, int]]], seed: int = 0,
                  hand: str = "right", distractors: Sequence[str] = (), num_distractors: int = 0,
                  models: ModelNames = ModelNames(), guide: wmh_editing.GuideConfig = wmh_editing.GuideConfig(),
                  ea: wmh_ea.EAConfig = wmh_ea.EAConfig(), prompts: wmh_prompts.WmhPrompts = wmh_prompts.WmhPrompts(),
                  start_index: int = 0) -> list[dict]:
    """One manifest entry per instruction ({text, noun, adjective, id?} each); scenes are (name, (h, w)).

    `hand` is 'left', 'right' or 'random'; distractor objects (phrases) are drawn without the target's noun.
    """
    if not scenes:
        raise ValueError("no scene images to plan on")
    if hand not in ("left", "right", "random"):
        raise ValueError(f"unknown hand {hand!r}; expected 'left', 'right' or 'random'")
    pos, neg = wmh_prompts.ea_edit_prompts(prompts)
    out = []
    for k, ins in enumerate(instructions):
        index = start_index + k
        ep_seed = episode_seed(seed, index)
        rng = np.random.default_rng(ep_seed)
        scene_name, hw = scenes[int(rng.integers(len(scenes)))]
        h = hand if hand != "random" else ("left", "right")[int(rng.integers(2))]
        target = wmh_editing.object_phrase(ins["adjective"], ins["noun"])
        pool = [d for d in distractors if ins["noun"] not in d and d != target]
        picks = rng.choice(len(pool), min(num_distractors, len(pool)), replace=False) if pool else []
        objects = [target] + [pool[int(i)] for i in picks]
        edits = wmh_editing.plan_scene_edits(tuple(hw), objects, rng, guide, prompts)
        out.append({
            "episode_id": f"wmh_{index:06d}", "index": index, "seed": ep_seed,
            "instruction": ins["text"], "instruction_id": ins.get("id"), "noun": ins["noun"],
            "adjective": ins["adjective"], "hand": h, "scene_image": scene_name, "image_hw": [int(hw[0]), int(hw[1])],
            "edits": [dataclasses.asdict(e) | {"rect": list(e.rect)} for e in edits],
            "vlm_prompt": wmh_prompts.vlm_dynamics_prompt(ins["text"], h, prompts),
            "dynamics": None,
            "i2v_prompt": wmh_prompts.i2v_prompt(ins["text"], h, "", prompts),
            "ea": {"interval": ea.interval, "offset": ea.offset, "prompt": pos, "negative_prompt": neg},
            "models": dataclasses.asdict(models),
            "version": MANIFEST_VERSION,
        })
    return out


def record_dynamics(entry: dict, dynamics: str, prompts: wmh_prompts.WmhPrompts = wmh_prompts.WmhPrompts()) -> dict:
    """The entry with the VLM's description stored and the image-to-video prompt rebuilt with it."""
    return entry | {"dynamics": dynamics,
                    "i2v_prompt": wmh_prompts.i2v_prompt(entry["instruction"], entry["hand"], dynamics, prompts)}


def write_manifest(path: str | Path, entries: Sequence[dict]) -> None:
    """Write entries as JSON lines, through a temporary file renamed into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    dup = sorted(str(i) for i, c in Counter(e.get("episode_id") for e in entries).items() if c > 1)
    if dup:
        raise ValueError(f"{path}: duplicate episode ids {dup[:5]}")
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w") as f:
        for e in entries:
            f.write(json.dumps(e, sort_keys=True) + "\n")
    os.replace(tmp, path)


def read_manifest(path: str | Path) -> list[dict]:
    """Read a manifest; a malformed line or a missing field raises naming the file, line and field."""
    path = Path(path)
    out = []
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                e = json.loads(line)
            except json.JSONDecodeError as err:
                raise ValueError(f"{path}:{lineno}: not valid JSON ({err})") from err
            if not isinstance(e, dict):
                raise ValueError(f"{path}:{lineno}: expected a JSON object")
            missing = [k for k in REQUIRED if k not in e]
            if missing:
                raise ValueError(f"{path}:{lineno}: episode {e.get('episode_id')!r} lacks fields {missing}")
            out.append(e)
    return out


def entries_by_id(entries: Sequence[dict]) -> dict[str, dict]:
    return {e["episode_id"]: e for e in entries}
