"""The CLI: config flags map onto the frozen configs; train/evaluate/report run end to end on a tiny dataset."""

import json
import os

import numpy as np
import pytest

from wsts_jax import cli, configs
from wsts_jax.configs import PlannerConfig, TrainConfig
from wsts_jax.data import save_d4rl_hdf5

from .test_training import learnable_dataset


def test_config_flags_override_presets():
    parser = cli.build_parser()
    args = parser.parse_args(["evaluate", "--model", "m", "--out", "o.json", "--preset", "walker2d-medium-replay",
                              "--plan-horizon", "3", "--plan-cdf-act", "none", "--plan-delta", "0.25"])
    base = PlannerConfig(horizon=20, cdf_act=0.6)
    cfg = cli.config_from_args(PlannerConfig, args, base, prefix="plan-")
    assert (cfg.horizon, cfg.cdf_act, cfg.delta) == (3, None, 0.25)
    args = parser.parse_args(["train", "--dataset", "d", "--out", "o", "--train-betas", "0.8,0.9",
                              "--train-max-steps", "5"])
    tcfg = cli.config_from_args(TrainConfig, args, prefix="train-")
    assert tcfg.betas == (0.8, 0.9) and tcfg.max_steps == 5


@pytest.mark.parametrize("command", ["demo", "train", "evaluate", "report", "generate", "import-tt"])
def test_every_subcommand_prints_its_help(command, capsys):
    """``--help`` formats every option's help text (a stray ``%`` in a config field's comment once broke it)."""
    with pytest.raises(SystemExit) as exit_info:
        cli.build_parser().parse_args([command, "--help"])
    assert exit_info.value.code == 0
    assert "usage: wsts-jax " + command in capsys.readouterr().out


def test_every_option_has_help_text():
    """Every flag says what it does (config flags from their field's comment, the one source of their docs)."""
    parser = cli.build_parser()
    for name, sub in parser._subparsers._group_actions[0].choices.items():
        for action in sub._actions:
            text = (action.help or "").split("(default")[0].strip()
            assert text, f"{name} {action.option_strings or action.dest} has no help text"
    evaluate = parser._subparsers._group_actions[0].choices["evaluate"].format_help()
    for flag in ("--seeds", "--seed", "--max-steps", "--chunk-steps", "--planner"):
        assert flag in evaluate


def test_env_of_dataset_names_the_env_of_a_model_s_training_data():
    env = configs.env_of_dataset

    assert env("walker2d-medium-replay") == "walker2d" and env("hopper_medium_replay-v2") == "hopper"
    assert env("toy-random") == "toy" and env("hopper") == "hopper"
    assert env("mujoco/halfcheetah/medium-v0") == "halfcheetah"  # a Minari dataset id
    assert env(None) is None and env("my-data") is None and env("") is None


