"""Every command fails in one line: usage errors (exit 2), HopeError (exit 1), escaped OSErrors and bugs
(exit 1) -- never a traceback, and without click installed. Config files and overrides are type-checked."""
from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path

import pytest
import typer

from hope_data.cli_runner import run_app
from hope_data.errors import HopeError

REPO = Path(__file__).resolve().parents[2]
ENTRY_POINTS = {  # program name -> module with `app` and `main(argv)`
    "hope-convert": "converters.cli",
    "hope-synth": "converters.synthesize",
    "hope-train": "hope_model.train",
    "hope-eval": "hope_model.evaluate",
    "hope-predict": "hope_model.predict",
    "hope-features": "hope_model.backbone",
    "python -m hope_apps.demo": "hope_apps.demo",
}


@pytest.fixture(autouse=True)
def no_click(monkeypatch):
    """typer 0.29 no longer installs click: any `import click` on these paths must fail the test."""
    monkeypatch.setitem(sys.modules, "click", None)


def _commands() -> list[tuple[str, list[str], bool]]:
    """(program, subcommand path, has a required parameter) for every command and subcommand."""
    out = []
    for prog, module in ENTRY_POINTS.items():
        command = typer.main.get_command(importlib.import_module(module).app)
        subs = getattr(command, "commands", None)
        if subs:
            out += [(prog, [name], any(p.required for p in sub.params)) for name, sub in sorted(subs.items())]
            out.append((prog, [], True))  # the group itself needs a command
        else:
            out.append((prog, [], any(p.required for p in command.params)))
    return out


COMMANDS = _commands()


def _run(prog: str, argv: list[str], capsys, *, with_stdout: bool = False) -> tuple[int, list[str]]:
    """Exit code and stderr lines (stdout's too, after them, if asked) of `prog argv` run in this process."""
    main = importlib.import_module(ENTRY_POINTS[prog]).main
    with pytest.raises(SystemExit) as exc:
        main(argv)
    captured = capsys.readouterr()
    return exc.value.code, (captured.err + (captured.out if with_stdout else "")).strip().splitlines()


def test_every_entry_point_and_subcommand_is_covered():
    names = {(p, tuple(s)) for p, s, _ in COMMANDS}
    assert {("hope-convert", ("pack",)), ("hope-convert", ("validate",)), ("hope-convert", ("arctic",)),
            ("hope-features", ("extract",)), ("hope-train", ()), ("python -m hope_apps.demo", ())} <= names
    assert {p for p, _, _ in COMMANDS} == set(ENTRY_POINTS)


def test_every_source_command_is_checked_for_usage_errors():
    """The mistyped-option and missing-argument tests run on every registered `hope-convert SOURCE`, which needs
    RAW and OUT (so its missing-argument case is not skipped)."""
    from converters.registry import sources

    required = {sub[0]: needs for prog, sub, needs in COMMANDS if prog == "hope-convert" and sub}
    assert {entry.name: required.get(entry.name) for entry in sources()} == {entry.name: True for entry in sources()}


# the run options every source shares, as --help lists them after the source's own (converters.options.RUN_OPTIONS)
RUN_FLAGS = ["--workers", "--limit", "--resume", "--overwrite", "--part", "--strict", "--format"]


@pytest.mark.parametrize("name", __import__("converters.registry", fromlist=["NAMES"]).NAMES)
def test_every_source_command_has_the_shared_run_options_once(name):
    """A SOURCE command is made by converters.options.source_command from the source's own options: the run options
    are the ones declared there (the same typer options), each once, last; no source declares one of its own."""
    import inspect

    from converters import options
    from converters.cli import app
    from converters.registry import source

    command = source(name).convert.command
    assert callable(getattr(command, "build", None)), f"{name}: command is not made by source_command"
    assert set(options.RUN_OPTIONS).isdisjoint(inspect.signature(command.build).parameters)
    parameters = inspect.signature(command).parameters
    for key, (kind, default) in options.RUN_OPTIONS.items():
        assert parameters[key].annotation is kind and parameters[key].default == default, key
    params = typer.main.get_command(app).commands[name].params
    flags = [flag for p in params for flag in (*p.opts, *p.secondary_opts)]
    assert [flag for flag in flags if flag in RUN_FLAGS] == RUN_FLAGS
    assert [p.name for p in params[-len(RUN_FLAGS):]] == list(options.RUN_OPTIONS)


