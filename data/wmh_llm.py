"""Vocabulary expansion: the LLM callables, the validated parse of their JSON answer, and the offline vocabulary.

An LLM here is any `Callable[[str], str]` (prompt in, text out): `openai_llm` talks to an OpenAI-compatible
`/chat/completions` endpoint with urllib, `transformers_llm` runs a local text-generation pipeline. An expander
turns a request for new words into words: `LLMExpander` prompts an LLM with the paper's vocabulary-expansion
prompt and validates the answer; `OfflineExpander` draws from the built-in vocabulary, so generation runs with no
model at all.
"""
from __future__ import annotations

import dataclasses
import json
import re
import urllib.request
from typing import Callable, Protocol, Sequence

import numpy as np

from wh0_jax.data import wmh_prompts

LLM = Callable[[str], str]

# Scene categories rotated through as `{diversity_hint}` (appendix A: "e.g., kitchen, office").
DIVERSITY_HINTS = (
    "kitchen", "office", "bathroom", "workshop", "garden", "children's playroom", "art studio", "grocery store",
    "laboratory", "dining table", "bedroom", "garage", "sports", "sewing and crafts", "pharmacy", "school desk",
)

# Graspable-object nouns and attribute adjectives used when no LLM is configured. The generator seeds its database
# with the first `initial_*` of each and draws the rest, in order, when expansion is triggered.
OFFLINE_NOUNS = (
    "cup", "mug", "bowl", "plate", "spoon", "fork", "apple", "banana", "mandarin", "bottle", "can", "box", "sponge",
    "towel", "cube", "ball", "toy car", "marker", "pen", "pencil", "eraser", "stapler", "scissors", "tape roll",
    "notebook", "book", "phone", "remote control", "computer mouse", "headphones", "glasses case", "wallet", "key",
    "lemon", "lime", "pear", "peach", "tomato", "potato", "onion", "carrot", "cucumber", "eggplant", "pepper",
    "corn cob", "egg", "bread roll", "donut", "cookie", "teapot", "kettle", "jar", "lid", "cutting board", "spatula",
    "ladle", "whisk", "tongs", "peeler", "grater", "measuring cup", "salt shaker", "pepper grinder", "soap bar",
    "toothbrush", "toothpaste tube", "comb", "hairbrush", "lotion bottle", "razor", "tissue box", "candle", "vase",
    "flower pot", "watering can", "trowel", "glove", "hammer", "screwdriver", "wrench", "pliers", "tape measure",
    "paintbrush", "paint tube", "clothespin", "spool of thread", "button", "thimble", "dice", "puzzle piece",
    "rubber duck", "building block", "teddy bear", "toy dinosaur", "yo-yo", "spinning top", "tennis ball",
    "baseball", "shuttlecock", "water bottle", "thermos", "lunch box", "sandwich", "juice box", "yogurt cup",
    "cereal box", "milk carton", "chopsticks", "napkin", "coaster", "ice cream scoop", "pill bottle", "bandage box",
    "thermometer", "test tube", "beaker", "flask", "petri dish", "battery", "light bulb", "charger", "usb stick",
    "calculator", "ruler", "protractor", "glue stick", "paper clip box", "sticky notes", "envelope", "stamp",
    "coin", "ring box", "watch", "bracelet", "hair clip", "lipstick", "perfume bottle", "nail polish", "mirror",
    "brush", "dustpan", "spray bottle", "scrub brush", "clothes hanger", "sock", "hat", "shoe", "umbrella",
    "flashlight", "padlock", "whistle", "compass", "binoculars", "camera", "film roll", "cassette", "game controller",
)
OFFLINE_ADJECTIVES = (
    "red", "blue", "green", "yellow", "white", "black", "small", "large", "round", "square", "wooden", "plastic",
    "metal", "glass", "orange", "purple", "pink", "brown", "gray", "silver", "golden", "transparent", "striped",
    "dotted", "shiny", "matte", "soft", "hard", "tall", "short", "long", "thin", "thick", "heavy", "light",
    "empty", "full", "open", "closed", "clean", "dirty", "new", "old", "rough", "smooth", "flat", "curved",
    "ceramic", "paper", "rubber", "fabric", "leather", "cardboard", "steel", "bamboo", "woven", "folded",
    "cylindrical", "oval", "triangular", "rectangular", "hexagonal", "tiny", "wide", "narrow", "dark", "pale",
    "bright", "colorful", "patterned", "checkered", "glossy", "frosted", "ribbed", "polished", "worn", "cracked",
    "dented", "wet", "dry", "fresh", "ripe", "sliced", "whole", "half", "plush", "squishy", "sturdy", "fragile",
    "floral", "vintage", "modern",
)

