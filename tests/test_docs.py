"""The documented commands run: README.md, docs/sources.md, docs/training.md and docs/cluster.md cannot drift
from the CLI. The run blocks of all pages run as a reader runs them: one page after another, in reading
order, in one fresh folder (no configs/ copied in), each block after the ones before it.

Convention (docs/sources.md, "How the commands here are checked"): every fenced `sh` or `python`
block is preceded by a marker comment, invisible on GitHub,

    <!-- docs-test: run -->                         executed by this test, in order, in one folder
    <!-- docs-test: not run: <the reason> -->       shown only (real datasets, weights, a GPU, a scheduler)

Run blocks use concrete relative paths (no placeholders) and only the toolkit's own commands; a
trailing `# writes PATH, PATH` comment is checked after the command (globs allowed). Every `hope-*`
command of every block, run or not, is also checked against its `--help`: the subcommand exists
and each `--option` it uses is one of that subcommand's options.
"""
from __future__ import annotations

import glob
import importlib
import re
import shlex
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = ["README.md", "docs/sources.md", "docs/training.md", "docs/cluster.md"]  # reading order
MARKER = re.compile(r"^<!--\s*docs-test:\s*(run|not run:\s*(?P<why>\S.*?))\s*-->$")
CHECKED_LANGS = {"sh", "bash", "shell", "console", "python"}
# Documented options that wait on another part of this round's work: name -> who wires it.
AWAITING: dict[tuple, str] = {}  # (program, subcommand, option) a documented command may use before it exists


@dataclass
class Block:
    page: str
    line: int
    lang: str
    text: str
    run: bool
    why: str | None


def blocks(page: str) -> list[Block]:
    lines = (ROOT / page).read_text().splitlines()
    out, i = [], 0
    while i < len(lines):
        m = re.match(r"^```(\w*)\s*$", lines[i])
        if not m:
            i += 1
            continue
        lang, start = m.group(1), i
        j = i + 1
        while not lines[j].startswith("```"):
            j += 1
        k = start - 1
        while k >= 0 and not lines[k].strip():
            k -= 1
        marker = MARKER.match(lines[k].strip()) if k >= 0 else None
        out.append(Block(page, start + 1, lang, "\n".join(lines[start + 1:j]), bool(marker and marker.group(1) == "run"),
                         marker.group("why") if marker and marker.group(1) != "run" else None))
        if lang in CHECKED_LANGS and marker is None:
            raise AssertionError(f"{page}:{start + 1}: a ```{lang} block without a <!-- docs-test: ... --> marker")
        i = j + 1
    return out


def commands(block: Block) -> list[tuple[list[str], list[str]]]:
    """(argv, paths the trailing '# writes ...' comment promises) per command line (backslash continuations joined)."""
    text = re.sub(r"\\\n\s*", " ", block.text)
    out = []
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        code, _, comment = line.partition(" #")
        writes = []
        m = re.search(r"\bwrites\s+(.+)$", comment)
        if m:
            writes = [w.strip().strip("`") for w in m.group(1).split(",") if w.strip()]
        out.append((shlex.split(code), writes))
    return out


def entry_points() -> dict[str, str]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]


def click_command(program: str, argv: list[str]):
    """(the click command that argv reaches, the subcommand name or None)."""
    import typer

    module = importlib.import_module(entry_points()[program].split(":")[0])
    cmd = typer.main.get_command(module.app)
    sub = None
    if hasattr(cmd, "commands") and argv and argv[0] in cmd.commands:
        sub = argv[0]
        cmd = cmd.commands[sub]
    return cmd, sub


def unknown_options(program: str, argv: list[str]) -> list[str]:
    cmd, sub = click_command(program, argv)
    if hasattr(cmd, "commands"):
        return [f"subcommand {argv[0] if argv else '(none)'} of {program}"]
    known = {o for p in cmd.params for o in (*p.opts, *p.secondary_opts)} | {"--help"}
    if program == "hope-synth":  # options after the common ones go to the source's writer, checked by hope-synth itself
        return []
    return [a.split("=", 1)[0] for a in argv if a.startswith("--") and a.split("=", 1)[0] not in known]


def every_block():
    return [b for page in PAGES for b in blocks(page)]


