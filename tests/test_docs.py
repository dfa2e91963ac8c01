"""The documentation that ships with the project: every reference to it resolves inside the repository.

Checks, over every file of the repository (git's tracked and not-ignored files):
- no file points outside the repository at the internal reference docs of the development setup;
- every path to a Markdown file under the docs folder exists, and so does the ``#anchor`` or the
  section number (``§N.M``) that follows it (a heading numbered ``N.M``);
- the relative links of the README and of the docs pages resolve (files, and anchors of .md files);
- the docs keep up with what they describe: every table column of the schema, every benchmark
  script and every reference-behaviour flag of the model config is documented.
The checker functions are tested on small texts first, so a broken checker cannot pass silently.
"""

from __future__ import annotations

import json
import re
import subprocess
from collections import Counter
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = "docs"
OUTSIDE_DOCS = (".." + "/shared", "shared" + "/docs")  # spelled apart so this file does not match itself
SKIPPED_DIRS = {".git", ".venv", "venv", "__pycache__", "demo_out", "build", "dist", ".pytest_cache"}
MAX_TEXT_BYTES = 4 << 20

DOC_REFERENCE = re.compile(
    r"(?<![\w.+/-])(?:\.\./)*(" + DOCS + r"/[\w.+-]+(?:/[\w.+-]+)*\.md)"  # the path
    r"(#[\w-]+)?"  # an optional anchor
    r"((?:\s*(?:,|and)?\s*§\s?\d+(?:\.\d+)*)*)"  # optional section numbers: "§1", "§7, §4.2", "§2 and §6"
)
SECTION_NUMBER = re.compile(r"§\s?(\d+(?:\.\d+)*)")
UNNAMED_SECTION = re.compile(r"\b" + DOCS + r"\s+§")  # the folder name then a section number: which file?
NUMBERED_HEADING = re.compile(r"^#{1,6}\s+§?(\d+(?:\.\d+)*)\.?\s", re.MULTILINE)
HEADING = re.compile(r"^#{1,6}\s+(.+?)\s*#*\s*$", re.MULTILINE)
FENCE = re.compile(r"^(```|~~~).*?^\1", re.MULTILINE | re.DOTALL)
CODE_SPAN = re.compile(r"`[^`\n]*`")
LINK = re.compile(r"\[(?:[^\]\[]|\[[^\]]*\])*\]\(([^()\s]+)\)")


# ---------------------------------------------------------------------------------------------- checkers


def repository_files(root: Path) -> list[Path]:
    """Tracked and untracked-but-not-ignored files (git), else every file outside build/venv folders."""
    try:
        listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=root,
                                capture_output=True, check=True).stdout.decode()
        return sorted({root / name for name in listed.split("\0") if name and (root / name).is_file()})
    except (OSError, subprocess.CalledProcessError):
        return sorted(p for p in root.rglob("*") if p.is_file() and not SKIPPED_DIRS & set(p.relative_to(root).parts))


def read_text(path: Path) -> str | None:
    """The file as text, or None for binary or very large files."""
    if path.stat().st_size > MAX_TEXT_BYTES:
        return None
    data = path.read_bytes()
    if b"\0" in data:
        return None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


def heading_slugs(markdown: str) -> set[str]:
    """GitHub's anchors of a Markdown text's headings (lowercase, punctuation dropped, spaces -> '-', -1.. for repeats)."""
    seen: Counter[str] = Counter()
    slugs = set()
    for title in HEADING.findall(FENCE.sub("", markdown)):
        text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", title).replace("`", "").strip().lower()
        slug = re.sub(r"[^\w\- ]", "", text).replace(" ", "-")
        slugs.add(slug if not seen[slug] else f"{slug}-{seen[slug]}")
        seen[slug] += 1
    return slugs


def section_numbers(markdown: str) -> set[str]:
    return set(NUMBERED_HEADING.findall(FENCE.sub("", markdown)))


def reference_problems(text: str, where: str, root: Path) -> list[str]:
    """Problems with the docs references in one file's text (empty: all resolve)."""
    problems = [f"{where}: points at {bad!r}, which users of the repository do not have" for bad in OUTSIDE_DOCS if bad in text]
    if UNNAMED_SECTION.search(text):
        problems.append(f"{where}: a '{DOCS} §N' reference that names no file")
    for match in DOC_REFERENCE.finditer(text):
        path, anchor, sections = match.group(1), match.group(2), match.group(3)
        target = root / path
        if not target.is_file():
            problems.append(f"{where}: {path} does not exist")
            continue
        markdown = target.read_text(encoding="utf-8")
        if anchor and anchor[1:] not in heading_slugs(markdown):
            problems.append(f"{where}: {path}{anchor}: no heading with that anchor")
        for number in SECTION_NUMBER.findall(sections or ""):
            if number not in section_numbers(markdown):
                problems.append(f"{where}: {path} §{number}: no heading numbered {number}")
    return problems


def link_problems(markdown_path: Path, root: Path) -> list[str]:
    """Relative links of a Markdown file that do not resolve (missing file, or missing anchor in a .md)."""
    text = markdown_path.read_text(encoding="utf-8")
    where = markdown_path.relative_to(root).as_posix()
    problems = []
    for target in LINK.findall(CODE_SPAN.sub("", FENCE.sub("", text))):  # code is not a link; link text may hold code
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        path_part, _, anchor = target.partition("#")
        resolved = (markdown_path.parent / path_part).resolve() if path_part else markdown_path
        if not resolved.exists():
            problems.append(f"{where}: link {target!r} -> {path_part} does not exist")
        elif anchor and resolved.suffix == ".md" and anchor not in heading_slugs(resolved.read_text(encoding="utf-8")):
            problems.append(f"{where}: link {target!r}: no heading with anchor #{anchor}")
    return problems


# ---------------------------------------------------------------------------------------------- the checkers themselves


@pytest.fixture()
def fake_repo(tmp_path: Path) -> Path:
    (tmp_path / DOCS).mkdir()
    (tmp_path / DOCS / "guide.md").write_text("# Guide\n\n## 1. First part\n\n### 1.2 Detail, with `code`\n\n## Notes\n## Notes\n")
    (tmp_path / "README.md").write_text(f"See [the guide]({DOCS}/guide.md#1-first-part) and [notes]({DOCS}/guide.md#notes-1).\n")
    return tmp_path


def test_heading_anchors_and_numbers_follow_github() -> None:
    markdown = "# Top\n## 2. Frames and conventions\n### 2.1 `.sens` (version 4)\n## Notes\n## Notes\n```\n# not a heading\n```\n"
    assert heading_slugs(markdown) == {"top", "2-frames-and-conventions", "21-sens-version-4", "notes", "notes-1"}
    assert section_numbers(markdown) == {"2", "2.1"}


