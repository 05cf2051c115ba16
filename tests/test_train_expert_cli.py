"""experiments.train_expert's command line: the expert's preset config is the default, each of its
fields a flag with its comment as help, and a bad value is named before training. Parsing only:
nothing here compiles or trains."""

import dataclasses
import re
import types

import pytest
import tyro

from dass_mjx import env as env_lib
from dass_mjx import ppo, train
from dass_mjx.presets import experts
from experiments import train_expert


def parse(*argv: str) -> train_expert.Args:
    """As python -m experiments.train_expert ARGV does."""
    return tyro.cli(train_expert.Args, default=train_expert.preset_args(argv), args=list(argv))


def _boom(*args, **kwargs):
    raise AssertionError("training started: the bad value was not refused first")


def test_no_config_flag_gives_the_preset():
    assert parse().config == experts.preset_config("forward", "cpu-smoke")
    args = parse("--expert", "backward", "--preset=gpu")
    assert (args.expert, args.preset) == ("backward", "gpu")
    assert args.config == experts.preset_config("backward", "gpu")


def test_a_flag_replaces_one_field_of_the_preset():
    args = parse("--expert", "forward", "--preset", "cpu-smoke", "--ppo.actor-lr", "6e-4")
    preset = experts.preset_config("forward", "cpu-smoke")
    assert args.config == dataclasses.replace(preset, ppo=dataclasses.replace(preset.ppo, actor_lr=6e-4))


def test_a_reward_and_the_shortcut_flags():
    args = parse(
        *("--expert", "backward", "--env.reward", "tracking", "0.5", "speed", "0.5", "--iterations", "3"),
        *("--seed", "2", "--time-budget-s", "60", "--eval-every", "0", "--ppo.actor-hidden", "32", "32"),
    )
    cfg = args.config
    assert cfg.env.reward == (("tracking", 0.5), ("speed", 0.5))
    assert (cfg.iterations, cfg.seed, cfg.time_budget_s, cfg.eval_every) == (3, 2, 60.0, 0)
    assert cfg.ppo.actor_hidden == (32, 32)
    assert cfg.env.gaits == ("backward",)  # the rest is the expert's


def test_unknown_flags_and_names_are_refused(capsys):
    with pytest.raises(SystemExit):
        parse("--ppo.actor-learning-rate", "6e-4")
    assert "--ppo.actor-learning-rate" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse("--env.reward", "tracking", "1", "speed")  # not (term, weight) pairs
    with pytest.raises(SystemExit, match=r"--expert 'sideways': expected one of"):
        parse("--expert", "sideways")
    with pytest.raises(SystemExit, match=r"--preset 'tpu': expected one of"):
        parse("--preset", "tpu")


BAD = [
    (["--ppo.actor-lr", "-1e-4"], "actor_lr must be > 0, got -0.0001"),
    (["--ppo.num-minibatches", "3"], "num_minibatches 3 must divide the batch"),
    (["--env.reward", "tracking", "1", "walking", "1"], "reward: unknown term 'walking'"),
    (["--env.reward"], "reward: at least one"),
    (["--iterations", "0"], "iterations must be >= 1, got 0"),
]


@pytest.mark.parametrize("argv, message", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_a_bad_value_is_named_before_training(monkeypatch, tmp_path, argv, message):
    monkeypatch.setattr(train, "train", _boom)
    with pytest.raises(ppo.ConfigError, match=re.escape(message)):
        train_expert.main(parse("--out", str(tmp_path), *argv))


def test_main_trains_the_parsed_config(monkeypatch, tmp_path):
    trained = {}

    def fake_train(cfg, out, **kwargs):
        trained.update(cfg=cfg, out=out)
        return types.SimpleNamespace(iteration=0), []

    monkeypatch.setattr(train, "train", fake_train)
    train_expert.main(parse("--out", str(tmp_path), "--ppo.critic-lr", "5e-4", "--portable-checkpoints"))
    preset = experts.preset_config("forward", "cpu-smoke", checkpoint_env_state=False)
    assert trained == {
        "cfg": dataclasses.replace(preset, ppo=dataclasses.replace(preset.ppo, critic_lr=5e-4)),
        "out": tmp_path,
    }


def _help(monkeypatch, capsys, *argv) -> str:
    """--help as one line: box drawing and line breaks removed."""
    monkeypatch.setenv("COLUMNS", "80")  # one column, so that lines follow each other
    with pytest.raises(SystemExit):
        parse(*argv, "--help")
    return " ".join(capsys.readouterr().out.replace("│", " ").split())


def test_help_shows_the_presets_values_and_each_fields_comment(monkeypatch, capsys):
    text = _help(monkeypatch, capsys, "--expert", "backward", "--preset", "gpu")
    assert "--ppo.actor-lr FLOAT Adam learning rate of the actor and its log std (default: 0.0006)" in text
    assert "--ppo.num-envs INT simulated robots, split over the devices (default: 8192)" in text
    assert "(default: tracking 0.75 speed 0.25)" in text  # backward's reward
    flags = [f"--{f.name}" for f in dataclasses.fields(train.TrainConfig) if f.name not in ("env", "ppo")]
    for prefix, cls in (("--env.", env_lib.EnvConfig), ("--ppo.", ppo.PPOConfig)):
        flags += [prefix + f.name for f in dataclasses.fields(cls)]
    for flag in flags:
        flag = flag.replace("_", "-")
        # what follows the flag up to its default: the metavar (capitals, None, brackets) and the help
        described = re.search(re.escape(flag) + r"(?:, --\S+)? (.*?)\(default:", text)
        assert described and re.search(r"[a-z]{2}", described[1].replace("None", "")), f"{flag} has no help"
