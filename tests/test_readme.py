"""The code blocks of README.md and docs/*.md are real: every ```python block runs, every
`ragnar ...` line of a ```sh block parses with the command's own parser, every `make` line
names a Makefile target, every ```toml block loads with its format's loader, and the README's
demo commands are the Makefile's demo recipe, verbatim."""

from __future__ import annotations

import re
import shlex
import tomllib
from pathlib import Path
from typing import NamedTuple

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCUMENTS = [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))
DEMO_MARKER = "<!-- demo:"


class Block(NamedTuple):
    path: Path
    line: int  # 1-based line of the opening fence
    lang: str  # the info string's first word
    tags: tuple  # the info string's other words ("no-run", a format name)
    text: str

    @property
    def where(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"


def fenced_blocks(path: Path) -> list[Block]:
    """Every ``` fenced block of a Markdown file; an unclosed fence is an error."""
    blocks, lines = [], path.read_text().splitlines()
    k = 0
    while k < len(lines):
        opening = re.match(r"^```\s*(\S*)\s*(.*)$", lines[k])
        if opening is None:
            k += 1
            continue
        end = next((j for j in range(k + 1, len(lines)) if lines[j].startswith("```")), None)
        assert end is not None, f"{path.relative_to(ROOT)}:{k + 1}: a ``` block is never closed"
        blocks.append(Block(path, k + 1, opening.group(1), tuple(opening.group(2).split()),
                            "\n".join(lines[k + 1:end]) + "\n"))
        k = end + 1
    return blocks


BLOCKS = [b for path in DOCUMENTS for b in fenced_blocks(path)]


def _blocks(lang: str) -> list[Block]:
    return [b for b in BLOCKS if b.lang == lang]


def command_lines(text: str) -> list[str]:
    """The shell lines of a block, continuation lines joined, comments and blanks left out."""
    joined, pending = [], ""
    for raw in text.splitlines():
        line = raw.strip()
        if line.endswith("\\"):
            pending += line[:-1].rstrip() + " "
            continue
        line, pending = pending + line, ""
        if line and not line.startswith("#"):
            joined.append(line)
    return joined


def makefile_targets() -> set[str]:
    text = (ROOT / "Makefile").read_text()
    return set(re.findall(r"^([A-Za-z0-9_.-]+)\s*:(?!=)", text, flags=re.MULTILINE))


def recipe(target: str) -> list[str]:
    """The recipe lines of a Makefile target, continuations joined, `$(BIN)/` stripped."""
    lines = (ROOT / "Makefile").read_text().splitlines()
    start = next(k for k, line in enumerate(lines) if re.match(rf"^{re.escape(target)}\s*:(?!=)", line))
    body = []
    for line in lines[start + 1:]:
        if not line.startswith("\t"):
            break
        body.append(line[1:])
    return [line.lstrip("@-").replace("$(BIN)/", "") for line in command_lines("\n".join(body))]


# --------------------------------------------------------------------------- python

PYTHON = [b for b in _blocks("python") if "no-run" not in b.tags]


def test_the_readme_has_a_python_example_and_commands():
    readme = [b for b in BLOCKS if b.path.name == "README.md"]
    assert any(b.lang == "python" for b in readme), "README.md has no ```python block"
    assert any(b.lang == "sh" for b in readme), "README.md has no ```sh block"


@pytest.mark.parametrize("block", PYTHON, ids=[b.where for b in PYTHON])
def test_python_block_runs(block, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # whatever a snippet writes stays out of the checkout
    namespace = {"__name__": "__doc_snippet__"}
    exec(compile(block.text, block.where, "exec"), namespace)  # noqa: S102
    assert len(namespace) > 2, f"{block.where}: the block defined nothing"


# --------------------------------------------------------------------------- shell

SHELL = [(b, line) for b in _blocks("sh") for line in command_lines(b.text)]
RAGNAR = [(b, line) for b, line in SHELL if line.split()[0] == "ragnar"]
MAKE = [(b, line) for b, line in SHELL if line.split()[0] == "make"]


def parse_ragnar(line: str):
    """Parse a `ragnar ...` line with the parser that `ragnar` would use (nothing is run):
    argparse's SystemExit for a usage error, or None for --help / --version."""
    from design.cli import build_parser as ragnar_parser
    from hil.cli import build_parser as hil_parser

    argv = shlex.split(line, comments=True)[1:]
    try:
        if argv and argv[0] == "hil":
            return hil_parser().parse_args(argv[1:])
        return ragnar_parser().parse_args(argv)
    except SystemExit as exc:
        if exc.code not in (0, None):
            raise
        return None


@pytest.mark.parametrize("block,line", RAGNAR, ids=[f"{b.where} {line}" for b, line in RAGNAR])
def test_ragnar_command_parses(block, line, capsys):
    try:
        parse_ragnar(line)
    except SystemExit:
        pytest.fail(f"{block.where}: `{line}` does not parse: {capsys.readouterr().err.strip()}")


def test_parse_ragnar_refuses_an_unknown_flag(capsys):
    with pytest.raises(SystemExit):
        parse_ragnar("ragnar tune --no-such-flag 1")
    with pytest.raises(SystemExit):
        parse_ragnar("ragnar hil --gains g.toml --no-such-flag")
    capsys.readouterr()


@pytest.mark.parametrize("block,line", MAKE, ids=[f"{b.where} {line}" for b, line in MAKE])
def test_make_target_exists(block, line):
    targets = shlex.split(line)[1:]
    assert targets, f"{block.where}: a bare `make` line; name the target"
    missing = sorted(set(targets) - makefile_targets())
    assert not missing, f"{block.where}: `{line}`: no Makefile target {missing}"


def test_benchmark_scripts_named_in_shell_blocks_exist():
    for block, line in SHELL:
        words = shlex.split(line, comments=True)
        if words[0].startswith("python") and len(words) > 1 and words[1].endswith(".py"):
            assert (ROOT / words[1]).is_file(), f"{block.where}: `{line}`: no file {words[1]}"


def test_the_readme_demo_commands_are_the_makefile_recipe():
    lines = (ROOT / "README.md").read_text().splitlines()
    marker = next((k + 1 for k, line in enumerate(lines) if line.startswith(DEMO_MARKER)), None)
    assert marker is not None, f"README.md has no {DEMO_MARKER} ... --> line before the demo's commands"
    block = next((b for b in fenced_blocks(ROOT / "README.md") if b.lang == "sh" and b.line > marker), None)
    assert block is not None, "README.md has no ```sh block after its demo marker"
    expected = recipe("demo")
    assert expected, "the Makefile's demo target has no recipe"
    assert command_lines(block.text) == expected, (
        f"{block.where}: the README's demo commands differ from the Makefile's demo recipe "
        f"(with $(BIN)/ stripped):\n  README:   {command_lines(block.text)}\n  Makefile: {expected}")


# --------------------------------------------------------------------------- toml

def _load_params(path):
    from ragnar_jax.io import load_params

    return load_params(path)


def _load_tune_spec(path):
    from design.spec import load_spec

    return load_spec(path)


def _load_plan_spec(path):
    from design.plan_workflow import load_spec

    return load_spec(path)


def _load_excitation(path):
    from ragnar_jax.io import load_excitation

    return load_excitation(path)


LOADERS = {"params": _load_params, "tune-spec": _load_tune_spec, "plan-spec": _load_plan_spec,
           "excite": _load_excitation}
TOML = _blocks("toml")


@pytest.mark.parametrize("block", TOML, ids=[b.where for b in TOML])
def test_toml_block_loads(block, tmp_path):
    data = tomllib.loads(block.text)
    kinds = [t for t in block.tags if t in LOADERS]
    if "schema" in data:  # a file format: say which, so its loader checks the block
        assert kinds, (f"{block.where}: a block with schema {data['schema']!r} must name its format "
                       f"after ```toml (one of {sorted(LOADERS)})")
    for kind in kinds:
        path = tmp_path / "block.toml"
        path.write_text(block.text)
        LOADERS[kind](path)
