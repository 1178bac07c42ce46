"""Damaged checkpoints fall back (issue 28, item 4): a step that cannot be restored is reported in
one line and the newest step that restores is used; none restores: one ConfigError line. Tiny
states (a dict of three arrays); the damage is done to the real files orbax 0.12 writes:

    checkpoints/<step>/_CHECKPOINT_METADATA           timestamps (orbax reads it when listing)
    checkpoints/<step>/config/metadata                 the config item, JSON
    checkpoints/<step>/integrity/metadata              {"format", "sha256", "config_sha256"}
    checkpoints/<step>/state/{_METADATA,_sharding}     tree and sharding metadata, JSON
    checkpoints/<step>/state/manifest.ocdbt            the OCDBT manifest indexing the arrays
    checkpoints/<step>/state/[ocdbt.process_0/]d/<id>  OCDBT data files: zstd-compressed zarr chunks
"""

from __future__ import annotations

import glob
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gensp_jax.experiment.checkpoint import Checkpointer, DamagedCheckpoint, state_digest
from gensp_jax.experiment.config import ConfigError

CONFIG = {"trainer": {"name": "tiny"}, "seed": 0, "run": {"chunk_updates": 1}}
W = np.random.default_rng(0).standard_normal((64, 64)).astype(np.float32)  # 16 KiB: stored out of line


def state_at(step: int) -> dict:
    return {"w": jnp.asarray(W * step), "b": jnp.full(5, step, jnp.float32), "n": jnp.asarray(step, jnp.int32)}


def abstract() -> dict:
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state_at(1))


def save_steps(run_dir, steps=(1, 2, 3), config=CONFIG) -> str:
    ckpt = Checkpointer(str(run_dir), keep=10)
    for s in steps:
        ckpt.save(s, state_at(s), config)
    ckpt.close()
    return str(run_dir)


def step_dir(run_dir, step: int) -> str:
    return os.path.join(str(run_dir), "checkpoints", str(step))


def restore(run_dir, config=CONFIG, **kw):
    """(state, step, log lines), the Checkpointer closed."""
    lines = []
    ckpt = Checkpointer(str(run_dir), create=False)
    try:
        state, step = ckpt.restore(abstract(), config, log=lines.append, **kw)
    finally:
        ckpt.close()
    return jax.device_get(state), step, lines


def exactly(state, step: int) -> bool:
    want = jax.device_get(state_at(step))
    return all(state[k].dtype == want[k].dtype and np.array_equal(state[k], want[k]) for k in want)


def snapshot(root) -> dict:
    """{relative path: bytes} of every file under `root`."""
    out = {}
    for dirpath, _, files in os.walk(str(root)):
        for f in files:
            p = os.path.join(dirpath, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, str(root))] = fh.read()
    return out


def data_files(d: str) -> list[str]:
    """The OCDBT data files of a step's state large enough to hold `w`'s chunk."""
    files = glob.glob(os.path.join(d, "state", "**", "d", "*"), recursive=True)
    return [f for f in files if os.path.getsize(f) > 4096]


