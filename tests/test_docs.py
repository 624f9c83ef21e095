"""The documents stay true: every shell block marked ```bash test in README.md and docs/*.md runs as written (the
cheap commands: `--help`, `wh0 config`, a tiny train), the README's table of commands is the CLI's and each of
them takes --help, and every relative link points at a file (and heading) that exists."""
from __future__ import annotations

import contextlib
import glob
import io
import os
import re
import shlex

import pytest

from wh0_jax import cli

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOCS = ["README.md"] + sorted(os.path.relpath(p, ROOT) for p in glob.glob(os.path.join(ROOT, "docs", "*.md")))
BLOCK = re.compile(r"^```bash test\n(.*?)^```", re.M | re.S)


def _text(path: str) -> str:
    with open(os.path.join(ROOT, path)) as f:
        return f.read()


def _commands(path: str) -> list[str]:
    """The command lines of the file's tested blocks (comments and blank lines dropped)."""
    out = []
    for block in BLOCK.findall(_text(path)):
        for line in block.splitlines():
            line = line.split(" #", 1)[0].strip()
            if line and not line.startswith("#"):
                out.append(line)
    return out


def _run(line: str) -> tuple[int, str]:
    """One `wh0 ...` line through the CLI in this process -> (exit code, stdout + stderr)."""
    argv = shlex.split(line)
    assert argv[0] == "wh0", f"a tested block may run only wh0 commands, got {line!r}"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        try:
            code = cli.main(argv[1:])
        except SystemExit as e:  # argparse's --help and usage errors
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    return code, buf.getvalue()


def test_the_tested_blocks_are_there():
    """The blocks the test relies on exist, so a renamed marker cannot make it pass by running nothing."""
    every = [c for p in DOCS for c in _commands(p)]
    assert "wh0 --help" in _commands("README.md")
    assert any(c.startswith("wh0 train --config tiny") for c in _commands("docs/training.md")), every
    assert len(every) >= 10, every


@pytest.mark.parametrize("path", [p for p in DOCS if _commands(p)])
def test_documented_commands_run_as_written(path, tmp_path, monkeypatch):
    """Each tested block's lines, in order, in a fresh directory (a later line may use what an earlier wrote)."""
    monkeypatch.chdir(tmp_path)
    for line in _commands(path):
        code, out = _run(line)
        assert code == 0, f"{path}: `{line}` exited {code}:\n{out[-3000:]}"
        assert out.strip(), f"{path}: `{line}` printed nothing"


@pytest.mark.parametrize("name", sorted(cli.COMMANDS))
def test_every_command_takes_help(name):
    """The README says each command takes --help: it prints its usage and exits 0."""
    code, out = _run(f"wh0 {name} --help")
    assert code == 0 and "usage" in out.lower(), out[-2000:]


def test_the_readme_lists_every_command():
    """The README's command table names exactly the CLI's commands."""
    listed = set(re.findall(r"^\| `wh0 ([a-z]+)` \|", _text("README.md"), re.M))
    assert listed == set(cli.COMMANDS), (sorted(listed), sorted(cli.COMMANDS))


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces as hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


@pytest.mark.parametrize("path", DOCS + ["bench/RESULTS.md", "data/README.md"])
def test_relative_links_resolve(path):
    """Every relative link of the documents names an existing file, and its #anchor a heading of that file."""
    for target in re.findall(r"\]\(([^)\s]+)\)", _text(path)):
        if re.match(r"[a-z]+://", target):
            continue
        file, _, anchor = target.partition("#")
        dest = os.path.normpath(os.path.join(os.path.dirname(os.path.join(ROOT, path)), file)) if file \
            else os.path.join(ROOT, path)
        assert os.path.exists(dest), f"{path}: link {target!r}: {dest} does not exist"
        if anchor:
            with open(dest) as f:
                slugs = {_slug(h) for h in re.findall(r"^#+ (.+)$", f.read(), re.M)}
            assert anchor in slugs, f"{path}: link {target!r}: no heading with anchor {anchor!r} in {file or path}"