@pytest.mark.attack("mistyped option (--no-such-option) on every command and subcommand",
                    "one line 'error: CMD: No such option: --no-such-option (see 'CMD --help')', exit 2, no traceback")
@pytest.mark.parametrize("prog, sub, _required", COMMANDS, ids=[" ".join([p, *s]) for p, s, _ in COMMANDS])
def test_mistyped_option_is_one_line(prog, sub, _required, capsys, tmp_path):
    cmd = " ".join([prog, *sub])
    if prog == "hope-synth":  # options after SOURCE OUT go to the writer, which names the flags it knows
        code, lines = _run(prog, ["pvdb", str(tmp_path / "raw"), "--no-such-option"], capsys)
        assert code == 1 and len(lines) == 1
        assert lines[0].startswith("error: hope-synth: option '--no-such-option' is not a flag of the")
        return
    code, lines = _run(prog, [*sub, "--no-such-option"], capsys)
    assert code == 2
    assert lines == [f"error: {cmd}: No such option: --no-such-option (see '{cmd} --help')"]


@pytest.mark.attack("required argument left out, on every command and subcommand that has one",
                    "one line 'error: CMD: Missing argument ...' (or the group's help), exit 2, no traceback")
@pytest.mark.parametrize("prog, sub, required", COMMANDS, ids=[" ".join([p, *s]) for p, s, _ in COMMANDS])
def test_missing_argument_is_one_line(prog, sub, required, capsys):
    if not required:
        pytest.skip("takes no required argument")
    cmd = " ".join([prog, *sub])
    code, lines = _run(prog, sub, capsys, with_stdout=True)
    assert code == 2 and lines and not any("Traceback" in line for line in lines)
    if prog == "hope-convert" and not sub:  # a bare group shows its help (no_args_is_help)
        assert any(line.lstrip("│ ").startswith("Usage: hope-convert") for line in lines)
        return
    assert len(lines) == 1 and lines[0].startswith(f"error: {cmd}: Missing ")
    assert lines[0].endswith(f"(see '{cmd} --help')")


@pytest.mark.attack("input a command cannot use (missing store, checkpoint, config, video; unknown source/size)",
                    "one line 'error: <file or field>: <why>', exit 1")
@pytest.mark.parametrize("prog, argv, message", [
    ("hope-convert", ["pack", "{tmp}/nope"], "error: {tmp}/nope: "),
    ("hope-convert", ["info", "{tmp}/nope"], "error: {tmp}/nope: "),
    ("hope-synth", ["nosuchsource", "{tmp}/raw"], "error: hope-synth: field 'SOURCE' is 'nosuchsource'"),
    ("hope-train", ["{tmp}/nope.yaml"], "error: {tmp}/nope.yaml: config file not found"),
    ("hope-eval", ["{tmp}/nope.pt", "{tmp}/store"], "error: {tmp}/nope.pt"),
    ("hope-predict", ["{tmp}/v.mp4", "--estimates", "{tmp}/e.npz", "--checkpoint", "{tmp}/c.pt"], "error: {tmp}/"),
    ("hope-features", ["extract", "{tmp}/store", "--weights", "{tmp}/w"], "error: {tmp}/store"),
    ("python -m hope_apps.demo", ["--size", "huge", "--out", "{tmp}/demo"], "error: --size: expected one of"),
])
def test_hope_error_is_one_line_exit_1(prog, argv, message, capsys, tmp_path):
    code, lines = _run(prog, [a.format(tmp=tmp_path) for a in argv], capsys)
    assert code == 1 and len(lines) == 1, lines
    assert lines[0].startswith(message.format(tmp=tmp_path)), lines[0]


def _tiny_app(exc: BaseException) -> typer.Typer:
    app = typer.Typer(add_completion=False)

    @app.command()
    def cli(path: str) -> None:
        raise exc

    return app


@pytest.mark.attack("disk full / permission denied escaping a command as OSError, and a bug (any other exception)",
                    "one line 'error: <file>: <reason>' / 'error: unexpected <Type>: ...', exit 1; "
                    "HOPE_TRACEBACK=1 re-raises")
