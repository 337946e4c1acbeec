"""One end-to-end run of each quick CLI command, and the settings scheme (--set, --config)."""

from __future__ import annotations

import gzip
import json
import subprocess
import sys

import pytest

import tpp.cli
from tpp import __version__
from tpp.cli import SHORTHANDS, build_parser, main, parse_seeds, settings_from_args
from tpp.config import CostWeights, PlannerConfig
from tpp.eval.experiment import Manifest, commit_warning
from tpp.eval.runner import EvalConfig
from tpp.settings import leaf_fields

SCENE = "synthetic:highway?seed=0"


def settings(argv: list[str]) -> EvalConfig:
    return settings_from_args(build_parser().parse_args(argv))


def test_version(capsys):
    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0
    assert capsys.readouterr().out.strip() == f"tpp {__version__}" == "tpp 0.1.0"


def test_plan_writes_the_plan_json(tmp_path, capsys):
    out = tmp_path / "plan.json"
    argv = ["plan", "--scene", SCENE, "--predictor", "cv", "--json", str(out)]
    assert main([*argv, "--set", "planner.sampler.max_children=4"]) == 0
    data = json.loads(out.read_text())
    assert len(data["ego_tree"]["stages"]) == 2
    assert (
        "collision" in data["plan"]["cost_terms"]
        and "route_heading" not in data["plan"]["cost_terms"]
    )
    assert data["ego_tree"]["stages"][0]["states"]  # at most 4 children of the root
    assert len(data["ego_tree"]["stages"][0]["states"]) <= 4
    assert "cost terms of the plan" in capsys.readouterr().out


def test_sim_one_second(tmp_path):
    out = tmp_path / "metrics.json"
    argv = ["sim", "--scene", SCENE, "--predictor", "cv", "--duration", "1", "--json", str(out)]
    assert main(argv) == 0
    assert json.loads(out.read_text())["progress_m"] > 0


def test_eval_on_a_tiny_synthetic_scene(tmp_path):
    argv = ["eval", "--scenes", SCENE, "--planners", "ncg", "--predictor", "cv"]
    argv += ["--seeds", "0-1", "--duration", "0.5", "--out", str(tmp_path)]
    assert main(argv) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["planners"]["ncg"]["episodes"] == 2


def test_eval_has_no_seed_flag_and_sim_no_seeds(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["eval", "--scenes", "x", "--out", "y", "--seed", "3"])
    with pytest.raises(SystemExit):
        build_parser().parse_args(["sim", "--seeds", "0,1"])
    assert "unrecognized arguments" in capsys.readouterr().err


def test_seeds_lists_and_ranges():
    assert parse_seeds("0,1,2") == (0, 1, 2)
    assert parse_seeds("0-4") == (0, 1, 2, 3, 4)
    assert parse_seeds("0-1,7") == (0, 1, 7)
    assert settings(["eval", "--scenes", "x", "--out", "y", "--seeds", "3-5"]).seeds == (3, 4, 5)


def test_set_reaches_any_nested_field_typed_from_its_annotation():
    config = settings(
        [
            "eval", "--scenes", "x", "--out", "y",
            "--set", "planner.cost.collision=800",
            "--set", "planner.sampler.accels=-3,0,1.5",
            "--set", "planner.sampler.use_neighbour_lanes=false",
            "--set", "sim.idm.time_headway=1.5",
            "--set", "sim.spawn=2",
        ]
    )  # fmt: skip
    assert config.planner.cost.collision == 800.0
    assert config.planner.sampler.accels == (-3.0, 0.0, 1.5)
    assert config.planner.sampler.use_neighbour_lanes is False
    assert config.sim.idm.time_headway == 1.5 and config.sim.spawn == 2
    assert config.planner.cost.offroad == CostWeights().offroad  # the rest at its default


