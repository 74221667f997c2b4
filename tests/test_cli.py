"""Command lines (``agents.cli``): every option described in ``--help``, bools and tuples parsed,
and ``command_line`` -> parse gives back the same config."""

from __future__ import annotations

import argparse
import json
import shlex
from dataclasses import asdict, dataclass, field
from pathlib import Path

import pytest

from agents.training import (sb3_trainer as training, train_bc, train_dagger, train_highway_dqn, train_prior, train_sac,
                             train_world_model)
from agents.cli import (add_config_options, command_line, config_from_options, field_docs, from_text, option,
                        parse_bool, parse_config, to_text)
from agents.networks.policy import NetworkConfig
from agents.training.ship import reconstructed_command

PARSERS = {
    "agents.training.train_prior": lambda: training.make_parser("dqn", train_prior.__doc__),
    "agents.training.train_sac": lambda: training.make_parser("sac", train_sac.__doc__),
    "agents.training.train_bc": train_bc.make_parser,
    "agents.training.train_dagger": train_dagger.make_parser,
    "agents.training.train_world_model": train_world_model.make_parser,
    "agents.training.train_highway_dqn": train_highway_dqn.make_parser,
}
MAINS = {
    "agents.training.train_prior": lambda argv: training.main("dqn", train_prior.__doc__, argv),
    "agents.training.train_sac": lambda argv: training.main("sac", train_sac.__doc__, argv),
    "agents.training.train_bc": train_bc.main,
    "agents.training.train_dagger": train_dagger.main,
    "agents.training.train_world_model": train_world_model.main,
    "agents.training.train_highway_dqn": train_highway_dqn.main,
}


@dataclass
class Options:
    """Every kind of field ``add_config_options`` handles."""

    flag: bool = False  # a trailing comment
    sizes: tuple[int, ...] = (16, 32)
    """An attribute docstring,
    over two lines."""
    pair: tuple[float, float] = (0.5, 1.5)  # fixed length
    name: str = "a b"  # a value the shell must quote
    rate: float = 0.1  # 10% of the time (a % in a help string)
    count: int = 3
    network: NetworkConfig = field(default_factory=NetworkConfig)  # a dataclass: --network.<field> options


def options_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(exit_on_error=False)
    add_config_options(parser, Options())
    return parser


def parse(argv: list[str]) -> Options:
    return config_from_options(Options, vars(options_parser().parse_args(argv)))


def test_field_docs_read_docstrings_and_comments():
    assert field_docs(Options) == {"flag": "a trailing comment", "sizes": "An attribute docstring, over two lines.",
                                   "pair": "fixed length", "name": "a value the shell must quote",
                                   "rate": "10% of the time (a % in a help string)",
                                   "network": "a dataclass: --network.<field> options"}


@pytest.mark.parametrize("module", PARSERS)
def test_every_option_has_a_description(module):
    parser = PARSERS[module]()
    text = parser.format_help()  # (raises on an unescaped % in a doc)
    for action in parser._actions:
        if action.dest != "help":
            description = (action.help or "").split("(default:")[0].strip()
            assert description, f"{module} {action.option_strings[0]} has no description"
            assert action.option_strings[0] in text


@pytest.mark.parametrize("module", MAINS)
def test_help_exits_cleanly(module, capsys):
    with pytest.raises(SystemExit) as exit_:
        MAINS[module](["--help"])
    assert exit_.value.code == 0
    assert "--seed" in capsys.readouterr().out


@pytest.mark.parametrize("text, value", [("true", True), ("True", True), ("1", True), ("YES", True),
                                         ("false", False), ("False", False), ("0", False), ("no", False)])
def test_bool_options(text, value):
    assert parse(["--flag", text]).flag is value


def test_bool_option_rejects_other_values(capsys):
    with pytest.raises(argparse.ArgumentTypeError, match="expected one of true, 1, yes, false, 0, no, got 'maybe'"):
        parse_bool("maybe")
    parser = argparse.ArgumentParser()
    add_config_options(parser, Options())
    with pytest.raises(SystemExit):
        parser.parse_args(["--flag", "maybe"])
    assert "argument --flag: expected one of" in capsys.readouterr().err


def test_tuple_options():
    assert parse([]) == Options()
    assert parse(["--sizes", "1", "2", "3"]).sizes == (1, 2, 3)
    assert parse(["--sizes"]).sizes == ()
    assert parse(["--pair", "1", "2.5"]).pair == (1.0, 2.5)
    with pytest.raises(argparse.ArgumentError):
        options_parser().parse_args(["--pair", "1"])
    with pytest.raises(argparse.ArgumentError):
        options_parser().parse_args(["--sizes", "1.5"])


def test_nested_dataclass_options():
    assert parse(["--network.image-features", "0"]).network == NetworkConfig(image_features=0)
    assert parse(["--network.head", "32", "16", "--count", "4"]) == Options(count=4, network=NetworkConfig(head=(32, 16)))
    assert not any(action.dest == "network" for action in options_parser()._actions)
    with pytest.raises(ValueError, match="image_features must be >= 0"):  # NetworkConfig's own check
        parse(["--network.image-features", "-1"])


