"""Rules of the project as a whole: the files speak of the product, not of how it was made, and the env package
stands alone."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HISTORY = re.compile(r"\bsessions?\b|\bissue \d+|\(issue\b|closing notes?|work items?|\bengineers?\b", re.I)
ALLOWED = re.compile(r"session_s|session_steps|t_session")  # names of the training loop's timers


def tracked_files() -> list[Path]:
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True)
    if out.returncode != 0:  # not a git checkout: every text file of the tree
        return [p for p in ROOT.rglob("*") if p.is_file() and ".venv" not in p.parts and ".git" not in p.parts]
    return [ROOT / f for f in out.stdout.split("\n") if f]


def test_no_file_narrates_the_making_of_the_project():
    """README, docs, code, tests, notebooks and committed results speak of the product only (CHANGELOG.md says
    what changed for a user, in release terms)."""
    hits = []
    for path in tracked_files():
        if path.name == "CHANGELOG.md" or path.suffix in (".png", ".pdf", ".npz", ".gif", ".mp4") or path == Path(__file__):
            continue
        try:
            text = path.read_text()
        except (UnicodeDecodeError, FileNotFoundError):
            continue
        for i, line in enumerate(text.splitlines(), 1):
            if HISTORY.search(ALLOWED.sub("", line)):
                hits.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()[:100]}")
    assert not hits, "\n".join(hits)


def test_import_envs_bullet_loads_neither_torch_nor_sgpo_diff():
    code = "import sys, envs_bullet; print('torch' in sys.modules, any(m.startswith('sgpo_diff') for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False False", out


def test_the_readme_layout_names_every_module():
    """The module map in the README matches the tree: every module of sgpo_diff/ and envs_bullet/ is named."""
    layout = (ROOT / "README.md").read_text().split("## Layout", 1)[1]
    missing = []
    for pkg in ("sgpo_diff", "envs_bullet"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            if path.name in ("__init__.py", "__main__.py") and path.parent.name in (pkg, "robots", "doggo"):
                continue
            name = path.name if path.name not in ("__init__.py", "__main__.py") else path.parent.name + "/"
            if name not in layout:
                missing.append(str(path.relative_to(ROOT)))
    assert not missing, missing


def test_no_ratio_is_attributed_to_the_paper():
    """The paper states no CV ratio between SGPO and CPO; a ratio the project aims at is "our target"."""
    docs = [ROOT / "README.md", *(ROOT / "docs").rglob("*.md")]
    found = [f"{p.relative_to(ROOT)}: {m.group(0)}" for p in docs
             for m in re.finditer(r"(?:the paper'?s?|paper:)[^.\n]{0,40}?\b\d+(?:\.\d+)?x\b", p.read_text(), re.I)]
    assert not found, found


def test_the_readme_install_takes_torch_from_the_cpu_wheel_index_and_gives_the_size():
    install = (ROOT / "README.md").read_text().split("## Install", 1)[1].split("\n## ", 1)[0]
    assert "pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu" in install
    assert re.search(r"\d+(\.\d+)? GB", install)