def test_escaped_oserror_and_bugs_are_one_line(capsys, monkeypatch):
    with pytest.raises(SystemExit) as exc:
        run_app(_tiny_app(OSError(28, "No space left on device", "/data/out/frames.zarr")), ["x"], prog_name="t")
    assert exc.value.code == 1
    assert capsys.readouterr().err == "error: /data/out/frames.zarr: No space left on device\n"
    with pytest.raises(SystemExit) as exc:
        run_app(_tiny_app(ZeroDivisionError("division by zero")), ["x"], prog_name="t")
    err = capsys.readouterr().err
    assert exc.value.code == 1 and err.count("\n") == 1
    assert err.startswith("error: unexpected ZeroDivisionError: division by zero (a bug in HOPE; rerun with HOPE_TRACEBACK=1")
    monkeypatch.setenv("HOPE_TRACEBACK", "1")
    with pytest.raises(ZeroDivisionError):
        run_app(_tiny_app(ZeroDivisionError("division by zero")), ["x"], prog_name="t")
    with pytest.raises(SystemExit) as exc:  # and a HopeError stays the user's one line, exit 1
        run_app(_tiny_app(HopeError("a.npz: field 'x' missing")), ["x"], prog_name="t")
    assert exc.value.code == 1 and capsys.readouterr().err == "error: a.npz: field 'x' missing\n"


@pytest.mark.attack("`hope-convert SUB --no-such-option` run as a program, with click not importable",
                    "one line on stderr, exit 2, no 'Traceback' anywhere in the output")
def test_standing_check_in_a_subprocess():
    code = ("import sys; sys.modules['click'] = None; sys.argv = ['hope-convert'] + sys.argv[1:]; "
            "from converters.cli import main; main()")
    run = subprocess.run([sys.executable, "-c", code, "pack", "--no-such-option"], cwd=REPO, capture_output=True,
                         text=True, timeout=300, env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"})
    out = run.stdout + run.stderr
    assert run.returncode == 2 and "Traceback" not in out, out
    assert run.stderr == "error: hope-convert pack: No such option: --no-such-option (see 'hope-convert pack --help')\n"


# ---------------------------------------------------------------- config files and overrides

def _load(tmp_path, text: str, overrides=()):
    from hope_model.config import load_config

    path = tmp_path / "cfg.yaml"
    path.write_text(text)
    return load_config(path, list(overrides))


def test_yaml_11_exponent_floats_are_numbers(tmp_path):
    cfg = _load(tmp_path, "train: {lr: 1e-3, weight_decay: 5E-2, grad_clip: .5}\nmodel: {mlp_ratio: 2}\n",
                ["train.contact_pos_weight=3e+1"])
    assert (cfg.train.lr, cfg.train.weight_decay, cfg.train.grad_clip) == (0.001, 0.05, 0.5)
    assert cfg.train.contact_pos_weight == 30.0 and type(cfg.model.mlp_ratio) is float and cfg.model.mlp_ratio == 2.0
    cfg = _load(tmp_path, "data: {stores: [a/b, {path: c, weight: 2}]}\n", ["data.mano_dir=null"])
    assert [(s.path, s.weight, s.split) for s in cfg.data.stores] == [("a/b", 1.0, "train"), ("c", 2.0, "train")]


@pytest.mark.attack("config values of the wrong type in YAML or in section.key=value overrides",
                    "one-line HopeError naming the file, section, key, value and expected type")
@pytest.mark.parametrize("text, overrides, message", [
    ("train: {epochs: '20'}", [], "train: key 'epochs' is '20', expected an integer"),
    ("train: {epochs: 2.5}", [], "train: key 'epochs' is 2.5, expected an integer"),
    ("model: {use_rgb: 'false'}", [], "model: key 'use_rgb' is 'false', expected true or false"),
    ("train: {lr: fast}", [], "train: key 'lr' is 'fast', expected a number"),
    ("train: {lr: .nan}", [], "train: key 'lr' is nan, expected a finite number"),
    ("train: {out: 2024}", [], "train: key 'out' is 2024, expected a string (quote it in YAML to make it a string)"),
    ("train: {grad_clip: none}", [], "train: key 'grad_clip' is 'none', expected a number or null"),
    ("data: {stores: stores/pvdb}", [], "data: key 'stores' is 'stores/pvdb', expected a list of StoreSource entries"),
    ("data: {stores: [{path: a, weight: heavy}]}", [], "data: stores[0]: key 'weight' is 'heavy', expected a number"),
    ("model: 3", [], "model: is 3, expected a mapping of ModelConfig keys"),
    ("- model", [], "holds list, expected a mapping with sections model, data, train"),
    ("", ["train.epochs=many"], "train: key 'epochs' is 'many', expected an integer"),
    ("", ["model.use_rgb=maybe"], "model: key 'use_rgb' is 'maybe', expected true or false"),
    ("model: 3", ["model.dim=8"], "section 'model' is 3, expected a mapping"),
])
def test_config_values_are_type_checked(tmp_path, text, overrides, message):
    with pytest.raises(HopeError) as exc:
        _load(tmp_path, text, overrides)
    assert str(exc.value).endswith(message) and "\n" not in str(exc.value)
    assert str(exc.value).startswith(str(tmp_path / "cfg.yaml")) or str(exc.value).startswith("overrides")


@pytest.mark.attack("YAML alias bomb ('billion laughs', 10**9 values from 300 bytes), a 2 MB config, 10000-deep nesting",
                    "HopeError before expansion or parsing")
def test_yaml_bombs_are_refused(tmp_path):
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x, x]"]
    lines += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]" for i in range(1, 9)]
    with pytest.raises(HopeError, match=r"cfg\.yaml: YAML aliases expand to more than 100000 values; refused"):
        _load(tmp_path, "\n".join(lines) + "\n")
    with pytest.raises(HopeError, match=r"cfg\.yaml: 2097152 bytes, more than the 1048576 bytes a config may hold"):
        _load(tmp_path, "#" * 2**21)
    with pytest.raises(HopeError, match=r"cfg\.yaml: YAML nested too deeply|cfg\.yaml: not valid YAML"):
        _load(tmp_path, "[" * 10000 + "]" * 10000)
    with pytest.raises(HopeError, match=r"overrides: 'train\.lr=\[\*a\]': not valid YAML"):
        _load(tmp_path, "train: {}", ["train.lr=[*a]"])


