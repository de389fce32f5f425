"""README.md and docs/*.md: every relative link and image resolves, the README stays short and its
per-task results table is the committed one."""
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


def glance_rows(text):
    """The table rows under the "At a glance" table's head (`| task | epochs | ...`)."""
    lines = text.splitlines()
    start = next((i for i, line in enumerate(lines) if line.startswith("| task | epochs |")), None)
    if start is None:
        return []
    rows = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        rows.append(line)
    return rows


def test_readme_glance_table_is_the_committed_one():
    """The README's per-task table is tasks.md's (benchmarks/plot.py --tasks, from the committed results)."""
    tasks = glance_rows((ROOT / "benchmarks" / "figures" / "tasks.md").read_text(encoding="utf-8"))
    readme = glance_rows(README.read_text(encoding="utf-8"))
    assert len(tasks) >= 8, "benchmarks/figures/tasks.md has no \"At a glance\" table: run benchmarks/plot.py --tasks"
    assert readme == tasks, ("README.md's \"Results at a glance\" table differs from benchmarks/figures/tasks.md's: "
                             "copy the rows from there")


def test_glance_rows_stop_at_the_table_end():
    text = "x\n| task | epochs | a |\n|---|---|---|\n| T | 5 | 1 |\n\n| other |\n"
    assert glance_rows(text) == ["| task | epochs | a |", "|---|---|---|", "| T | 5 | 1 |"]
    assert glance_rows("no table\n") == []