_WORD = re.compile(r"^[a-z][a-z' -]*[a-z]$")
MAX_WORDS_PER_TERM = 3
MAX_TERM_CHARS = 30


class VocabParseError(ValueError):
    """An LLM answer that is not a valid vocabulary JSON object."""


def normalize_word(word: str) -> str:
    """Lower-case, single-spaced form of a term."""
    return " ".join(word.strip().lower().split())


def valid_word(word: str) -> bool:
    """A term is 2-30 letters (spaces, hyphens, apostrophes inside), at most 3 words."""
    return (2 <= len(word) <= MAX_TERM_CHARS and bool(_WORD.match(word))
            and len(word.split()) <= MAX_WORDS_PER_TERM)


def _json_object_span(text: str) -> str:
    """The first balanced `{...}` of `text` (LLMs wrap JSON in prose or code fences)."""
    start = text.find("{")
    if start < 0:
        raise VocabParseError(f"no JSON object in LLM answer: {text[:120]!r}")
    depth, in_str, esc = 0, False, False
    for i in range(start, len(text)):
        c = text[i]
        if in_str:
            if esc:
                esc = False
            elif c == "\\":
                esc = True
            elif c == '"':
                in_str = False
            continue
        if c == '"':
            in_str = True
        elif c == "{":
            depth += 1
        elif c == "}":
            depth -= 1
            if depth == 0:
                return text[start:i + 1]
    raise VocabParseError(f"unterminated JSON object in LLM answer: {text[start:start + 120]!r}")


@dataclasses.dataclass(frozen=True)
class ParsedVocab:
    """Accepted words and the rejected ones with the reason for each."""

    nouns: tuple[str, ...]
    adjectives: tuple[str, ...]
    rejected: tuple[tuple[str, str], ...]  # (term, reason)


def parse_vocab_answer(text: str, existing: set[str] = frozenset()) -> ParsedVocab:
    """Parse and validate `{"nouns": [...], "adjectives": [...]}`; raise `VocabParseError` on a wrong structure.

    Individual bad terms (not strings, malformed, duplicates, already in `existing`, or given as both a noun and an
    adjective) are rejected with a reason rather than failing the whole answer.
    """
    try:
        obj = json.loads(_json_object_span(text))
    except json.JSONDecodeError as e:
        raise VocabParseError(f"LLM answer is not valid JSON ({e}): {text[:120]!r}") from e
    if not isinstance(obj, dict):
        raise VocabParseError(f"LLM answer is a {type(obj).__name__}, expected an object")
    for key in ("nouns", "adjectives"):
        if key not in obj:
            raise VocabParseError(f"LLM answer has no {key!r} field (fields: {sorted(obj)})")
        if not isinstance(obj[key], list):
            raise VocabParseError(f"LLM answer field {key!r} is a {type(obj[key]).__name__}, expected a list")
    rejected: list[tuple[str, str]] = []
    seen = {normalize_word(w) for w in existing}
    out: dict[str, list[str]] = {"nouns": [], "adjectives": []}
    for key in ("nouns", "adjectives"):
        for raw in obj[key]:
            if not isinstance(raw, str):
                rejected.append((repr(raw), f"{key}: not a string"))
                continue
            w = normalize_word(raw)
            if not valid_word(w):
                rejected.append((raw, f"{key}: not a 1-{MAX_WORDS_PER_TERM} word lower-case term"))
            elif w in seen:
                rejected.append((raw, f"{key}: already known"))
            else:
                seen.add(w)
                out[key].append(w)
    return ParsedVocab(tuple(out["nouns"]), tuple(out["adjectives"]), tuple(rejected))


class Expander(Protocol):
    """Proposes up to `num_*` new words not in `known_*`."""

    def __call__(self, num_nouns: int, num_adjectives: int, known_nouns: Sequence[str],
                 known_adjectives: Sequence[str], rng: np.random.Generator,
                 expansion_index: int) -> ParsedVocab: ...


@dataclasses.dataclass
class OfflineExpander:
    """Draws the next unused words from the built-in (or given) vocabulary lists."""

    nouns: Sequence[str] = OFFLINE_NOUNS
    adjectives: Sequence[str] = OFFLINE_ADJECTIVES

    def __call__(self, num_nouns, num_adjectives, known_nouns, known_adjectives, rng, expansion_index):
        known = set(known_nouns) | set(known_adjectives)
        new_n = [w for w in self.nouns if w not in known][:num_nouns]
        new_a = [w for w in self.adjectives if w not in known][:num_adjectives]
        return ParsedVocab(tuple(new_n), tuple(new_a), ())


