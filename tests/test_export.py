"""Exported policies (ONNX through onnxruntime, StableHLO through jax.export) agree with the JAX
policy on random inputs, for every policy architecture.

Architectures: the 4 contexts x 3 heads of `policies/networks.py`, each exported as a routed
hybrid (the generalist with that context and head, and its specialists: the same head with
context none), with the three action layers: deterministic (differentiable rollouts), Gaussian
mean (PPO) without and with PPO's observation normalizer. The default suite covers every
context x head once and every action layer with every context and every head (a Latin square:
layer = (context + head) mod 3), plus tanh-squashed state-dependent Gaussians, a shared critic
encoder and a categorical policy; `-m slow` runs the full product, and BC.

Parameters and normalizer statistics are random (not the initialization, whose zero FiLM
kernels and 0.01-scaled heads would hide wiring errors): every floating leaf of the state is
drawn N(0, 0.5^2); standard deviations are drawn positive.

Tolerance: 1e-5 on max|exported - jax| / max(1, |jax|) (the issue's float32 requirement);
float32 round-off of these small nets is ~1e-7. Discrete actions must match exactly.
"""

from __future__ import annotations

import errno
import hashlib
import itertools
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from omegaconf import OmegaConf

from gensp_jax.deploy import export as ex
from gensp_jax.deploy.task_policy import Context, TaskPolicy
from gensp_jax.experiment import cli, rundir
from gensp_jax.experiment.config import validate
from gensp_jax.experiment.build import build
from gensp_jax.policies.networks import CONTEXTS, HEADS

# instruction reads token ids of a family's vocabulary: tests/test_export_images.py
VECTOR_CONTEXTS = tuple(c for c in CONTEXTS if c != "instruction")

LAYERS = {
    "deterministic": ["trainer=diffrollout"],
    "gaussian": ["trainer=ppo", "trainer.normalize_obs=false"],
    "gaussian_obs_norm": ["trainer=ppo", "trainer.normalize_obs=true"],
}
SMALL = ["policy.encoder=[8]", "policy.head_hidden=[8]", "policy.context_hidden=[4]"]
EXTRAS = {
    "tanh_state_dependent_shared": ["policy.context=descriptor", "policy.head=concat", "trainer=ppo",
                                    "trainer.tanh=true", "trainer.action_scale=2.0",
                                    "trainer.log_std=state_dependent", "trainer.share_encoder=true",
                                    "trainer.normalize_obs=true"],
    "categorical": ["experiment=bandit", "policy.context=one_hot", "policy.head=multihead"],
    "linear_skip_state_dependent": ["policy.context=descriptor", "policy.head=film", "policy.linear_skip=true",
                                    "trainer=ppo", "trainer.log_std=state_dependent"],
}


def latin_square():
    return [(c, h, list(LAYERS)[(i + j) % 3]) for i, c in enumerate(VECTOR_CONTEXTS) for j, h in enumerate(HEADS)]


def architecture_overrides(context, head, layer):
    return LAYERS[layer] + [f"policy.context={context}", f"policy.head={head}"]


def experiment(overrides, tmp="/tmp/unused_run_dir"):
    cfg = OmegaConf.to_container(cli.compose(list(overrides) + [f"run_dir={tmp}"]), resolve=True)
    return build(validate(cfg))


def random_state(exp, seed: int):
    """A population state of the experiment's shapes with random floating leaves (std leaves
    positive); integer leaves (counters) zero. Host RNG: a trace, no compile."""
    rng = np.random.default_rng(seed)
    leaves, treedef = jax.tree_util.tree_flatten_with_path(exp.abstract_state())
    out = []
    for path, leaf in leaves:
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            x = 0.5 * rng.standard_normal(leaf.shape)
            name = jax.tree_util.keystr(path).lower()
            if "std" in name and "log" not in name:
                x = np.abs(x) + 0.5
            out.append(jnp.asarray(x, leaf.dtype))
        else:
            out.append(jnp.zeros(leaf.shape, leaf.dtype))
    return jax.tree_util.tree_unflatten(treedef, out)


def hybrid_policy(overrides, seed=0):
    exp = experiment(SMALL + list(overrides))
    state = random_state(exp, seed)
    n = exp.spec.train.n_tasks
    return TaskPolicy.from_experiment(exp, state, use_specialist=np.arange(n) % 2 == 1)


