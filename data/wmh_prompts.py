"""The prompt templates of WM-H construction, with the paper's text (appendix A) as defaults.

Templates use `{name}` placeholders. Only identifier-shaped braces are placeholders, so the literal JSON in the
vocabulary-expansion prompt (`{"nouns": [...], ...}`) needs no escaping and templates can be edited as plain text
in a JSON file (`load_prompts`). Hands: `{hand}` is filled with `left`/`right`, `{HAND}` with `LEFT`/`RIGHT`, as
the paper writes them.
"""
from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

_PLACEHOLDER = re.compile(r"\{([A-Za-z_][A-Za-z0-9_]*)\}")

# Appendix A, "Vocabulary Expansion Prompt" (the box breaks lines explicitly, so the lines stay lines).
VOCAB_EXPANSION = (
    "Generate {num_nouns} new nouns and {num_adjectives} new adjectives for graspable manipulation objects.\n"
    "Existing nouns: {existing_nouns}\n"
    "Existing adjectives: {existing_adjectives}\n"
    "Diversity hint: {diversity_hint}\n"
    "Return only a JSON object:\n"
    '{"nouns": [...], "adjectives": [...]}'
)

# Appendix A, "Scene-Aligned Image Editing Prompt".
SCENE_EDIT = (
    "Add {object} inside the rectangle drawn on the image. The rectangle is only a guide. The final image must not "
    "show the rectangle. Keep the original desktop layout, lighting, camera perspective, background, and existing "
    "objects unchanged."
)

# Appendix A, "Qwen3-VL Video Dynamics Prompt" (one paragraph: the box's line ends are spaces in LaTeX).
VLM_DYNAMICS = (
    "The image shows a scene, and a person's {HAND} hand will perform the following action in the frame: "
    "{instruction}. The task is completed using only the {HAND} hand. Please carefully observe the objects and "
    "layout in the image, and based on this action, describe in detail the video dynamics that should occur during "
    "the action. Focus on the hand motion, object motion, hand-object interaction, and the temporal order of the "
    "manipulation. Make sure to mention that the {HAND} hand is performing the action. Please describe the video "
    "dynamics in English, output the description text directly, do not add any other content. Be specific."
)

# Appendix A, "Image-to-Video Generation Prompt"; `{dynamics}` is the VLM's description (dropped when empty).
I2V = (
    "4k high definition, fixed camera, first-person top-down view, showing a human {hand} hand and objects on the "
    "desktop. The {hand} hand extends from the lower part of the frame. A person's {HAND} hand performs the "
    "following action in the frame: {instruction}. Only the {hand} hand is used to complete this task. {dynamics} "
    "After the action is completed, the hand stops, with no extra movements."
)

# Appendix A, "Embodiment-Aligned Image Editing Prompt" (positive and negative).
EA_EDIT = (
    "Replace the human hand in the image with a realistic robot hand, with a white back shell, black palm, black "
    "fingertips, and a silver robotic forearm. Only change the hand appearance and material. Keep the original hand "
    "pose, position, proportion, background, and composition unchanged."
)
EA_NEGATIVE = (
    "cartoon, anime, comic, toy hand, plastic hand, CGI look, stylized, 3d render, illustration, low poly, fake "
    "robot hand, deformed fingers, extra fingers, blurry, low quality"
)


@dataclasses.dataclass(frozen=True)
class WmhPrompts:
    """Every prompt template of the pipeline; defaults are the paper's text."""

    vocab_expansion: str = VOCAB_EXPANSION
    scene_edit: str = SCENE_EDIT
    vlm_dynamics: str = VLM_DYNAMICS
    i2v: str = I2V
    ea_edit: str = EA_EDIT
    ea_negative: str = EA_NEGATIVE


