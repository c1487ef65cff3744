"""README.md and docs/*.md hold together: every relative link resolves (to a file of the
repository, and to a heading where it names one), the README stays a short guide without commit
hashes or history, nothing refers to the unpublished MODEL.md, and the reference tables of
docs/formats.md list exactly the keys the code reads and writes."""

from __future__ import annotations

import argparse
import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCUMENTS = [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))
FORMATS = ROOT / "docs" / "formats.md"
README_MAX_LINES = 250

LINK = re.compile(r"!?\[[^\]]*\]\(\s*([^)\s]+)(?:\s+\"[^\"]*\")?\s*\)")
# 7-40 hex digits with at least one letter and one digit, standing alone: a commit hash
COMMIT = re.compile(r"(?<![0-9A-Za-z_])(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}(?![0-9A-Za-z_])")
HISTORY = re.compile(r"\bissue\s+\d+|\bbefore (?:the )?(?:review|issue)\b", re.IGNORECASE)


def prose(text: str) -> str:
    """The text without fenced code blocks and inline code spans."""
    text = re.sub(r"^```.*?^```", "", text, flags=re.MULTILINE | re.DOTALL)
    return re.sub(r"`[^`\n]*`", "", text)


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = heading.strip().lower().replace("`", "")
    return re.sub(r"\s", "-", re.sub(r"[^\w\- ]", "", text))


def anchors(path: Path) -> set[str]:
    """The anchors of a file's headings; a repeated heading gets -1, -2, ... as on GitHub."""
    found, count = set(), {}
    for line in re.sub(r"^```.*?^```", "", path.read_text(), flags=re.MULTILINE | re.DOTALL).splitlines():
        heading = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if heading:
            base = slug(heading.group(1))
            n = count.get(base, 0)
            found.add(base if n == 0 else f"{base}-{n}")
            count[base] = n + 1
    return found


def relative_links(path: Path) -> list[str]:
    return [t for t in LINK.findall(prose(path.read_text()))
            if not re.match(r"^[a-z][a-z0-9+.-]*:", t)]  # http:, https:, mailto: ...


@pytest.mark.parametrize("path", DOCUMENTS, ids=[p.name for p in DOCUMENTS])
def test_every_relative_link_resolves(path):
    broken = []
    for target in relative_links(path):
        file, _, anchor = target.partition("#")
        dest = (path.parent / file).resolve() if file else path
        if not (dest.is_file() and dest.is_relative_to(ROOT)):
            broken.append(f"{target} (no file {dest})")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(f"{target} (no heading #{anchor} in {dest.relative_to(ROOT)})")
    assert not broken, f"{path.relative_to(ROOT)}: broken links: {broken}"


def test_the_link_check_sees_links():
    readme = relative_links(ROOT / "README.md")
    assert "docs/model.md" in readme and any(t.startswith("docs/formats.md#") for t in readme)
    assert slug("Streamed references: `--excite` and `--plan`") == "streamed-references---excite-and---plan"
    assert slug("The report's journals on the full model") == "the-reports-journals-on-the-full-model"


def test_the_readme_is_a_short_guide():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines, at most {README_MAX_LINES}"


@pytest.mark.parametrize("path", DOCUMENTS, ids=[p.name for p in DOCUMENTS])
def test_no_commit_hashes_or_history(path):
    text = path.read_text()
    hashes = COMMIT.findall(text)
    assert not hashes, f"{path.relative_to(ROOT)}: commit hashes {hashes}: history belongs to git"
    history = HISTORY.findall(prose(text))
    assert not history, f"{path.relative_to(ROOT)}: history {history}: say what is, not what was"


def test_the_hash_and_history_patterns_match_what_they_mean():
    assert COMMIT.findall("measured at 9b0c72f, then 0x6072 at 1000000 and deadbeef") == ["9b0c72f"]
    assert HISTORY.findall("Before issue 14 it was slower; see issue 15") == ["Before issue", "issue 15"]


def test_nothing_refers_to_the_unpublished_model_md():
    """The specification is docs/model.md; MODEL.md is not in the repository."""
    files = [p for folder in ("ragnar_jax", "design", "hil") for p in sorted((ROOT / folder).rglob("*.py"))]
    files += sorted((ROOT / "docs").glob("*.md"))
    found = [f"{p.relative_to(ROOT)}:{k}" for p in files
             for k, line in enumerate(p.read_text().splitlines(), 1) if "MODEL.md" in line]
    assert not found, f"{len(found)} references to MODEL.md (point them at docs/model.md): {found}"


# --------------------------------------------------------------------------- formats.md tables

def documented(section: str) -> set[str]:
    """The keys (first column, in backticks) of the tables under `## section` of formats.md."""
    text = FORMATS.read_text()
    match = re.search(rf"^## {re.escape(section)}\n(.*?)(?=^## |\Z)", text, flags=re.MULTILINE | re.DOTALL)
    assert match, f"docs/formats.md has no section '## {section}'"
    return set(re.findall(r"^\|\s*`([^`]+)`\s*\|", match.group(1), flags=re.MULTILINE))


