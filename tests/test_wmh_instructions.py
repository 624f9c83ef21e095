"""Balanced instruction generation, duplicate rejection, vocabulary expansion and the h-index."""
import json
import threading
from http.server import BaseHTTPRequestHandler, HTTPServer

import numpy as np
import pytest

from wh0_jax.data import wmh_instructions as wi
from wh0_jax.data import wmh_llm


def _gen(tmp_path, name="w.db", seed=0, expander=None, **cfg):
    db = wi.InstructionDB(tmp_path / name)
    return db, wi.InstructionGenerator(db, wi.InstructionConfig(**cfg), seed=seed, expander=expander)


def test_usage_counts_stay_balanced_without_expansion(tmp_path):
    # 24 nouns x 12 adjectives x 3 templates = 864 commands; spread 1 while under a third are used, and at most 2
    # right up to the last unused combination
    db, gen = _gen(tmp_path, min_usage=10**6)
    for n, spread in ((37, 1), (200, 1), (288, 1), (600, 2), (864, 2)):
        gen.generate(n - gen.iteration)
        for kind in ("noun", "adjective"):
            c = np.array(list(db.word_counts(kind).values()))
            assert c.max() - c.min() <= spread, (kind, n, c)
            assert c.sum() == n
        t = np.array([c for _, c in db.template_counts().values()])
        assert t.max() - t.min() <= spread and t.sum() == n
    assert db.expansions() == []
    assert len({r["text"] for r in db.instructions()}) == 864


def test_balanced_after_expansions_and_new_words_are_preferred(tmp_path):
    db, gen = _gen(tmp_path, min_usage=2, initial_nouns=6, initial_adjectives=4, expand_nouns=3,
                   expand_adjectives=2)
    rows = gen.generate(300)
    exps = db.expansions()
    assert len(exps) >= 3 and all(e["nouns"] for e in exps)
    # expansion only once every word had reached min_usage: at each trigger, every earlier word was used >= 2
    for e in exps:
        before = [r for r in rows if r["iteration"] < e["iteration"]]
        used = {}
        for r in before:
            used[r["noun"]] = used.get(r["noun"], 0) + 1
        earlier = [w for w, c in db.word_counts("noun").items()
                   if w not in e["nouns"] and not any(w in x["nouns"] for x in exps if x["iteration"] > e["iteration"])]
        assert all(used.get(w, 0) >= 2 for w in earlier)
    # a word added at iteration i is used in the next iterations before any older word is used again
    first = exps[0]
    nxt = [r["noun"] for r in rows if r["iteration"] >= first["iteration"]][:len(first["nouns"])]
    assert sorted(nxt) == sorted(first["nouns"])
    for kind in ("noun", "adjective"):
        c = np.array(list(db.word_counts(kind).values()))
        assert c.max() - c.min() <= 2, (kind, c)


def test_no_duplicate_instructions_and_resume_is_deterministic(tmp_path):
    db, gen = _gen(tmp_path, "a.db", seed=7)
    gen.generate(400)
    texts = [r["text"] for r in db.instructions()]
    assert len(texts) == len(set(texts)) == 400
    assert not db.add_instruction(texts[5], "pick", "x", "y", 999)  # the store itself rejects a duplicate
    db.close()
    db_b, gen_b = _gen(tmp_path, "b.db", seed=7)
    gen_b.generate(150)
    db_b.close()
    db_b, gen_b = _gen(tmp_path, "b.db", seed=7)  # reopened: continues where it stopped
    gen_b.generate(250)
    assert [r["text"] for r in db_b.instructions()] == texts
    with pytest.raises(ValueError, match="seed 7"):
        wi.InstructionGenerator(db_b, seed=8)


def test_duplicates_are_skipped_when_combinations_run_out(tmp_path):
    # 2 nouns x 2 adjectives x 1 template: 4 commands exist, and an expander with nothing to add
    db, gen = _gen(tmp_path, initial_nouns=2, initial_adjectives=2, templates=(("pick", "pick the {adj} {noun}"),),
                   expander=wmh_llm.OfflineExpander(nouns=(), adjectives=()))
    out = [r["text"] for r in gen.generate(4)]
    assert len(set(out)) == 4
    with pytest.raises(RuntimeError, match="combination is used"):
        gen.step()


def _fake_llm(answers):
    calls = []

    def llm(prompt):
        calls.append(prompt)
        return answers[min(len(calls) - 1, len(answers) - 1)]
    return llm, calls


def test_llm_expansion_uses_the_paper_prompt_and_survives_malformed_json(tmp_path):
    llm, calls = _fake_llm([
        "Sure, here are some words!",                                     # no JSON at all
        '{"nouns": ["whisk", "ladle"], "adjectives": ["copper"',          # truncated
        '```json\n{"nouns": ["Soup Ladle", "cup", 7, "x!"], "adjectives": ["copper", "Copper"]}\n```',
    ])
    exp = wmh_llm.LLMExpander(llm, retries=2)
    db, gen = _gen(tmp_path, min_usage=1, initial_nouns=3, initial_adjectives=2, expander=exp)
    gen.expander_name = "fake-llm"
    gen.generate(4)  # all words used once after 3 iterations -> one expansion, then its words are used
    assert len(calls) == 3
    assert calls[0].startswith("Generate 12 new nouns and 6 new adjectives for graspable manipulation objects.")
    assert "Existing nouns: bowl, cup, mug" in calls[0]
    assert '{"nouns": [...], "adjectives": [...]}' in calls[0]
    assert "Diversity hint: kitchen" in calls[0] and "Diversity hint: office" in calls[1]  # new hint per retry
    e = db.expansions()[0]
    assert e["nouns"] == ["soup ladle"] and e["adjectives"] == ["copper"]
    assert len(e["failures"]) == 2 and "no JSON object" in e["failures"][0]
    reasons = dict((t, r) for t, r in e["rejected"])
    assert reasons["cup"] == "nouns: already known" and "not a string" in reasons["7"]
    assert db.word_counts("noun")["soup ladle"] >= 0 and "soup ladle" in db.word_counts("noun")


