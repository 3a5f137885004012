"""The method document and the citations of it in the repository.

Code comments, docstrings, tests and README cite ``docs/method.md section N``; every cited
section must exist in the document, and nothing may cite ``OLD_SPEC``, a file outside the
repository that older citations named (its name is built below so that this file does not
contain it either).
"""
import os
import re
import subprocess

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
METHOD_DOC = os.path.join("docs", "method.md")
OLD_SPEC = "REFERENCE" + ".md"
THIS_FILE = os.path.relpath(os.path.abspath(__file__), ROOT)

_HEADING = re.compile(r"^## (\d+)\. \S", re.MULTILINE)
# "docs/method.md section 5", "sections 1-3 and 8", "sections 3 and 6", "s. 5"; the words may
# be split across lines (and comment or docstring continuation marks).
_CITATION = re.compile(
    r"docs/method\.md[\s#*]+(?:sections?|s\.)[\s#*]+(\d+(?:[\s#*]*(?:-|,|and)[\s#*]*\d+)*)")
_SKIPPED_DIRS = {".git", ".venv", "__pycache__", ".pytest_cache", "results", "runs"}


def document_sections(text: str) -> set[int]:
    """Numbers N of the ``## N. Title`` headings of a markdown text."""
    return {int(n) for n in _HEADING.findall(text)}


def cited_sections(text: str) -> list[tuple[int, int]]:
    """(line number, section) of every ``docs/method.md section N`` citation in ``text``;
    a range ``1-3`` cites each of 1, 2, 3."""
    found = []
    for match in _CITATION.finditer(text):
        line = text.count("\n", 0, match.start()) + 1
        numbers = match.group(1)
        for part in re.split(r"[\s#*]*(?:,|and)[\s#*]*", numbers):
            bounds = [int(v) for v in re.split(r"[\s#*]*-[\s#*]*", part.strip())]
            for n in range(bounds[0], bounds[-1] + 1):
                found.append((line, n))
    return found


def repository_files() -> list[str]:
    """Paths (relative to the repository root) of the repository's text files: git's tracked
    and untracked-but-not-ignored files, or a walk of the tree without generated folders."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
            cwd=ROOT, capture_output=True, check=True).stdout.decode()
        paths = [p for p in out.split("\0") if p]
    except (OSError, subprocess.CalledProcessError):
        paths = []
        for folder, dirs, files in os.walk(ROOT):
            dirs[:] = [d for d in dirs if d not in _SKIPPED_DIRS and not d.endswith(".egg-info")]
            paths += [os.path.relpath(os.path.join(folder, f), ROOT) for f in files]
    return sorted(p for p in paths if os.path.isfile(os.path.join(ROOT, p)))


def read_text(path: str) -> str | None:
    """The file's text, or None for a binary or non-UTF-8 file."""
    with open(os.path.join(ROOT, path), "rb") as f:
        data = f.read()
    if b"\0" in data:
        return None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


@pytest.fixture(scope="module")
def texts() -> dict[str, str]:
    out = {}
    for path in repository_files():
        text = read_text(path)
        if text is not None:
            out[path] = text
    return out


@pytest.fixture(scope="module")
def sections() -> set[int]:
    with open(os.path.join(ROOT, METHOD_DOC), encoding="utf-8") as f:
        return document_sections(f.read())


def test_method_document_has_sections_1_to_9_in_order():
    with open(os.path.join(ROOT, METHOD_DOC), encoding="utf-8") as f:
        numbers = [int(n) for n in _HEADING.findall(f.read())]
    assert numbers == list(range(1, len(numbers) + 1))
    assert len(numbers) >= 9


def test_every_cited_section_exists(texts, sections):
    missing = [f"{path}:{line}: section {n}" for path, text in texts.items()
               if path != THIS_FILE  # its examples cite missing sections on purpose
               for line, n in cited_sections(text) if n not in sections]
    assert not missing, f"citations of sections {METHOD_DOC} does not have:\n" + "\n".join(missing)


def test_the_code_cites_the_method_document(texts):
    cited = {path for path, text in texts.items() if path.endswith(".py") and cited_sections(text)}
    assert len(cited) >= 20, sorted(cited)


def test_nothing_cites_the_old_file(texts):
    assert THIS_FILE in texts  # the scan sees the test files
    offenders = [f"{path}:{text.count(chr(10), 0, text.index(OLD_SPEC)) + 1}"
                 for path, text in texts.items() if OLD_SPEC in text and path != THIS_FILE]
    assert not offenders, f"{OLD_SPEC} is cited (use {METHOD_DOC}):\n" + "\n".join(offenders)


def test_citation_parser_reads_every_form():
    text = ("a (docs/method.md section 5) b\n"
            "c docs/method.md sections 1-3 and 8, d\n"
            "e docs/method.md section\n    4), f docs/method.md s. 6\n"
            "g docs/method.md sections 3 and 6\n"
            "h docs/method.md\n# section 7\n"
            "i docs/method.md and nothing else\n")
    assert cited_sections(text) == [(1, 5), (2, 1), (2, 2), (2, 3), (2, 8), (3, 4), (4, 6),
                                    (5, 3), (5, 6), (6, 7)]


def test_a_citation_of_a_missing_section_is_found():
    doc = "# Title\n\n## 1. One\n\ntext\n\n## 2. Two\n### 2.1 not a section\n"
    assert document_sections(doc) == {1, 2}
    code = '"""Uses docs/method.md section 2 and docs/method.md section 12."""\n'
    assert [n for _, n in cited_sections(code) if n not in document_sections(doc)] == [12]