def check_exports(policy, tmp_path):
    # Lowered for this machine's platform only (cpu here, cuda on a GPU): half the lowering work.
    meta = ex.export_policy(policy, str(tmp_path), batch=64, platforms=(jax.export.default_export_platform(),))
    for fmt in ex.FORMATS:
        p = meta["artifacts"][fmt]["parity"]
        assert p["ok"], (fmt, p)
        if "max_scaled_error" in p:
            assert p["max_scaled_error"] <= 1e-5, (fmt, p)
        else:
            assert p["mismatches"] == 0, (fmt, p)
    return meta


@pytest.mark.parametrize("context,head,layer", latin_square(), ids=lambda x: str(x))
def test_exports_agree_with_jax_latin_square(context, head, layer, tmp_path):
    policy = hybrid_policy(architecture_overrides(context, head, layer))
    meta = check_exports(policy, tmp_path)
    if layer == "gaussian_obs_norm":  # the normalizer's constants are in the graph and the metadata
        assert meta["normalization"]["obs"]["generalist"]["std"]


@pytest.mark.parametrize("name", sorted(EXTRAS))
def test_exports_agree_with_jax_extra_layers(name, tmp_path):
    policy = hybrid_policy(EXTRAS[name])
    meta = check_exports(policy, tmp_path)
    if name == "categorical":
        assert meta["outputs"][0]["dtype"] == "int32" and policy.layout.n_actions


@pytest.mark.slow
@pytest.mark.parametrize("context,head,layer", list(itertools.product(VECTOR_CONTEXTS, HEADS, LAYERS)),
                         ids=lambda x: str(x))
def test_exports_agree_with_jax_full_product(context, head, layer, tmp_path):
    check_exports(hybrid_policy(architecture_overrides(context, head, layer)), tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["generalist", "specialists"])
def test_exports_agree_with_jax_bc_and_pure_kinds(kind, tmp_path):
    exp = experiment(SMALL + ["trainer=bc", "trainer.demos_per_task=2", "policy.head=multihead"])
    policy = TaskPolicy.from_experiment(exp, random_state(exp, 3), kind)
    check_exports(policy, tmp_path)


def test_task_policy_batched_unbatched_and_per_sample_act():
    """TaskPolicy equals the trainers' one-sample `act` applied per sample with the family's own
    normalized descriptor (so batching, routing and descriptor standardization are right),
    batched or not; the gathered and the select-all specialist paths agree."""
    exp = experiment(SMALL + architecture_overrides("descriptor", "multihead", "gaussian_obs_norm"))
    state = random_state(exp, 1)
    fam = exp.spec.train
    route = np.arange(fam.n_tasks) % 2 == 0
    policy = TaskPolicy.from_experiment(exp, state, use_specialist=route)
    obs = 2.0 * jax.random.normal(jax.random.PRNGKey(2), (fam.n_tasks, exp.spec.env.obs_dim))
    from gensp_jax.train.base import policy_state

    gen_act, spec_act = jax.jit(exp.generalist.act), jax.jit(exp.specialist.act)
    expected = []
    for i in range(fam.n_tasks):
        if route[i]:
            s = jax.tree.map(lambda p: p[i], policy_state(state.specialists))
            expected.append(spec_act(s, obs[i], jnp.int32(0), fam.descriptor[i]))
        else:
            expected.append(gen_act(policy_state(state.generalist), obs[i], jnp.int32(i), fam.descriptor[i]))
    expected = np.stack(expected)
    batched = policy.act(obs, Context(task_id=jnp.arange(fam.n_tasks), descriptor=fam.raw_descriptor))
    one_by_one = np.stack([policy.act(obs[i], i) for i in range(fam.n_tasks)])
    select_all = jax.jit(lambda p, *x: p.apply(*x, gather=False))(
        policy, obs, jnp.arange(fam.n_tasks), jnp.asarray(fam.raw_descriptor))
    # float32: the descriptor is standardized in float32 here, in float64 by the family (~1e-7).
    np.testing.assert_allclose(batched, expected, atol=1e-5)
    np.testing.assert_allclose(one_by_one, expected, atol=1e-5)
    np.testing.assert_allclose(select_all, batched, atol=1e-6)
    near = policy.context_from_descriptor(fam.raw_descriptor + 1e-3)
    assert np.array_equal(np.asarray(near.task_id), np.arange(fam.n_tasks))
    with pytest.raises(ValueError, match="context.task_id"):
        policy.act(obs[0], Context(task_id=jnp.int32(fam.n_tasks), descriptor=fam.raw_descriptor[0]))
    with pytest.raises(ValueError, match="state: shape"):
        policy.act(np.zeros(exp.spec.env.obs_dim + 1), 0)


