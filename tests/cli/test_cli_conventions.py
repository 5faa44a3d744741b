"""The command line's conventions hold for every command: help on every argument and option, examples at the end
of every help, the store first, one spelling per concept, several values after a repeatable option — and the old
spellings still parse."""

from __future__ import annotations

import pytest
from typer.main import get_command
from typer.testing import CliRunner

from piv3etl.cli import app
from piv3etl.cli.common import spread_values

# Wide enough that no message is wrapped inside its box (temporary paths are long, longer still under xdist).
runner = CliRunner(env={"COLUMNS": "400"})
ROOT = get_command(app)


def _commands(group=ROOT, path=("piv3etl",)):
    for name, cmd in group.commands.items():
        if hasattr(cmd, "commands"):
            yield from _commands(cmd, (*path, name))
        else:
            yield (*path, name), cmd


COMMANDS = dict(_commands())


def test_every_command_and_option_has_help_and_every_help_ends_with_examples():
    assert len(COMMANDS) >= 16
    for path, cmd in COMMANDS.items():
        name = " ".join(path)
        assert cmd.help and cmd.help.strip(), name
        examples = [line.strip()[2:] for line in (cmd.epilog or "").splitlines() if line.strip().startswith("$ ")]
        assert examples and all(e.startswith(name + " ") or e == name for e in examples), (name, cmd.epilog)
        for param in cmd.params:
            if not getattr(param, "hidden", False):
                assert (param.help or "").strip(), f"{name}: {param.name} has no help"
        shown = runner.invoke(app, [*path[1:], "--help"], env={"COLUMNS": "200"})
        text = " ".join(shown.output.split())  # as a reader sees it, whatever the terminal's width
        assert shown.exit_code == 0 and "Examples:" in text and " ".join(examples[0].split()) in text, name


def test_top_level_help_lists_every_command_and_the_exit_codes():
    shown = runner.invoke(app, ["--help"], env={"COLUMNS": "200"}).output
    for name in ROOT.commands:
        assert f" {name} " in shown, name
    assert "Exit codes:" in shown and all(f"{code} " in shown for code in range(5))
    assert "``" not in shown  # no raw reST markup


def test_the_store_is_the_first_argument_of_every_command_that_takes_one():
    for path, cmd in COMMANDS.items():
        arguments = [p for p in cmd.params if p.__class__.__name__ == "TyperArgument"]
        stores = [p for p in arguments if p.name == "store"]
        if stores:
            assert arguments[0] is stores[0] and stores[0].metavar == "STORE", " ".join(path)
    assert {"ingest", "serve"} <= {
        path[-1] for path, cmd in COMMANDS.items() if any(p.metavar == "STORE" for p in cmd.params)
    }
    nvs = {path[-1] for path, cmd in COMMANDS.items() if path[1] == "nvs" and cmd.params[0].metavar == "STORE"}
    assert nvs == {"train", "eval"}


@pytest.mark.parametrize(
    ("command", "args", "spread"),
    [
        (("nvs", "eval"), ["--runs", "a", "b", "--out", "x"], ["--runs", "a", "--runs", "b", "--out", "x"]),
        (("register",), ["S", "--pair", "a:b", "c:d", "--serial"], ["S", "--pair", "a:b", "--pair", "c:d", "--serial"]),
        (("register",), ["S", "--pair=a:b", "c:d"], ["S", "--pair=a:b", "--pair", "c:d"]),
        # the store after the option (an old call) stays the store
        (("register",), ["--pair", "a:b", "S"], ["--pair", "a:b", "S"]),
        (("ingest",), ["S", "C", "--offset", "x", "y"], ["S", "C", "--offset", "x", "--offset", "y"]),
        (("ingest",), ["S", "--offset", "x", "C"], ["S", "--offset", "x", "C"]),
        # a single-valued option never takes a second value
        (("ingest",), ["S", "C", "--workers", "2", "x"], ["S", "C", "--workers", "2", "x"]),
    ],
)
def test_a_repeatable_option_takes_several_values(command, args, spread):
    assert spread_values(COMMANDS[("piv3etl", *command)], args) == spread


def test_several_values_and_repeated_flags_parse_to_the_same_list(tmp_path):
    runs = [tmp_path / "a", tmp_path / "b"]
    for run in runs:
        run.mkdir()
    cmd = COMMANDS[("piv3etl", "nvs", "eval")]
    spread = cmd.make_context("eval", ["--runs", str(runs[0]), str(runs[1])]).params
    repeated = cmd.make_context("eval", ["--runs", str(runs[0]), "--runs", str(runs[1])]).params
    assert spread["runs"] == repeated["runs"] and [str(r) for r in spread["runs"]] == [str(r) for r in runs]
    assert spread["store"] is None


def test_old_spellings_still_parse(tmp_path):
    ingest = COMMANDS[("piv3etl", "ingest")]
    old = ingest.make_context("ingest", ["capture", "--store", "store"]).params
    new = ingest.make_context("ingest", ["store", "capture"]).params
    assert (old["store"], old["input_root"], old["legacy_store"]) == ("capture", None, "store")
    assert (new["store"], new["input_root"], new["legacy_store"]) == ("store", "capture", None)
    status = COMMANDS[("piv3etl", "status")].make_context("status", ["store", "--json"]).params
    assert status["as_json"] is True and status["fmt"] == "table"
    pairs = (
        COMMANDS[("piv3etl", "pairs")]
        .make_context("pairs", ["store", "--from", "p20", "--to", "canon", "--out", str(tmp_path)])
        .params
    )
    assert (pairs["camera_from"], pairs["camera_to"], pairs["pair"]) == ("p20", "canon", None)
    train = COMMANDS[("piv3etl", "nvs", "train")].make_context("train", ["--store", "s", "--out", str(tmp_path)])
    assert train.params["legacy_store"] == "s" and train.params["store"] is None