def test_bad_config_through_hope_train_is_one_line(tmp_path, capsys):
    path = tmp_path / "cfg.yaml"
    path.write_text("train: {lr: 1e-3, epochs: twenty}\n")
    code, lines = _run("hope-train", [str(path)], capsys)
    assert code == 1 and lines == [f"error: {path}: train: key 'epochs' is 'twenty', expected an integer"]


@pytest.mark.attack("numeric training options outside their range (max_steps=-5, batch_size=0, lr=-1, heads=0, "
                    "heads=3 with dim 32, clip_len=-1, stride=0, num_workers=-3, dim=10**9)",
                    "exit 1 before anything is written, one line naming the key and its declared range")
@pytest.mark.parametrize("override, message", [
    ("train.max_steps=-5", "key 'max_steps' is -5, expected a value >= 1"),
    ("train.batch_size=0", "key 'batch_size' is 0, expected a value >= 1 and <= 1048576"),
    ("train.lr=-1", "key 'lr' is -1.0, expected a value > 0"),
    ("model.heads=0", "key 'heads' is 0, expected a value >= 1 and <= 256"),
    ("model.heads=3", "key 'heads' is 3, which does not divide key 'dim' (32)"),
    ("data.clip_len=-1", "key 'clip_len' is -1, expected a value >= 1 and <= 100000"),
    ("data.stride=0", "key 'stride' is 0, expected a value >= 1 and <= 100000"),
    ("data.num_workers=-3", "key 'num_workers' is -3, expected a value >= 0 and <= 1024"),
    ("model.dim=1000000000", "key 'dim' is 1000000000, expected a value >= 1 and <= 4096"),
])
def test_training_options_out_of_range(override, message, tmp_path, capsys):
    from hope_model.train import main as train_main

    with pytest.raises(SystemExit) as exc:
        train_main(["configs/cpu_small.yaml", override, "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 1 and message in err and len(err.splitlines()) == 1 and "unexpected" not in err
    assert not (tmp_path / "run").exists()