# ----------------------------------------------------------------------------- the CLI's files

# A finished run small enough to train in seconds (the lab family, 2 updates), hermetic caches.
TINY_RUN = ["family.horizon=6", "trainer.updates=2", "run.chunk_updates=2", "run.checkpoint_every_chunks=1",
            "eval.episodes=4", "run.progress=false", "run.plots=false", "budget.episodes_per_task=2",
            "run.compilation_cache=null", "run.program_cache=null"]
EXPORT_SCRIPT = os.path.join(os.path.dirname(sys.executable), "gensp-export")


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    from gensp_jax.experiment.run import train

    run_dir = str(tmp_path_factory.mktemp("export_runs") / "lab")
    cfg = OmegaConf.to_container(cli.compose(TINY_RUN + [f"run_dir={run_dir}"]), resolve=True)
    assert train(validate(cfg), cfg, log=lambda *a: None)["status"] == "finished"
    return run_dir


def gensp_export(*args, no_backend=False):
    """The console script in a fresh process: (exit status, stdout, stderr). `no_backend`: JAX
    gets a platform that does not exist, so anything that loads the run or compiles dies with a
    traceback (exit 1): the refusals must come before."""
    cmd = [EXPORT_SCRIPT] if os.path.exists(EXPORT_SCRIPT) else [
        sys.executable, "-c", "import sys; from gensp_jax.deploy.export import main; sys.argv[0] = 'gensp-export'; main()"]
    env = dict(os.environ, **({"JAX_PLATFORMS": "no_such_platform"} if no_backend else {}))
    p = subprocess.run(cmd + [str(a) for a in args], capture_output=True, text=True, env=env, timeout=600)
    return p.returncode, p.stdout, p.stderr


def tree(root):
    """{path relative to root: sha256} of every file, and every directory as a key ending in /."""
    out = {}
    for d, dirs, files in os.walk(root):
        for name in dirs:
            out[os.path.relpath(os.path.join(d, name), root) + "/"] = None
        for name in files:
            with open(os.path.join(d, name), "rb") as f:
                out[os.path.relpath(os.path.join(d, name), root)] = hashlib.sha256(f.read()).hexdigest()
    return out


def assert_refused(rc, out, err, flag, *fragments):
    assert rc == cli.EXIT_BAD_INPUT, (rc, out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {flag}"), err
    assert "Traceback" not in err and not out.strip(), (out, err)
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])


_LO, _HI = ex.opset_range()
_PLATFORM_LIST = ", ".join(ex.PLATFORMS)
BAD_FLAGS = {  # case: (extra args given (run_dir, tmp), the flag the message names, fragments)
    "tolerance_nan": (lambda r, t: ["--tolerance", "nan"], "--tolerance", "finite number > 0"),
    "tolerance_inf": (lambda r, t: ["--tolerance", "inf"], "--tolerance", "finite number > 0"),
    "tolerance_minus_inf": (lambda r, t: ["--tolerance=-inf"], "--tolerance", "finite number > 0"),
    "tolerance_zero": (lambda r, t: ["--tolerance", "0"], "--tolerance", "finite number > 0"),
    "tolerance_negative": (lambda r, t: ["--tolerance=-1e-5"], "--tolerance", "finite number > 0"),
    "opset_below": (lambda r, t: ["--opset", _LO - 1], "--opset", f"{_LO}..{_HI}"),
    "opset_above": (lambda r, t: ["--opset", _HI + 1], "--opset", f"{_LO}..{_HI}"),
    "platforms_unknown": (lambda r, t: ["--platforms", "cpu,gpu"], "--platforms", "'gpu'", _PLATFORM_LIST),
    "platforms_empty_entry": (lambda r, t: ["--platforms", "cpu,,cuda"], "--platforms", _PLATFORM_LIST),
    "out_is_a_file": (lambda r, t: ["--out", os.path.join(r, "config.json")], "--out", "not a directory"),
    "out_below_a_file": (lambda r, t: ["--out", os.path.join(r, "config.json", "export")], "--out",
                         "not a directory"),
    "out_name_too_long": (lambda r, t: ["--out", os.path.join(t, "new", "x" * 300)], "--out", "300 bytes"),
    "out_path_too_long": (lambda r, t: ["--out", os.path.join(t, *["y" * 200] * 21)], "--out", "too long"),
    "out_empty": (lambda r, t: ["--out", ""], "--out", "empty"),
}


