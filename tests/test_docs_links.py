"""README.md and docs/*.md: every relative link and image resolves, and the README stays short."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
MAX_README_LINES = 260
TEST_COMMAND = "python -m pytest -q tests"

# [text](target) and ![alt](target); the target may carry a "title" after a space
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^(```|~~~).*?^\1", re.S | re.M)
INLINE_CODE = re.compile(r"`[^`\n]*`")


def markdown_files():
    return [README] + sorted((ROOT / "docs").glob("*.md"))


def link_targets(text):
    """Link and image targets outside code blocks and inline code."""
    text = FENCE.sub("", text)
    text = "\n".join(INLINE_CODE.sub("", line) for line in text.splitlines())
    return LINK.findall(text)


def broken_links(path):
    broken = []
    for target in link_targets(path.read_text(encoding="utf-8")):
        if re.match(r"^(https?:|mailto:)", target, re.I) or target.startswith("#"):
            continue
        file_part = target.split("#", 1)[0]
        if not file_part:
            continue
        if not (path.parent / file_part).exists():
            broken.append(f"{path.relative_to(ROOT)}: {target}")
    return broken


def test_links_resolve():
    files = markdown_files()
    assert len(files) > 1, "no docs/*.md found"
    broken = [entry for path in files for entry in broken_links(path)]
    assert not broken, "broken relative links:\n" + "\n".join(broken)


def test_link_pattern_finds_links_and_images():
    text = "[a](docs/x.md) ![b](fig.png) [c](#anchor) [d](https://e.org) `[e](code)`\n```\n[f](g)\n```\n"
    assert link_targets(text) == ["docs/x.md", "fig.png", "#anchor", "https://e.org"]


def test_readme_is_short():
    n = len(README.read_text(encoding="utf-8").splitlines())
    assert n <= MAX_README_LINES, f"README.md has {n} lines, at most {MAX_README_LINES}"


def test_readme_names_the_test_command():
    assert TEST_COMMAND in README.read_text(encoding="utf-8"), f"README.md does not mention `{TEST_COMMAND}`"