def _fake_model(directory, text):
    """A model directory holding only ``model.json`` (enough for the checks made before the weights load)."""
    directory.mkdir(parents=True)
    (directory / "model.json").write_text(text)
    return str(directory)


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_bad_input_is_one_line_naming_the_flag_or_file(tmp_path, capsys):
    """Each bad input exits with 2 and one line naming the flag, file or field the user gave."""
    toy = json.dumps({"model": {}, "temperature": 1.0, "metadata": {"env_name": "toy-mixed"}})
    model = _fake_model(tmp_path / "toy", toy)
    out = ["--out", str(tmp_path / "r.json"), "--no-progress"]
    cases = [
        (["evaluate", "--model", _fake_model(tmp_path / "junk", "{not json"), *out],
         "junk/model.json: not valid JSON"),
        (["evaluate", "--model", _fake_model(tmp_path / "list", "[1]"), *out], "model.json: expected a JSON object"),
        (["evaluate", "--model", _fake_model(tmp_path / "temp", '{"model": {}, "temperature": "hot"}'), *out],
         "key 'temperature': expected a number"),
        (["evaluate", "--model", model, "--seeds", "0", *out], "--seeds 0: expected an integer >= 1"),
        (["evaluate", "--model", model, "--max-steps", "0", *out], "--max-steps 0: expected an integer >= 1"),
        (["evaluate", "--model", model, "--plan-beam-width", "0", *out], "--plan-beam-width 0: expected"),
        (["evaluate", "--model", model, "--physics", "bogus", *out], "--physics 'bogus': expected one of"),
        # no --env, no --preset: the env is the model's (hopper, from a Minari id), which has no physics "none"
        (["evaluate", "--model", _fake_model(tmp_path / "hop", toy.replace("toy-mixed", "mujoco/hopper/medium-v0")),
          "--physics", "none", *out], "--physics none: env 'hopper' runs in MJX"),
        (["evaluate", "--model", _fake_model(tmp_path / "anon", '{"model": {}, "temperature": 1}'), *out],
         "does not say which env it was trained in (metadata env_name None); give --env or --preset"),
        (["evaluate", "--model", model, "--env", "hopper", *out], "was trained on 'toy-mixed' (toy), not on env"),
        (["train", "--dataset", "d.hdf5", "--out", str(tmp_path / "m"), "--train-batch-size", "0"],
         "--train-batch-size 0: expected an integer >= 1"),
        (["train", "--dataset", "d.hdf5", "--out", str(tmp_path / "m"), "--model-n-embd", "30", "--model-n-head", "4"],
         "--model-n-embd 30 and --model-n-head 4: the width must be a multiple of the head count"),
        (["train", "--dataset", "d.hdf5", "--out", str(tmp_path / "m"), "--model-n-head", "3"],  # the preset's width
         "ModelConfig.n_embd = 128 and --model-n-head 3"),
        (["report", str(tmp_path / "toy")], "no result files in this folder or below it"),
        (["report", str(tmp_path / "nowhere")], "nowhere"),
        (["generate", "--env", "toy", "--dataset", "medium", "--out", str(tmp_path / "g.hdf5")],
         "--env toy --dataset medium: the shipped behaviour policies are for hopper"),
    ]
    for argv, message in cases:
        assert cli.main(argv) == 2, argv
        assert message in _one_line_error(capsys), argv
    assert not os.path.exists(tmp_path / "g.hdf5") and not os.path.exists(tmp_path / "r.json")


def test_report_reads_every_result_in_a_folder(tmp_path, capsys):
    from tests.test_stats import SYNTHETIC
    from wsts_jax.evaluation import report

    for i, r in enumerate(SYNTHETIC):
        report.save_result(r, tmp_path / "results" / ("deep" if i % 2 else "") / f"r{i}.json")
    (tmp_path / "results" / "notes.json").write_text('{"datasets": []}')  # e.g. a report's aggregate_ci.json
    assert cli.main(["report", str(tmp_path / "results")]) == 0
    captured = capsys.readouterr()
    assert "| medium-replay | walker2d | 82.0 ± 1.2 | 86.0 ± 0.6 | 2.0 |" in captured.out  # all 5 files read
    assert "| medium | hopper | 70.0 ± 5.8 | 67.0 ± 0.6 | 0.5 |" in captured.out
    assert "skipped 1 JSON file(s) that are not results (notes.json)" in captured.err
    (tmp_path / "results" / "deep" / "bad.json").write_text('{"planner": "wsts", "seeds": []}')  # means to be one
    assert cli.main(["report", str(tmp_path / "results")]) == 2
    assert "bad.json: missing key 'dataset'" in _one_line_error(capsys)