@pytest.mark.parametrize("case", sorted(BAD_FLAGS))
def test_cli_refuses_bad_flags_and_out_before_loading(case, finished_run, tmp_path):
    """One line naming the flag and what it accepts, exit status 2, before the run is loaded or
    anything compiled (JAX has no backend in that process), nothing created anywhere."""
    args, flag, *fragments = BAD_FLAGS[case]
    before_run, before_tmp = tree(finished_run), tree(tmp_path)
    rc, out, err = gensp_export(finished_run, "--policy", "generalist", *args(finished_run, str(tmp_path)),
                                no_backend=True)
    assert_refused(rc, out, err, flag, *fragments)
    assert tree(finished_run) == before_run and tree(tmp_path) == before_tmp


def test_cli_refuses_a_population_the_run_did_not_train(finished_run, tmp_path):
    """--policy hybrid of a run without one: one line naming --policy, exit 2, nothing written."""
    before = tree(finished_run)
    rc, out, err = gensp_export(finished_run, "--policy", "hybrid", "--out", tmp_path / "x")
    assert_refused(rc, out, err, "--policy", "trained none", "populations.hybrid")
    assert tree(finished_run) == before and not os.path.exists(tmp_path / "x")


def test_cli_refuses_an_unwritable_out(finished_run, tmp_path):
    """A directory the process cannot create files in (probed: root passes permission bits, so
    this uses sysfs, where even root cannot create files), or create a directory in."""
    if not os.path.isdir("/sys"):
        pytest.skip("no /sys")
    try:
        os.close(os.open("/sys/.gensp_probe", os.O_CREAT | os.O_WRONLY))
        os.unlink("/sys/.gensp_probe")
        pytest.skip("/sys is writable here")
    except OSError:
        pass
    for out in ("/sys", "/sys/gensp_export_new/sub"):
        rc, stdout, err = gensp_export(finished_run, "--policy", "generalist", "--out", out, no_backend=True)
        assert_refused(rc, stdout, err, "--out", "cannot create", "/sys")
    assert not os.path.exists("/sys/gensp_export_new")


def test_cli_existing_artifacts_refused_unless_force(finished_run, tmp_path):
    """An export over existing files is refused before loading (each file of the requested
    formats' set is checked: the metadata JSON too), the files unchanged; --force replaces them
    atomically (no temp files left)."""
    out = tmp_path / "exp"
    plat = jax.export.default_export_platform()
    rc, stdout, err = gensp_export(finished_run, "--policy", "generalist", "--platforms", plat, "--out", out)
    assert rc == 0, err
    names = ex.artifact_names("generalist")
    assert sorted(os.listdir(out)) == sorted(names)
    before = tree(out)
    for fmt, first in (("all", "policy_generalist.onnx"), ("stablehlo", "policy_generalist.stablehlo"),
                       ("onnx", "policy_generalist.onnx")):
        rc, stdout, err = gensp_export(finished_run, "--policy", "generalist", "--format", fmt, "--out", out,
                                       no_backend=True)
        assert_refused(rc, stdout, err, "--out", str(out / first), "--force")
        assert tree(out) == before
    os.remove(out / "policy_generalist.onnx")  # only the JSON of the set left: still refused
    rc, stdout, err = gensp_export(finished_run, "--policy", "generalist", "--format", "onnx", "--out", out,
                                   no_backend=True)
    assert_refused(rc, stdout, err, "--out", "policy_generalist.json", "--force")

    (out / "policy_generalist.stablehlo").write_bytes(b"junk")
    (out / "policy_generalist.json").write_text("{}")
    rc, stdout, err = gensp_export(finished_run, "--policy", "generalist", "--format", "stablehlo",
                                   "--platforms", plat, "--out", out, "--force")
    assert rc == 0, err
    assert sorted(os.listdir(out)) == sorted(["policy_generalist.stablehlo", "policy_generalist.json"])
    exported, meta = ex.load_stablehlo(str(out / "policy_generalist.stablehlo"))
    assert list(meta["artifacts"]) == ["stablehlo"] and exported.platforms == (plat,)

    os.remove(out / "policy_generalist.json")
    os.mkdir(out / "policy_generalist.json")  # not a file: refused even with --force
    rc, stdout, err = gensp_export(finished_run, "--policy", "generalist", "--format", "stablehlo",
                                   "--out", out, "--force", no_backend=True)
    assert_refused(rc, stdout, err, "--out", "policy_generalist.json", "not a file")


