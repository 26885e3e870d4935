"""Docs that cannot rot: every `tailctl` command in a shell block parses, every relative link
resolves.

Each command line of the README's and docs/'s fenced ``sh``/``console`` blocks that runs
`tailctl` (also as ``.venv/bin/tailctl`` or behind ``sudo``) goes through the CLI's own
argparse, so a renamed option or a removed verb fails here; nothing is executed. Links are
checked for their file and, into Markdown, their heading anchor (GitHub's slugs).
"""

from __future__ import annotations

import contextlib
import io
import re
import shlex
from pathlib import Path

import pytest

from tailctl.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "tailctl" / "models" / "README.md"]
DOCS += sorted((ROOT / "docs").glob("*.md"))
SHELLS = {"sh", "shell", "bash", "console"}
FENCE = re.compile(r"^```(\S*)[^\n]*\n(.*?)^```", re.S | re.M)
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
OPERATORS = {"&&", "||", ";", "|", "&"}
REDIRECTS = {">", ">>", "<", ">&", "2>"}


def _name(path: Path) -> str:
    return str(path.relative_to(ROOT))


def _shell_lines(text: str) -> list[str]:
    """The command lines of the shell blocks: prompts stripped, continuations joined."""
    lines: list[str] = []
    for lang, body in FENCE.findall(text):
        if lang not in SHELLS:
            continue
        joined = body.replace("\\\n", " ")
        for line in joined.splitlines():
            line = line.strip()
            if lang == "console":
                if not line.startswith("$ "):
                    continue  # output, not a command
                line = line[2:]
            if line:
                lines.append(line)
    return lines


def _commands(line: str) -> list[list[str]]:
    """The argv after ``tailctl`` of each command of the line that runs it."""
    lexer = shlex.shlex(line, posix=True, punctuation_chars=True)
    lexer.whitespace_split = True
    lexer.commenters = "#"
    segments: list[list[str]] = [[]]
    skip = False
    for token in lexer:
        if skip:
            skip = False
        elif token in OPERATORS:
            segments.append([])
        elif token in REDIRECTS:
            skip = True
        else:
            segments[-1].append(token)
    found = []
    for words in segments:
        while words and (words[0] == "sudo" or re.match(r"^[A-Z_]+=", words[0])):
            words = words[1:]
        if words and Path(words[0]).name == "tailctl":
            found.append(words[1:])
    return found


def _documented_commands() -> list[tuple[str, list[str]]]:
    return [
        (f"{_name(doc)}: {line}", argv)
        for doc in DOCS
        for line in _shell_lines(doc.read_text())
        for argv in _commands(line)
    ]


COMMANDS = _documented_commands()


def test_the_docs_document_commands() -> None:
    """Guards the collector itself: a README without commands would pass every check."""
    readme = [where for where, _ in COMMANDS if where.startswith("README.md")]
    assert len(readme) >= 10


@pytest.mark.parametrize(("where", "argv"), COMMANDS, ids=[w for w, _ in COMMANDS])
def test_documented_command_parses(where: str, argv: list[str]) -> None:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            build_parser().parse_args(argv)
        except SystemExit as exc:
            assert exc.code == 0, f"{where}\n{err.getvalue()}"


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    text = FENCE.sub("", path.read_text())
    seen: dict[str, int] = {}
    anchors = set()
    for heading in re.findall(r"^#{1,6} (.+)$", text, re.M):
        slug = _slug(heading)
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        anchors.add(slug if n == 0 else f"{slug}-{n}")
    return anchors


def _links(path: Path) -> list[str]:
    text = FENCE.sub("", path.read_text())
    text = re.sub(r"`[^`\n]*`", "", text)
    return [t for t in LINK.findall(text) if not re.match(r"^[a-z][a-z+.-]*:", t)]


LINKS = [(doc, target) for doc in DOCS for target in _links(doc)]


@pytest.mark.parametrize(("doc", "target"), LINKS, ids=[f"{_name(d)}->{t}" for d, t in LINKS])
def test_relative_link_resolves(doc: Path, target: str) -> None:
    file, _, anchor = target.partition("#")
    dest = (doc.parent / file).resolve() if file else doc
    assert dest.exists(), f"{_name(doc)}: {target}: no such file"
    if anchor and dest.suffix == ".md":
        assert anchor in _anchors(dest), f"{_name(doc)}: {target}: no such heading"


def test_ci_runs_the_readme_test_command() -> None:
    """CI proves the README's promise only if it runs the very command the README gives."""
    readme = (ROOT / "README.md").read_text()
    command = next(
        line for _, body in FENCE.findall(readme) for line in body.splitlines() if "pytest" in line
    )
    assert command in (ROOT / ".ci" / "run").read_text().splitlines()
