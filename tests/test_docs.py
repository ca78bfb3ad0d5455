"""The documentation's links to files of the repository point at files that exist (in a fresh
clone, i.e. files that are committed, not ignored), and the flockrl commands it shows use flags
the commands have."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
# Markdown links and images: [text](target) / ![alt](target); web links and anchors are skipped.
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def _local_targets(doc: Path) -> list[str]:
    targets = [m.group(1).split("#")[0] for m in LINK.finditer(doc.read_text())]
    return [t for t in targets if t and not re.match(r"[a-z]+:", t)]


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_linked_files_exist(doc: Path) -> None:
    missing = [t for t in _local_targets(doc) if not (doc.parent / t).exists()]
    assert not missing, f"{doc.relative_to(ROOT)} links to missing files: {missing}"


def test_the_link_pattern_finds_images_and_links() -> None:
    text = "see ![a gif](img/x.gif) and [the spec](environment.md#rules), [web](https://x.org)"
    found = [m.group(1) for m in LINK.finditer(text)]
    assert found == ["img/x.gif", "environment.md#rules", "https://x.org"]


def _shell_blocks(text: str) -> list[str]:
    """The contents of the fenced code blocks tagged bash, sh or untagged."""
    blocks, current, lang = [], None, ""
    for line in text.splitlines():
        if line.startswith("```"):
            if current is None:
                current, lang = [], line[3:].strip()
            else:
                if lang in ("", "bash", "sh"):
                    blocks.append("\n".join(current))
                current = None
        elif current is not None:
            current.append(line)
    return blocks


def _documented_commands(doc: Path) -> list[tuple[str, list[str]]]:
    """(subcommand, its --flags) of every ``flockrl SUB ...`` line in the doc's shell blocks,
    continuation lines joined, comments cut and leading ``VAR=value`` assignments skipped."""
    out = []
    for block in _shell_blocks(doc.read_text()):
        for line in block.replace("\\\n", " ").splitlines():
            words = line.split("#")[0].split()
            while words and "=" in words[0]:
                words = words[1:]
            if len(words) >= 2 and words[0] == "flockrl":
                out.append((words[1], [w.split("=")[0] for w in words[2:] if w.startswith("--")]))
    return out


def test_the_command_finder_reads_shell_blocks_only(tmp_path: Path) -> None:
    text = ("```python\nx = 1\n```\n```bash\nPYTHONPATH=examples flockrl sweep s.yaml \\\n"
            "    --out o  # --not-this\n```\n```\nflockrl train --seed 1\n```\n")
    doc = tmp_path / "probe.md"
    doc.write_text(text)
    assert _documented_commands(doc) == [("sweep", ["--out"]), ("train", ["--seed"])]


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_documented_flockrl_commands_use_real_flags(doc: Path) -> None:
    import argparse

    from flockrl.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    bad = []
    for command, flags in _documented_commands(doc):
        if command not in sub.choices:
            bad.append(f"flockrl {command}")
            continue
        known = set(sub.choices[command]._option_string_actions)
        bad += [f"flockrl {command} {f}" for f in flags if f not in known]
    assert not bad, f"{doc.relative_to(ROOT)} shows flags the command does not have: {bad}"