def test_store_and_input_resolve_the_same_from_both_spellings_and_a_swap_is_refused(tmp_path):
    capture, store = tmp_path / "capture", tmp_path / "store"
    (capture / "IMAGE_DATA").mkdir(parents=True)
    missing = runner.invoke(app, ["ingest", str(store)])
    assert missing.exit_code == 2 and "missing INPUT" in missing.output
    twice = runner.invoke(app, ["ingest", str(store), str(capture), "--store", str(store)])
    assert twice.exit_code == 2 and "give the store once" in twice.output
    swapped = runner.invoke(app, ["ingest", str(capture), str(store)])
    assert swapped.exit_code == 2 and "the store comes first" in swapped.output
    assert not store.exists()
    for args in (["ingest", str(store), str(capture)], ["ingest", str(capture), "--store", str(store)]):
        bad = runner.invoke(app, [*args, "--config", str(tmp_path / "nope.json")])
        assert bad.exit_code == 2 and "nope.json" in bad.output  # parsed as far as the options: both spellings


def test_format_is_one_option_with_one_set_of_values():
    for name in ("sql", "status"):
        cmd = COMMANDS[("piv3etl", name)]
        (fmt,) = [p for p in cmd.params if "--format" in getattr(p, "opts", [])]
        assert fmt.metavar == "table|csv|json|jsonl", name
    bad = runner.invoke(app, ["status", "store", "--format", "yaml"])
    assert bad.exit_code == 2 and "table, csv, json or jsonl" in bad.output


def test_every_command_takes_verbose_and_its_help_shows_no_bool_type_on_a_flag():
    """The top-level help promises --verbose everywhere; a flag takes no value, so no ``<bool>`` (issue 41)."""
    for path, cmd in COMMANDS.items():
        names = {o for p in cmd.params for o in getattr(p, "opts", [])}
        assert {"--verbose", "-v"} <= names, " ".join(path)
        shown = runner.invoke(app, [*path[1:], "--help"]).output
        assert "<bool>" not in shown, " ".join(path)
    assert "<bool>" not in runner.invoke(app, ["--help"]).output
    res = runner.invoke(app, ["sql", "-v", "/nonexistent/store", "SELECT 1"])
    assert res.exit_code == 2 and "No such option" not in res.output and "no such folder" in res.output


CHOICES = {
    ("pairs", "--mode"): ("enhance", "sr"),
    ("pairs", "--min-status"): ("ok", "weak"),
    ("export", "--images"): ("srgb", "camera-jpeg"),
    ("export", "--layout"): ("piv3cams",),
    ("nvs train", "--variant"): ("baseline", "nd-tgt"),
}


@pytest.mark.parametrize(("command", "flag"), list(CHOICES))
def test_a_choice_option_lists_its_choices_in_help_and_any_other_value_is_a_usage_error(command, flag):
    path = ("piv3etl", *command.split())
    (option,) = [p for p in COMMANDS[path].params if flag in getattr(p, "opts", [])]
    assert set(CHOICES[command, flag]) <= set(option.metavar.split("|"))
    shown = " ".join(runner.invoke(app, [*path[1:], "--help"]).output.split())
    assert option.metavar in shown
    where = ["/nonexistent/store", "/tmp/never"] if command == "export" else ["/nonexistent/store", "--out", "/tmp/x"]
    bad = runner.invoke(app, [*path[1:], *where, flag, "superres"])
    assert bad.exit_code == 2 and "'superres': use" in bad.output, bad.output


def test_the_cli_choices_are_the_libraries_own():
    """The CLI lists choices without importing the exporter (fast --help); they must stay the exporter's."""
    from piv3etl.cli import export
    from piv3etl.config import NVS_VARIANTS
    from piv3etl.export.lerobot import VIDEO_CODECS
    from piv3etl.export.piv3cams import IMAGE_SOURCES

    assert export.IMAGE_SOURCES == IMAGE_SOURCES
    assert export.VIDEO_CODECS == tuple(VIDEO_CODECS)
    (variant,) = [p for p in COMMANDS["piv3etl", "nvs", "train"].params if p.name == "variant"]
    assert variant.metavar.split("|") == list(NVS_VARIANTS)


def test_each_command_lives_in_the_module_of_its_group():
    """The package's layout is the list of commands (issue 41): piv3etl/cli/<group>.py declares its group."""
    groups = {
        "ingest": {"sample", "ingest", "serve", "calib"},
        "export": {"export"},
        "analysis": {"stats", "report", "register", "pairs"},
        "store": {"verify", "status", "sql", "migrate", "maintain"},
        "view": {"view"},
        "nvs": {"train", "eval"},
    }
    found: dict[str, set[str]] = {}
    for path, cmd in COMMANDS.items():
        module = getattr(cmd.callback, "__wrapped__", cmd.callback).__module__
        assert module.startswith("piv3etl.cli."), (path, module)
        found.setdefault(module.removeprefix("piv3etl.cli."), set()).add(path[-1])
    assert found == groups
