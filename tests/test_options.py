"""One source for every setting, both ways: a config's options parse back to the config (to_argv is the
inverse of the parser add_dataclass_options builds), and the experiment's plan runs each command with
exactly the settings it hashed; every tool prints its help."""

import argparse
import re
from dataclasses import asdict, replace
from pathlib import Path

import pytest

from conftest import ROOT, cli
from last_ros.experiment.config import DemoConfig
from last_ros.evaluate.config import EvalConfig, ExportConfig, SkillsConfig, VideoConfig
from last_ros.experiment.config import ExperimentConfig
from last_ros.experiment.plan import Plan, digest
from last_ros.nodes.config import RecordConfig
from last_ros.options import RunFlags, add_dataclass_options, dataclass_from_args, to_argv
from last_ros.rl.config import RLConfig
from last_ros.rl.config import ReportConfig
from last_ros.segment.llm import LLMConfig
from last_ros.tvi.config import TrainConfig


def round_trip(cfg, skip=()):
    ap = argparse.ArgumentParser()
    add_dataclass_options(ap, type(cfg), skip=skip)
    return dataclass_from_args(type(cfg), ap.parse_args(to_argv(cfg, skip=skip)))


@pytest.mark.parametrize("cfg", [
    TrainConfig(bags=["data/demos", "more.mcap"], method="bc", lam=0.01, K=12, snapshots=[2, 4], tau_final=0.1, model={"beta_logit_scale": 0.1}),
    TrainConfig(model={"pi_history": "skill", "pi_goal": False}, seed=3, compression="mdl-prior"),
    RLConfig(checkpoint="x/checkpoint.pt", method="flat", graph=True, target_kl=0.5, lr=1e-4, steps=123),
    ExperimentConfig(levels=["BabyAI-GoTo-v0"], methods=["last"], lambdas=[0.1], studies=[], quick=True,
                     rl_tasks=["BabyAI-SynthLoc-v0"]),
    ExperimentConfig(),
    EvalConfig(checkpoints=["a/checkpoint.pt", "b"], levels=["BabyAI-GoTo-v0"], in_process=True, skills=["p", "fixed"], out=Path("x/e"), action_timeout=2.5),
    RecordConfig(levels=["BabyAI-GoTo-v0", "BabyAI-Pickup-v0"], workers=2, expert_budget=10),
    DemoConfig(episodes=2, eval_max_steps=0, out=Path("/tmp/d")),
    LLMConfig(base_url="http://127.0.0.1:9/v1", timeout_s=3.0, cache_dir=Path("/tmp/c")),
    LLMConfig(cache_dir=None),  # --no-cache, the none of --cache
    ReportConfig(runs=["flat=runs/a,runs/b", "last=runs/last-s*"], target=47.0),
    ExportConfig(checkpoint="runs/train/last", out="pretrained/last.pt", demos=["data/demos", "more"]),
    VideoConfig(bags=["runs/eval/bags/last"], episodes=[0, 3], gif=True),
    SkillsConfig(checkpoint="pretrained/last.pt", demos=["runs/val"], oracle=True),
    RunFlags(progress=False),
], ids=["train", "train-model", "rl", "experiment", "defaults", "eval", "record", "demo", "llm", "llm-no-cache",
        "rl-report", "export", "video", "skills", "flags"])
def test_options_parse_back_to_the_config(cfg):
    assert round_trip(cfg) == cfg


def test_a_model_override_is_stored_only_when_given():
    ap = argparse.ArgumentParser()
    add_dataclass_options(ap, TrainConfig)
    assert dataclass_from_args(TrainConfig, ap.parse_args([])).model == {}
    given = dataclass_from_args(TrainConfig, ap.parse_args(["--pi-history", "skill"]))
    assert given.model == {"pi_history": "skill"}
    # at its default, as last-train stored it before the overrides were options: runs made then still resume
    assert dataclass_from_args(TrainConfig, ap.parse_args(["--beta-logit-scale", "1.0"])).model == {}
    with pytest.raises(SystemExit):
        ap.parse_args(["--pi-history", "skills"])
    assert dataclass_from_args(TrainConfig, ap.parse_args(["--pi-goal", "false"])).model == {"pi_goal": False}
    assert dataclass_from_args(TrainConfig, ap.parse_args(["--pi-goal", "true"])).model == {}  # its default
    with pytest.raises(SystemExit):
        ap.parse_args(["--pi-goal", "maybe"])
    with pytest.raises(ValueError, match="model"):
        to_argv(TrainConfig(model={"window": 4}))