def test_unsupported_field_types_are_named():
    @dataclass
    class Weights:
        weights: dict = field(default_factory=dict)

    with pytest.raises(TypeError, match=r"Weights.weights has type .*skip=\('weights',\)"):
        add_config_options(argparse.ArgumentParser(), Weights())


@pytest.mark.parametrize("config", [Options(), Options(flag=True, sizes=(), pair=(2.0, 3.0), name="x y", rate=0.25),
                                    Options(sizes=(7,), name="", count=-1),
                                    Options(network=NetworkConfig(image_features=0, head=(256, 256)))])
def test_command_line_round_trip(config):
    command = command_line("m", asdict(config), Options())
    assert command_line("m", json.loads(json.dumps(asdict(config))), Options()) == command  # tuples as lists
    words = shlex.split(command)
    assert words[:3] == ["python", "-m", "m"]
    assert parse(words[3:]) == config


@pytest.mark.parametrize("module, config", [
    ("agents.training.train_prior", training.TrainConfig(algorithm="dqn", out_dir="runs/my prior", n_envs=3,
                                                learning_rate=1e-5, init="models/prior_bc.zip")),
    ("agents.training.train_sac", training.TrainConfig(algorithm="sac", vec_env="subproc", gamma=0.9,
                                                        network=NetworkConfig(image_features=0))),
    ("agents.training.train_bc", train_bc.BCConfig(episodes=5, noise=0.0)),
    ("agents.training.train_dagger", train_dagger.DaggerConfig(episodes=8, beta_decay=0.7, out_dir="runs/d s1")),
    ("agents.training.train_world_model", train_world_model.WorldModelTrainConfig(prior="p.zip", updates=7)),
])
def test_cli_command_line_round_trip(module, config):
    if module == "agents.training.train_world_model":
        command = train_world_model.command_line(config)
    elif module in ("agents.training.train_bc", "agents.training.train_dagger"):
        command = command_line(module, asdict(config), type(config)())
    else:  # what agents.training.ship records for a run whose config.json has no command
        command = reconstructed_command(asdict(config))
    args = vars(PARSERS[module]().parse_args(shlex.split(command)[3:]))
    for extra in ("resume", "overwrite", "no_progress_bar"):
        args.pop(extra, None)
    if module in ("agents.training.train_prior", "agents.training.train_sac"):
        args["algorithm"] = config.algorithm
    assert config_from_options(type(config), args) == config


# every other CLI: its parser from its options dataclass (benchmarks.figures: one per subcommand)
OPTIONS = {"benchmarks.evaluate": "EvaluateOptions", "benchmarks.compare": "CompareOptions",
           "benchmarks.plan_time": "PlanTimeOptions", "benchmarks.ablation": "AblationOptions",
           "benchmarks.unseen": "UnseenOptions", "benchmarks.stock_envs": "StockEnvsOptions",
           "benchmarks.env_speed": "EnvSpeedOptions", "benchmarks.figures": "SuccessFigure",
           "benchmarks.figures:trajectories": "TrajectoriesFigure", "benchmarks.figures:animation": "AnimationFigure",
           "agents.training.evaluate": "EvaluateModelOptions",
           "agents.training.evaluate_world_model": "EvaluateWorldModelOptions", "agents.training.ship": "ShipOptions",
           "agents.training.curves": "CurvesOptions", "agents.sweep": "SweepOptions"}


def options_parser_of(name: str) -> argparse.ArgumentParser:
    import importlib

    from agents.cli import make_parser

    module = importlib.import_module(name.partition(":")[0])
    return make_parser(getattr(module, OPTIONS[name]), module.__doc__)


@pytest.mark.parametrize("name", OPTIONS)
def test_every_option_of_the_other_clis_has_a_description(name):
    parser = options_parser_of(name)
    parser.format_help()  # (raises on an unescaped % in a doc)
    undocumented = [action.dest for action in parser._actions
                    if action.dest != "help" and not (action.help or "").split("(default:")[0].strip()]
    assert not undocumented, f"{name}: {undocumented} have no description"


@pytest.mark.parametrize("module", dict.fromkeys(name.partition(":")[0] for name in OPTIONS))
def test_the_other_clis_help_exits_cleanly(module, capsys):
    import importlib

    with pytest.raises(SystemExit) as exit_:
        importlib.import_module(module).main(["--help"])
    assert exit_.value.code == 0
    assert "usage:" in capsys.readouterr().out


@dataclass(frozen=True)
class Ranged:
    """The generator's extras: a positional tuple, optional values, a range, choices, a flag, an extended list."""

    runs: tuple[str, ...] = option(positional=True, nargs="+")  # positional
    episodes: int = option(10, low=1, high=100)  # a range
    ratios: tuple[float, ...] = option((0.5,), low=0.0, high=1.0)  # a range of each element
    cpu: int | None = None  # optional
    method: str = option("a", choices=("a", "b"))  # a choice
    sweep: bool = False  # a flag
    set: tuple[str, ...] = option((), extend=True, nargs="+")  # repeated: appended