def test_every_shell_block_is_marked_and_every_documented_option_exists():
    """Structural: run or not, each hope-* command's subcommand and options are the CLI's own."""
    problems = []
    for b in every_block():
        if b.lang == "python" or b.lang not in CHECKED_LANGS:
            continue
        if not b.run and not b.why:
            problems.append(f"{b.page}:{b.line}: 'not run' without a reason")
        for argv, _ in commands(b):
            if not argv or argv[0] not in entry_points():
                if b.run:
                    problems.append(f"{b.page}:{b.line}: run block calls {argv[:1]}, not a toolkit command")
                continue
            for opt in unknown_options(argv[0], argv[1:]):
                if (argv[0], argv[1] if len(argv) > 1 else None, opt) in AWAITING:
                    continue
                problems.append(f"{b.page}:{b.line}: `{' '.join(argv[:2])}` has no option {opt}")
    assert not problems, "\n".join(problems)


def run_argv(argv: list[str]) -> None:
    """Run one documented command in this process, as its console script would; fail on a non-zero exit."""
    module_name, func = entry_points()[argv[0]].split(":")
    main = getattr(importlib.import_module(module_name), func)
    old = sys.argv
    sys.argv = list(argv)
    try:
        main()
    except SystemExit as e:
        if e.code not in (0, None):
            raise AssertionError(f"`{shlex.join(argv)}` exited with {e.code}") from None
    finally:
        sys.argv = old


def run_page(page: str, tmp_path: Path, monkeypatch) -> list[str]:
    """Every run block of a page, in order, in the folder tmp_path (which may hold what earlier pages wrote);
    returns the awaited commands that were skipped."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HOPE_PROGRESS", "off")
    skipped = []
    namespace: dict = {}
    for b in blocks(page):
        if not b.run:
            continue
        if b.lang == "python":
            exec(compile(b.text, f"{page}:{b.line}", "exec"), namespace)  # noqa: S102 - our own documentation
            continue
        for argv, writes in commands(b):
            if argv[0] == "export":
                key, _, value = argv[1].partition("=")
                monkeypatch.setenv(key, value)
                continue
            awaited = [AWAITING[(argv[0], argv[1], o)] for o in unknown_options(argv[0], argv[1:])
                       if (argv[0], argv[1] if len(argv) > 1 else None, o) in AWAITING]
            if awaited:
                skipped.append(f"{page}:{b.line}: `{shlex.join(argv)}` waits on: {awaited[0]}")
                continue
            run_argv(argv)
            for w in writes:
                assert glob.glob(w), f"{page}:{b.line}: `{shlex.join(argv)}` should write {w}; it did not"
    return skipped


def test_documented_commands_run_in_order_as_a_reader_runs_them(tmp_path, monkeypatch):
    """A fresh folder, then every page's run blocks in reading order: no block may depend on a file the
    reader does not have (configs/ included) or overwrite what an earlier block made."""
    assert not (tmp_path / "configs").exists()
    skipped = []
    for page in PAGES:
        skipped += run_page(page, tmp_path, monkeypatch)
    if skipped:
        pytest.xfail("; ".join(skipped))


def test_marker_parser_on_a_page_written_here(tmp_path):
    """The convention itself: markers bind to the next block, writes comments and continuations parse."""
    text = ("intro\n\n<!-- docs-test: run -->\n```sh\nhope-convert validate stores/x   # writes stores/x/a.json, b\n"
            "hope-synth mow raw \\\n    --sequences 2\n```\n\n<!-- docs-test: not run: needs a GPU -->\n```sh\n"
            "hope-train configs/paper.yaml\n```\n\n```\nplain text, not checked\n```\n")
    (tmp_path / "page.md").write_text(text)
    old = ROOT
    try:
        globals()["ROOT"] = tmp_path
        got = blocks("page.md")
    finally:
        globals()["ROOT"] = old
    assert [(b.lang, b.run, b.why) for b in got] == [("sh", True, None), ("sh", False, "needs a GPU"), ("", False, None)]
    assert commands(got[0]) == [(["hope-convert", "validate", "stores/x"], ["stores/x/a.json", "b"]),
                                (["hope-synth", "mow", "raw", "--sequences", "2"], [])]
    (tmp_path / "bad.md").write_text("```sh\nhope-convert info x\n```\n")
    globals()["ROOT"] = tmp_path
    try:
        with pytest.raises(AssertionError, match="bad.md:1: a ```sh block without a <!-- docs-test"):
            blocks("bad.md")
    finally:
        globals()["ROOT"] = old