# The placeholders each template may use (what its fill function supplies).
ALLOWED: dict[str, frozenset[str]] = {
    "vocab_expansion": frozenset({"num_nouns", "num_adjectives", "existing_nouns", "existing_adjectives",
                                  "diversity_hint"}),
    "scene_edit": frozenset({"object"}),
    "vlm_dynamics": frozenset({"instruction", "hand", "HAND"}),
    "i2v": frozenset({"instruction", "hand", "HAND", "dynamics"}),
    "ea_edit": frozenset(),
    "ea_negative": frozenset(),
}


def placeholders(template: str) -> list[str]:
    """The placeholder names of a template, in order of first appearance."""
    return list(dict.fromkeys(_PLACEHOLDER.findall(template)))


def fill(template: str, name: str = "template", **values) -> str:
    """Fill `{key}` placeholders; a placeholder without a value raises, naming the template and the key."""
    def sub(m: re.Match) -> str:
        key = m.group(1)
        if key not in values:
            raise KeyError(f"prompt {name!r}: no value for placeholder {{{key}}} (given: {sorted(values)})")
        return str(values[key])
    return _PLACEHOLDER.sub(sub, template)


def _hand(hand: str) -> dict[str, str]:
    if hand not in ("left", "right"):
        raise ValueError(f"unknown hand {hand!r}; expected 'left' or 'right'")
    return {"hand": hand, "HAND": hand.upper()}


def vocab_expansion_prompt(num_nouns: int, num_adjectives: int, existing_nouns, existing_adjectives,
                           diversity_hint: str, prompts: WmhPrompts = WmhPrompts()) -> str:
    """The LLM prompt asking for new nouns and adjectives (existing words are a compact subset, comma-joined)."""
    return fill(prompts.vocab_expansion, "vocab_expansion", num_nouns=num_nouns, num_adjectives=num_adjectives,
                existing_nouns=", ".join(existing_nouns) or "(none)",
                existing_adjectives=", ".join(existing_adjectives) or "(none)", diversity_hint=diversity_hint)


def scene_edit_prompt(obj: str, prompts: WmhPrompts = WmhPrompts()) -> str:
    """The image-editor prompt inserting one object into the guide rectangle."""
    return fill(prompts.scene_edit, "scene_edit", object=obj)


def vlm_dynamics_prompt(instruction: str, hand: str = "right", prompts: WmhPrompts = WmhPrompts()) -> str:
    """The VLM prompt asking for the expected hand-object dynamics of `instruction`."""
    return fill(prompts.vlm_dynamics, "vlm_dynamics", instruction=instruction, **_hand(hand))


def i2v_prompt(instruction: str, hand: str = "right", dynamics: str = "", prompts: WmhPrompts = WmhPrompts()) -> str:
    """The image-to-video prompt; the VLM's dynamics description is inserted before the stop sentence."""
    text = fill(prompts.i2v, "i2v", instruction=instruction, dynamics=dynamics.strip(), **_hand(hand))
    return re.sub(r"[ \t]{2,}", " ", text).strip()  # an empty description leaves no double space


def ea_edit_prompts(prompts: WmhPrompts = WmhPrompts()) -> tuple[str, str]:
    """(positive, negative) prompts of the embodiment-alignment (robot-hand) edit."""
    return fill(prompts.ea_edit, "ea_edit"), fill(prompts.ea_negative, "ea_negative")


def load_prompts(path: str | Path) -> WmhPrompts:
    """Read a JSON object of template overrides (keys are `WmhPrompts` fields; missing keys keep the defaults)."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected a JSON object of templates, got {type(raw).__name__}")
    for key, value in raw.items():
        if key not in ALLOWED:
            raise ValueError(f"{path}: unknown template {key!r}; expected one of {sorted(ALLOWED)}")
        if not isinstance(value, str):
            raise ValueError(f"{path}: template {key!r} must be a string, got {type(value).__name__}")
        unknown = [k for k in placeholders(value) if k not in ALLOWED[key]]
        if unknown:
            raise ValueError(f"{path}: template {key!r} uses unknown placeholders {unknown}; "
                             f"allowed: {sorted(ALLOWED[key])}")
    return WmhPrompts(**raw)