def test_positional_optional_range_flag_and_extend():
    options, _ = parse_config(Ranged, ["r1", "r2", "--cpu", "3", "--sweep", "--set", "a=1", "--set", "b=2"])
    assert options == Ranged(runs=("r1", "r2"), cpu=3, sweep=True, set=("a=1", "b=2"))
    assert parse_config(Ranged, ["r", "--cpu", "none", "--sweep", "false"])[0] == Ranged(runs=("r",))


@pytest.mark.parametrize("argv, message", [(["r", "--episodes", "0"], "--episodes must be an integer in [1, 100], got 0"),
                                           (["r", "--ratios", "0.5", "nan"], "--ratios must be a finite number in [0.0, 1.0], got nan"),
                                           (["r", "--method", "c"], "invalid choice: 'c'"),
                                           ([], "the following arguments are required: RUNS")])
def test_a_value_out_of_its_range_is_a_usage_error(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_:
        parse_config(Ranged, argv)
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("hint, text, value", [(int, "12", 12), (int, "1e3", 1000), (float, "0.25", 0.25),
                                               (bool, "yes", True), (tuple[float, ...], "1,0.5 0.25", (1.0, 0.5, 0.25)),
                                               (float | None, "none", None), (float | None, "2", 2.0), (str, "lanes", "lanes")])
def test_one_word_values_as_the_setup_overrides_read_them(hint, text, value):
    assert from_text(hint, text) == value
    assert from_text(hint, to_text(value)) == value


def test_the_evaluate_set_option_is_read_by_the_setups_fields():
    from agents.planning.setup import OURS, resolve_setup
    from benchmarks.evaluate import build_parser

    args = build_parser().parse_args(["--set", "mppi.horizon=12", "--set", "g_max_speedup=none", "cost.w_goal_lane=2"])
    setup = resolve_setup(args.setup, args.set)
    assert (setup.mppi.horizon, setup.g_max_speedup, setup.cost.w_goal_lane) == (12, None, 2.0)
    assert setup.mppi.samples == OURS.mppi.samples
    with pytest.raises(ValueError, match="mppi.horizon takes an integer|horizon"):
        resolve_setup("ours", ["mppi.horizon=1.5"])


RECORDS = sorted((Path(__file__).parents[1] / "models").glob("*.json"))
# records shipped before agents had sub-packages name the CLIs' old module paths
MOVED = {f"agents.{name}": f"agents.training.{name}" for name in ("train_prior", "train_sac", "train_bc",
                                                                 "train_dagger", "train_world_model")}


@pytest.mark.parametrize("record", RECORDS, ids=lambda p: p.name)
def test_shipped_commands_still_parse(record):
    command = json.loads(record.read_text())["command"]
    words = shlex.split(command)
    module = MOVED.get(words[2], words[2])
    assert words[:2] == ["python", "-m"] and module in PARSERS
    PARSERS[module]().parse_args(words[3:])


@pytest.mark.parametrize("module", ["agents.training.train_sac", "agents.training.train_dagger",
                                    "agents.training.train_world_model"])
def test_resume_takes_the_runs_own_options(module, tmp_path):
    """``--resume --out-dir D`` goes on with D's config.json, not the CLI's defaults; an option given
    on the resuming command line (even one equal to its default) overrides the record."""
    from agents.training.resume import parse_resumable

    run = str(tmp_path / "run")
    first = {"agents.training.train_sac": ["--eval-every", "1234", "--network.goal-input-scale", "3.5",
                                           "--network.head", "32", "16"],
             "agents.training.train_dagger": ["--updates", "77", "--network.head", "32", "16"],
             "agents.training.train_world_model": ["--updates", "77"]}[module]
    parser = PARSERS[module]
    options = vars(parser().parse_args(["--out-dir", run, *first]))
    Path(run).mkdir()
    record = {"command": "python -m x"}  # as the CLIs write it: dataclass fields nested
    for dest, value in options.items():
        head, _, rest = dest.partition(".")
        (record.setdefault(head, {}).__setitem__(rest, value) if rest else record.__setitem__(dest, value))
    Path(run, "config.json").write_text(json.dumps(record))

    resumed = parse_resumable(parser(), ["--out-dir", run, "--resume"])
    for dest in options:
        if dest != "resume":
            assert resumed[dest] == options[dest], dest
    assert resumed["resume"] is True
    default = vars(parser().parse_args([]))
    name, dest = ("--eval-every", "eval_every") if module.endswith("sac") else ("--updates", "updates")
    overridden = parse_resumable(parser(), ["--out-dir", run, "--resume", name, str(default[dest])])
    assert overridden[dest] == default[dest] != options[dest]
    with pytest.raises(SystemExit):  # not resuming: a folder that holds a run is refused...
        parse_resumable(parser(), ["--out-dir", run])
    fresh = parse_resumable(parser(), ["--out-dir", run, "--overwrite"])  # ...or emptied: the defaults as ever
    assert fresh[dest] == default[dest] and not Path(run, "config.json").exists()
