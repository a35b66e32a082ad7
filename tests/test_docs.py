"""Every fenced code block of README.md and docs/ runs as written.

- ``python`` blocks of README.md and docs/*.md run, each in a fresh interpreter, in a directory that holds
  ``runs/demo``, a tiny SGPO run made by a fixture (the name the README's quickstart gives its run).
- ``bash`` blocks (README.md, docs/ and docs/results/): every ``sgpo-*`` or ``python -m MODULE`` command is parsed
  by its module's own argument parser (``build_parser()``), so a renamed or removed option fails here. Notation:
  ``[...]`` is optional (each option in it must exist), ``a|b`` and ``{a,b}`` mean one of (the first is parsed),
  and a line with ``...`` elides arguments (only the options it names are checked). Cheap commands, those with
  ``--help`` or ``--dry-run`` and nothing elided, are run.
- A block right after a ``<!-- not run: REASON -->`` line is not run (for blocks that cannot be, e.g. a cluster).
"""

from __future__ import annotations

import importlib
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PYTHON_DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SHELL_DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
NOT_RUN = re.compile(r"<!-- not run: [^>]+-->\s*$")
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)


def fenced(paths: list[Path], lang: str) -> list[tuple[str, str]]:
    out = []
    for path in paths:
        text = path.read_text()
        for m in FENCE.finditer(text):
            if m.group(1) != lang or NOT_RUN.search(text[:m.start()].rstrip("\n").rsplit("\n", 1)[-1]):
                continue
            out.append((f"{path.relative_to(ROOT)}:{text[:m.start()].count(chr(10)) + 1}", m.group(2)))
    return out


def commands(block: str) -> list[str]:
    """The logical lines of a shell block: continuations joined, comments and shell keywords dropped."""
    joined = re.sub(r"\s*\\\n\s*", " ", block)
    out = []
    for line in joined.splitlines():
        line = re.sub(r"(^|\s)#.*$", "", line).strip()
        line = re.sub(r"^(for .*?; do|do|done)\s*", "", line).strip()
        if line.startswith(("sgpo-", "python -m ")):
            out.append(line)
    return out


def _module(cmd: list[str]) -> tuple[str, list[str]]:
    from sgpo_diff.cli import COMMANDS

    if cmd[0] == "python":
        return cmd[2], cmd[3:]
    scripts = {script: module for script, module, _ in COMMANDS}
    assert cmd[0] in scripts, f"{cmd[0]} is no console script of pyproject.toml"
    return scripts[cmd[0]], cmd[1:]


def _options(parser) -> set[str]:
    return set(parser._option_string_actions)


PYTHON_BLOCKS = fenced(PYTHON_DOCS, "python")
SHELL_COMMANDS = [(f"{where} {c.split(' --')[0][:60]}", c) for where, block in fenced(SHELL_DOCS, "bash")
                  for c in commands(block)]


def test_the_docs_have_blocks_to_check():
    assert len(PYTHON_BLOCKS) >= 6 and len(SHELL_COMMANDS) >= 30


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    from sgpo_diff import config as cfgmod
    from sgpo_diff import train as trainmod

    d = tmp_path_factory.mktemp("docs")
    cfg = cfgmod.resolve("sgpo", sets={"total_steps": 400, "num_envs": 2, "steps_per_epoch": 200, "seed": 0,
                                       "tensorboard": False, "progress_bar": False, "logdir": str(d / "runs"),
                                       "run_name": "demo"})
    trainmod.train(cfg, d / "runs" / "demo")
    return d


@pytest.mark.parametrize("where,code", PYTHON_BLOCKS, ids=[w for w, _ in PYTHON_BLOCKS])
def test_python_block_runs(where, code, workdir):
    env = {**os.environ, "MPLBACKEND": "Agg", "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
    res = subprocess.run([sys.executable, "-c", code], cwd=workdir, env=env, capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, f"{where}:\n{res.stderr[-3000:]}"


def check_command(line: str, cwd: Path) -> str | None:
    """None if ``line`` parses (and, when cheap, runs); else what is wrong."""
    module, args = _module(shlex.split(line.replace("[", " [ ").replace("]", " ] ")))
    mod = importlib.import_module(module)
    if not hasattr(mod, "build_parser"):  # a package whose command line is its __main__
        mod = importlib.import_module(module + ".__main__")
    parser = mod.build_parser()
    known = _options(parser)
    optional, main, depth = [], [], 0
    for tok in args:
        if tok in ("[", "]"):
            depth += 1 if tok == "[" else -1
            continue
        (optional if depth else main).append(tok)
    unknown = [t.split("=")[0] for t in optional + main if t.startswith("--") and t.split("=")[0] not in known]
    if unknown:
        return f"{module} has no option {', '.join(unknown)}"
    if "..." in line:
        return None
    main = [re.sub(r"^\{([^,}]+)[^}]*\}$", r"\1", t).split("|")[0] for t in main]
    try:
        parser.parse_args(main)
    except SystemExit as e:
        if e.code != 0:  # --help exits with 0
            return f"{module} does not parse {main}"
    if "--help" in main or "--dry-run" in main:
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
        res = subprocess.run([sys.executable, "-m", module, *main], cwd=cwd, env=env, capture_output=True,
                             text=True, timeout=300)
        if res.returncode != 0:
            return f"exit {res.returncode}: {res.stderr[-2000:]}"
    return None


@pytest.mark.parametrize("where,line", SHELL_COMMANDS, ids=[w for w, _ in SHELL_COMMANDS])
def test_shell_command_parses_and_cheap_ones_run(where, line, tmp_path):
    problem = check_command(line, tmp_path)
    assert problem is None, f"{where}: {problem}"


def test_the_command_check_catches_what_it_should(tmp_path, capsys):
    assert "no option --no-such" in check_command("sgpo-train --algo sgpo --no-such 1", tmp_path)
    assert "no option --nope" in check_command("python -m sgpo_diff.evaluate RUN ... [--nope]", tmp_path)
    assert "does not parse" in check_command("python -m sgpo_diff.bench everything", tmp_path)
    assert "does not parse" in check_command("sgpo-evaluate RUN --episodes ten", tmp_path)
    assert check_command("python -m sgpo_diff.bench {safeguard,envs} [--quick]", tmp_path) is None
    assert commands("a\nsgpo-train --seed 1 \\\n    --num-envs 2   # note\nfor s in 1 2; do sgpo-evaluate r\n") == [
        "sgpo-train --seed 1 --num-envs 2", "sgpo-evaluate r"]


LINK = re.compile(r"\]\(([^)\s]+)\)")


def broken_links(paths: list[Path]) -> list[str]:
    """Relative Markdown links (``[text](path#anchor)``) of ``paths`` whose file does not exist."""
    out = []
    for path in paths:
        for m in LINK.finditer(path.read_text()):
            target = m.group(1).split("#", 1)[0]
            if not target or re.match(r"[a-z]+:", target):  # an anchor in the same file, or a URL
                continue
            if not (path.parent / target).exists():
                out.append(f"{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}: {m.group(1)}")
    return out


def test_every_relative_link_leads_to_a_file(tmp_path):
    assert broken_links([ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").rglob("*.md"))]) == []
    page = tmp_path / "a.md"
    page.write_text("[ok](a.md) [anchor](#x) [url](https://example.org) [gone](missing/README.md#y)")
    assert broken_links([page]) == [f"{page}: missing/README.md#y"]