def flat_keys(data: dict) -> set[str]:
    """`key` for a top-level value, `table.key` for a key of a table (one level deep)."""
    return {f"{k}.{sub}" if isinstance(v, dict) else k
            for k, v in data.items() for sub in (v if isinstance(v, dict) else [None])}


def assert_same(section: str, actual: set[str]):
    docs = documented(section)
    wildcards = {d[:-1] for d in docs if d.endswith(".*")}
    covered = {a for a in actual if any(a.startswith(w) for w in wildcards)}
    missing = sorted(actual - docs - covered)
    invented = sorted(d for d in docs - actual if not d.endswith(".*"))
    empty = sorted(w + "*" for w in wildcards if not any(a.startswith(w) for a in actual))
    assert not (missing or invented or empty), (
        f"docs/formats.md '## {section}': undocumented {missing}; not in the code {invented + empty}")


def test_robot_parameter_keys_are_documented():
    from ragnar_jax.types import SHAPES

    assert_same("Robot parameters", {f"{s}.{k}" for s, keys in SHAPES.items() for k in keys})


def test_gains_file_keys_are_documented(params):
    from design.spec import TuneSpec
    from design.workflow import gains_file
    from ragnar_jax.controller import Gains
    from ragnar_jax.io import gains_file_to_dict

    figures = dict(worst_abs_error=0.01, mean_abs_error=0.005, spread=0.02, divergences=0,
                   peak_torque_over_limit=0.0)
    gf = gains_file(params, TuneSpec(), Gains(np.full(4, 20.0), np.full(4, 0.7), "scheduled"), figures,
                    (0.0, 0.01), "ragnar tune", ideal=figures, mismatch=figures,
                    smallest_load=np.array([0.1, 0.1, 0.1, 0.01]), exact=figures)
    assert_same("Gains files", flat_keys(gains_file_to_dict(gf)))


def test_plan_file_keys_are_documented(params):
    import ragnar_jax as rj
    from ragnar_jax import contact as ct, io, plan as pl, trajectory as tr

    pick, place = np.array([-0.13, -0.10, -0.45, 0.0]), np.array([-0.02, 0.10, -0.45, 0.0])
    plan = pl.build(tr.pick_and_place(pick, place, params=params), ct.object_at(params, pick),
                    kp={"default": [400.0, 400.0, 400.0, 4.0]}, zeta=0.7, payload=0.1)
    pf = io.PlanFile(plan, (0.0,), (0.0,), io.params_digest(params), rj.__version__, "created", "ragnar plan",
                     {k: 0.0 for k in io.PLAN_METRIC_KEYS},
                     controller=rj.controller.ControllerConfig(cutoff_hz=25.0))
    assert_same("Plan files", flat_keys(io.plan_file_to_dict(pf)))


@pytest.mark.parametrize("section,cls", [("Excitation specs", "ragnar_jax.excitation.ExcitationSpec"),
                                         ("Tune specs", "design.spec.TuneSpec"),
                                         ("Plan specs", "design.planning.PlanSpec")])
def test_spec_fields_are_documented(section, cls):
    import importlib

    module, _, name = cls.rpartition(".")
    spec = getattr(importlib.import_module(module), name)
    assert_same(section, {f.name for f in dataclasses.fields(spec)})


def test_signal_log_keys_are_documented(params, tmp_path):
    from hil.cli import provenance_meta
    from hil.loop import RUNNER_META_KEYS, SignalLog

    gains = tmp_path / "gains.toml"
    gains.write_text("")
    args = argparse.Namespace(gains=str(gains), plan=None, excite=None, params=None, virtual=True)
    provenance = provenance_meta(args, params, "the built-in robot", None, ["--gains", str(gains)])
    # the virtual plant's contact force, which `ragnar hil --plan --virtual` adds to the log
    assert '"contact_force_n"' in (ROOT / "hil" / "cli.py").read_text()
    cycles = set(SignalLog(1, 4).arrays) | {"contact_force_n"}
    meta = {f"meta_{k}" for k in (*RUNNER_META_KEYS, *provenance)}
    assert_same("Signal logs", cycles | meta)


def test_the_layout_lists_every_module():
    """docs/layout.md's table names each module of the three packages (a bare `x.py` after a
    `pkg/y.py` in the same cell is pkg/x.py)."""
    listed = set()
    for cell in re.findall(r"^\|([^|]*)\|", (ROOT / "docs" / "layout.md").read_text(), flags=re.MULTILINE):
        package = None
        for name in re.findall(r"`([\w/]+\.py)`", cell):
            package, _, base = name.rpartition("/") if "/" in name else (package, "/", name)
            listed.add(f"{package}/{base}")
    actual = {str(p.relative_to(ROOT)) for folder in ("ragnar_jax", "design", "hil")
              for p in (ROOT / folder).glob("*.py") if p.name != "__init__.py"}
    assert not actual - listed, f"docs/layout.md does not list {sorted(actual - listed)}"
    assert not listed - actual, f"docs/layout.md lists modules that do not exist: {sorted(listed - actual)}"
