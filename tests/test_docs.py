"""The documentation against the code: the README's results block is what summarize.py renders from
results/cpu.json, every command in the README's code blocks names a script (or make target) that
exists and flags that script's --help lists, every relative link in README.md and docs/ resolves,
docs/files.md names every source file, and the study's rendered tables list A in ascending order."""
import json
import re
import shlex
import subprocess
import sys
from functools import lru_cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def test_the_readme_results_block_is_the_rendering_of_results_cpu_json():
    out = subprocess.run([sys.executable, str(ROOT / "summarize.py"), "--check"], cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr


def code_block_commands(path: Path) -> list[list[str]]:
    """The commands in a markdown file's ``` blocks (comments dropped), as argument lists."""
    commands, inside = [], False
    for line in path.read_text().splitlines():
        if line.startswith("```"):
            inside = not inside
            continue
        if inside:
            text = line.split("  #")[0].split(" # ")[0].strip()
            if text and not text.startswith("#"):
                try:
                    commands.append(shlex.split(text))
                except ValueError:
                    continue
    return commands


@lru_cache(maxsize=None)
def help_text(script: str) -> str:
    argv = [sys.executable, "-m", script] if script.startswith("common.") else [sys.executable, str(ROOT / script)]
    out = subprocess.run(argv + ["--help"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, (script, out.stderr[-1000:])
    return out.stdout


def test_every_readme_command_exists_with_the_flags_it_names():
    makefile = (ROOT / "Makefile").read_text()
    checked = 0
    for argv in code_block_commands(ROOT / "README.md"):
        if argv[0] == "make":
            for target in [a for a in argv[1:] if "=" not in a]:
                assert re.search(rf"^{re.escape(target)}:", makefile, re.M), f"make {target}: no such target"
            checked += 1
            continue
        script = next((a for a in argv if a.endswith(".py")), None)
        if argv[0:2] == [".venv/bin/python", "-m"] or argv[0:2] == ["python", "-m"]:
            script = argv[2]
        if script is None:
            continue  # not a command (a directory listing, a diagram)
        if not script.startswith("common."):
            assert (ROOT / script).is_file(), f"{script} named in README.md does not exist"
        text = help_text(script)
        for flag in [a for a in argv[argv.index(script) + 1:] if a.startswith("--")]:  # the script's own flags
            assert flag in text, f"README.md: {script} has no flag {flag} in its --help"
        checked += 1
    assert checked >= 10  # the README's commands were found at all


LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(doc):
    for target in LINK.findall(doc.read_text()):
        if "://" in target or target.startswith("mailto:"):
            continue
        assert (doc.parent / target).exists(), f"{doc.relative_to(ROOT)} links to {target}, which does not exist"


def test_the_readme_stays_short():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 250


STAGE_LINE_BUDGET = 600  # what a reader follows in one sitting (CleanRL's one-file algorithms: 300-500 lines)


def test_every_stage_stays_within_its_line_budget():
    """Each top-level script (the five stages, reproduce, summarize, study) within STAGE_LINE_BUDGET lines."""
    over = {p.name: n for p in sorted(ROOT.glob("*.py")) if (n := len(p.read_text().splitlines())) > STAGE_LINE_BUDGET}
    assert not over, f"over {STAGE_LINE_BUDGET} lines: {over}"


def test_train_student_reaches_the_published_methods_through_one_seam():
    """train_student.py reads as the paper's method: the Table IV rows' training (common/published.py) comes in
    through PublishedMethod alone, and none of their parts (common/saliency.py's mixing and maps) is imported."""
    import ast
    tree = ast.parse((ROOT / "train_student.py").read_text())
    imported = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            imported.setdefault(node.module, set()).update(a.name for a in node.names)
        elif isinstance(node, ast.Import):
            for a in node.names:
                imported.setdefault(a.name, set())
    assert imported.get("common.published") == {"PublishedMethod"}, imported.get("common.published")
    assert "common.saliency" not in imported and not {"published", "saliency"} & imported.get("common", set())


def test_the_file_by_file_map_names_every_source_file():
    """docs/files.md says it describes the repository file by file: every script, every common/ module and
    every deploy/ file has its line there (a module added without one fails here)."""
    listed = {line.split()[0] for line in (ROOT / "docs" / "files.md").read_text().splitlines() if line.strip()}
    sources = [*ROOT.glob("*.py"), *(ROOT / "common").glob("*.py"),
               *(p for p in (ROOT / "deploy").iterdir() if p.is_file())]
    missing = [str(p.relative_to(ROOT)) for p in sources
               if p.name != "__init__.py" and str(p.relative_to(ROOT)) not in listed]
    assert not missing, f"docs/files.md has no line for {missing}"


def test_the_study_tables_list_a_in_ascending_order():
    """results/study.json keeps its points under string keys, which sort 1, 16, 4, 64: both renderings
    list A in ascending numeric order (on the committed summary, where the wrong order showed)."""
    from summarize import render_study_block, render_study_doc_block
    summary = json.loads((ROOT / "results" / "study.json").read_text())
    ascending = sorted(summary["table"]["appearances"])
    for text in (render_study_block(summary, ([], [])), render_study_doc_block(summary, ([], []))):
        rows = [int(line.split("|")[1]) for line in text.splitlines() if re.match(r"\| \d+ \|", line)]
        tables = [rows[i:i + len(ascending)] for i in range(0, len(rows), len(ascending))]
        assert tables and all(t == ascending for t in tables), rows