def test_train_evaluate_report_end_to_end(tmp_path, capsys):
    data = str(tmp_path / "d.hdf5")
    save_d4rl_hdf5(data, learnable_dataset(n_episodes=6, length=20))
    model = str(tmp_path / "model")
    assert cli.main(["train", "--dataset", data, "--out", model, "--no-progress", "--data-n-bins", "8",
                     "--data-seq-transitions", "3", "--model-n-layer", "1", "--model-n-embd", "16",
                     "--model-n-head", "1", "--train-max-steps", "20", "--train-steps-per-call", "10",
                     "--train-batch-size", "8"]) == 0
    assert os.path.exists(os.path.join(model, "model.json"))
    out = str(tmp_path / "r.json")
    # the toy env has the learnable data's shapes (obs 2, act 1); its physics (none) is the default
    evaluate = ["evaluate", "--model", model, "--planner", "wsts", "--env", "toy", "--seeds", "2",
                "--max-steps", "4", "--chunk-steps", "2", "--plan-horizon", "2", "--plan-beam-width", "2",
                "--plan-context-transitions", "2", "--out", out, "--no-progress"]
    capsys.readouterr()
    assert cli.main(evaluate + ["--chunk-steps", "0", "--ref-returns", "0,4"]) == 2  # a one-line error, no hang
    assert "error: --chunk-steps 0: expected an integer >= 1" in capsys.readouterr().err
    assert cli.main(evaluate) == 2
    assert "--ref-returns=RANDOM,EXPERT" in capsys.readouterr().err
    assert cli.main(evaluate + ["--ref-returns", "0,4", "--plan-context-transitions", "5"]) == 2
    assert "--plan-context-transitions" in capsys.readouterr().err
    for bad, message in ((["--ref-returns", "a,b"], "--ref-returns: expected comma-separated numbers"),
                         (["--ref-returns", "5"], "--ref-returns: expected 2 comma-separated numbers"),
                         (["--ref-returns", "5,5"], "must differ"),
                         (["--ref-returns", "0,4", "--deltas", "0.1,,1"], "--deltas: expected comma-separated"),
                         (["--ref-returns", "0,4", "--deltas", "-1"], "--deltas: every value must be >= 0"),
                         (["--ref-returns", "0,4", "--deltas", "0.5,0.5"], "a delta appears twice"),
                         (["--ref-returns", "0,4", "--time-budget-s", "-1"], "--time-budget-s must be >= 0"),
                         (["--ref-returns", "0,4", "--preset", "hopper-medium"], "is env 'hopper', but --env"),
                         (["--ref-returns", "0,4", "--out", str(tmp_path)], "is a directory")):
        assert cli.main(evaluate + bad) == 2
        assert message in capsys.readouterr().err
    assert not os.path.exists(out)
    assert cli.main(evaluate + ["--ref-returns", "0,4"]) == 0
    result = json.load(open(out))
    assert result["complete"] and len(result["seeds"]) == 2 and result["planner"] == "wsts"
    assert all(np.isfinite(s["score"]) for s in result["seeds"])
    calibrated = json.load(open(os.path.join(model, "model.json")))["temperature"]
    assert result["temperature"] == calibrated != 1.0
    raw = str(tmp_path / "raw.json")  # --uncalibrated: TT's raw softmax, recorded as such
    assert cli.main(evaluate[:-3] + ["--out", raw, "--no-progress", "--ref-returns", "0,4", "--uncalibrated"]) == 0
    assert json.load(open(raw))["temperature"] == 1.0
    assert cli.main(["report", out, "--out", str(tmp_path / "report"), "--reps", "200"]) == 0
    printed = capsys.readouterr().out
    assert "| dataset | env | EM-BS | WSTS | delta |" in printed
    # a complete result is not replaced by a run of other settings: an error naming them, the file untouched
    assert cli.main(evaluate + ["--ref-returns", "0,4", "--seeds", "1"]) == 2
    assert "complete result of other settings (eval_config.n_seeds: 2 -> 1);" in capsys.readouterr().err
    assert json.load(open(out)) == result
    assert cli.main(evaluate + ["--ref-returns", "0,4", "--seeds", "1", "--force"]) == 0
    assert len(json.load(open(out))["seeds"]) == 1


