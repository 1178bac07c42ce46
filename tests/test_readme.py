"""The README's Python example runs as written, and its install and test commands are `.ci/run`'s."""

import contextlib
import io
import json
import os
import pathlib
import re
import shlex
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def section(title: str) -> str:
    """The text of the README's `## title` section, up to the next `## ` heading."""
    match = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", README, re.S | re.M)
    assert match, f"README has no section {title!r}"
    return match.group(1)


def code_blocks(text: str, lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```", text, re.S | re.M)


def test_python_example_runs():
    (example,) = code_blocks(section("Python example"), "python")
    namespace = {"__name__": "readme_example"}
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(example, "README.md:Python example", "exec"), namespace)
    lines = out.getvalue().splitlines()
    assert [line.split()[0] for line in lines] == ["generalist", "specialists"], lines
    s, J_opt = namespace["s"], namespace["J_opt"]
    # The example's own claim: the trained specialists (the last population printed) are within
    # a few percent of the exact optimum, well inside the Monte Carlo noise of 512 episodes.
    assert abs(s["mean"] - float(J_opt.mean())) < 0.05 * abs(float(J_opt.mean())) + 3 * s["mean_stderr"]
    assert namespace["metrics"]["generalist"]["loss"].shape == (100,)


def test_install_and_test_commands_are_the_ci_ones():
    """`.ci/run` runs exactly the README's install and test commands."""
    (block,) = [b for b in code_blocks(section("Set-up, main job, tests"), "bash") if "pip install" in b]
    commands = [line.split("   #")[0].strip() for line in block.splitlines() if line.strip()]
    install, main_job, tests = commands
    ci = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()
          if line.strip() and not line.startswith(("#", "set ", "cd "))]
    assert ci == [install, tests]
    assert main_job == ".venv/bin/gensp-train"


def test_links_and_anchors_resolve():
    """Relative links point at files that exist; the heading other files cite stays."""
    for target in re.findall(r"\]\(((?!https?:|#)[^)]+)\)", README):
        assert (ROOT / target).exists(), target
    headings = {re.sub(r"[^a-z0-9 -]", "", h.lower()).replace(" ", "-")
                for h in re.findall(r"^#+ (.+)$", README, re.M)}
    for anchor in re.findall(r"\]\(#([^)]+)\)", README):
        assert anchor in headings, anchor
    assert "## Several devices and hosts" in README  # gensp_jax/configs/config.yaml cites it


def own_robot_command(route: str) -> str:
    """The one `gensp-train` command of the "Your own robot" route `route` (its family)."""
    (cmd,) = [line for block in code_blocks(section("Your own robot"), "bash") for line in block.splitlines()
              if "gensp-train" in line and route in line]
    return cmd


def run_as_written(cmd: str, cwd) -> list[dict]:
    """Run a README command line in `cwd` (its `VAR=value` prefixes as the environment, the
    repository's `.venv/bin/...` as this interpreter's); -> the reports it wrote."""
    words = shlex.split(cmd)
    env = dict(os.environ)
    while "=" in words[0] and not words[0].startswith("."):
        key, _, value = words.pop(0).partition("=")
        env[key] = os.path.abspath(os.path.join(cwd, value))
    assert words[0].startswith(".venv/bin/")
    words[0] = os.path.join(os.path.dirname(sys.executable), words[0][len(".venv/bin/"):])
    out = subprocess.run(words, cwd=cwd, env=env, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    return [json.loads(p.read_text()) for p in pathlib.Path(cwd).glob("runs/*/*/report.json")]


def test_own_robot_mjcf_route_runs_as_written(tmp_path):
    """The README's MJCF file and command, as written: 4 tasks of the file's arm."""
    (xml,) = code_blocks(section("Your own robot"), "xml")
    name = re.match(r"<!-- (\S+) -->", xml).group(1)
    (tmp_path / name).write_text(xml)
    (report,) = run_as_written(own_robot_command("family=mjcf"), tmp_path)
    assert report["family"] == "mjcf:arm.xml" and report["n_tasks"] == 4
    assert [k for k in report["tasks"][0] if ":" in k] == ["body:upper_arm.mass", "joint:shoulder.damping"]


def test_own_robot_python_route_runs_as_written(tmp_path):
    """The README's Python family module and command, as written."""
    (module,) = [b for b in code_blocks(section("Your own robot"), "python") if "def make_family" in b]
    (tmp_path / "my_family.py").write_text(module)
    (report,) = run_as_written(own_robot_command("family._target_"), tmp_path)
    assert [t["a"] for t in report["tasks"]] == pytest.approx([0.75, 0.8833333, 1.0166667, 1.15])


@pytest.mark.slow
def test_own_robot_playground_route_runs_as_written(tmp_path):
    """The README's Playground command, as written (the playground extra)."""
    pytest.importorskip("mujoco_playground")
    (report,) = run_as_written(own_robot_command("family=playground"), tmp_path)
    assert report["family"] == "playground:CartpoleBalance" and report["n_tasks"] == 4
    assert report["obs_layout"] == [{"key": "obs", "shape": [5]}]


def test_notebook_example_runs(tmp_path, monkeypatch):
    """The README's notebook block as written (in a scratch working directory)."""
    (example,) = code_blocks(section("In a notebook"), "python")
    monkeypatch.chdir(tmp_path)
    namespace = {"__name__": "readme_notebook"}
    with contextlib.redirect_stdout(io.StringIO()):
        exec(compile(example, "README.md:In a notebook", "exec"), namespace)
    result, again = namespace["result"], namespace["again"]
    assert result.report == again.report and namespace["u"].shape == (1,) and namespace["U"].shape == (2, 1)
    assert len(namespace["steps"]) == len(result.metrics) == 100 // 20
