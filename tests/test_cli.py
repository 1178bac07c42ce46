"""`gensp-train` as Hydra's: `--help`, `--cfg`, `-m` with the default run directory, `.hydra/`
records, and bad input still one line (exit 2, nothing made) whatever the flag; the other
console scripts' argparse style.

Through the real entry points: the console script in a subprocess wherever `hydra.main` runs
(it configures the process's logging: not in the test process) or the exit status is the
point, `cli.train_main` with `sys.argv` patched where it is cheaper (a single run, bad input,
which stops before Hydra is handed anything). The runs are tiny and shared by module-scoped
fixtures.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import json
import os
import shutil
import subprocess
import sys

import pytest
import yaml

from gensp_jax.errors import ConfigError
from gensp_jax.experiment import cli, sweep_cli

BIN = os.path.dirname(sys.executable)  # the console scripts sit beside the interpreter
TINY = ["trainer.updates=20", "run.chunk_updates=20", "eval.episodes=64", "run.progress=false", "run.plots=false",
        "run.program_cache=null"]
GROUPS = ("experiment", "family", "logger", "policy", "trainer")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return f"run.compilation_cache={tmp_path_factory.mktemp('xla')}"


def gensp_train(*args, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([os.path.join(BIN, "gensp-train"), *map(str, args)], capture_output=True, text=True,
                          timeout=600, cwd=cwd, stdin=subprocess.DEVNULL)


def train_main(argv, monkeypatch, capsys) -> tuple[int, str, str]:
    """`gensp-train ARGV` in this process: (exit status, stdout, stderr)."""
    monkeypatch.setattr(sys, "argv", ["gensp-train", *argv])
    code = 0
    try:
        cli.train_main()
    except SystemExit as e:
        code = e.code or 0
    out = capsys.readouterr()
    return code, out.out, out.err


def assert_one_line(code: int, err: str, *needles: str) -> None:
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), (code, err)
    assert "Traceback" not in err and all(n in err for n in needles), err


def read_yaml(path):
    with open(path) as f:
        return yaml.safe_load(f)


def read_json(path):
    with open(path) as f:
        return json.load(f)


# ----------------------------------------------------------------------------- multirun


@pytest.fixture(scope="module")
def multirun(tmp_path_factory, cache):
    """`gensp-train -m experiment=seed_lab seed=0,1` with the default run directory, in a fresh
    working directory: the one sweep directory it made."""
    cwd = tmp_path_factory.mktemp("multirun")
    proc = gensp_train("-m", "experiment=seed_lab", "seed=0,1", *TINY, cache, cwd=cwd)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert os.listdir(cwd) == ["multirun"] and os.listdir(cwd / "multirun") == ["seed_lab"]
    (stamp,) = os.listdir(cwd / "multirun" / "seed_lab")
    return cwd / "multirun" / "seed_lab" / stamp, proc


def test_multirun_of_two_seeds_gives_two_finished_dirs(multirun):
    sweep_dir, proc = multirun
    assert sorted(os.listdir(sweep_dir)) == ["0", "1", "multirun.yaml"]
    for job in (0, 1):
        run_dir = sweep_dir / str(job)
        assert read_json(run_dir / "report.json")["status"] == "finished"
        assert read_json(run_dir / "config.json")["seed"] == job
        assert read_json(run_dir / "config.json")["run_dir"] == str(run_dir)
        assert f"seed={job}" in read_yaml(run_dir / ".hydra" / "overrides.yaml")
        assert read_yaml(run_dir / ".hydra" / "hydra.yaml")["hydra"]["runtime"]["output_dir"] == str(run_dir)
        assert read_yaml(run_dir / ".hydra" / "config.yaml")["seed"] == job
        assert f"run directory: {run_dir}" in proc.stdout


def test_sweep_report_reads_the_multirun_dir(multirun, capsys):
    sweep_dir, _ = multirun
    sweep_cli.sweep_report_main([str(sweep_dir), "--no-plots"])
    study = read_json(sweep_dir / "sweep_report.json")
    assert study["n_points"] == 2 and sorted(p["seed"] for p in study["points"]) == [0, 1]


def test_a_job_that_diverges_lets_the_others_run(tmp_path, cache):
    """Under -m a failing job is one line naming it, the others still run, and the exit status
    is the first failure's (3: diverged)."""
    a_values = "family.a_values=[0.8,0.875,0.95,1.025,1e30]"  # the lab's N=5: the multirun's programs
    proc = gensp_train("-m", "seed=0,1", a_values, *TINY, cache, "hydra.sweep.dir=sw", cwd=tmp_path)
    err = [line for line in proc.stderr.splitlines() if line.startswith("error: ")]
    assert proc.returncode == 3 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert [line[:13] for line in err] == ["error: job 0 ", "error: job 1 "] and all("non-finite" in e for e in err)
    assert sorted(os.listdir(tmp_path / "sw")) == ["0", "1", "multirun.yaml"]  # diverged runs keep their metrics


