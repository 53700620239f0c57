"""The README and docs/ as a user reads them: the worked example in docs/trainer.md runs as written, every relative
link (and its #anchor) resolves, and every command of the README's "What you can run" table starts."""

from __future__ import annotations

import math
import re
import runpy
import shlex
import subprocess
import sys
from pathlib import Path
from urllib.parse import unquote

import pytest
from paths import REPOSITORY

TRAINER_DOC = REPOSITORY / "docs" / "trainer.md"
PAGES = [REPOSITORY / "README.md", *sorted((REPOSITORY / "docs").rglob("*.md"))]
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)|!\[[^\]]*\]\(([^)\s]+)\)")


def worked_example() -> str:
    text = TRAINER_DOC.read_text()
    match = re.search(r"<!-- worked-example -->\n```python\n(.*?)```", text, re.DOTALL)
    assert match, "docs/trainer.md lost its worked example (the block after <!-- worked-example -->)"
    return match.group(1)


@pytest.mark.e2e
@pytest.mark.timeout(300)
def test_the_trainer_doc_worked_example_trains_through_the_host_driver(capsys):
    namespace: dict = {"__name__": "docs_example"}
    exec(compile(worked_example(), "docs/trainer.md worked example", "exec"), namespace)
    updates, loss, success_rate = capsys.readouterr().out.split()
    assert int(updates) == 3 and math.isfinite(float(loss))
    assert 0.0 <= float(success_rate) <= 1.0  # read from the env's final_info, not NaN (= not reported)


def slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: lower case, punctuation but '-' and '_' dropped, spaces to '-'."""
    text = re.sub(r"[`*]", "", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(page: Path) -> set[str]:
    headings, fence = [], False
    for line in page.read_text().splitlines():
        fence ^= line.startswith("```")
        if not fence and (match := re.match(r"#{1,6} (.+)", line)):
            headings.append(slug(match.group(1)))
    return set(headings)


def links(page: Path) -> list[str]:
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.DOTALL)  # code blocks hold no links
    return [a or b for a, b in LINK.findall(text)]


@pytest.mark.timeout(60)
def test_every_relative_link_and_anchor_in_the_readme_and_docs_resolves():
    broken = []
    for page in PAGES:
        for target in links(page):
            if re.match(r"[a-z]+:", target):  # https:, mailto:: not checked offline
                continue
            path, _, anchor = unquote(target).partition("#")
            resolved = (page.parent / path).resolve() if path else page
            if not resolved.exists():
                broken.append(f"{page.relative_to(REPOSITORY)}: {target} (no such file)")
            elif anchor and resolved.suffix == ".md" and anchor not in anchors(resolved):
                broken.append(f"{page.relative_to(REPOSITORY)}: {target} (no such heading)")
    assert not broken, "\n".join(broken)
    assert all(
        page.relative_to(REPOSITORY).as_posix() in linked_from_readme()
        for page in PAGES[1:]
        if page.parent.name == "docs"
    ), "a page of docs/ the README does not link"


def linked_from_readme() -> set[str]:
    readme = REPOSITORY / "README.md"
    return {
        (readme.parent / unquote(t).partition("#")[0]).resolve().relative_to(REPOSITORY).as_posix()
        for t in links(readme)
        if not re.match(r"[a-z]+:", t)
    }


def readme_commands() -> list[str]:
    """The commands of the README's "What you can run" table (its first column)."""
    text = (REPOSITORY / "README.md").read_text()
    table = text.split("## What you can run", 1)[1].split("\n\n", 2)[1]
    return [row.split("|")[1].strip().strip("`") for row in table.splitlines()[2:]]


@pytest.mark.e2e
@pytest.mark.timeout(300)
def test_every_command_the_readme_lists_starts_and_prints_its_help(capsys, monkeypatch):
    """`python -m module --help` runs in this process (`runpy`, as `python -m` runs it: the module as __main__),
    which saves a JAX import per command; a script (`python path.py`) runs in a subprocess, from the root."""
    commands = readme_commands()
    assert len(commands) >= 8 and all(c.startswith("python ") for c in commands), commands
    monkeypatch.chdir(REPOSITORY)
    scripts = {
        command: subprocess.Popen(
            [sys.executable, shlex.split(command)[1], "--help"],
            cwd=REPOSITORY,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for command in commands
        if shlex.split(command)[1] != "-m"
    }
    failed = []
    for command in commands:
        if command in scripts:
            continue
        module = shlex.split(command)[2]
        monkeypatch.setattr(sys, "argv", [module, "--help"])
        code = 0
        try:
            runpy.run_module(module, run_name="__main__", alter_sys=True)
        except SystemExit as exit:
            code = exit.code or 0
        except Exception as error:  # noqa: BLE001 (named in the failure, with the others)
            code = f"{type(error).__name__}: {error}"
        output = capsys.readouterr()
        output = output.out + output.err
        if code != 0 or "usage" not in output.lower():
            failed.append(f"{command}: exit {code}\n{output[-1500:]}")
    for command, process in scripts.items():
        output, _ = process.communicate(timeout=240)
        if process.returncode != 0 or "usage" not in output.lower():
            failed.append(f"{command}: exit {process.returncode}\n{output[-1500:]}")
    assert not failed, "\n".join(failed)