def test_reference_checker_accepts_good_and_names_each_bad_reference(fake_repo: Path) -> None:
    good = f"see {DOCS}/guide.md §1, §1.2 and {DOCS}/guide.md#notes; also {DOCS}/guide.md §1 and §1.2"
    assert reference_problems(good, "a.py", fake_repo) == []
    bad = (f"{DOCS}/missing.md; {DOCS}/guide.md §3; {DOCS}/guide.md §1, §1.7; {DOCS}/guide.md#nowhere; "
           f"{DOCS} §1.2; see {OUTSIDE_DOCS[0]}/x.md")
    problems = reference_problems(bad, "a.py", fake_repo)
    assert len(problems) == 6, problems
    for expected in ("missing.md does not exist", "§3: no heading", "§1.7: no heading", "#nowhere", "names no file", "do not have"):
        assert any(expected in p for p in problems), (expected, problems)


def test_link_checker_resolves_files_and_anchors(fake_repo: Path) -> None:
    assert link_problems(fake_repo / "README.md", fake_repo) == []
    (fake_repo / "README.md").write_text(f"[a]({DOCS}/guide.md#2-second) [b](nowhere.md) [c](https://example.org/x) `[d](code.md)`\n"
                                         "[`e`](gone.txt)\n```\n[f](fenced.md)\n```\n")
    problems = link_problems(fake_repo / "README.md", fake_repo)
    assert [p.split(": ", 1)[1] for p in problems] == [
        f"link '{DOCS}/guide.md#2-second': no heading with anchor #2-second",
        "link 'nowhere.md' -> nowhere.md does not exist",
        "link 'gone.txt' -> gone.txt does not exist",
    ]


# ---------------------------------------------------------------------------------------------- the repository


def test_docs_folder_ships_with_the_project() -> None:
    for page in ("README.md", "dataset-formats.md", "dataset-layout.md", "g3dlf-model.md", "benchmarks.md"):
        assert (REPO / DOCS / page).is_file(), f"{DOCS}/{page} is missing"


def test_every_docs_reference_in_the_repository_resolves() -> None:
    problems = []
    for path in repository_files(REPO):
        text = read_text(path)
        if text is not None:
            problems += reference_problems(text, path.relative_to(REPO).as_posix(), REPO)
    assert not problems, "\n".join(problems)


def test_readme_and_docs_links_resolve() -> None:
    pages = [REPO / "README.md", *sorted((REPO / DOCS).glob("*.md"))]
    problems = [problem for page in pages for problem in link_problems(page, REPO)]
    assert not problems, "\n".join(problems)


def test_readme_points_to_the_docs() -> None:
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    assert "## Documentation" in readme and f"]({DOCS}/README.md)" in readme


def test_layout_doc_names_every_schema_column() -> None:
    schema = json.loads((REPO / "schemas" / "tables-v1.json").read_text(encoding="utf-8"))
    layout = (REPO / DOCS / "dataset-layout.md").read_text(encoding="utf-8")
    missing = [f"{table}.{column['name']}" for table, spec in schema["tables"].items() for column in spec["columns"]
               if f"`{column['name']}`" not in layout]
    missing += [f"table {table}" for table in schema["tables"] if f"`{table}`" not in layout]
    assert not missing, f"{DOCS}/dataset-layout.md does not describe: {', '.join(missing)}"


def test_benchmarks_doc_names_every_benchmark_script() -> None:
    text = (REPO / DOCS / "benchmarks.md").read_text(encoding="utf-8")
    missing = [p.name for p in sorted((REPO / "benchmarks").glob("bench_*.py")) if f"## `{p.name}`" not in text]
    assert not missing, f"{DOCS}/benchmarks.md has no section for: {', '.join(missing)}"


def test_model_doc_names_every_reference_behaviour_flag() -> None:
    from model import config

    text = (REPO / DOCS / "g3dlf-model.md").read_text(encoding="utf-8")
    flags = {"field.radius_mode": config.RADIUS_MODES, "loss.fine_grained_loss": config.FINE_GRAINED_LOSSES,
             "loss.ray_label_rule": config.RAY_LABEL_RULES}
    missing = [name for name in flags if f"`{name}`" not in text]
    missing += [f'{name} = "{value}"' for name, values in flags.items() for value in values if f'"{value}"' not in text]
    assert not missing, f"{DOCS}/g3dlf-model.md does not document: {', '.join(missing)}"