def test_generate_random_dataset_and_missing_policies(tmp_path, capsys):
    from wsts_jax.data import load_dataset

    out = str(tmp_path / "toy-random.hdf5")
    assert cli.main(["generate", "--env", "toy", "--dataset", "random", "--n", "3000", "--out", out]) == 0
    ds = load_dataset(out)
    assert ds.n_transitions == 3000 and ds.obs_dim == 2 and ds.source == "generated"
    assert cli.main(["generate", "--env", "toy", "--dataset", "random", "--out", out]) == 0  # cached: made once
    assert "exists" in capsys.readouterr().out
    for args, message in ((["--n", "0", "--out", str(tmp_path / "z.hdf5")], "--n must be >= 1"),
                          (["--n", "10", "--out", str(tmp_path)], "is a directory")):
        assert cli.main(["generate", "--env", "toy", "--dataset", "random"] + args) == 2
        assert message in capsys.readouterr().err
    assert cli.main(["generate", "--env", "toy", "--dataset", "medium", "--out", str(tmp_path / "m.hdf5"),
                     "--policies", str(tmp_path)]) == 2
    assert "no behaviour policies" in (err := capsys.readouterr().err) and "wsts-jax demo" in err
    assert cli.main(["generate", "--env", "toy", "--dataset", "random", "--n", "10", "--physics", "brax",
                     "--out", str(tmp_path / "b.hdf5")]) == 2
    assert "--physics 'brax': the toy env has one physics" in capsys.readouterr().err
    (tmp_path / "refs" / "toy").mkdir(parents=True)
    refs = tmp_path / "refs" / "toy" / "reference_returns.json"
    for text, message in (("{not json", "not valid JSON"), ('{"env": "hopper"}', "measured in 'hopper', not 'toy'"),
                          ('{"reference_returns": {"random": "low"}}', "expected numbers 'random' and 'expert'")):
        refs.write_text(text)
        assert cli.main(["generate", "--env", "toy", "--dataset", "random", "--n", "10", "--policies",
                         str(tmp_path / "refs"), "--out", str(tmp_path / "r.hdf5")]) == 2
        assert "reference_returns.json" in (err := capsys.readouterr().err) and message in err, err


def test_generate_twice_gives_the_same_file_digest(tmp_path, capsys):
    """The same command in two places writes byte-identical files, and prints the file's sha256."""
    import hashlib
    import re

    digests = []
    for name in ("a", "b"):
        out = tmp_path / name / "toy-random.hdf5"
        assert cli.main(["generate", "--env", "toy", "--dataset", "random", "--n", "1500", "--seed", "3",
                         "--out", str(out)]) == 0
        printed = re.search(r"sha256 ([0-9a-f]{64})", capsys.readouterr().out).group(1)
        assert printed == hashlib.sha256(out.read_bytes()).hexdigest()
        digests.append(printed)
    assert digests[0] == digests[1]
    assert cli.main(["generate", "--env", "toy", "--dataset", "random", "--n", "1500", "--seed", "4",
                     "--out", str(tmp_path / "c.hdf5")]) == 0
    assert re.search(r"sha256 ([0-9a-f]{64})", capsys.readouterr().out).group(1) != digests[0]


def test_report_delta_picks_the_wsts_column(tmp_path, capsys):
    from tests.test_stats import SYNTHETIC
    from wsts_jax.evaluation import report

    files = [report.save_result(r, tmp_path / f"r{i}.json") for i, r in enumerate(SYNTHETIC)]
    assert cli.main(["report", *files, "--delta", "hopper-medium=2.0"]) == 0
    assert "| medium | hopper | 70.0 ± 5.8 | 20.0 ± 5.8 | 2.0 |" in capsys.readouterr().out
    for bad in ("hopper-medium", "hopper-medium=x", "=0.5", "hopper-medium=nan"):
        assert cli.main(["report", *files, "--delta", bad]) == 2
        assert "expected DATASET=DELTA" in capsys.readouterr().err
    assert cli.main(["report", *files, "--delta", "hopper-medium=7"]) == 2
    assert "no wsts result at delta 7.0" in capsys.readouterr().err