def test_the_plan_runs_what_it_hashed(tmp_path):
    from last_ros.cli import train

    plan = Plan(ExperimentConfig(root=str(tmp_path), device="cuda:1", rl_tasks=["BabyAI-SynthLoc-v0"],
                                 studies=["warmup=0.1", "beta_logit_scale=0.1"]))
    runs = plan.runs()
    # the folders of the default experiment as the driver named them before the plan was its own module:
    # what a finished run's cache is found by
    assert runs[0].folder == tmp_path / "train" / "last-lam0.1-s0-856a97c6"
    for r in runs:
        argv = plan.train_argv(r)
        _, args = train.parse_args(argv[3:])  # after python -m last_ros.cli.train; no bags recorded yet
        got = dataclass_from_args(TrainConfig, args)
        assert argv[-1] == "--no-progress" and not args.progress and args.resume
        assert got == replace(r.config, out=str(r.folder), device="cuda:1"), r.name
        assert {k: v for k, v in asdict(got).items() if k not in ("bags", "out", "device")}.items() \
            >= r.settings.items()
        from last_ros.cli import eval as eval_cli

        for kind, levels in (("val", plan.cfg.val_levels), ("eval", list(EvalConfig().levels))):
            _, args = eval_cli.parse_args(plan.eval_argv(kind, r, [20, 40])[3:])
            ec = dataclass_from_args(EvalConfig, args)
            assert ec.out == plan.evaluation(kind, r, [20, 40]) and ec.levels == levels and ec.in_process
            assert [Path(p).name for p in ec.checkpoints] == ["checkpoint_e20.pt", "checkpoint_e40.pt"]
            assert not args.progress
            assert ec.labels == ["e20", "e40"] and ec.device == "cuda:1"
    studies = {r.name: r.config for r in runs if r.study}
    assert studies["last-lam0.1-warmup0.1-s0"].warmup == 0.1
    assert studies["last-lam0.1-beta-logit-scale0.1-s0"].model == {"beta_logit_scale": 0.1}
    choice = {"variant": ("mdl", 0.1, ""), "best": {(r.method, r.variant): (40, {}) for r in runs}}
    rl = plan.rl_runs(runs, choice)
    before = digest([{"steps": 20_000, "eval_every": 2_000, "eval_episodes": 32}, rl[0].config.checkpoint])
    assert rl[0].folder == tmp_path / f"rl-{before}" / "SynthLoc-v0" / "last-s0"  # named as before --rl-max-steps
    # RL settings name RL's folders only: adding or changing them leaves every evaluation where it is
    without = Plan(replace(plan.cfg, rl_tasks=[], rl_steps=5, rl_seeds=1))
    assert all(without.evaluation(k, r, [40]) == plan.evaluation(k, r, [40]) for r in runs for k in ("val", "eval"))
    capped = Plan(replace(plan.cfg, rl_max_steps=64)).rl_runs(runs, choice)[0]
    assert capped.config.max_steps == 64 and capped.folder != rl[0].folder
    for r in rl:
        ap = argparse.ArgumentParser()
        add_dataclass_options(ap, RLConfig)
        assert dataclass_from_args(RLConfig, ap.parse_args(plan.rl_argv(r)[3:])) == r.config
        assert Path(r.config.checkpoint).name == "checkpoint_e40.pt" and r.config.device == "cuda:1"


TOOLS = re.findall(r'"(last-[a-z-]+) = last_ros\.cli\.', (ROOT / "setup.py").read_text())


@pytest.mark.parametrize("tool", TOOLS)
def test_every_tool_prints_its_help(tool):
    """Every console script's --help, from the options its dataclass declares (a "%" in a help text once
    made argparse's formatting fail: last-rl-report --help was a traceback)."""
    r = cli(tool, "--help")
    assert r.returncode == 0 and r.stdout.startswith(f"usage: {tool}"), r.stderr[-2000:]
    assert "--" in r.stdout.split("usage:", 1)[1]  # its options are listed


def test_the_tools_are_found():
    assert len(TOOLS) >= 10 and "last-rl-report" in TOOLS


COMMANDS = ["last-record", "last-segment", "last-demo", "last-train", "last-eval", "last-experiment", "last-rl",
            "last-rl-report", "last-video", "last-export", "last-skills"]


def _entries(text: str) -> dict[str, str]:
    """--help's options section: {the option's flags and metavar: its help text}."""
    import re

    entries, key = {}, None
    for line in text.split("\n"):
        m = re.match(r"^  (-\S.*?)(?:\s{2,}(.*))?$", line)
        if m:
            key = m.group(1).strip()
            entries[key] = (m.group(2) or "").strip()
        elif key and line.startswith(" " * 8) and line.strip():
            entries[key] = (entries[key] + " " + line.strip()).strip()
        elif not line.strip() or not line.startswith(" "):
            key = None
    return entries


@pytest.mark.parametrize("command", COMMANDS)
def test_every_help_text_is_whole_and_says_each_default_once(command):
    """`--help` printed defaults twice ("(default: Table 1's) (default: BabyAI-..."), an empty default
    "(default: )" for a required option, an empty choice "{,mdl,...}", a MODEL.BETA_LOGIT_SCALE metavar, and
    options with no help at all (issue 42)."""
    import re

    r = cli(command, "--help")
    assert r.returncode == 0, r.stderr
    entries = _entries(r.stdout)
    assert entries, r.stdout
    faults = [f"{k}: no help" for k, v in entries.items() if not v and k not in ("-h, --help",)]
    faults += [f"{k}: {v}" for k, v in entries.items() if v.count("(default") > 1 or "(default: )" in v]
    faults += [f"empty choice: {m}" for m in re.findall(r"\{,[^}]*\}|\{[^}]*,\}|\{[^}]*,,[^}]*\}", r.stdout)]
    faults += [f"metavar: {m}" for m in re.findall(r"\b[A-Z][A-Z_]*\.[A-Z][A-Z_]*\b", r.stdout)]
    assert not faults, "\n".join(faults)