def test_failed_export_leaves_no_files_or_directories(finished_run, tmp_path, monkeypatch, capsys):
    """A parity failure (exit 4) creates nothing; a write failure (disk full on the second
    file) is one line `error: <file>: <reason>`, exit 2, and leaves neither temp files nor the
    directories it created."""
    out = tmp_path / "new" / "a" / "b"
    args = [finished_run, "--policy", "generalist", "--format", "stablehlo", "--out", str(out),
            "--platforms", jax.export.default_export_platform()]
    monkeypatch.setattr(ex, "stablehlo_parity", lambda *a: {"ok": False, "batch_sizes": [256]})
    with pytest.raises(SystemExit) as e:
        ex.main(args)
    assert e.value.code == ex.EXIT_PARITY and not os.path.exists(tmp_path / "new")
    monkeypatch.undo()

    real, calls = rundir._write_bytes, []

    def disk_full(fd, data):
        calls.append(len(data))
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(fd, data)

    monkeypatch.setattr(rundir, "_write_bytes", disk_full)
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        ex.main(args)
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == cli.EXIT_BAD_INPUT and len(calls) == 2
    assert err == [f"error: {out / 'policy_generalist.json'}: {os.strerror(errno.ENOSPC)}"]
    assert os.listdir(tmp_path) == []


def test_write_artifacts_atomic_over_existing_files(tmp_path, monkeypatch):
    """With force, a failed write leaves the old files as they were and no temp files; a
    successful one replaces them, metadata last, with the umask's permissions."""
    (tmp_path / "a.bin").write_bytes(b"old a")
    (tmp_path / "a.json").write_bytes(b"old json")
    with pytest.raises(ex.ConfigError, match="a.bin exists; pass --force"):
        ex.check_out(str(tmp_path), ["a.bin", "a.json"])
    ex.check_out(str(tmp_path), ["a.bin", "a.json"], force=True)
    with pytest.raises(FileExistsError):
        rundir.write_files(str(tmp_path), {"a.bin": b"new a", "a.json": b"new json"}, overwrite=False)
    order = []
    real_replace = os.replace

    def replace(src, dst):
        order.append(os.path.basename(dst))
        if dst.endswith(".json"):
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        real_replace(src, dst)

    monkeypatch.setattr(ex.os, "replace", replace)
    with pytest.raises(OSError) as e:
        rundir.write_files(str(tmp_path), {"a.bin": b"new a", "a.json": b"new json"}, overwrite=True)
    monkeypatch.undo()
    assert e.value.filename == str(tmp_path / "a.json") and order == ["a.bin", "a.json"]
    assert sorted(os.listdir(tmp_path)) == ["a.bin", "a.json"]  # no temp file left
    rundir.write_files(str(tmp_path), {"a.bin": b"new a", "a.json": b"new json"}, overwrite=True)
    assert (tmp_path / "a.bin").read_bytes() == b"new a" and (tmp_path / "a.json").read_bytes() == b"new json"
    mask = os.umask(0)
    os.umask(mask)
    assert os.stat(tmp_path / "a.json").st_mode & 0o777 == 0o666 & ~mask
