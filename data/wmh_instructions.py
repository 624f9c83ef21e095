"""Balanced instruction generation over a SQLite word store, and the noun / adjective h-index (paper section 3).

The database holds nouns, adjectives, templates, instructions and usage counts. Each iteration assembles one
command from the least-used noun, adjective and template (ties broken by a seeded draw), skipping combinations
already in the database; vocabulary expansion runs only once every word has been used `min_usage` times (appendix
A), through a pluggable expander (an LLM, or the built-in offline vocabulary). Iteration `i` draws from
`default_rng([seed, i])`, so a run is reproducible and can be resumed on the same database.
"""
from __future__ import annotations

import dataclasses
import json
import re
import sqlite3
from collections import Counter
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from wh0_jax.data import wmh_llm

# Pick, place and grasp commands (section 3: "structured templates such as pick the {adj} {noun}").
DEFAULT_TEMPLATES: tuple[tuple[str, str], ...] = (
    ("pick", "pick the {adj} {noun}"),
    ("place", "place the {adj} {noun} on the table"),
    ("grasp", "grasp the {adj} {noun}"),
)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS words (
    word TEXT PRIMARY KEY, kind TEXT NOT NULL CHECK (kind IN ('noun', 'adjective')),
    count INTEGER NOT NULL DEFAULT 0, source TEXT NOT NULL, added_at INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS templates (
    name TEXT PRIMARY KEY, text TEXT NOT NULL, count INTEGER NOT NULL DEFAULT 0);
CREATE TABLE IF NOT EXISTS instructions (
    id INTEGER PRIMARY KEY, text TEXT NOT NULL UNIQUE, template TEXT NOT NULL, noun TEXT NOT NULL,
    adjective TEXT NOT NULL, iteration INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS expansions (
    id INTEGER PRIMARY KEY, iteration INTEGER NOT NULL, source TEXT NOT NULL, nouns TEXT NOT NULL,
    adjectives TEXT NOT NULL, rejected TEXT NOT NULL, failures TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
"""


@dataclasses.dataclass(frozen=True)
class InstructionConfig:
    """Generator settings. The paper gives no numbers for these; the defaults are ours."""

    templates: tuple[tuple[str, str], ...] = DEFAULT_TEMPLATES
    min_usage: int = 3            # appendix A: expand only when every word is used at least this often
    expand_nouns: int = 12        # `{num_nouns}` of one expansion
    expand_adjectives: int = 6    # `{num_adjectives}` of one expansion
    initial_nouns: int = 24       # offline words a new database starts with
    initial_adjectives: int = 12
    candidates: int = 8           # least-used nouns x adjectives searched for an unused combination
    commit_every: int = 200


class InstructionDB:
    """A SQLite store of words, templates, instructions and usage counts."""

    def __init__(self, path: str | Path):
        self.path = str(path)
        self.conn = sqlite3.connect(self.path)
        self.conn.execute("PRAGMA journal_mode=WAL")
        self.conn.executescript(_SCHEMA)

    def close(self) -> None:
        self.conn.commit()
        self.conn.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # meta
    def get_meta(self, key: str, default=None):
        row = self.conn.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return json.loads(row[0]) if row else default

    def set_meta(self, key: str, value) -> None:
        self.conn.execute("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", (key, json.dumps(value)))

    # words
    def add_words(self, words: Iterable[str], kind: str, source: str, added_at: int) -> list[str]:
        """Insert new words with count 0; returns the ones that were new (a word has one kind)."""
        added = []
        for w in words:
            w = wmh_llm.normalize_word(w)
            if not wmh_llm.valid_word(w):
                raise ValueError(f"{self.path}: invalid {kind} {w!r}")
            cur = self.conn.execute("INSERT OR IGNORE INTO words (word, kind, count, source, added_at) "
                                    "VALUES (?, ?, 0, ?, ?)", (w, kind, source, added_at))
            if cur.rowcount:
                added.append(w)
        return added

    def word_counts(self, kind: str) -> dict[str, int]:
        """{word: usage count} of one kind ('noun' or 'adjective'), in insertion order."""
        rows = self.conn.execute("SELECT word, count FROM words WHERE kind = ? ORDER BY rowid", (kind,))
        return dict(rows.fetchall())

    def template_counts(self) -> dict[str, tuple[str, int]]:
        rows = self.conn.execute("SELECT name, text, count FROM templates ORDER BY rowid").fetchall()
        return {name: (text, count) for name, text, count in rows}

    def sync_templates(self, templates: Sequence[tuple[str, str]]) -> None:
        """Register templates; a name already stored with another text is an error (counts would mix)."""
        for name, text in templates:
            if "{adj}" not in text or "{noun}" not in text:
                raise ValueError(f"template {name!r}: {text!r} needs both {{adj}} and {{noun}}")
            row = self.conn.execute("SELECT text FROM templates WHERE name = ?", (name,)).fetchone()
            if row is None:
                self.conn.execute("INSERT INTO templates (name, text, count) VALUES (?, ?, 0)", (name, text))
            elif row[0] != text:
                raise ValueError(f"{self.path}: template {name!r} is stored as {row[0]!r}, not {text!r}")

    # instructions
    def has_instruction(self, text: str) -> bool:
        return self.conn.execute("SELECT 1 FROM instructions WHERE text = ?", (text,)).fetchone() is not None

    def add_instruction(self, text: str, template: str, noun: str, adjective: str, iteration: int) -> bool:
        """Insert an instruction and bump its words' and template's counts; False (and no change) if a duplicate."""
        cur = self.conn.execute("INSERT OR IGNORE INTO instructions (text, template, noun, adjective, iteration) "
                                "VALUES (?, ?, ?, ?, ?)", (text, template, noun, adjective, iteration))
        if not cur.rowcount:
            return False
        self.conn.execute("UPDATE words SET count = count + 1 WHERE word IN (?, ?)", (noun, adjective))
        self.conn.execute("UPDATE templates SET count = count + 1 WHERE name = ?", (template,))
        return True

    def instructions(self) -> list[dict]:
        """Every instruction in generation order: {id, text, template, noun, adjective}."""
        rows = self.conn.execute("SELECT id, text, template, noun, adjective FROM instructions ORDER BY id")
        return [dict(zip(("id", "text", "template", "noun", "adjective"), r)) for r in rows.fetchall()]

    def log_expansion(self, iteration: int, source: str, parsed: wmh_llm.ParsedVocab, failures: Sequence[str]):
        self.conn.execute("INSERT INTO expansions (iteration, source, nouns, adjectives, rejected, failures) "
                          "VALUES (?, ?, ?, ?, ?, ?)",
                          (iteration, source, json.dumps(parsed.nouns), json.dumps(parsed.adjectives),
                           json.dumps(parsed.rejected), json.dumps(list(failures))))

    def expansions(self) -> list[dict]:
        rows = self.conn.execute("SELECT iteration, source, nouns, adjectives, rejected, failures FROM expansions "
                                 "ORDER BY id").fetchall()
        return [{"iteration": it, "source": src, "nouns": json.loads(n), "adjectives": json.loads(a),
                 "rejected": json.loads(r), "failures": json.loads(f)} for it, src, n, a, r, f in rows]


def _ranked(counts: dict[str, int], rng: np.random.Generator) -> list[tuple[str, int]]:
    """Words sorted by usage count, ties in a seeded random order."""
    items = list(counts.items())
    keys = rng.random(len(items))
    order = sorted(range(len(items)), key=lambda i: (items[i][1], keys[i]))
    return [items[i] for i in order]


class InstructionGenerator:
    """The sampling agent: assembles balanced, unique commands; calls the expander when all words are used."""

    def __init__(self, db: InstructionDB, cfg: InstructionConfig = InstructionConfig(), seed: int = 0,
                 expander: wmh_llm.Expander | None = None, expander_name: str = "offline"):
        self.db, self.cfg = db, cfg
        self.expander = expander if expander is not None else wmh_llm.OfflineExpander()
        self.expander_name = expander_name
        stored_seed = db.get_meta("seed")
        if stored_seed is not None and stored_seed != seed:
            raise ValueError(f"{db.path}: database was generated with seed {stored_seed}, not {seed}")
        db.set_meta("seed", seed)
        self.seed = seed
        db.sync_templates(cfg.templates)
        if not db.word_counts("noun") and not db.word_counts("adjective"):
            offline = wmh_llm.OfflineExpander()
            db.add_words(offline.nouns[:cfg.initial_nouns], "noun", "offline", 0)
            db.add_words(offline.adjectives[:cfg.initial_adjectives], "adjective", "offline", 0)
        if db.get_meta("next_expansion_at") is None:
            db.set_meta("next_expansion_at", cfg.min_usage)
        db.conn.commit()

    @property
    def iteration(self) -> int:
        return self.db.get_meta("iteration", 0)

    def expand(self, iteration: int, rng: np.random.Generator) -> int:
        """One vocabulary expansion; returns the number of words added (logged with rejects and failures)."""
        nouns, adjs = self.db.word_counts("noun"), self.db.word_counts("adjective")
        failures = getattr(self.expander, "failures", None)
        n_fail = len(failures) if failures is not None else 0
        index = len(self.db.expansions())
        parsed = self.expander(self.cfg.expand_nouns, self.cfg.expand_adjectives, list(nouns), list(adjs), rng,
                               index)
        known = set(nouns) | set(adjs)
        new_n = self.db.add_words([w for w in parsed.nouns if w not in known], "noun", self.expander_name, iteration)
        new_a = self.db.add_words([w for w in parsed.adjectives if w not in known and w not in new_n], "adjective",
                                  self.expander_name, iteration)
        new_failures = failures[n_fail:] if failures is not None else []
        self.db.log_expansion(iteration, self.expander_name,
                              wmh_llm.ParsedVocab(tuple(new_n), tuple(new_a), parsed.rejected), new_failures)
        return len(new_n) + len(new_a)

    def _maybe_expand(self, iteration: int, rng: np.random.Generator, force: bool = False) -> int:
        counts = list(self.db.word_counts("noun").values()) + list(self.db.word_counts("adjective").values())
        threshold = self.db.get_meta("next_expansion_at")
        if not force and counts and min(counts) < threshold:
            return 0
        added = self.expand(iteration, rng)
        # a fruitless expansion (offline list used up, LLM failing) is retried only after another round of usage
        current_min = min(counts) if counts else 0
        self.db.set_meta("next_expansion_at", self.cfg.min_usage if added else current_min + self.cfg.min_usage)
        return added

    def _candidates(self, rng: np.random.Generator, k: int | None):
        nouns = _ranked(self.db.word_counts("noun"), rng)
        adjs = _ranked(self.db.word_counts("adjective"), rng)
        temps = _ranked({n: c for n, (_, c) in self.db.template_counts().items()}, rng)
        if k is not None:
            nouns, adjs = nouns[:k], adjs[:k]
        texts = {n: t for n, (t, _) in self.db.template_counts().items()}
        mn, ma, mt = nouns[0][1], adjs[0][1], temps[0][1]
        cands = []
        for i, (noun, cn) in enumerate(nouns):
            for j, (adj, ca) in enumerate(adjs):
                for r, (tname, ct) in enumerate(temps):
                    # excess over each kind's least-used word: the larger one first keeps both spreads small
                    dn, da, dt = cn - mn, ca - ma, ct - mt
                    cands.append(((max(dn, da), dn + da, dt, i + j, i, r), noun, adj, tname))
        cands.sort(key=lambda c: c[0])
        for _, noun, adj, tname in cands:
            yield texts[tname].format(adj=adj, noun=noun), tname, noun, adj

    def step(self) -> dict:
        """Generate one new instruction: {text, template, noun, adjective, iteration}."""
        it = self.iteration
        rng = np.random.default_rng([self.seed, it])
        self._maybe_expand(it, rng)
        # the least-used window first, then every combination; expansion out of turn only when all are used
        for attempt, k in enumerate((self.cfg.candidates, None, None)):
            if attempt == 2 and not self._maybe_expand(it, rng, force=True):
                break
            for text, tname, noun, adj in self._candidates(rng, k):
                if self.db.add_instruction(text, tname, noun, adj, it):
                    self.db.set_meta("iteration", it + 1)
                    return {"text": text, "template": tname, "noun": noun, "adjective": adj, "iteration": it}
        raise RuntimeError(f"{self.db.path}: every noun x adjective x template combination is used and the "
                           f"expander added no words; configure an LLM or more templates")

    def generate(self, n: int) -> list[dict]:
        """`n` new instructions (committed every `commit_every` and at the end)."""
        out = []
        for i in range(n):
            out.append(self.step())
            if (i + 1) % self.cfg.commit_every == 0:
                self.db.conn.commit()
        self.db.conn.commit()
        return out


def h_index(counts: Iterable[int]) -> int:
    """The largest h such that h items each have a count of at least h."""
    c = sorted((int(x) for x in counts), reverse=True)
    h = 0
    while h < len(c) and c[h] >= h + 1:
        h += 1
    return h


def _tokens(text: str) -> list[str]:
    return re.findall(r"[a-z][a-z'-]*", text.lower())


def match_terms(text: str, terms: Iterable[str]) -> set[str]:
    """The vocabulary terms (one to three words) occurring in `text`, longest match first, no overlaps."""
    by_len: dict[int, set[tuple[str, ...]]] = {}
    for t in terms:
        toks = tuple(_tokens(t))
        if toks:
            by_len.setdefault(len(toks), set()).add(toks)
    toks = _tokens(text)
    found, i = set(), 0
    while i < len(toks):
        for n in sorted(by_len, reverse=True):
            if tuple(toks[i:i + n]) in by_len[n]:
                found.add(" ".join(toks[i:i + n]))
                i += n
                break
        else:
            i += 1
    return found


def diversity_stats(samples: Sequence[tuple[Iterable[str], Iterable[str]]]) -> dict:
    """Noun / adjective h-index over samples given as (nouns, adjectives) each; a word counts once per sample."""
    nc, ac = Counter(), Counter()
    for nouns, adjs in samples:
        nc.update(set(nouns))
        ac.update(set(adjs))
    return {"samples": len(samples), "nouns": len(nc), "adjectives": len(ac),
            "noun_h_index": h_index(nc.values()), "adjective_h_index": h_index(ac.values()),
            "top_nouns": nc.most_common(10), "top_adjectives": ac.most_common(10)}


def db_stats(db: InstructionDB) -> dict:
    """h-indexes of the database's instructions plus the spread of word and template usage."""
    rows = db.instructions()
    out = diversity_stats([([r["noun"]], [r["adjective"]]) for r in rows])
    for kind in ("noun", "adjective"):
        counts = list(db.word_counts(kind).values())
        out[f"{kind}_vocabulary"] = len(counts)
        out[f"{kind}_usage_min"] = min(counts, default=0)
        out[f"{kind}_usage_max"] = max(counts, default=0)
    out["templates"] = {n: c for n, (_, c) in db.template_counts().items()}
    out["expansions"] = len(db.expansions())
    return out


def text_stats(lines: Sequence[str], nouns: Iterable[str], adjectives: Iterable[str]) -> dict:
    """h-indexes of free-text instructions, words found by matching the given vocabulary."""
    nouns, adjectives = list(nouns), list(adjectives)
    return diversity_stats([(match_terms(t, nouns), match_terms(t, adjectives)) for t in lines])