# ----------------------------------------------------------------------------- single run


@pytest.fixture(scope="module")
def single_run(tmp_path_factory, cache):
    """One run with the default run directory (runs/<name>/<time>), in this process."""
    cwd = tmp_path_factory.mktemp("single")
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(cwd)
        mp.setattr(sys, "argv", ["gensp-train", *TINY, cache, "seed=3", "logger=[jsonl]"])
        cli.train_main()
    (stamp,) = os.listdir(cwd / "runs" / "seed_lab")
    return cwd / "runs" / "seed_lab" / stamp


def test_a_single_run_keeps_its_hydra_record(single_run):
    record = single_run / ".hydra"
    assert sorted(os.listdir(record)) == ["config.yaml", "hydra.yaml", "overrides.yaml"]
    assert read_yaml(record / "overrides.yaml")[-2:] == ["seed=3", "logger=[jsonl]"]
    assert read_yaml(record / "config.yaml")["run_dir"] == "${hydra:runtime.output_dir}"  # composed, unresolved
    assert read_yaml(record / "hydra.yaml")["hydra"]["runtime"]["output_dir"] == str(single_run)
    assert read_json(single_run / "report.json")["status"] == "finished"


def test_a_resume_overwrites_the_record(single_run, cache, tmp_path, monkeypatch, capsys):
    """The record tells the invocation that last wrote the run, as report.json does."""
    run_dir = shutil.copytree(single_run, tmp_path / "run")
    code, _, err = train_main([*TINY, cache, "seed=3", f"run_dir={run_dir}", "eval.episodes=32"], monkeypatch, capsys)
    assert code == 0, err
    assert read_yaml(run_dir / ".hydra" / "overrides.yaml")[-2:] == [f"run_dir={run_dir}", "eval.episodes=32"]
    assert read_yaml(run_dir / ".hydra" / "hydra.yaml")["hydra"]["runtime"]["output_dir"] == str(run_dir)


# ----------------------------------------------------------------------------- Hydra's flags