def test_failing_llm_does_not_stall_generation(tmp_path):
    llm, calls = _fake_llm(["not json"])
    db, gen = _gen(tmp_path, min_usage=1, initial_nouns=4, initial_adjectives=3,
                   expander=wmh_llm.LLMExpander(llm, retries=1))
    gen.generate(30)
    assert len({r["text"] for r in db.instructions()}) == 30
    # a fruitless expansion is retried only after another round of usage (4 nouns: every 4th iteration)
    assert 1 <= len(db.expansions()) <= 30 // 4 + 1
    assert len(calls) == 2 * len(db.expansions())

    def down(prompt):
        raise RuntimeError("LLM endpoint http://localhost:1/v1/chat/completions: connection refused")
    db2, gen2 = _gen(tmp_path, "down.db", min_usage=1, initial_nouns=4, initial_adjectives=3,
                     expander=wmh_llm.LLMExpander(down, retries=0))
    gen2.generate(10)
    assert "LLM call failed: LLM endpoint" in db2.expansions()[0]["failures"][0]


@pytest.mark.parametrize("text,msg", [
    ("[1, 2]", "no JSON object"),
    ('{"nouns": ["a"]}', "no 'adjectives' field"),
    ('{"nouns": "mug", "adjectives": []}', "field 'nouns' is a str"),
    ('{"nouns": [}', "not valid JSON"),
])
def test_parse_rejects_wrong_structure(text, msg):
    with pytest.raises(wmh_llm.VocabParseError, match=msg):
        wmh_llm.parse_vocab_answer(text)


def test_parse_handles_braces_inside_strings_and_cross_kind_duplicates():
    p = wmh_llm.parse_vocab_answer('x {"nouns": ["lid", "a}b"], "adjectives": ["lid", "teal"]} y {"z": 1}')
    assert p.nouns == ("lid",) and p.adjectives == ("teal",)
    assert ("lid", "adjectives: already known") in p.rejected


def test_openai_llm_posts_chat_completion_to_a_local_endpoint():
    seen = {}

    class Handler(BaseHTTPRequestHandler):
        def do_POST(self):
            seen["path"] = self.path
            seen["auth"] = self.headers.get("Authorization")
            seen["body"] = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
            reply = json.dumps({"choices": [{"message": {"content": '{"nouns": [], "adjectives": []}'}}]}).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(reply)))
            self.end_headers()
            self.wfile.write(reply)

        def log_message(self, *a):
            pass

    server = HTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        llm = wmh_llm.openai_llm(f"http://127.0.0.1:{server.server_port}/v1", "some-model", api_key="k", timeout=5)
        assert llm("hello") == '{"nouns": [], "adjectives": []}'
    finally:
        server.shutdown()
    assert seen["path"] == "/v1/chat/completions" and seen["auth"] == "Bearer k"
    assert seen["body"]["model"] == "some-model" and seen["body"]["messages"][0]["content"] == "hello"


def test_h_index_on_hand_made_examples():
    assert wi.h_index([]) == 0
    assert wi.h_index([0, 0]) == 0
    assert wi.h_index([1]) == 1
    assert wi.h_index([3, 0, 6, 1, 5]) == 3
    assert wi.h_index([10, 10, 10]) == 3
    assert wi.h_index([4, 4, 4, 4, 1]) == 4
    assert wi.h_index([100]) == 1


def test_stats_count_a_word_once_per_sample_and_match_multiword_terms():
    lines = ["pick the red mug", "grasp the red soup ladle", "place the red red mug", "pick the blue mug",
             "grasp the blue ladle"]
    s = wi.text_stats(lines, nouns=["mug", "soup ladle", "ladle"], adjectives=["red", "blue"])
    assert dict(s["top_nouns"]) == {"mug": 3, "soup ladle": 1, "ladle": 1}
    assert dict(s["top_adjectives"]) == {"red": 3, "blue": 2}
    assert s["noun_h_index"] == 1 and s["adjective_h_index"] == 2


def test_db_stats_match_instruction_rows(tmp_path):
    db, gen = _gen(tmp_path, min_usage=10**6, initial_nouns=5, initial_adjectives=4)
    gen.generate(60)  # 12 per noun, 15 per adjective
    s = wi.db_stats(db)
    assert s["samples"] == 60 and s["noun_h_index"] == 5 and s["adjective_h_index"] == 4
    assert (s["noun_usage_min"], s["noun_usage_max"]) == (12, 12)
    assert sum(s["templates"].values()) == 60
