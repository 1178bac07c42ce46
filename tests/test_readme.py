"""The README's Python example runs as written, and its install and test commands are `.ci/run`'s."""

import contextlib
import io
import pathlib
import re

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