def test_help_lists_the_groups_and_the_keys(tmp_path):
    proc = gensp_train("--help", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = proc.stdout
    groups = cli.config_groups()
    for group in GROUPS:
        assert f"{group}: {', '.join(groups[group])}" in out, group
    keys = out.split("== Keys")[1].split("== The composed config")[0]
    config = read_yaml(os.path.join(cli.CONFIG_DIR, "config.yaml"))
    for section, value in config.items():  # every key of the primary config has its line
        if section in ("defaults", "hydra"):
            continue
        for name in [section] if not isinstance(value, dict) else [f"{section}.{k}" for k in value]:
            assert name.split(".")[-1] in keys, name
    assert "\n  lr: 0.02\n" in out  # the composed config follows
    assert os.listdir(tmp_path) == []


def test_cfg_job_prints_the_composed_config(tmp_path):
    proc = gensp_train("--cfg", "job", "seed=7", "policy=film", "trainer.lr=0.5", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    config = yaml.safe_load(proc.stdout)
    assert config["seed"] == 7 and config["trainer"]["lr"] == 0.5 and config["policy"]["head"] == "film"
    assert "hydra" not in config and config["run_dir"] == "${hydra:runtime.output_dir}"
    proc = gensp_train("seed=7", "--cfg=job", "--resolve", cwd=tmp_path)  # flags anywhere
    assert proc.returncode == 0 and yaml.safe_load(proc.stdout)["run_dir"].startswith("runs/seed_lab/"), proc.stderr
    proc = gensp_train("--cfg", "hydra", cwd=tmp_path)
    assert proc.returncode == 0 and yaml.safe_load(proc.stdout)["hydra"]["sweep"]["subdir"] == "${hydra.job.num}"
    assert os.listdir(tmp_path) == []


def test_version(monkeypatch, capsys):
    code, out, _ = train_main(["--version"], monkeypatch, capsys)
    assert code == 0 and out.startswith("gensp-train ") and "Hydra" in out


# ----------------------------------------------------------------------------- bad input


BAD = [
    (["-m", "family=scalar_linear,nope"], "family: unknown 'nope'; allowed:"),
    (["-m", "family=choice(scalar_linear,nope)", "seed=0,1"], "family: unknown 'nope'"),
    (["-m", "logger=[tensorboard,nope]"], "logger: unknown 'nope'; allowed: jsonl, tensorboard, wandb"),
    (["-m", "seed=0,1", "trainer.lr=fast"], "trainer.lr: must be a number, got 'fast'"),
    (["-m", "trainer.lr=0.1,fast"], "trainer.lr: must be a number, got 'fast'"),
    (["-m", "seed=0,1", "family.nope=1"], "family.nope: unknown key"),
    (["-m", "seed=0,1", "run_dir=shared"], "run_dir: jobs 0 and 1 of this multirun would share shared"),
    (["-m", "hydra.sweep.subdir=a,b"], "a multirun cannot sweep Hydra's own config"),
    (["-m", "seed=0,1", "family.a_values=[1,2"], "family.a_values: cannot parse '[1,2'"),
    (["--cfg", "job", "family=nope"], "family: unknown 'nope'"),
    (["--cfg", "job", "trainer.lr=fast"], "trainer.lr: must be a number, got 'fast'"),
    (["--cfg", "job", "family.nope=1"], "family.nope: unknown key"),
    (["--help", "policy=nope"], "policy: unknown 'nope'"),
    (["seed=0,1"], "seed: 0,1 is a sweep: run it with -m"),
    (["-m", "--cfg", "job"], "--multirun and --cfg do not go together"),
    (["--resolve"], "--resolve goes with --cfg or --help"),
    (["--bogus"], "unrecognized arguments: --bogus"),
    (["-cd", "somewhere"], "--config-dir is not supported"),
    (["--cfg", "everything"], "invalid choice: 'everything'"),
]


@pytest.mark.parametrize("argv,message", BAD, ids=lambda v: " ".join(v) if isinstance(v, list) else "")
def test_bad_input_is_one_line_and_makes_nothing(argv, message, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    code, _, err = train_main(argv + TINY, monkeypatch, capsys)
    assert_one_line(code, err, message)
    assert os.listdir(tmp_path) == []


def test_bad_sweep_through_the_console_script(tmp_path):
    proc = gensp_train("-m", "family=scalar_linear,nope", "seed=0,1", cwd=tmp_path)
    assert_one_line(proc.returncode, proc.stderr, "family: unknown 'nope'")
    assert os.listdir(tmp_path) == []


def test_group_options_lists_and_sweeps():
    cli.check_group_overrides(["logger=[tensorboard,wandb]", "logger=null"], sweeps=False)
    cli.check_group_overrides(["family=scalar_linear,joint2", "experiment=glob(seed_*)", "policy=choice(film,one_hot)",
                               "seed=range(0,3)", "logger=[tensorboard],[tensorboard,wandb]", "+trainer=ppo", "~policy"])
    for args, sweeps, message in ((["logger=[tensorboard,wandb,nope]"], False, "logger: unknown 'nope'"),
                                  (["policy=film,null"], True, "policy: a run needs one"),
                                  (["family=scalar_linear,joint2"], False, "family: scalar_linear,joint2 is a sweep")):
        with pytest.raises(ConfigError, match=message):
            cli.check_group_overrides(args, sweeps=sweeps)


# ----------------------------------------------------------------------------- the other scripts


SCRIPTS = {ep.name: ep.value for ep in importlib.metadata.entry_points(group="console_scripts")
           if ep.value.startswith("gensp_jax.") and ep.name != "gensp-train"}


def test_the_other_scripts_are_the_argparse_ones():
    assert set(SCRIPTS) == {"gensp-eval", "gensp-compare", "gensp-export", "gensp-sweep", "gensp-sweep-report",
                            "gensp-render"}


@pytest.mark.parametrize("name", SCRIPTS)
def test_the_argparse_scripts_share_one_style(name, capsys):
    """`-h` prints the whole help (exit 0); a usage error is one line (exit 2)."""
    module, function = SCRIPTS[name].split(":")
    main = getattr(importlib.import_module(module), function)
    with pytest.raises(SystemExit) as exit_info:
        main(["-h"])
    out = capsys.readouterr().out
    assert exit_info.value.code == 0 and out.startswith(f"usage: {name}")
    with pytest.raises(SystemExit) as exit_info:
        main(["--no-such-flag", "x"])
    assert_one_line(exit_info.value.code, capsys.readouterr().err, f"{name}: unrecognized arguments: --no-such-flag",
                    f"(see {name} -h)")