def truncate_data(d):
    for f in data_files(d):
        os.truncate(f, os.path.getsize(f) // 2)


def delete_metadata(d):
    for name in ("_CHECKPOINT_METADATA", "state/_METADATA", "state/manifest.ocdbt"):
        os.remove(os.path.join(d, name))


def empty_dir(d):
    shutil.rmtree(d)
    os.mkdir(d)


def flip_data(d):
    """One byte in the middle of `w`'s zstd frame: random float32s are stored as raw literals,
    so the frame still decodes, to other numbers (zstd's frames carry no checksum here)."""
    for f in data_files(d):
        with open(f, "r+b") as fh:
            fh.seek(os.path.getsize(f) // 2)
            b = fh.read(1)
            fh.seek(-1, os.SEEK_CUR)
            fh.write(bytes([b[0] ^ 0xFF]))


def corrupt_config(d):
    path = os.path.join(d, "config", "metadata")
    with open(path) as f:
        text = f.read()
    with open(path, "w") as f:
        f.write(text[:len(text) // 2])


DAMAGE = {"truncated data": truncate_data, "missing metadata": delete_metadata, "empty step dir": empty_dir,
          "flipped bytes": flip_data, "corrupt config": corrupt_config}


def test_layout_has_the_files_the_damage_targets(tmp_path):
    run = save_steps(tmp_path, steps=(1,))
    d = step_dir(run, 1)
    for name in ("_CHECKPOINT_METADATA", "config/metadata", "integrity/metadata", "state/_METADATA",
                 "state/manifest.ocdbt"):
        assert os.path.isfile(os.path.join(d, name)), name
    assert data_files(d)
    with open(os.path.join(d, "integrity", "metadata")) as f:
        record = json.load(f)
    assert record["format"] == 1 and record["sha256"] == state_digest(state_at(1))


def test_intact_checkpoints_restore_the_newest(tmp_path):
    state, step, lines = restore(save_steps(tmp_path))
    assert step == 3 and exactly(state, 3) and lines == []


@pytest.mark.parametrize("kind", list(DAMAGE))
def test_damaged_newest_falls_back_to_the_previous_step(tmp_path, kind, capsys):
    run = save_steps(tmp_path)
    DAMAGE[kind](step_dir(run, 3))
    before = snapshot(run)
    state, step, lines = restore(run)
    assert step == 2 and exactly(state, 2)
    assert len(lines) == 1 and lines[0].startswith(f"warning: checkpoint 3 in {os.path.join(run, 'checkpoints')} "
                                                   "cannot be restored (") and lines[0].endswith("restored 2 instead")
    assert "\n" not in lines[0]
    assert snapshot(run) == before  # evaluation's restore leaves the run directory as it is
    err = capsys.readouterr().err
    assert "Traceback" not in err and "Exception ignored" not in err and "absl" not in err, err


def test_flipped_bytes_are_silent_without_the_digest(tmp_path):
    """The flip test is not vacuous: orbax alone restores the flipped step, to other numbers."""
    run = save_steps(tmp_path)
    flip_data(step_dir(run, 3))
    shutil.rmtree(os.path.join(step_dir(run, 3), "integrity"))  # as written before the digest
    state, step, lines = restore(run)
    assert step == 3 and lines == [] and not exactly(state, 3)
    assert np.array_equal(state["b"], np.asarray(state_at(3)["b"])) and state["n"] == 3  # only `w` changed


def test_the_reason_is_named(tmp_path):
    run = save_steps(tmp_path)
    flip_data(step_dir(run, 3))
    corrupt_config(step_dir(run, 2))
    _, step, lines = restore(run)
    assert step == 1 and len(lines) == 2
    assert "(state digest mismatch)" in lines[0] and lines[0].startswith("warning: checkpoint 3 ")
    assert "(config: JSONDecodeError: " in lines[1] and lines[1].startswith("warning: checkpoint 2 ")


def test_a_config_that_still_parses_but_changed_is_damage(tmp_path):
    """Flipped bytes in the config item that leave valid JSON are caught by its digest: a
    fall back, not a "different config" refusal."""
    run = save_steps(tmp_path)
    path = os.path.join(step_dir(run, 3), "config", "metadata")
    with open(path) as f:
        text = f.read()
    with open(path, "w") as f:
        f.write(text.replace('"seed": 0', '"seed": 8'))
    state, step, lines = restore(run)
    assert step == 2 and exactly(state, 2) and "(config digest mismatch)" in lines[0]


def test_no_step_restores_is_one_config_error(tmp_path):
    run = save_steps(tmp_path)
    for s, kind in zip((1, 2, 3), ("truncated data", "flipped bytes", "empty step dir")):
        DAMAGE[kind](step_dir(run, s))
    before = snapshot(run)
    lines = []
    ckpt = Checkpointer(run, create=False)
    with pytest.raises(ConfigError) as e:
        ckpt.restore(abstract(), CONFIG, log=lines.append, quarantine=True)
    ckpt.close()
    msg = str(e.value)
    assert e.value.field == "checkpoint" and "\n" not in msg
    assert msg.startswith(f"checkpoint: no checkpoint in {os.path.join(run, 'checkpoints')} restores (3 tried; newest: 3: ")
    assert lines == [] and snapshot(run) == before  # nothing moved when nothing restores


def test_quarantine_moves_the_damaged_step_and_its_step_saves_again(tmp_path):
    run = save_steps(tmp_path)
    truncate_data(step_dir(run, 3))
    damaged = snapshot(step_dir(run, 3))
    others = {k: v for k, v in snapshot(run).items() if not k.startswith(os.path.join("checkpoints", "3"))}
    lines = []
    ckpt = Checkpointer(run, keep=10)
    state, step = ckpt.restore(abstract(), CONFIG, log=lines.append, quarantine=True)
    dest = os.path.join(run, "damaged_checkpoints", "3")
    assert step == 2 and exactly(jax.device_get(state), 2)
    assert len(lines) == 1 and lines[0].endswith(f"; moved it to {dest}; restored 2 instead")
    assert not os.path.exists(step_dir(run, 3)) and snapshot(dest) == damaged  # moved, byte for byte
    assert {k: v for k, v in snapshot(run).items() if not k.startswith("damaged_checkpoints")} == others
    assert ckpt.all_steps() == [1, 2] and ckpt.latest_step() == 2
    ckpt.save(3, state_at(30), CONFIG)  # the resumed run saves the quarantined step again
    ckpt.close()
    ckpt = Checkpointer(run, create=False)
    restored, step = ckpt.restore(abstract(), CONFIG, log=lines.append)
    ckpt.close()
    assert step == 3 and exactly(jax.device_get(restored), 30) and len(lines) == 1


def test_quarantine_never_overwrites(tmp_path):
    run = save_steps(tmp_path)
    os.makedirs(os.path.join(run, "damaged_checkpoints", "3"))
    empty_dir(step_dir(run, 3))
    lines = []
    ckpt = Checkpointer(run, keep=10)
    ckpt.restore(abstract(), CONFIG, log=lines.append, quarantine=True)
    ckpt.close()
    assert lines[0].endswith(f"moved it to {os.path.join(run, 'damaged_checkpoints', '3.1')}; restored 2 instead")
    assert os.path.isdir(os.path.join(run, "damaged_checkpoints", "3"))


def test_a_different_config_is_refused_without_falling_back(tmp_path):
    run = save_steps(tmp_path)
    lines = []
    ckpt = Checkpointer(run, create=False)
    with pytest.raises(ConfigError, match="written by a different config \\(differs in: seed\\)"):
        ckpt.restore(abstract(), {**CONFIG, "seed": 1}, log=lines.append, quarantine=True)
    ckpt.close()
    assert lines == [] and os.path.isdir(step_dir(run, 3))
    # The run's own keys (run.*) may differ: a resume may change them.
    _, step, _ = restore(run, {**CONFIG, "run": {"chunk_updates": 2}})
    assert step == 3


def test_a_different_dtype_is_not_cast_silently(tmp_path):
    run = save_steps(tmp_path)
    target = {**abstract(), "w": jax.ShapeDtypeStruct((64, 64), jnp.bfloat16)}
    ckpt = Checkpointer(run, create=False)
    with pytest.raises(ConfigError, match=r"newest: 3: state\['w'\] is float32\[64, 64\] on disk, "
                                          r"bfloat16\[64, 64\] expected"):
        ckpt.restore(target, CONFIG, log=lambda line: None)
    with pytest.raises(ConfigError, match="newest: 3: the state has 3 leaves on disk, 4 expected"):
        ckpt.restore({**abstract(), "z": jax.ShapeDtypeStruct((2,), jnp.float32)}, CONFIG, log=lambda line: None)
    ckpt.close()


def test_an_explicit_step_is_that_step_or_an_error(tmp_path):
    run = save_steps(tmp_path)
    state, step, lines = restore(run, step=2)
    assert step == 2 and exactly(state, 2) and lines == []
    empty_dir(step_dir(run, 3))
    with pytest.raises(ConfigError, match="checkpoint 3 in .* cannot be restored \\(config: KeyError"):
        restore(run, step=3)
    ckpt = Checkpointer(run, create=False)
    with pytest.raises(DamagedCheckpoint):
        ckpt.saved_config(3)
    assert ckpt.saved_config(2) == CONFIG
    ckpt.close()


def test_listing_a_damaged_directory(tmp_path):
    """Constructing the Checkpointer and `latest_step` do not fail on damage (orbax lists each
    integer-named directory; files, other names and unfinished tmp dirs are not steps)."""
    run = save_steps(tmp_path)
    os.remove(os.path.join(step_dir(run, 1), "_CHECKPOINT_METADATA"))
    with open(os.path.join(step_dir(run, 2), "_CHECKPOINT_METADATA"), "w") as f:
        f.write("{garbage")
    empty_dir(step_dir(run, 3))
    os.mkdir(step_dir(run, 4) + ".orbax-checkpoint-tmp-1")
    with open(step_dir(run, 5), "w") as f:
        f.write("not a step")
    os.mkdir(os.path.join(run, "checkpoints", "notes"))
    ckpt = Checkpointer(run, create=False)
    assert ckpt.all_steps() == [1, 2, 3] and ckpt.latest_step() == 3
    state, step = ckpt.restore(abstract(), CONFIG, log=lambda line: None)
    ckpt.close()
    # Timestamps only: the data and its digest are intact, so step 2 restores.
    assert step == 2 and exactly(jax.device_get(state), 2)


def test_checkpoints_written_before_the_digest_restore_unverified(tmp_path):
    """The layout before the integrity item: `state` and `config` only."""
    import orbax.checkpoint as ocp

    from gensp_jax.experiment.checkpoint import _state_handler

    directory = os.path.join(str(tmp_path), "checkpoints")
    handlers = {"state": _state_handler(ocp), "config": ocp.JsonCheckpointHandler()}
    manager = ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(max_to_keep=5),
                                    item_handlers=handlers)
    for s in (1, 2):
        manager.save(s, args=ocp.args.Composite(state=ocp.args.PyTreeSave(state_at(s)),
                                                config=ocp.args.JsonSave(CONFIG)))
    manager.wait_until_finished()
    manager.close()
    state, step, lines = restore(tmp_path)
    assert step == 2 and exactly(state, 2) and lines == []
    truncate_data(step_dir(tmp_path, 2))  # damage orbax sees is still a fall back
    state, step, lines = restore(tmp_path)
    assert step == 1 and exactly(state, 1) and len(lines) == 1


def test_sharded_state_digest_round_trips(tmp_path):
    """A state sharded over the 4 virtual devices: the digest of the host copy at save equals
    the one of the restored, resharded arrays."""
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:4]), ("d",))
    rows = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("d"))
    state = {**state_at(3), "w": jax.device_put(state_at(3)["w"], rows)}
    ckpt = Checkpointer(str(tmp_path))
    ckpt.save(3, state, CONFIG)
    ckpt.close()
    cols = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(None, "d"))
    target = {**abstract(), "w": jax.ShapeDtypeStruct((64, 64), jnp.float32, sharding=cols)}
    ckpt = Checkpointer(str(tmp_path), create=False)
    restored, step = ckpt.restore(target, CONFIG, log=pytest.fail)
    ckpt.close()
    assert step == 3 and restored["w"].sharding == cols and exactly(jax.device_get(restored), 3)


def test_size_zero_leaves_round_trip(tmp_path):
    """orbax refuses arrays of size 0 (an MJX rollout's `act: [L, 0]`): they are stored as a
    one-element stand-in and come back empty, of their dtype, the state's digest intact."""
    state = {"w": jnp.arange(3, dtype=jnp.float32), "act": jnp.zeros((4, 0), jnp.float32),
             "ids": jnp.zeros((0,), jnp.int32)}
    ckpt = Checkpointer(str(tmp_path))
    ckpt.save(1, state, CONFIG)
    ckpt.close()
    ckpt = Checkpointer(str(tmp_path), create=False)
    restored, step = ckpt.restore(jax.eval_shape(lambda: state), CONFIG)
    ckpt.close()
    assert step == 1 and state_digest(restored) == state_digest(state)
    assert restored["act"].shape == (4, 0) and restored["ids"].dtype == jnp.int32