@dataclasses.dataclass
class LLMExpander:
    """Asks an LLM with the paper's prompt; retries on a malformed answer or a failed call (RuntimeError), then
    returns no words (the generator carries on with its vocabulary and tries again after another round)."""

    llm: LLM
    prompts: wmh_prompts.WmhPrompts = wmh_prompts.WmhPrompts()
    max_existing: int = 40   # size of the "compact subset" of known words shown to the model
    retries: int = 2
    hints: Sequence[str] = DIVERSITY_HINTS
    failures: list[str] = dataclasses.field(default_factory=list)  # one message per malformed answer

    def prompt(self, num_nouns, num_adjectives, known_nouns, known_adjectives, rng, expansion_index) -> str:
        def subset(words):
            words = sorted(words)
            if len(words) <= self.max_existing:
                return words
            return sorted(rng.choice(words, self.max_existing, replace=False).tolist())
        hint = self.hints[expansion_index % len(self.hints)]
        return wmh_prompts.vocab_expansion_prompt(num_nouns, num_adjectives, subset(known_nouns),
                                                  subset(known_adjectives), hint, self.prompts)

    def __call__(self, num_nouns, num_adjectives, known_nouns, known_adjectives, rng, expansion_index):
        known = set(known_nouns) | set(known_adjectives)
        for attempt in range(self.retries + 1):
            # a new hint per retry: the same prompt tends to give the same broken answer
            prompt = self.prompt(num_nouns, num_adjectives, known_nouns, known_adjectives, rng,
                                 expansion_index + attempt)
            try:
                text = self.llm(prompt)
            except RuntimeError as e:  # an unreachable endpoint costs this expansion, not the whole run
                self.failures.append(f"expansion {expansion_index} attempt {attempt}: LLM call failed: {e}")
                continue
            try:
                parsed = parse_vocab_answer(text, known)
            except VocabParseError as e:
                self.failures.append(f"expansion {expansion_index} attempt {attempt}: {e}")
                continue
            return ParsedVocab(parsed.nouns[:num_nouns], parsed.adjectives[:num_adjectives], parsed.rejected)
        return ParsedVocab((), (), ())


def openai_llm(base_url: str, model: str, api_key: str | None = None, temperature: float = 0.9,
               max_tokens: int = 512, timeout: float = 60.0) -> LLM:
    """An LLM callable over an OpenAI-compatible `POST {base_url}/chat/completions` endpoint."""
    url = base_url.rstrip("/") + "/chat/completions"

    def call(prompt: str) -> str:
        body = json.dumps({"model": model, "temperature": temperature, "max_tokens": max_tokens,
                           "messages": [{"role": "user", "content": prompt}]}).encode()
        headers = {"Content-Type": "application/json"}
        if api_key:
            headers["Authorization"] = f"Bearer {api_key}"
        req = urllib.request.Request(url, data=body, headers=headers, method="POST")
        try:
            with urllib.request.urlopen(req, timeout=timeout) as resp:
                answer = json.loads(resp.read().decode())
        except (OSError, ValueError) as e:  # URLError, HTTPError, timeouts; an answer that is not JSON
            raise RuntimeError(f"LLM endpoint {url}: {e}") from e
        try:
            return answer["choices"][0]["message"]["content"]
        except (KeyError, IndexError, TypeError) as e:
            raise RuntimeError(f"LLM endpoint {url}: no choices[0].message.content in answer "
                               f"{str(answer)[:200]!r}") from e
    return call


def transformers_llm(model: str, max_new_tokens: int = 256, temperature: float = 0.9, **pipeline_kwargs) -> LLM:
    """An LLM callable over a local `transformers` text-generation pipeline (chat template when the model has one)."""
    import transformers  # heavy: only when a local model is asked for

    pipe = transformers.pipeline("text-generation", model=model, **pipeline_kwargs)

    def call(prompt: str) -> str:
        chat = getattr(pipe.tokenizer, "chat_template", None) is not None
        inputs = [{"role": "user", "content": prompt}] if chat else prompt
        out = pipe(inputs, max_new_tokens=max_new_tokens, do_sample=temperature > 0,
                   temperature=temperature if temperature > 0 else None, return_full_text=False)
        text = out[0]["generated_text"]
        if isinstance(text, list):  # chat output: the message list with the reply last
            text = text[-1]["content"]
        return text
    return call