def test_shorthands_set_the_same_fields_and_set_wins():
    config = settings(["sim", "--duration", "3", "--no-policy", "--unconditioned", "--seed", "7"])
    assert config.sim.duration == 3.0 and not config.sim.follow_policy and config.sim.seed == 7
    assert not config.planner.predictor.is_ego_conditioned
    assert settings(["plan", "--seed", "5"]).planner.sampler.seed == 5
    both = settings(["sim", "--duration", "3", "--set", "sim.duration=2"])
    assert both.sim.duration == 2.0
    fields = leaf_fields(EvalConfig)
    assert all(shorthand.setting in fields for shorthand in SHORTHANDS)


def test_config_file_under_flags_over_defaults(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text("seeds = [1, 2]\n[planner.cost]\ncollision = 700\n[sim]\nduration = 4\n")
    config = settings(["eval", "--scenes", "x", "--out", "y", "--config", str(path)])
    assert config.planner.cost.collision == 700.0 and config.sim.duration == 4.0
    assert config.seeds == (1, 2)
    argv = ["eval", "--scenes", "x", "--out", "y", "--config", str(path)]
    assert settings([*argv, "--duration", "6"]).sim.duration == 6.0
    assert settings([*argv, "--set", "planner.cost.collision=900"]).planner.cost.collision == 900


def test_default_spawn_is_four_on_the_builtin_simulator():
    assert settings(["sim"]).sim.spawn == 4
    assert settings(["eval", "--scenes", "x", "--out", "y", "--sim", "sumo"]).sim.spawn == 0


def test_setting_errors_name_the_field(tmp_path, capsys):
    assert main(["plan", "--scene", SCENE, "--set", "planner.cost.colision=1"]) == 2
    err = capsys.readouterr().err
    assert "unknown setting 'planner.cost.colision'" in err and "planner.cost.collision" in err
    assert main(["plan", "--scene", SCENE, "--set", "planner.cost.collision=abc"]) == 2
    assert "planner.cost.collision: cannot read 'abc' as float" in capsys.readouterr().err
    assert main(["plan", "--scene", SCENE, "--set", "planner.cost.collision=-1"]) == 2
    err = capsys.readouterr().err
    assert "planner.cost.collision=-1.0: CostWeights.collision must be >= 0" in err
    assert main(["sim", "--scene", SCENE, "--duration", "-5"]) == 2
    assert (
        "sim.duration=-5.0: SimConfig.duration must be > 0 [s], got -5.0" in capsys.readouterr().err
    )
    assert main(["plan", "--scene", SCENE, "--set", "sim.duration=2"]) == 2
    assert "tpp plan reads no sim.duration" in capsys.readouterr().err
    assert main(["plan", "--scene", SCENE, "--set", "planner.cost.collision"]) == 2
    assert "NAME=VALUE" in capsys.readouterr().err
    path = tmp_path / "bad.toml"
    path.write_text("[planner.cost]\nroute_heading = 1.0\n")
    assert main(["plan", "--scene", SCENE, "--config", str(path)]) == 2
    assert "unknown setting 'planner.cost.route_heading'" in capsys.readouterr().err
    path.write_text('[planner.cost]\ncollision = "high"\n')
    assert main(["plan", "--scene", SCENE, "--config", str(path)]) == 2
    assert "planner.cost.collision: 'high' is not float" in capsys.readouterr().err


def test_config_show_prints_the_defaults_as_toml(capsys):
    import tomllib

    assert main(["config", "show", "--set", "planner.cost.collision=800"]) == 0
    data = tomllib.loads(capsys.readouterr().out)
    assert data["planner"]["cost"]["collision"] == 800.0
    assert data["planner"]["sampler"]["accels"] == list(PlannerConfig().sampler.accels)
    assert data["sim"]["spawn"] == 4 and data["seeds"] == [0]


def test_help_lists_the_settings_and_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["eval", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--set NAME=VALUE" in text and "tpp config show" in text
    assert "sim.duration, default 8.0" in text


def test_experiment_rerun_from_a_manifest(tmp_path, capsys):
    out = tmp_path / "plan.json"
    manifest = tmp_path / "run.json"
    command = ["tpp", "plan", "--scene", SCENE, "--predictor", "cv", "--json", str(out)]
    record = {"name": "tiny", "command": command, "commit": "0000000", "seeds": [], "out": ""}
    manifest.write_text(json.dumps(record))
    assert main(["experiment", "rerun", str(manifest), "--dry-run"]) == 0
    captured = capsys.readouterr()
    assert "tpp plan --scene" in captured.out and not out.exists()
    assert "made at commit 0000000" in captured.err
    assert main(["experiment", "rerun", str(manifest)]) == 0
    assert out.exists()
    # a script runs as a subprocess, with `python` this interpreter
    script = tmp_path / "script.py"
    script.write_text(f"open({str(tmp_path / 'ran.txt')!r}, 'w').write('yes')\n")
    manifest.write_text(json.dumps({**record, "command": ["python", str(script)]}))
    assert main(["experiment", "rerun", str(manifest)]) == 0
    assert (tmp_path / "ran.txt").read_text() == "yes"
    manifest.write_text(json.dumps({"name": "bad", "command": [], "extra": 1}))
    assert main(["experiment", "rerun", str(manifest)]) == 2


def test_commit_warning():
    manifest = Manifest(name="m", command=("tpp",), commit="abc1234")
    assert commit_warning(manifest, "abc1234def") == ""
    assert "made at commit abc1234" in commit_warning(manifest, "fff0000")
    assert "names no commit" in commit_warning(Manifest(name="m", command=("tpp",)), "abc")


def test_console_script_version():
    done = subprocess.run(
        [sys.executable, "-m", "tpp.cli", "--version"], capture_output=True, text=True
    )
    assert done.stdout.strip() == "tpp 0.1.0"


def test_cli_sim_writes_a_gif(tmp_path):
    gif = tmp_path / "episode.gif"
    code = main(
        [
            "sim",
            "--scene",
            "synthetic:intersection?seed=1",
            "--planner",
            "tpp",
            "--predictor",
            "kinematic",
            "--duration",
            "1.0",
            "--gif",
            str(gif),
        ]
    )
    assert code == 0 and gif.stat().st_size > 10_000


def test_cli_demo(tmp_path, capsys):
    from PIL import Image

    assert main(["demo", "--out", str(tmp_path), "--duration", "1.0"]) == 0
    assert "score missing" not in capsys.readouterr().out  # every drive is scored
    with Image.open(tmp_path / "demo.gif") as gif:
        assert gif.size == (1500, 700) and gif.n_frames == 6  # steps 0, 2, ..., 10
    text = (tmp_path / "demo.md").read_text()
    assert text.startswith("# tpp demo: contingency:lead-brake?seed=0, predictor learned, 1 s")
    assert "![TPP, NCR and NCG side by side](demo.gif)" in text
    assert all(f"| {name} |" in text for name in ("tpp", "ncr", "ncg"))
    assert "one panel per planner: TPP" in text and "NCR" in text and "NCG" in text
    assert "percent of the" in text
    assert "| planner | score |" in text and "nuPlan-style closed-loop score" in text


def test_cli_sim_refuses_a_negative_brake_rate(capsys):
    code = main(["sim", "--scene", "synthetic:highway?seed=0", "--brake-rate", "-1"])
    assert code == 2
    assert "brake_rate must be >= 0" in capsys.readouterr().err


def test_cli_passes_the_inattentive_share(capsys):
    from tpp.cli import build_parser, settings_from_args

    args = build_parser().parse_args(["eval", "--scenes", "x", "--out", "y"])
    assert settings_from_args(args).sim.inattentive == 0.0
    args = build_parser().parse_args(["sim", "--inattentive", "0.25"])
    assert settings_from_args(args).sim.inattentive == 0.25
    code = main(["sim", "--scene", "synthetic:highway?seed=0", "--inattentive", "2"])
    assert code == 2
    assert "inattentive must be in [0, 1]" in capsys.readouterr().err


def test_cli_reads_the_training_settings_without_torch():
    script = (
        "import sys\n"
        "from tpp.cli import build_parser\n"
        "from tpp.commands_learning import train_settings_from_args\n"
        "args = build_parser().parse_args(['train', '--set', 'model.hidden=32'])\n"
        "assert train_settings_from_args(args).model.hidden == 32\n"
        "assert 'torch' not in sys.modules, 'the command line imported torch'\n"
    )
    subprocess.run([sys.executable, "-c", script], check=True)


def test_eval_exits_non_zero_when_no_episode_succeeds(tmp_path, capsys):
    bad = tmp_path / "text.pkl"
    bad.write_text("not a pickle")
    argv = ["eval", "--scenes", str(bad), "--planners", "tpp", "--predictor", "cv"]
    assert main([*argv, "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert f"failed: {bad}||tpp|cv|0: ValueError: cannot read {bad}" in err
    assert "no episode succeeded (1 failed)" in err


def test_eval_refuses_an_empty_folder_and_an_unknown_predictor_before_running(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    out = tmp_path / "out"
    assert main(["eval", "--scenes", str(tmp_path / "empty"), "--out", str(out)]) == 2
    assert "no scene files (.pkl, .xml, .xml.gz) in the folder" in capsys.readouterr().err
    assert main(["eval", "--scenes", SCENE, "--predictor", "foo", "--out", str(out)]) == 2
    assert "unknown predictor(s) foo" in capsys.readouterr().err
    assert not out.exists()


def test_eval_interrupted_says_how_to_resume(tmp_path, monkeypatch, capsys):
    def interrupted(*args, on_result, **kwargs):
        on_result({})
        raise KeyboardInterrupt

    monkeypatch.setattr(tpp.cli, "evaluate", interrupted)
    (tmp_path / "episodes.jsonl").write_text('{"key": "a", "planner": "tpp"}\n')
    assert main(["eval", "--scenes", SCENE, "--out", str(tmp_path)]) == 130
    err = capsys.readouterr().err
    assert "interrupted: 1 episodes kept" in err and "rerun the same command to resume" in err


def test_eval_progress_counts_what_is_left(tmp_path, monkeypatch):
    starts = []
    monkeypatch.setattr(tpp.cli.tqdm, "refresh", lambda bar, *a, **k: starts.append(bar.total))
    argv = ["eval", "--scenes", SCENE, "--planners", "tpp,ncg", "--predictor", "cv"]
    argv += ["--duration", "0.5", "--out", str(tmp_path)]
    assert main([*argv, "--seeds", "0"]) == 0
    assert main([*argv, "--seeds", "0,1,2"]) == 0  # two episodes done, four left
    totals = [total for total in starts if total is not None]
    assert totals[0] == 2 and 4 in totals and 6 not in totals


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["eval", "--scenes", SCENE, "--out", "x", "--workers", "0"], "--workers: must be >= 1"),
        (["plan", "--png", "plan.jpgx"], "--png: plan.jpgx: want a .png file"),
        (["sim", "--gif", "/no-such-folder/s.gif"], "no folder /no-such-folder"),
        (["bench", "--out", "bench.txt"], "want a .json file"),
    ],
)
def test_arguments_are_checked_when_parsed(argv, message, capsys):
    with pytest.raises(SystemExit) as done:
        main(argv)
    assert done.value.code == 2 and message in capsys.readouterr().err


def test_unreadable_scene_files_name_the_file(tmp_path, capsys):
    text = tmp_path / "text.pkl"
    text.write_text("hello")
    cut = tmp_path / "cut.xml.gz"
    cut.write_bytes(gzip.compress(b"<CommonRoad>" * 100)[:30])
    for path, what in ((text, "UnpicklingError"), (cut, "EOFError")):
        assert main(["plan", "--scene", str(path)]) == 2
        assert f"cannot read {path}: {what}" in capsys.readouterr().err
    assert main(["plan", "--scene", str(tmp_path)]) == 2
    assert f"{tmp_path} is a folder" in capsys.readouterr().err
    assert main(["plan", "--scene", "synthetic:highway?seed=0&num_agents=-3"]) == 2
    assert "num_agents must be >= 0, got -3" in capsys.readouterr().err
